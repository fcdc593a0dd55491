//! A LeRobot dataset writer built directly on arrow/parquet, independent of the crate's own
//! writer: it lays files out as LeRobot 0.4.4 does (plain `List<float>` columns, a
//! `huggingface` footer key, pandas-style `tasks.parquet`), and can break any rule on purpose.
#![allow(dead_code)]

use arrow_array::{
    ArrayRef, BinaryArray, BooleanArray, Float32Array, Int64Array, ListArray, RecordBatch, StringArray,
    StructArray,
};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Fields};
use parquet::arrow::ArrowWriter;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use serde_json::json;
use std::path::Path;
use std::sync::Arc;

/// One episode of the foreign dataset.
#[derive(Clone, Debug)]
pub struct ForeignEpisode {
    pub length: usize,
    pub task: String,
    /// `(command, onset, tau)`; `tau = None` marks a failed segment.
    pub segments: Vec<(String, i64, Option<i64>)>,
    pub kind: &'static str,
    /// Overrides of individual values, to plant bad input.
    pub frame_index: Option<Vec<i64>>,
    pub action_nan_at: Option<usize>,
    pub state_inf_at: Option<usize>,
    /// `language_persistent` rows `(style, content, timestamp)`, repeated on every frame.
    pub language: Option<Vec<(&'static str, &'static str, f32)>>,
    /// The legacy per-frame `subtask_index`.
    pub subtask_index: Option<Vec<i64>>,
}

impl ForeignEpisode {
    pub fn new(length: usize, segments: &[(&str, i64, Option<i64>)]) -> Self {
        Self {
            length,
            task: "tidy the table".into(),
            segments: segments.iter().map(|(c, o, t)| (c.to_string(), *o, *t)).collect(),
            kind: "demo",
            frame_index: None,
            action_nan_at: None,
            state_inf_at: None,
            language: None,
            subtask_index: None,
        }
    }
}

pub const STATE_DIM: usize = 8;
pub const ACTION_DIM: usize = 7;
pub const CAMERA: &str = "observation.images.image";

pub fn state_value(episode: usize, t: usize, d: usize) -> f32 {
    episode as f32 * 100.0 + t as f32 + d as f32 * 0.01
}

pub fn action_value(episode: usize, t: usize, d: usize) -> f32 {
    -(episode as f32) * 100.0 - t as f32 - d as f32 * 0.01
}

fn list(values: Vec<f32>, dim: usize) -> ArrayRef {
    let rows = values.len() / dim;
    Arc::new(ListArray::new(
        Arc::new(Field::new("element", DataType::Float32, true)),
        OffsetBuffer::from_lengths(std::iter::repeat_n(dim, rows)),
        Arc::new(Float32Array::from(values)),
        None,
    ))
}

fn png(value: u8) -> Vec<u8> {
    sparkvla_data::codec::Rgb8Image::from_fn(4, 4, |_, _| [value, 255 - value, 7]).encode_png().unwrap()
}

fn images(episode: usize, length: usize) -> ArrayRef {
    let bytes: Vec<Vec<u8>> = (0..length).map(|t| png(((episode * 31 + t) % 256) as u8)).collect();
    let fields = Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]);
    Arc::new(StructArray::new(
        fields,
        vec![
            Arc::new(BinaryArray::from_iter_values(bytes.iter())) as ArrayRef,
            Arc::new(StringArray::from_iter(std::iter::repeat_n(Some("frame.png"), length))) as ArrayRef,
        ],
        None,
    ))
}

thread_local! {
    /// Rows per row group of the data files this thread writes (parquet's default when unset).
    pub static ROW_GROUP_ROWS: std::cell::Cell<Option<usize>> = const { std::cell::Cell::new(None) };
}

fn write(path: &Path, batch: &RecordBatch, metadata: Vec<KeyValue>) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let mut props = WriterProperties::builder().set_key_value_metadata(Some(metadata));
    if let Some(rows) = ROW_GROUP_ROWS.with(|r| r.get()) {
        props = props.set_max_row_group_row_count(Some(rows));
    }
    let props = props.build();
    let mut writer =
        ArrowWriter::try_new(std::fs::File::create(path).unwrap(), batch.schema(), Some(props)).unwrap();
    writer.write(batch).unwrap();
    writer.close().unwrap();
}

