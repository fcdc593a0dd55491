//! The `meta/segments.parquet` sidecar: one row per annotated subtask (DESIGN §3.2).
//!
//! | column          | type          |
//! |-----------------|---------------|
//! | `episode_index` | int64         |
//! | `segment_index` | int64         |
//! | `command`       | string        |
//! | `onset_frame`   | int64         |
//! | `tau_frame`     | int64, null when the subtask did not complete |
//! | `success`       | bool          |
//! | `kind`          | string, `"demo"` or `"rollout"` |

use crate::error::{DataError, Origin, Result};
use crate::ids::{EpisodeIndex, FrameIndex, SegmentIndex};
use crate::lerobot::columns::{extend_ints, string_values};
use crate::parquet_io::{read_parquet, write_parquet};
use crate::record::{RecordKind, Segment};
use arrow_array::cast::AsArray;
use arrow_array::types::Int64Type;
use arrow_array::{Array, ArrayRef, BooleanArray, Int64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema};
use std::path::Path;
use std::sync::Arc;

fn schema() -> Arc<Schema> {
    Arc::new(Schema::new(vec![
        Field::new("episode_index", DataType::Int64, false),
        Field::new("segment_index", DataType::Int64, false),
        Field::new("command", DataType::Utf8, false),
        Field::new("onset_frame", DataType::Int64, false),
        Field::new("tau_frame", DataType::Int64, true),
        Field::new("success", DataType::Boolean, false),
        Field::new("kind", DataType::Utf8, false),
    ]))
}

/// Writes the sidecar, segments in the order given.
pub fn write_segments(path: &Path, segments: &[Segment]) -> Result<()> {
    let columns: Vec<ArrayRef> = vec![
        Arc::new(Int64Array::from_iter_values(segments.iter().map(|s| s.episode.get()))),
        Arc::new(Int64Array::from_iter_values(segments.iter().map(|s| s.index.get()))),
        Arc::new(StringArray::from_iter_values(segments.iter().map(|s| s.command.as_str()))),
        Arc::new(Int64Array::from_iter_values(segments.iter().map(|s| s.onset.get()))),
        Arc::new(Int64Array::from_iter(segments.iter().map(|s| s.tau.map(FrameIndex::get)))),
        Arc::new(BooleanArray::from_iter(segments.iter().map(|s| Some(s.success)))),
        Arc::new(StringArray::from_iter_values(segments.iter().map(|s| s.kind.as_str()))),
    ];
    let batch = RecordBatch::try_new(schema(), columns)
        .map_err(|source| DataError::Arrow { at: Origin::file(path), source })?;
    write_parquet(path, &[batch], Default::default())
}

/// Reads the sidecar. Rows come back sorted by `(episode_index, segment_index)`; per-row
/// checks against the episodes happen in [`crate::Dataset`], which knows their lengths.
pub fn read_segments(path: &Path) -> Result<Vec<Segment>> {
    let batches = read_parquet(path, None)?;
    let mut segments = Vec::new();
    for batch in &batches {
        let at = |name: &str| Origin::file(path).field(name);
        let column = |name: &str| -> Result<&ArrayRef> {
            batch
                .column_by_name(name)
                .ok_or_else(|| DataError::invalid(at(name), "column missing from the segments sidecar"))
        };
        // Required columns hold no nulls; `tau_frame` may be all null (pyarrow then stores type null).
        let required = |name: &str| -> Result<&ArrayRef> {
            let c = column(name)?;
            // logical_null_count: a column of type null reports no physical nulls.
            if c.logical_null_count() > 0 {
                return Err(DataError::invalid(
                    at(name),
                    format!("{} null rows in a required column", c.logical_null_count()),
                ));
            }
            Ok(c)
        };
        let ints = |name: &str| -> Result<Vec<i64>> {
            let mut out = Vec::with_capacity(batch.num_rows());
            extend_ints(required(name)?, &mut out).map_err(|reason| DataError::invalid(at(name), reason))?;
            Ok(out)
        };
        let strings = |name: &str| -> Result<Vec<String>> {
            let values = string_values(required(name)?)
                .ok_or_else(|| DataError::invalid(at(name), "expected string"))?;
            Ok(values.into_iter().map(Option::unwrap_or_default).collect())
        };
        let (episode, index, onset) = (ints("episode_index")?, ints("segment_index")?, ints("onset_frame")?);
        let tau_column = column("tau_frame")?;
        let tau: Vec<Option<i64>> = match tau_column.data_type() {
            DataType::Null => vec![None; batch.num_rows()],
            _ => {
                let values = tau_column
                    .as_primitive_opt::<Int64Type>()
                    .ok_or_else(|| DataError::invalid(at("tau_frame"), "expected int64"))?;
                (0..values.len()).map(|i| values.is_valid(i).then(|| values.value(i))).collect()
            }
        };
        let (command, kind) = (strings("command")?, strings("kind")?);
        let success = required("success")?
            .as_boolean_opt()
            .ok_or_else(|| DataError::invalid(at("success"), "expected bool"))?;
        for row in 0..batch.num_rows() {
            let episode_index = EpisodeIndex(episode[row]);
            let kind = kind[row].parse::<RecordKind>().map_err(|reason| {
                DataError::invalid(Origin::file(path).episode(episode_index).field("kind"), reason)
            })?;
            segments.push(Segment {
                episode: episode_index,
                index: SegmentIndex(index[row]),
                command: command[row].clone(),
                onset: FrameIndex(onset[row]),
                tau: tau[row].map(FrameIndex),
                success: success.value(row),
                kind,
            });
        }
    }
    segments.sort_by_key(|s| (s.episode, s.index));
    Ok(segments)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sidecar_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("segments.parquet");
        let segments = vec![
            Segment {
                episode: EpisodeIndex(0),
                index: SegmentIndex(0),
                command: "pick up the red cube".into(),
                onset: FrameIndex(0),
                tau: Some(FrameIndex(30)),
                success: true,
                kind: RecordKind::Demo,
            },
            Segment {
                episode: EpisodeIndex(0),
                index: SegmentIndex(1),
                command: "open the drawer".into(),
                onset: FrameIndex(31),
                tau: None,
                success: false,
                kind: RecordKind::Rollout,
            },
        ];
        write_segments(&path, &segments).unwrap();
        assert_eq!(read_segments(&path).unwrap(), segments);
    }
}
