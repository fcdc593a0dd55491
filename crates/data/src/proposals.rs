//! The `meta/proposals.parquet` sidecar: the executor's proposed chunk for a segment's
//! command at the frames where that segment has decision samples.
//!
//! The recorded actions after a boundary belong to the next subtask, while a policy in the
//! loop sees what its executor proposes for the current command (after completion, often
//! a re-grasp or a hover). A dataset that records these proposals lets the selector train on
//! the chunks it will score (`train.selector.chunk = "proposal"`). Frames outside every
//! segment's decision range have no row.
//!
//! | column          | type                                         |
//! |-----------------|----------------------------------------------|
//! | `episode_index` | int64                                        |
//! | `segment_index` | int64                                        |
//! | `frame_index`   | int64                                        |
//! | `actions`       | fixed_size_list<float32>, `[H, action_dim]` row-major |

use crate::error::{DataError, Origin, Result};
use crate::lerobot::columns::{extend_float_vectors, extend_ints};
use crate::parquet_io::{read_parquet, write_parquet};
use arrow_array::{ArrayRef, FixedSizeListArray, Float32Array, Int64Array, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

/// One proposed chunk of an episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Proposal {
    /// The segment whose command the chunk was proposed for.
    pub segment: i64,
    /// The frame it was proposed at.
    pub frame: i64,
    /// `[H, action_dim]` row-major, in the dataset's action units.
    pub actions: Vec<f32>,
}

/// Every proposal of a dataset, looked up by `(episode, segment, frame)`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ProposalTable {
    width: usize,
    rows: HashMap<(i64, i64, i64), usize>,
    values: Vec<f32>,
}

impl ProposalTable {
    /// Values per chunk (`H · action_dim`); 0 for an empty table.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Chunks in the table.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Whether the table holds no chunk.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// The chunk proposed for `segment`'s command at `frame` of `episode`.
    pub fn get(&self, episode: i64, segment: i64, frame: i64) -> Option<&[f32]> {
        self.rows
            .get(&(episode, segment, frame))
            .map(|&row| &self.values[row * self.width..(row + 1) * self.width])
    }
}

fn schema(width: usize) -> Arc<Schema> {
    Arc::new(Schema::new(vec![
        Field::new("episode_index", DataType::Int64, false),
        Field::new("segment_index", DataType::Int64, false),
        Field::new("frame_index", DataType::Int64, false),
        Field::new(
            "actions",
            DataType::FixedSizeList(Arc::new(Field::new_list_field(DataType::Float32, false)), width as i32),
            false,
        ),
    ]))
}

/// Writes the sidecar: `(episode_index, proposal)` rows, all of one width.
pub fn write_proposals(path: &Path, rows: &[(i64, Proposal)]) -> Result<()> {
    let width = rows.first().map_or(0, |(_, p)| p.actions.len());
    if let Some((episode, p)) = rows.iter().find(|(_, p)| p.actions.len() != width) {
        return Err(DataError::invalid(
            Origin::file(path).field("actions"),
            format!(
                "episode {episode} segment {} frame {}: {} values, the first chunk has {width}",
                p.segment,
                p.frame,
                p.actions.len()
            ),
        ));
    }
    let values: Vec<f32> = rows.iter().flat_map(|(_, p)| p.actions.iter().copied()).collect();
    let columns: Vec<ArrayRef> = vec![
        Arc::new(Int64Array::from_iter_values(rows.iter().map(|(e, _)| *e))),
        Arc::new(Int64Array::from_iter_values(rows.iter().map(|(_, p)| p.segment))),
        Arc::new(Int64Array::from_iter_values(rows.iter().map(|(_, p)| p.frame))),
        Arc::new(FixedSizeListArray::new(
            Arc::new(Field::new_list_field(DataType::Float32, false)),
            width as i32,
            Arc::new(Float32Array::from(values)),
            None,
        )),
    ];
    let batch = RecordBatch::try_new(schema(width), columns)
        .map_err(|source| DataError::Arrow { at: Origin::file(path), source })?;
    write_parquet(path, &[batch], Default::default())
}

