//! The label store: `labels.parquet` (one row per decision sample) and `labels.json` (what
//! was built from what). Both are written deterministically: the same inputs give the same
//! bytes.

use super::build::{BuildReport, SkippedRecord};
use super::config::LabelConfig;
use super::table::LabelTable;
use crate::error::{DataError, Origin, Result};
use crate::files::{Siblings, publish, write_json};
use crate::lerobot::{CodebaseVersion, Dataset};
use crate::parquet_io::{WriteOptions, read_parquet, write_parquet};
use crate::record::RecordKind;
use arrow_array::cast::AsArray;
use arrow_array::types::{Int64Type, UInt32Type, UInt64Type};
use arrow_array::{
    Array, ArrayRef, BooleanArray, Int64Array, RecordBatch, StringArray, UInt32Array, UInt64Array,
};
use arrow_schema::{DataType, Field, Schema};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

/// File name of the sample table.
pub const LABELS_PARQUET: &str = "labels.parquet";
/// File name of the manifest.
pub const LABELS_JSON: &str = "labels.json";
/// Version of the label store layout.
pub const LABELS_FORMAT: u32 = 1;

/// One input dataset as the manifest records it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetSummary {
    /// The path as given to `labels build`.
    pub path: String,
    /// Its LeRobot version.
    pub codebase_version: CodebaseVersion,
    /// Records in the dataset.
    pub records: u64,
    /// Frames in the dataset.
    pub frames: u64,
    /// Annotated segments.
    pub segments: u64,
    /// Records with no annotated segment; they yield no samples.
    pub records_without_segments: u64,
}

impl DatasetSummary {
    /// The summary of an opened dataset given as `path`.
    pub fn of(dataset: &Dataset, path: &str, records_without_segments: u64) -> Self {
        Self {
            path: path.to_string(),
            codebase_version: dataset.info().codebase_version,
            records: dataset.episodes().len() as u64,
            frames: dataset.episodes().iter().map(|e| e.length as u64).sum(),
            segments: dataset.episodes().iter().map(|e| dataset.segments(e.index).len() as u64).sum(),
            records_without_segments,
        }
    }
}

/// `labels.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LabelManifest {
    /// Layout version of the store.
    pub format: u32,
    /// The label configuration used.
    pub config: LabelConfig,
    /// Input datasets, by `dataset_index`.
    pub datasets: Vec<DatasetSummary>,
    /// Number of records that yielded decision samples.
    pub records: u64,
    /// Number of decision samples.
    pub samples: u64,
    /// Samples by `"<kind>/<success|failure>"`.
    pub counts: BTreeMap<String, u64>,
    /// Fraction of samples with `y_stop = 1` in epoch 0.
    pub stop_positive_fraction: f64,
    /// Records and sidecar rows left out with `--skip-invalid`.
    pub skipped: Vec<SkippedRecord>,
}

impl LabelManifest {
    /// Reads and checks `labels.json` of the label store in `dir`, without its table.
    pub fn read(dir: &Path) -> Result<Self> {
        let json_path = dir.join(LABELS_JSON);
        let text = std::fs::read_to_string(&json_path).map_err(|e| DataError::io(&json_path, e))?;
        let manifest: LabelManifest = serde_json::from_str(&text)
            .map_err(|source| DataError::Json { path: json_path.clone(), source })?;
        if manifest.format != LABELS_FORMAT {
            return Err(DataError::invalid(
                Origin::file(&json_path).field("format"),
                format!("label store format {} (this build reads {LABELS_FORMAT})", manifest.format),
            ));
        }
        manifest.config.validate()?;
        Ok(manifest)
    }
}

/// A label table with its manifest.
#[derive(Clone, Debug, PartialEq)]
pub struct LabelSet {
    /// `labels.json`.
    pub manifest: LabelManifest,
    /// `labels.parquet`.
    pub table: LabelTable,
}

impl LabelSet {
    /// Assembles the manifest of a build from `datasets`, named by `paths` as given.
    pub fn from_build(
        report: BuildReport,
        config: &LabelConfig,
        datasets: &[Dataset],
        paths: &[String],
    ) -> Self {
        let summaries = datasets
            .iter()
            .zip(paths)
            .zip(&report.records_without_segments)
            .map(|((dataset, path), without)| DatasetSummary::of(dataset, path, *without))
            .collect();
        Self::from_table(report.table, config, summaries, report.skipped)
    }

    /// Assembles the manifest of a table built from inputs described by `datasets`.
    pub fn from_table(
        table: LabelTable,
        config: &LabelConfig,
        datasets: Vec<DatasetSummary>,
        skipped: Vec<SkippedRecord>,
    ) -> Self {
        let mut counts = BTreeMap::new();
        for (kind, success) in [
            (RecordKind::Demo, true),
            (RecordKind::Demo, false),
            (RecordKind::Rollout, true),
            (RecordKind::Rollout, false),
        ] {
            counts.insert(count_key(kind, success), 0u64);
        }
        for (kind, success) in table.kind.iter().zip(&table.success) {
            *counts.entry(count_key(*kind, *success)).or_default() += 1;
        }
        let manifest = LabelManifest {
            format: LABELS_FORMAT,
            config: config.clone(),
            datasets,
            records: table.record_count() as u64,
            samples: table.len() as u64,
            counts,
            stop_positive_fraction: table.stop_positive_fraction(config, 0),
            skipped,
        };
        Self { manifest, table }
    }