fn data_batch(episodes: &[ForeignEpisode], first_episode: usize, first_index: i64) -> RecordBatch {
    let mut state = Vec::new();
    let mut action = Vec::new();
    let mut frame_index = Vec::new();
    let mut episode_index = Vec::new();
    let mut image_columns: Vec<ArrayRef> = Vec::new();
    for (i, e) in episodes.iter().enumerate() {
        let ep = first_episode + i;
        for t in 0..e.length {
            for d in 0..STATE_DIM {
                state.push(if e.state_inf_at == Some(t) && d == 0 {
                    f32::INFINITY
                } else {
                    state_value(ep, t, d)
                });
            }
            for d in 0..ACTION_DIM {
                action.push(if e.action_nan_at == Some(t) && d == 3 {
                    f32::NAN
                } else {
                    action_value(ep, t, d)
                });
            }
        }
        frame_index.extend(e.frame_index.clone().unwrap_or_else(|| (0..e.length as i64).collect()));
        episode_index.extend(std::iter::repeat_n(ep as i64, e.length));
        image_columns.push(images(ep, e.length));
    }
    let n = frame_index.len();
    let image_refs: Vec<&dyn arrow_array::Array> = image_columns.iter().map(|a| a.as_ref()).collect();
    let mut extra: Vec<(&str, ArrayRef)> = Vec::new();
    if episodes.iter().any(|e| e.language.is_some()) {
        extra.push(("language_persistent", language_column(episodes)));
    }
    if episodes.iter().any(|e| e.subtask_index.is_some()) {
        let values: Vec<i64> = episodes
            .iter()
            .flat_map(|e| e.subtask_index.clone().unwrap_or_else(|| vec![0; e.length]))
            .collect();
        extra.push(("subtask_index", Arc::new(Int64Array::from(values))));
    }
    let batch = RecordBatch::try_from_iter(vec![
        ("observation.state", list(state, STATE_DIM)),
        ("action", list(action, ACTION_DIM)),
        (CAMERA, arrow_select::concat::concat(&image_refs).unwrap()),
        (
            "timestamp",
            Arc::new(Float32Array::from_iter_values(frame_index.iter().map(|&f| f as f32 / 20.0)))
                as ArrayRef,
        ),
        ("frame_index", Arc::new(Int64Array::from(frame_index)) as ArrayRef),
        ("episode_index", Arc::new(Int64Array::from(episode_index)) as ArrayRef),
        ("index", Arc::new(Int64Array::from_iter_values(first_index..first_index + n as i64)) as ArrayRef),
        ("task_index", Arc::new(Int64Array::from(vec![0i64; n])) as ArrayRef),
    ])
    .unwrap();
    let mut columns: Vec<(String, ArrayRef)> = batch
        .schema()
        .fields()
        .iter()
        .zip(batch.columns())
        .map(|(f, c)| (f.name().clone(), c.clone()))
        .collect();
    columns.extend(extra.into_iter().map(|(k, v)| (k.to_string(), v)));
    RecordBatch::try_from_iter(columns).unwrap()
}

/// `list<struct<role, content, style, timestamp: float32, camera>>`, the persistent rows of
/// each episode broadcast to all its frames, as LeRobot stores them.
fn language_column(episodes: &[ForeignEpisode]) -> ArrayRef {
    let (mut role, mut content, mut style, mut stamp, mut lengths) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for e in episodes {
        let rows = e.language.clone().unwrap_or_default();
        for _ in 0..e.length {
            lengths.push(rows.len());
            for (s, c, t) in &rows {
                role.push("assistant");
                content.push(Some(*c));
                style.push(Some(*s));
                stamp.push(*t);
            }
        }
    }
    let n = role.len();
    let fields = Fields::from(vec![
        Field::new("role", DataType::Utf8, false),
        Field::new("content", DataType::Utf8, true),
        Field::new("style", DataType::Utf8, true),
        Field::new("timestamp", DataType::Float32, false),
        Field::new("camera", DataType::Null, true),
    ]);
    let rows = StructArray::new(
        fields.clone(),
        vec![
            Arc::new(StringArray::from(role)) as ArrayRef,
            Arc::new(StringArray::from(content)),
            Arc::new(StringArray::from(style)),
            Arc::new(Float32Array::from(stamp)),
            Arc::new(arrow_array::NullArray::new(n)),
        ],
        None,
    );
    Arc::new(ListArray::new(
        Arc::new(Field::new("item", DataType::Struct(fields), true)),
        OffsetBuffer::from_lengths(lengths),
        Arc::new(rows),
        None,
    ))
}