/// Reads the sidecar; a key listed twice is an error naming it.
pub fn read_proposals(path: &Path) -> Result<ProposalTable> {
    let mut table = ProposalTable::default();
    for batch in &read_parquet(path, None)? {
        let at = |name: &str| Origin::file(path).field(name);
        let column = |name: &str| -> Result<&ArrayRef> {
            batch
                .column_by_name(name)
                .ok_or_else(|| DataError::invalid(at(name), "column missing from the proposals sidecar"))
        };
        let ints = |name: &str| -> Result<Vec<i64>> {
            let mut out = Vec::with_capacity(batch.num_rows());
            extend_ints(column(name)?, &mut out).map_err(|reason| DataError::invalid(at(name), reason))?;
            Ok(out)
        };
        let (episode, segment, frame) =
            (ints("episode_index")?, ints("segment_index")?, ints("frame_index")?);
        let actions = column("actions")?;
        let width = match actions.data_type() {
            DataType::FixedSizeList(_, width) => *width as usize,
            other => {
                return Err(DataError::invalid(
                    at("actions"),
                    format!("expected a fixed-size list of float32, found {other}"),
                ));
            }
        };
        if table.width != 0 && table.width != width {
            return Err(DataError::invalid(
                at("actions"),
                format!("chunks of {width} values after chunks of {}", table.width),
            ));
        }
        table.width = width;
        extend_float_vectors(actions, width, &mut table.values)
            .map_err(|reason| DataError::invalid(at("actions"), reason))?;
        for row in 0..batch.num_rows() {
            let key = (episode[row], segment[row], frame[row]);
            let next = table.rows.len();
            if table.rows.insert(key, next).is_some() {
                return Err(DataError::invalid(
                    Origin::file(path).field("frame_index"),
                    format!("episode {} segment {} frame {} is listed twice", key.0, key.1, key.2),
                ));
            }
        }
    }
    Ok(table)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn proposal(segment: i64, frame: i64, base: f32) -> Proposal {
        Proposal { segment, frame, actions: vec![base, base + 1.0, base + 2.0, base + 3.0] }
    }

    #[test]
    fn sidecar_round_trips_and_is_looked_up_by_segment_and_frame() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("proposals.parquet");
        let rows = vec![(0, proposal(0, 5, 0.0)), (0, proposal(1, 5, 10.0)), (3, proposal(0, 0, 20.0))];
        write_proposals(&path, &rows).unwrap();
        let table = read_proposals(&path).unwrap();
        assert_eq!((table.len(), table.width()), (3, 4));
        // One frame, two segments: each command has its own chunk.
        assert_eq!(table.get(0, 0, 5).unwrap(), [0.0, 1.0, 2.0, 3.0]);
        assert_eq!(table.get(0, 1, 5).unwrap(), [10.0, 11.0, 12.0, 13.0]);
        assert_eq!(table.get(3, 0, 0).unwrap(), [20.0, 21.0, 22.0, 23.0]);
        assert!(table.get(0, 0, 6).is_none());
    }

    #[test]
    fn chunks_of_different_widths_and_repeated_keys_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("proposals.parquet");
        let mut short = proposal(0, 1, 0.0);
        short.actions.pop();
        let message =
            write_proposals(&path, &[(0, proposal(0, 0, 0.0)), (0, short)]).unwrap_err().to_string();
        assert!(message.contains("segment 0 frame 1: 3 values"), "{message}");
        write_proposals(&path, &[(2, proposal(1, 4, 0.0)), (2, proposal(1, 4, 1.0))]).unwrap();
        let message = read_proposals(&path).unwrap_err().to_string();
        assert!(message.contains("episode 2 segment 1 frame 4 is listed twice"), "{message}");
    }
}