    /// Writes `labels.parquet` and `labels.json` as folder `dir`, published whole (written
    /// into `dir.partial` and renamed), replacing an earlier label set there.
    pub fn write(&self, dir: &Path) -> Result<()> {
        // Only a folder of label files is replaced: labels kept beside other files are
        // refused rather than taken with them.
        let earlier = |dir: &Path| {
            dir.join(LABELS_JSON).is_file()
                && std::fs::read_dir(dir).is_ok_and(|entries| {
                    entries
                        .flatten()
                        .all(|e| [LABELS_JSON, LABELS_PARQUET].contains(&&*e.file_name().to_string_lossy()))
                })
        };
        publish(dir, Siblings::Visible, earlier, |staging| self.write_files(staging))
    }

    fn write_files(&self, dir: &Path) -> Result<()> {
        let path = dir.join(LABELS_PARQUET);
        let t = &self.table;
        let columns: Vec<ArrayRef> = vec![
            Arc::new(UInt64Array::from(t.sample_id.clone())),
            Arc::new(UInt32Array::from(t.dataset_index.clone())),
            Arc::new(Int64Array::from(t.episode_index.clone())),
            Arc::new(Int64Array::from(t.segment_index.clone())),
            Arc::new(Int64Array::from(t.t.clone())),
            Arc::new(Int64Array::from(t.episode_length.clone())),
            Arc::new(Int64Array::from(t.onset_frame.clone())),
            Arc::new(Int64Array::from(t.tau_frame.clone())),
            Arc::new(BooleanArray::from(t.success.clone())),
            Arc::new(StringArray::from_iter_values(t.kind.iter().map(|k| k.as_str()))),
        ];
        let batch = RecordBatch::try_new(schema(), columns)
            .map_err(|source| DataError::Arrow { at: Origin::file(&path), source })?;
        write_parquet(&path, &[batch], WriteOptions::default())?;
        write_json(&dir.join(LABELS_JSON), &self.manifest)
    }

    /// Reads a label store written by [`Self::write`].
    pub fn read(dir: &Path) -> Result<Self> {
        let manifest = LabelManifest::read(dir)?;
        let path = dir.join(LABELS_PARQUET);
        let mut table = LabelTable::default();
        for batch in read_parquet(&path, None)? {
            append_batch(&path, &batch, &mut table)?;
        }
        if let Some(w) = table.sample_id.windows(2).position(|w| w[1] <= w[0]) {
            return Err(DataError::invalid(
                Origin::file(&path).field("sample_id"),
                format!(
                    "not increasing at row {}: {} after {}",
                    w + 1,
                    table.sample_id[w + 1],
                    table.sample_id[w]
                ),
            ));
        }
        if table.len() as u64 != manifest.samples {
            return Err(DataError::invalid(
                Origin::file(&path),
                format!("{} rows but labels.json lists {} samples", table.len(), manifest.samples),
            ));
        }
        Ok(Self { manifest, table })
    }
}

fn count_key(kind: RecordKind, success: bool) -> String {
    format!("{kind}/{}", if success { "success" } else { "failure" })
}

fn schema() -> Arc<Schema> {
    Arc::new(Schema::new(vec![
        Field::new("sample_id", DataType::UInt64, false),
        Field::new("dataset_index", DataType::UInt32, false),
        Field::new("episode_index", DataType::Int64, false),
        Field::new("segment_index", DataType::Int64, false),
        Field::new("t", DataType::Int64, false),
        Field::new("episode_length", DataType::Int64, false),
        Field::new("onset_frame", DataType::Int64, false),
        Field::new("tau_frame", DataType::Int64, true),
        Field::new("success", DataType::Boolean, false),
        Field::new("kind", DataType::Utf8, false),
    ]))
}

fn append_batch(path: &Path, batch: &RecordBatch, table: &mut LabelTable) -> Result<()> {
    let column = |name: &str| {
        batch
            .column_by_name(name)
            .ok_or_else(|| DataError::invalid(Origin::file(path).field(name), "column missing"))
    };
    let wrong = |name: &str| DataError::invalid(Origin::file(path).field(name), "unexpected type");
    let i64s = |name: &str| -> Result<Vec<i64>> {
        Ok(column(name)?.as_primitive_opt::<Int64Type>().ok_or_else(|| wrong(name))?.values().to_vec())
    };
    table.sample_id.extend(
        column("sample_id")?.as_primitive_opt::<UInt64Type>().ok_or_else(|| wrong("sample_id"))?.values(),
    );
    table.dataset_index.extend(
        column("dataset_index")?
            .as_primitive_opt::<UInt32Type>()
            .ok_or_else(|| wrong("dataset_index"))?
            .values(),
    );
    table.episode_index.extend(i64s("episode_index")?);
    table.segment_index.extend(i64s("segment_index")?);
    table.t.extend(i64s("t")?);
    table.episode_length.extend(i64s("episode_length")?);
    table.onset_frame.extend(i64s("onset_frame")?);
    let tau = column("tau_frame")?.as_primitive_opt::<Int64Type>().ok_or_else(|| wrong("tau_frame"))?;
    table.tau_frame.extend((0..tau.len()).map(|i| (!tau.is_null(i)).then(|| tau.value(i))));
    let success = column("success")?.as_boolean_opt().ok_or_else(|| wrong("success"))?;
    table.success.extend((0..success.len()).map(|i| success.value(i)));
    let kind = column("kind")?.as_any().downcast_ref::<StringArray>().ok_or_else(|| wrong("kind"))?;
    for i in 0..kind.len() {
        table.kind.push(
            kind.value(i)
                .parse()
                .map_err(|reason: String| DataError::invalid(Origin::file(path).field("kind"), reason))?,
        );
    }
    Ok(())
}