fn features(episodes: &[ForeignEpisode]) -> serde_json::Value {
    let mut features = base_features();
    if episodes.iter().any(|e| e.language.is_some()) {
        features["language_persistent"] = json!({"dtype": "language", "shape": [1], "names": null});
    }
    if episodes.iter().any(|e| e.subtask_index.is_some()) {
        features["subtask_index"] = json!({"dtype": "int64", "shape": [1], "names": null});
    }
    features
}

fn base_features() -> serde_json::Value {
    json!({
        "observation.state": {"dtype": "float32", "shape": [STATE_DIM], "names": {"motors": (0..STATE_DIM).map(|i| format!("m{i}")).collect::<Vec<_>>()}},
        "action": {"dtype": "float32", "shape": [ACTION_DIM], "names": null},
        CAMERA: {"dtype": "image", "shape": [4, 4, 3], "names": ["height", "width", "channel"]},
        "timestamp": {"dtype": "float32", "shape": [1], "names": null},
        "frame_index": {"dtype": "int64", "shape": [1], "names": null},
        "episode_index": {"dtype": "int64", "shape": [1], "names": null},
        "index": {"dtype": "int64", "shape": [1], "names": null},
        "task_index": {"dtype": "int64", "shape": [1], "names": null},
    })
}

/// A sidecar row: episode, segment, command, onset, tau, success, kind.
pub type SidecarRow<'a> = (i64, i64, &'a str, i64, Option<i64>, bool, &'a str);

pub fn write_segments_sidecar(root: &Path, rows: &[SidecarRow<'_>]) {
    let batch = RecordBatch::try_from_iter(vec![
        ("episode_index", Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.0))) as ArrayRef),
        ("segment_index", Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.1))) as ArrayRef),
        ("command", Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.2))) as ArrayRef),
        ("onset_frame", Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.3))) as ArrayRef),
        ("tau_frame", Arc::new(Int64Array::from_iter(rows.iter().map(|r| r.4))) as ArrayRef),
        ("success", Arc::new(BooleanArray::from_iter(rows.iter().map(|r| Some(r.5)))) as ArrayRef),
        ("kind", Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.6))) as ArrayRef),
    ])
    .unwrap();
    write(&root.join("meta/segments.parquet"), &batch, vec![]);
}

fn write_sidecar_of(root: &Path, episodes: &[ForeignEpisode]) {
    let mut rows: Vec<SidecarRow<'_>> = Vec::new();
    for (ep, e) in episodes.iter().enumerate() {
        for (k, (command, onset, tau)) in e.segments.iter().enumerate() {
            rows.push((ep as i64, k as i64, command.as_str(), *onset, *tau, tau.is_some(), e.kind));
        }
    }
    write_segments_sidecar(root, &rows);
}

