//! Writing LeRobot v3.0 datasets with the segments sidecar.
//!
//! Each episode is one parquet row group, so a reader decodes exactly the episode it needs;
//! a data file is closed once it reaches `data_files_size_in_mb` and the next one opened.
//! The dataset is assembled in `<root>.partial` and renamed to `<root>` by
//! [`DatasetWriter::finish`], so an interrupted write never looks like a finished dataset.
//! Cameras stored as video go to one mp4 per camera, encoded as LeRobot encodes them
//! ([`crate::video::VideoEncoder`]), each episode located by its timestamps in the file.

use super::info::{CodebaseVersion, Dtype, FeatureSpec, Info, expand_path_template};
use crate::camera::decode_png;
use crate::error::{DataError, Origin, Result};
use crate::files::write_json;
use crate::ids::{EpisodeIndex, FrameIndex, SegmentIndex};
use crate::keys;
use crate::lock::OutputLock;
use crate::parquet_io::{WriteOptions, write_parquet, writer_properties};
use crate::proposals::{Proposal, write_proposals};
use crate::record::{RecordKind, Segment};
use crate::segments::write_segments;
use crate::stats::{FeatureStats, Stats};
use crate::video::{VideoCodec, VideoEncoder};
use arrow_array::{
    ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array, ListArray,
    RecordBatch, StringArray, StructArray,
};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::ArrowWriter;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Default `chunks_size` of LeRobot.
pub const DEFAULT_CHUNKS_SIZE: u64 = 1000;
/// Default `data_files_size_in_mb` of LeRobot.
pub const DEFAULT_DATA_FILES_SIZE_IN_MB: f64 = 100.0;
/// Default `video_files_size_in_mb` of LeRobot.
pub const DEFAULT_VIDEO_FILES_SIZE_IN_MB: f64 = 200.0;
const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
const EPISODES_META_PATH: &str = "meta/episodes/chunk-000/file-000.parquet";

const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";

/// A camera feature, stored as PNG images in the data files or, with `video`, as one mp4 per
/// camera holding many episodes (LeRobot's v3.0 video layout).
#[derive(Clone, Debug, PartialEq)]
pub struct CameraSpec {
    /// Full feature key, e.g. `observation.images.agentview`.
    pub key: String,
    /// Image height in pixels.
    pub height: u32,
    /// Image width in pixels.
    pub width: u32,
    /// The codec of a camera stored as video; `None` stores PNG images.
    pub video: Option<VideoCodec>,
}

/// What the dataset holds, fixed for all its episodes.
#[derive(Clone, Debug, PartialEq)]
pub struct DatasetSpec {
    /// Frames per second.
    pub fps: u32,
    /// Robot name for `info.json`.
    pub robot_type: String,
    /// One name per state dimension.
    pub state_names: Vec<String>,
    /// One name per action dimension.
    pub action_names: Vec<String>,
    /// One name per dimension of `observation.environment_state`; empty when the dataset
    /// records none.
    pub environment_names: Vec<String>,
    /// Cameras.
    pub cameras: Vec<CameraSpec>,
    /// Files per chunk folder.
    pub chunks_size: u64,
    /// Size at which a data file is closed.
    pub data_files_size_in_mb: f64,
}

impl DatasetSpec {
    /// A spec with LeRobot's default file sizes.
    pub fn new(fps: u32, state_dim: usize, action_dim: usize, cameras: Vec<CameraSpec>) -> Self {
        Self {
            fps,
            robot_type: "unknown".into(),
            state_names: (0..state_dim).map(|i| format!("state_{i}")).collect(),
            action_names: (0..action_dim).map(|i| format!("action_{i}")).collect(),
            environment_names: Vec::new(),
            cameras,
            chunks_size: DEFAULT_CHUNKS_SIZE,
            data_files_size_in_mb: DEFAULT_DATA_FILES_SIZE_IN_MB,
        }
    }
}

/// A subtask of an episode being written; `success` is `tau.is_some()`.
#[derive(Clone, Debug, PartialEq)]
pub struct SegmentSpec {
    /// Command `c_k`.
    pub command: String,
    /// First frame.
    pub onset: i64,
    /// Completion boundary, `None` if the subtask did not complete.
    pub tau: Option<i64>,
}

/// One episode to write.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Episode {
    /// The global instruction.
    pub task: String,
    /// `[T, state_dim]` row-major.
    pub state: Vec<f32>,
    /// `[T, action_dim]` row-major.
    pub action: Vec<f32>,
    /// `[T, environment_dim]` row-major; empty when the spec records no environment state.
    pub environment_state: Vec<f32>,
    /// `images[camera][frame]`: PNG bytes, cameras in [`DatasetSpec::cameras`] order (a
    /// camera stored as video is encoded from them).
    pub images: Vec<Vec<Vec<u8>>>,
    /// Subtasks, in order.
    pub segments: Vec<SegmentSpec>,
    /// Demonstration or rollout; applies to every segment of the episode.
    pub kind: Option<RecordKind>,
    /// The executor's proposed chunks for segments' commands at their decision frames
    /// (`meta/proposals.parquet`); empty for a dataset that records none.
    pub proposals: Vec<Proposal>,
}

struct OpenFile {
    writer: ArrowWriter<File>,
    chunk: u64,
    file: u64,
}

struct EpisodeRow {
    index: i64,
    task: String,
    length: i64,
    chunk: u64,
    file: u64,
    from: i64,
    /// Per video camera, in spec order: where the episode lies.
    videos: Vec<VideoRow>,
}

/// An episode's place in one camera's mp4 files.
#[derive(Clone, Copy)]
struct VideoRow {
    chunk: u64,
    file: u64,
    from_timestamp: f64,
    to_timestamp: f64,
}

/// The open mp4 of one video camera.
struct OpenVideo {
    encoder: VideoEncoder,
    chunk: u64,
    file: u64,
}

/// Writes a LeRobot v3.0 dataset episode by episode.
pub struct DatasetWriter {
    root: PathBuf,
    staging: PathBuf,
    spec: DatasetSpec,
    schema: Arc<Schema>,
    current: Option<OpenFile>,
    next_file: (u64, u64),
    episodes: Vec<EpisodeRow>,
    tasks: Vec<String>,
    task_lookup: HashMap<String, i64>,
    segments: Vec<Segment>,
    proposals: Vec<(i64, Proposal)>,
    numeric: BTreeMap<&'static str, (Vec<f32>, usize)>,
    frames: i64,
    /// Per camera in spec order: its open mp4, for cameras stored as video.
    videos: Vec<Option<OpenVideo>>,
    finished: bool,
    /// Held from `create` until the writer is dropped, after its staging folder is gone.
    _lock: OutputLock,
}

impl Drop for DatasetWriter {
    /// A writer dropped before [`DatasetWriter::finish`] (an error, a panic) removes its
    /// staging folder, so a failed write leaves nothing behind.
    fn drop(&mut self) {
        if !self.finished {
            self.current = None;
            self.videos.clear();
            let _ = std::fs::remove_dir_all(&self.staging);
        }
    }
}

impl std::fmt::Debug for DatasetWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DatasetWriter")
            .field("root", &self.root)
            .field("episodes", &self.episodes.len())
            .finish()
    }
}