/// A v3.0 dataset: episodes split over `files` data files, like LeRobot's size-based split.
pub fn write_v3(root: &Path, episodes: &[ForeignEpisode], files: usize) {
    let per_file = episodes.len().div_ceil(files.max(1));
    let hf = KeyValue::new("huggingface".into(), r#"{"info": {"features": {}}}"#.to_string());
    let mut index = 0i64;
    let mut meta_rows = Vec::new();
    for (f, group) in episodes.chunks(per_file).enumerate() {
        let first_episode = f * per_file;
        let batch = data_batch(group, first_episode, index);
        write(&root.join(format!("data/chunk-000/file-{f:03}.parquet")), &batch, vec![hf.clone()]);
        for (i, e) in group.iter().enumerate() {
            meta_rows.push((first_episode + i, e.length as i64, f as i64, index));
            index += e.length as i64;
        }
    }
    let n = meta_rows.len();
    let tasks = ListArray::new(
        Arc::new(Field::new("item", DataType::Utf8, true)),
        OffsetBuffer::from_lengths(std::iter::repeat_n(1, n)),
        Arc::new(StringArray::from_iter_values(episodes.iter().map(|e| e.task.as_str()))),
        None,
    );
    let meta = RecordBatch::try_from_iter(vec![
        (
            "episode_index",
            Arc::new(Int64Array::from_iter_values(meta_rows.iter().map(|r| r.0 as i64))) as ArrayRef,
        ),
        ("data/chunk_index", Arc::new(Int64Array::from(vec![0i64; n])) as ArrayRef),
        ("data/file_index", Arc::new(Int64Array::from_iter_values(meta_rows.iter().map(|r| r.2)))),
        ("dataset_from_index", Arc::new(Int64Array::from_iter_values(meta_rows.iter().map(|r| r.3)))),
        ("dataset_to_index", Arc::new(Int64Array::from_iter_values(meta_rows.iter().map(|r| r.3 + r.1)))),
        ("tasks", Arc::new(tasks) as ArrayRef),
        ("length", Arc::new(Int64Array::from_iter_values(meta_rows.iter().map(|r| r.1)))),
    ])
    .unwrap();
    write(&root.join("meta/episodes/chunk-000/file-000.parquet"), &meta, vec![]);
    let task_batch = RecordBatch::try_from_iter(vec![
        ("task_index", Arc::new(Int64Array::from(vec![0i64])) as ArrayRef),
        ("__index_level_0__", Arc::new(StringArray::from(vec!["tidy the table"])) as ArrayRef),
    ])
    .unwrap();
    write(&root.join("meta/tasks.parquet"), &task_batch, vec![]);
    let total: usize = episodes.iter().map(|e| e.length).sum();
    let info = json!({
        "codebase_version": "v3.0",
        "robot_type": "panda",
        "total_episodes": episodes.len(),
        "total_frames": total,
        "total_tasks": 1,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": 20,
        "splits": {"train": format!("0:{}", episodes.len())},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": null,
        "features": features(episodes),
    });
    std::fs::write(root.join("meta/info.json"), serde_json::to_string_pretty(&info).unwrap()).unwrap();
    write_sidecar_of(root, episodes);
}

/// A v2.1 dataset: one parquet file per episode, JSON-lines metadata.
pub fn write_v21(root: &Path, episodes: &[ForeignEpisode]) {
    let mut index = 0i64;
    let mut lines = String::new();
    for (ep, e) in episodes.iter().enumerate() {
        let batch = data_batch(std::slice::from_ref(e), ep, index);
        write(&root.join(format!("data/chunk-000/episode_{ep:06}.parquet")), &batch, vec![]);
        index += e.length as i64;
        lines.push_str(&json!({"episode_index": ep, "tasks": [e.task], "length": e.length}).to_string());
        lines.push('\n');
    }
    std::fs::create_dir_all(root.join("meta")).unwrap();
    std::fs::write(root.join("meta/episodes.jsonl"), lines).unwrap();
    std::fs::write(root.join("meta/tasks.jsonl"), "{\"task_index\": 0, \"task\": \"tidy the table\"}\n")
        .unwrap();
    let info = json!({
        "codebase_version": "v2.1",
        "robot_type": "panda",
        "total_episodes": episodes.len(),
        "total_frames": index,
        "total_tasks": 1,
        "total_chunks": 1,
        "total_videos": 0,
        "chunks_size": 1000,
        "fps": 20,
        "splits": {"train": format!("0:{}", episodes.len())},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": null,
        "features": features(episodes),
    });
    std::fs::write(root.join("meta/info.json"), serde_json::to_string_pretty(&info).unwrap()).unwrap();
    write_sidecar_of(root, episodes);
}

/// `meta/subtasks.parquet` as pandas writes it: the text is the index (`subtask` column).
pub fn write_subtasks_table(root: &Path, names: &[&str]) {
    let batch = RecordBatch::try_from_iter(vec![
        ("subtask_index", Arc::new(Int64Array::from_iter_values(0..names.len() as i64)) as ArrayRef),
        ("subtask", Arc::new(StringArray::from(names.to_vec())) as ArrayRef),
    ])
    .unwrap();
    write(&root.join("meta/subtasks.parquet"), &batch, vec![]);
}

/// `meta/subtasks.parquet` with an explicit `subtask_index` column, rows in the given order.
pub fn write_subtasks_table_indexed(root: &Path, rows: &[(i64, &str)]) {
    let batch = RecordBatch::try_from_iter(vec![
        ("subtask_index", Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.0))) as ArrayRef),
        ("subtask", Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.1))) as ArrayRef),
    ])
    .unwrap();
    write(&root.join("meta/subtasks.parquet"), &batch, vec![]);
}