impl DatasetWriter {
    /// Starts a dataset at `root`, which must not exist or be empty.
    pub fn create(root: impl AsRef<Path>, spec: DatasetSpec) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        // Before anything is looked at or removed: another writer's staging folder is its own.
        let lock = OutputLock::beside(&root)?;
        if root.exists() && std::fs::read_dir(&root).map_err(|e| DataError::io(&root, e))?.next().is_some() {
            return Err(DataError::invalid(
                Origin::file(&root),
                "output folder exists and is not empty; refusing to overwrite",
            ));
        }
        let mut staging_name = root.file_name().unwrap_or_default().to_os_string();
        staging_name.push(".partial");
        let staging = root.with_file_name(staging_name);
        if staging.exists() {
            std::fs::remove_dir_all(&staging).map_err(|e| DataError::io(&staging, e))?;
        }
        std::fs::create_dir_all(&staging).map_err(|e| DataError::io(&staging, e))?;
        let schema = data_schema(&spec);
        let environment = (!spec.environment_names.is_empty())
            .then_some((keys::OBS_ENV_STATE, spec.environment_names.len()));
        let numeric = [
            (keys::OBS_STATE, spec.state_names.len()),
            (keys::ACTION, spec.action_names.len()),
            (keys::TIMESTAMP, 1),
            (keys::FRAME_INDEX, 1),
            (keys::EPISODE_INDEX, 1),
            (keys::INDEX, 1),
            (keys::TASK_INDEX, 1),
        ]
        .into_iter()
        .chain(environment)
        .map(|(k, d)| (k, (Vec::new(), d)))
        .collect();
        Ok(Self {
            root,
            staging,
            schema,
            current: None,
            next_file: (0, 0),
            episodes: Vec::new(),
            tasks: Vec::new(),
            task_lookup: HashMap::new(),
            segments: Vec::new(),
            proposals: Vec::new(),
            numeric,
            frames: 0,
            videos: std::iter::repeat_with(|| None).take(spec.cameras.len()).collect(),
            spec,
            finished: false,
            _lock: lock,
        })
    }

    /// What the dataset holds.
    pub fn spec(&self) -> &DatasetSpec {
        &self.spec
    }

    /// Checks and appends one episode; returns its index.
    pub fn add_episode(&mut self, episode: &Episode) -> Result<EpisodeIndex> {
        let index = EpisodeIndex(self.episodes.len() as i64);
        let at = || Origin::file(&self.root).episode(index);
        let (ds, da) = (self.spec.state_names.len(), self.spec.action_names.len());
        if ds == 0 || !episode.state.len().is_multiple_of(ds) {
            return Err(DataError::invalid(
                at().field(keys::OBS_STATE),
                format!("{} values is not a multiple of {ds}", episode.state.len()),
            ));
        }
        let length = episode.state.len() / ds;
        if length == 0 {
            return Err(DataError::invalid(at(), "episode has no frames"));
        }
        if episode.action.len() != length * da {
            return Err(DataError::invalid(
                at().field(keys::ACTION),
                format!("{} values, expected {length} frames × {da}", episode.action.len()),
            ));
        }
        let de = self.spec.environment_names.len();
        if episode.environment_state.len() != length * de {
            return Err(DataError::invalid(
                at().field(keys::OBS_ENV_STATE),
                format!("{} values, expected {length} frames × {de}", episode.environment_state.len()),
            ));
        }
        for (field, values, dim) in [
            (keys::OBS_STATE, &episode.state, ds),
            (keys::ACTION, &episode.action, da),
            (keys::OBS_ENV_STATE, &episode.environment_state, de),
        ] {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(DataError::invalid(
                    at().field(field),
                    format!("non-finite value at frame {}, dimension {}", i / dim, i % dim),
                ));
            }
        }
        if episode.images.len() != self.spec.cameras.len() {
            return Err(DataError::invalid(
                at(),
                format!(
                    "{} cameras of images, the spec has {}",
                    episode.images.len(),
                    self.spec.cameras.len()
                ),
            ));
        }
        for (camera, images) in self.spec.cameras.iter().zip(&episode.images) {
            if images.len() != length {
                return Err(DataError::invalid(
                    at().field(&camera.key),
                    format!("{} images for {length} frames", images.len()),
                ));
            }
        }
        let kind = episode.kind.unwrap_or(RecordKind::Demo);
        let segments: Vec<Segment> = episode
            .segments
            .iter()
            .enumerate()
            .map(|(k, s)| Segment {
                episode: index,
                index: SegmentIndex(k as i64),
                command: s.command.clone(),
                onset: FrameIndex(s.onset),
                tau: s.tau.map(FrameIndex),
                success: s.tau.is_some(),
                kind,
            })
            .collect();
        for (k, segment) in segments.iter().enumerate() {
            segment
                .check(length as i64, segments.get(k + 1))
                .map_err(|reason| DataError::invalid(at(), reason))?;
        }
        self.check_proposals(episode, length, &at)?;

        let task_index = match self.task_lookup.get(&episode.task) {
            Some(&i) => i,
            None => {
                let i = self.tasks.len() as i64;
                self.tasks.push(episode.task.clone());
                self.task_lookup.insert(episode.task.clone(), i);
                i
            }
        };
        let from = self.frames;
        let videos = self.write_videos(episode, index, length)?;
        let batch = self.episode_batch(episode, index.get(), task_index, from, length)?;
        let (chunk, file) = self.write_batch(&batch)?;
        self.record_numeric(episode, index.get(), task_index, from, length);
        self.episodes.push(EpisodeRow {
            index: index.get(),
            task: episode.task.clone(),
            length: length as i64,
            chunk,
            file,
            from,
            videos,
        });
        self.segments.extend(segments);
        self.proposals.extend(episode.proposals.iter().map(|p| (index.get(), p.clone())));
        self.frames += length as i64;
        Ok(index)
    }

    /// Encodes the episode's frames of every video camera; returns where they lie. A camera's
    /// file is closed and the next begun once it passes LeRobot's `video_files_size_in_mb`.
    fn write_videos(
        &mut self,
        episode: &Episode,
        index: EpisodeIndex,
        length: usize,
    ) -> Result<Vec<VideoRow>> {
        let fps = self.spec.fps;
        let limit = (DEFAULT_VIDEO_FILES_SIZE_IN_MB * 1024.0 * 1024.0) as u64;
        let mut rows = Vec::new();
        for (c, camera) in self.spec.cameras.iter().enumerate() {
            let Some(codec) = camera.video else { continue };
            let next = match &self.videos[c] {
                Some(open) if open.encoder.bytes() >= limit => {
                    Some(self.next_video_file(open.chunk, open.file))
                }
                Some(_) => None,
                None => Some((0, 0)),
            };
            if let Some((chunk, file)) = next {
                if let Some(full) = self.videos[c].take() {
                    let path = self.video_path(&camera.key, full.chunk, full.file);
                    full.encoder
                        .finish()
                        .map_err(|e| DataError::invalid(Origin::file(&path), e.to_string()))?;
                }
                let path = self.video_path(&camera.key, chunk, file);
                if let Some(parent) = path.parent() {
                    std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
                }
                let encoder = VideoEncoder::create(&path, codec, camera.width, camera.height, fps)
                    .map_err(|e| DataError::invalid(Origin::file(&path).field(&camera.key), e.to_string()))?;
                self.videos[c] = Some(OpenVideo { encoder, chunk, file });
            }
            let (chunk, file) = self.videos[c].as_ref().map(|o| (o.chunk, o.file)).expect("opened above");
            let path = self.video_path(&camera.key, chunk, file);
            let open = self.videos[c].as_mut().expect("opened above");
            let at = || Origin::file(&path).episode(index).field(&camera.key);
            let from_timestamp = open.encoder.frames() as f64 / f64::from(fps);
            for (t, png) in episode.images[c].iter().enumerate() {
                let image = decode_png(&camera.key, png)
                    .map_err(|source| DataError::Image { at: at(), source: Box::new(source) })?;
                if (image.width, image.height) != (camera.width, camera.height) {
                    return Err(DataError::invalid(
                        at(),
                        format!(
                            "frame {t} is {}×{}, the camera is {}×{}",
                            image.width, image.height, camera.width, camera.height
                        ),
                    ));
                }
                open.encoder
                    .push(&image.rgb)
                    .map_err(|e| DataError::invalid(at(), format!("frame {t}: {e}")))?;
            }
            rows.push(VideoRow {
                chunk: open.chunk,
                file: open.file,
                from_timestamp,
                to_timestamp: from_timestamp + length as f64 / f64::from(fps),
            });
        }
        Ok(rows)
    }

    fn next_video_file(&self, chunk: u64, file: u64) -> (u64, u64) {
        if file + 1 >= self.spec.chunks_size { (chunk + 1, 0) } else { (chunk, file + 1) }
    }

    fn video_path(&self, key: &str, chunk: u64, file: u64) -> PathBuf {
        self.staging.join(expand_path_template(
            &VIDEO_PATH.replace("{video_key}", key),
            &[("chunk_index", chunk), ("file_index", file)],
        ))
    }

    /// Every proposal names a segment and a frame of the episode, holds finite whole
    /// actions, and is as long as every other chunk of the dataset.
    fn check_proposals(&self, episode: &Episode, length: usize, at: &dyn Fn() -> Origin) -> Result<()> {
        let da = self.spec.action_names.len();
        let Some(first) = self.proposals.first().map(|(_, p)| p).or(episode.proposals.first()) else {
            return Ok(());
        };
        let width = first.actions.len();
        for p in &episode.proposals {
            let at = || at().field(keys::PROPOSALS_PATH);
            if p.segment < 0 || p.segment as usize >= episode.segments.len() {
                return Err(DataError::invalid(
                    at(),
                    format!("a chunk for segment {} of {}", p.segment, episode.segments.len()),
                ));
            }
            if p.frame < 0 || p.frame as usize >= length {
                return Err(DataError::invalid(at(), format!("a chunk at frame {} of {length}", p.frame)));
            }
            if p.actions.is_empty() || !p.actions.len().is_multiple_of(da) || p.actions.len() != width {
                return Err(DataError::invalid(
                    at(),
                    format!(
                        "segment {} frame {}: {} values, expected whole actions of {da} and {width} as in the first chunk",
                        p.segment,
                        p.frame,
                        p.actions.len()
                    ),
                ));
            }
            if p.actions.iter().any(|v| !v.is_finite()) {
                return Err(DataError::invalid(
                    at(),
                    format!("segment {} frame {}: a non-finite action", p.segment, p.frame),
                ));
            }
        }
        Ok(())
    }

    fn episode_batch(
        &self,
        episode: &Episode,
        index: i64,
        task_index: i64,
        from: i64,
        length: usize,
    ) -> Result<RecordBatch> {
        let fps = self.spec.fps as f32;
        let mut columns: Vec<ArrayRef> = vec![
            float_vectors(&episode.state, self.spec.state_names.len()),
            float_vectors(&episode.action, self.spec.action_names.len()),
        ];
        if !self.spec.environment_names.is_empty() {
            columns.push(float_vectors(&episode.environment_state, self.spec.environment_names.len()));
        }
        for (camera, images) in self.spec.cameras.iter().zip(&episode.images) {
            if camera.video.is_none() {
                columns.push(image_structs(images));
            }
        }
        columns.extend([
            Arc::new(Float32Array::from_iter_values((0..length).map(|i| i as f32 / fps))) as ArrayRef,
            Arc::new(Int64Array::from_iter_values(0..length as i64)),
            Arc::new(Int64Array::from_iter_values(std::iter::repeat_n(index, length))),
            Arc::new(Int64Array::from_iter_values(from..from + length as i64)),
            Arc::new(Int64Array::from_iter_values(std::iter::repeat_n(task_index, length))),
        ]);
        RecordBatch::try_new(self.schema.clone(), columns).map_err(|source| DataError::Arrow {
            at: Origin::file(&self.root).episode(EpisodeIndex(index)),
            source,
        })
    }

    fn write_batch(&mut self, batch: &RecordBatch) -> Result<(u64, u64)> {
        if self.current.is_none() {
            let (chunk, file) = self.next_file;
            let path = self
                .staging
                .join(expand_path_template(DATA_PATH, &[("chunk_index", chunk), ("file_index", file)]));
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
            }
            let sink = File::create(&path).map_err(|e| DataError::io(&path, e))?;
            let writer =
                ArrowWriter::try_new(sink, self.schema.clone(), Some(writer_properties(&HashMap::new())))
                    .map_err(|source| DataError::Parquet { at: Origin::file(&path), source })?;
            self.current = Some(OpenFile { writer, chunk, file });
            self.next_file =
                if file + 1 >= self.spec.chunks_size { (chunk + 1, 0) } else { (chunk, file + 1) };
        }
        let limit = (self.spec.data_files_size_in_mb * 1024.0 * 1024.0) as usize;
        let Some(open) = self.current.as_mut() else { unreachable!("a data file was just opened") };
        let at = Origin::file(self.staging.join(expand_path_template(
            DATA_PATH,
            &[("chunk_index", open.chunk), ("file_index", open.file)],
        )));
        let written = (open.chunk, open.file);
        open.writer.write(batch).map_err(|source| DataError::Parquet { at: at.clone(), source })?;
        // One row group per episode keeps random access to an episode a single decode.
        open.writer.flush().map_err(|source| DataError::Parquet { at: at.clone(), source })?;
        if open.writer.bytes_written() >= limit {
            self.close_file()?;
        }
        Ok(written)
    }

    fn close_file(&mut self) -> Result<()> {
        if let Some(open) = self.current.take() {
            open.writer
                .close()
                .map_err(|source| DataError::Parquet { at: Origin::file(&self.staging), source })?;
        }
        Ok(())
    }

    fn record_numeric(&mut self, episode: &Episode, index: i64, task_index: i64, from: i64, length: usize) {
        let fps = self.spec.fps as f32;
        let push = |numeric: &mut BTreeMap<&'static str, (Vec<f32>, usize)>,
                    key: &'static str,
                    values: &mut dyn Iterator<Item = f32>| {
            if let Some((buf, _)) = numeric.get_mut(key) {
                buf.extend(values);
            }
        };
        push(&mut self.numeric, keys::OBS_STATE, &mut episode.state.iter().copied());
        push(&mut self.numeric, keys::ACTION, &mut episode.action.iter().copied());
        push(&mut self.numeric, keys::OBS_ENV_STATE, &mut episode.environment_state.iter().copied());
        push(&mut self.numeric, keys::TIMESTAMP, &mut (0..length).map(|i| i as f32 / fps));
        push(&mut self.numeric, keys::FRAME_INDEX, &mut (0..length).map(|i| i as f32));
        push(&mut self.numeric, keys::EPISODE_INDEX, &mut std::iter::repeat_n(index as f32, length));
        push(&mut self.numeric, keys::INDEX, &mut (from..from + length as i64).map(|i| i as f32));
        push(&mut self.numeric, keys::TASK_INDEX, &mut std::iter::repeat_n(task_index as f32, length));
    }

    /// Writes the metadata and moves the dataset into place. Returns the dataset folder.
    pub fn finish(mut self) -> Result<PathBuf> {
        if self.episodes.is_empty() {
            return Err(DataError::invalid(Origin::file(&self.root), "no episodes were added"));
        }
        self.close_file()?;
        for (camera, open) in self.spec.cameras.iter().zip(std::mem::take(&mut self.videos)) {
            if let Some(open) = open {
                let path = self.video_path(&camera.key, open.chunk, open.file);
                open.encoder.finish().map_err(|e| DataError::invalid(Origin::file(&path), e.to_string()))?;
            }
        }
        let meta = |rel: &str| self.staging.join(rel);

        let ep = &self.episodes;
        let tasks_list = ListArray::new(
            Arc::new(Field::new_list_field(DataType::Utf8, false)),
            OffsetBuffer::from_lengths(std::iter::repeat_n(1, ep.len())),
            Arc::new(StringArray::from_iter_values(ep.iter().map(|e| e.task.as_str()))),
            None,
        );
        let int_column = |f: &dyn Fn(&EpisodeRow) -> i64| {
            Arc::new(Int64Array::from_iter_values(ep.iter().map(f))) as ArrayRef
        };
        let mut columns: Vec<(String, ArrayRef)> = vec![
            ("episode_index".into(), int_column(&|e| e.index)),
            ("tasks".into(), Arc::new(tasks_list) as ArrayRef),
            ("length".into(), int_column(&|e| e.length)),
            ("data/chunk_index".into(), int_column(&|e| e.chunk as i64)),
            ("data/file_index".into(), int_column(&|e| e.file as i64)),
            ("dataset_from_index".into(), int_column(&|e| e.from)),
            ("dataset_to_index".into(), int_column(&|e| e.from + e.length)),
        ];
        let video_keys: Vec<&str> =
            self.spec.cameras.iter().filter(|c| c.video.is_some()).map(|c| c.key.as_str()).collect();
        for (v, key) in video_keys.iter().enumerate() {
            let float_column = |f: &dyn Fn(&VideoRow) -> f64| {
                Arc::new(Float64Array::from_iter_values(ep.iter().map(|e| f(&e.videos[v])))) as ArrayRef
            };
            columns.extend([
                (format!("videos/{key}/chunk_index"), int_column(&|e| e.videos[v].chunk as i64)),
                (format!("videos/{key}/file_index"), int_column(&|e| e.videos[v].file as i64)),
                (format!("videos/{key}/from_timestamp"), float_column(&|r| r.from_timestamp)),
                (format!("videos/{key}/to_timestamp"), float_column(&|r| r.to_timestamp)),
            ]);
        }
        columns.extend([
            ("meta/episodes/chunk_index".into(), int_column(&|_| 0)),
            ("meta/episodes/file_index".into(), int_column(&|_| 0)),
        ]);
        let episodes_batch = RecordBatch::try_from_iter(columns)
            .map_err(|source| DataError::Arrow { at: Origin::file(meta(EPISODES_META_PATH)), source })?;
        write_parquet(&meta(EPISODES_META_PATH), &[episodes_batch], WriteOptions::default())?;

        // pandas reads `task` back as the index, as LeRobot's own tasks.parquet has it.
        let tasks_batch = RecordBatch::try_from_iter(vec![
            ("task_index", Arc::new(Int64Array::from_iter_values(0..self.tasks.len() as i64)) as ArrayRef),
            (
                "task",
                Arc::new(StringArray::from_iter_values(self.tasks.iter().map(String::as_str))) as ArrayRef,
            ),
        ])
        .map_err(|source| DataError::Arrow { at: Origin::file(meta(keys::TASKS_PARQUET_PATH)), source })?;
        let pandas = serde_json::json!({
            "index_columns": ["task"],
            "column_indexes": [],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
                {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
            ],
            "pandas_version": "2.2.3"
        });
        let options = WriteOptions { metadata: HashMap::from([("pandas".to_string(), pandas.to_string())]) };
        write_parquet(&meta(keys::TASKS_PARQUET_PATH), &[tasks_batch], options)?;

        write_segments(&meta(keys::SEGMENTS_PATH), &self.segments)?;
        if !self.proposals.is_empty() {
            write_proposals(&meta(keys::PROPOSALS_PATH), &self.proposals)?;
        }

        let stats = Stats(
            self.numeric
                .iter()
                .map(|(k, (values, dim))| (k.to_string(), FeatureStats::compute(values, *dim)))
                .collect(),
        );
        write_json(&meta(keys::STATS_PATH), &stats)?;

        let info = Info {
            codebase_version: CodebaseVersion::V3_0,
            robot_type: Some(self.spec.robot_type.clone()),
            total_episodes: ep.len() as u64,
            total_frames: self.frames as u64,
            total_tasks: self.tasks.len() as u64,
            chunks_size: self.spec.chunks_size,
            data_files_size_in_mb: Some(self.spec.data_files_size_in_mb),
            video_files_size_in_mb: Some(DEFAULT_VIDEO_FILES_SIZE_IN_MB),
            fps: self.spec.fps,
            splits: BTreeMap::from([("train".to_string(), format!("0:{}", ep.len()))]),
            data_path: DATA_PATH.to_string(),
            video_path: self.spec.cameras.iter().any(|c| c.video.is_some()).then(|| VIDEO_PATH.to_string()),
            features: features(&self.spec),
            extra: BTreeMap::new(),
        };
        write_json(&meta(keys::INFO_PATH), &info)?;

        if self.root.exists() {
            std::fs::remove_dir(&self.root).map_err(|e| DataError::io(&self.root, e))?;
        }
        std::fs::rename(&self.staging, &self.root).map_err(|e| DataError::io(&self.root, e))?;
        self.finished = true;
        Ok(self.root.clone())
    }
}

fn image_struct_type() -> DataType {
    DataType::Struct(Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]))
}

fn data_schema(spec: &DatasetSpec) -> Arc<Schema> {
    let vector = |n: usize| {
        DataType::FixedSizeList(Arc::new(Field::new_list_field(DataType::Float32, false)), n as i32)
    };
    let mut fields = vec![
        Field::new(keys::OBS_STATE, vector(spec.state_names.len()), false),
        Field::new(keys::ACTION, vector(spec.action_names.len()), false),
    ];
    if !spec.environment_names.is_empty() {
        fields.push(Field::new(keys::OBS_ENV_STATE, vector(spec.environment_names.len()), false));
    }
    // Video cameras live in their mp4 files, not in the data parquet.
    fields.extend(
        spec.cameras
            .iter()
            .filter(|c| c.video.is_none())
            .map(|c| Field::new(&c.key, image_struct_type(), false)),
    );
    fields.extend([
        Field::new(keys::TIMESTAMP, DataType::Float32, false),
        Field::new(keys::FRAME_INDEX, DataType::Int64, false),
        Field::new(keys::EPISODE_INDEX, DataType::Int64, false),
        Field::new(keys::INDEX, DataType::Int64, false),
        Field::new(keys::TASK_INDEX, DataType::Int64, false),
    ]);
    Arc::new(Schema::new(fields))
}

fn features(spec: &DatasetSpec) -> BTreeMap<String, FeatureSpec> {
    let feature =
        |dtype, shape: Vec<usize>, names: serde_json::Value| FeatureSpec { dtype, shape, names, info: None };
    let mut out = BTreeMap::from([
        (
            keys::OBS_STATE.to_string(),
            feature(Dtype::Float32, vec![spec.state_names.len()], serde_json::json!(spec.state_names)),
        ),
        (
            keys::ACTION.to_string(),
            feature(Dtype::Float32, vec![spec.action_names.len()], serde_json::json!(spec.action_names)),
        ),
        (keys::TIMESTAMP.to_string(), feature(Dtype::Float32, vec![1], serde_json::Value::Null)),
    ]);
    if !spec.environment_names.is_empty() {
        out.insert(
            keys::OBS_ENV_STATE.to_string(),
            feature(
                Dtype::Float32,
                vec![spec.environment_names.len()],
                serde_json::json!(spec.environment_names),
            ),
        );
    }
    for key in [keys::FRAME_INDEX, keys::EPISODE_INDEX, keys::INDEX, keys::TASK_INDEX] {
        out.insert(key.to_string(), feature(Dtype::Int64, vec![1], serde_json::Value::Null));
    }
    for camera in &spec.cameras {
        let shape = vec![camera.height as usize, camera.width as usize, 3];
        let entry = match camera.video {
            None => feature(Dtype::Image, shape, serde_json::json!(["height", "width", "channel"])),
            // The block LeRobot writes for its own video features.
            Some(codec) => FeatureSpec {
                info: Some(serde_json::json!({
                    "video.height": camera.height,
                    "video.width": camera.width,
                    "video.codec": codec.name(),
                    "video.pix_fmt": crate::video::PIXEL_FORMAT,
                    "video.is_depth_map": false,
                    "video.fps": spec.fps,
                    "video.channels": 3,
                    "has_audio": false,
                })),
                ..feature(Dtype::Video, shape, serde_json::json!(["height", "width", "channels"]))
            },
        };
        out.insert(camera.key.clone(), entry);
    }
    out
}

fn float_vectors(values: &[f32], dim: usize) -> ArrayRef {
    let items = Arc::new(Float32Array::from(values.to_vec()));
    Arc::new(FixedSizeListArray::new(
        Arc::new(Field::new_list_field(DataType::Float32, false)),
        dim as i32,
        items,
        None,
    ))
}

fn image_structs(images: &[Vec<u8>]) -> ArrayRef {
    let bytes = Arc::new(BinaryArray::from_iter_values(images.iter())) as ArrayRef;
    let paths = Arc::new(StringArray::from_iter(std::iter::repeat_n(None::<&str>, images.len()))) as ArrayRef;
    let DataType::Struct(fields) = image_struct_type() else { unreachable!("image type is a struct") };
    Arc::new(StructArray::new(fields, vec![bytes, paths], None))
}
