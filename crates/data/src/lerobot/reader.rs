//! Reading LeRobot v3.0 and v2.1 datasets with random access to any episode or frame.
//!
//! ```text
//! root/
//! ├── meta/info.json                         codebase_version, fps, features, path templates
//! ├── meta/stats.json                        per-feature min/max/mean/std/count/q01…q99
//! ├── meta/tasks.parquet | tasks.jsonl       task_index → instruction
//! ├── meta/episodes/chunk-000/file-000.parquet | episodes.jsonl
//! ├── meta/segments.parquet                  subtask annotations (this project's sidecar)
//! └── data/chunk-000/file-000.parquet | episode_000000.parquet
//! ```
//!
//! Opening reads only metadata. A data file's footer is read the first time one of its
//! episodes is needed, and its schema is checked against `info.json` then; an episode read
//! decodes only the row groups and columns it needs. Cameras stored as video are decoded
//! from `videos/…mp4` at the frames asked for ([`crate::video`]).

use super::columns::{
    describe, extend_f64s, extend_float_vectors, extend_image_bytes, extend_ints, is_float_vector,
    is_image_struct, string_values,
};
use super::info::{CodebaseVersion, Dtype, Info, expand_path_template};
use crate::camera::{CameraImage, CameraStorage, decode_png};
use crate::error::{DataError, Origin, Result, collect_in_order};
use crate::files::files_below;
use crate::ids::{EpisodeIndex, TaskIndex};
use crate::keys;
use crate::parquet_io::read_parquet;
use crate::proposals::{ProposalTable, read_proposals};
use crate::record::{RecordMeta, Segment};
use crate::segments::read_segments;
use crate::stats::{FeatureStats, Stats};
use crate::video::{self, VideoPool};
use arrow_array::Array;
use arrow_array::cast::AsArray;
use arrow_schema::DataType;
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder, RowSelection, RowSelector,
};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

/// One episode as listed by the episodes metadata.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeEntry {
    /// The episode.
    pub index: EpisodeIndex,
    /// Number of frames.
    pub length: i64,
    /// Instructions of the episode (usually one).
    pub tasks: Vec<String>,
    file: usize,
    row_start: usize,
    /// Per video camera: the mp4 holding the episode and where in it the episode starts.
    videos: BTreeMap<String, VideoSpan>,
}

/// Where one episode of one video camera lies.
#[derive(Clone, Debug, PartialEq)]
struct VideoSpan {
    path: PathBuf,
    /// Seconds from the file's start to the episode's first frame.
    from_timestamp: f64,
}

#[derive(Debug)]
struct DataFile {
    path: PathBuf,
    metadata: OnceLock<std::result::Result<ArrowReaderMetadata, String>>,
}

/// The numeric columns of one episode, checked: frame indices strictly increasing, every
/// row of the declared width, every value finite.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeFrames {
    /// The episode.
    pub episode: EpisodeIndex,
    /// `frame_index` of each row.
    pub frame_index: Vec<i64>,
    /// `observation.state`, `[T, state_dim]` row-major.
    pub state: Vec<f32>,
    /// `action`, `[T, action_dim]` row-major.
    pub action: Vec<f32>,
    /// `observation.environment_state`, `[T, environment_dim]` row-major; empty when the
    /// dataset records none.
    pub environment: Vec<f32>,
    /// Width of a state row.
    pub state_dim: usize,
    /// Width of an action row.
    pub action_dim: usize,
    /// Width of an environment-state row (0 when the dataset records none).
    pub environment_dim: usize,
}

impl EpisodeFrames {
    /// Number of frames `T`.
    pub fn len(&self) -> usize {
        self.frame_index.len()
    }

    /// Whether the episode has no frames.
    pub fn is_empty(&self) -> bool {
        self.frame_index.is_empty()
    }

    /// State `s_t`.
    pub fn state_at(&self, t: usize) -> &[f32] {
        &self.state[t * self.state_dim..(t + 1) * self.state_dim]
    }

    /// Action `a_t`.
    pub fn action_at(&self, t: usize) -> &[f32] {
        &self.action[t * self.action_dim..(t + 1) * self.action_dim]
    }

    /// Environment state at `t` (empty when the dataset records none).
    pub fn environment_at(&self, t: usize) -> &[f32] {
        &self.environment[t * self.environment_dim..(t + 1) * self.environment_dim]
    }
}

/// An opened LeRobot dataset.
#[derive(Debug)]
pub struct Dataset {
    root: PathBuf,
    info: Info,
    stats: Option<Stats>,
    episodes: Vec<EpisodeEntry>,
    position: HashMap<EpisodeIndex, usize>,
    tasks: BTreeMap<TaskIndex, String>,
    segments: Vec<Vec<Segment>>,
    /// Broken segment rules, per episode position, found when the sidecar was attached.
    segment_problems: Vec<Option<(Origin, String)>>,
    /// Sidecar rows naming episodes the dataset does not have.
    orphan_segments: Vec<(Origin, String)>,
    has_sidecar: bool,
    files: Vec<DataFile>,
    cameras: Vec<String>,
    /// `meta/proposals.parquet`, read on first use and shared by every loader after.
    proposals: OnceLock<Option<Arc<ProposalTable>>>,
    /// Open video decoders, shared by every reader of the dataset.
    videos: VideoPool,
}

impl Dataset {
    /// Opens the dataset at `root`, reading its metadata and segments sidecar and checking
    /// every segment against its episode.
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        let info_path = root.join(keys::INFO_PATH);
        let info = Info::read(&info_path)?;
        for key in [keys::OBS_STATE, keys::ACTION] {
            match info.features.get(key) {
                None => {
                    return Err(DataError::invalid(
                        Origin::file(&info_path).field(key),
                        "feature missing from info.json",
                    ));
                }
                Some(f) if f.dtype != Dtype::Float32 && f.dtype != Dtype::Float64 => {
                    return Err(DataError::invalid(
                        Origin::file(&info_path).field(key),
                        format!("dtype {}, expected float32", f.dtype),
                    ));
                }
                Some(_) => {}
            }
        }
        let (episodes, files, tasks) = match info.codebase_version {
            CodebaseVersion::V3_0 => read_v3_meta(&root, &info)?,
            CodebaseVersion::V2_1 => read_v21_meta(&root, &info)?,
        };
        let position = episodes.iter().enumerate().map(|(i, e)| (e.index, i)).collect();
        let stats_path = root.join(keys::STATS_PATH);
        let episodes_stats = root.join(keys::EPISODES_STATS_JSONL_PATH);
        // v2.1 keeps per-episode statistics only; LeRobot combines them when it loads.
        let stats = if stats_path.exists() {
            Some(Stats::read(&stats_path)?)
        } else if info.codebase_version == CodebaseVersion::V2_1 && episodes_stats.is_file() {
            Some(Stats::read_episodes_jsonl(&episodes_stats)?)
        } else {
            None
        };
        let cameras = info.camera_keys();
        let mut dataset = Self {
            segments: vec![Vec::new(); episodes.len()],
            segment_problems: vec![None; episodes.len()],
            orphan_segments: Vec::new(),
            root,
            info,
            stats,
            episodes,
            position,
            tasks,
            has_sidecar: false,
            files,
            cameras,
            proposals: OnceLock::new(),
            videos: VideoPool::default(),
        };
        let sidecar = dataset.root.join(keys::SEGMENTS_PATH);
        if sidecar.exists() {
            dataset.attach_segments(&sidecar, read_segments(&sidecar)?);
        }
        Ok(dataset)
    }

    /// Attaches sidecar rows to their episodes. Broken rules are kept per record rather than
    /// failing the whole dataset, so `labels build --skip-invalid` can leave out just the
    /// records concerned; [`Self::check_record`] reports them.
    fn attach_segments(&mut self, path: &Path, segments: Vec<Segment>) {
        for segment in segments {
            let Some(&pos) = self.position.get(&segment.episode) else {
                self.orphan_segments.push((
                    Origin::file(path).episode(segment.episode).field("episode_index"),
                    format!(
                        "segment {} names an episode the dataset does not have ({} episodes)",
                        segment.index.get(),
                        self.episodes.len()
                    ),
                ));
                continue;
            };
            self.segments[pos].push(segment);
        }
        for (pos, segments) in self.segments.iter().enumerate() {
            let entry = &self.episodes[pos];
            for (i, segment) in segments.iter().enumerate() {
                if let Err(reason) = segment.check(entry.length, segments.get(i + 1)) {
                    self.segment_problems[pos] = Some((Origin::file(path).episode(entry.index), reason));
                    break;
                }
            }
        }
        self.has_sidecar = true;
    }

    /// Records whose segments break a rule (see [`Self::check_record`] for the reason).
    pub fn records_with_invalid_segments(&self) -> usize {
        self.segment_problems.iter().filter(|p| p.is_some()).count()
    }

    /// Sidecar rows that name episodes this dataset does not have, as errors.
    pub fn orphan_segments(&self) -> Vec<DataError> {
        self.orphan_segments
            .iter()
            .map(|(at, reason)| DataError::invalid(at.clone(), reason.clone()))
            .collect()
    }

    /// Checks one record for labelling: its segments against the record, then its numeric
    /// columns (see [`Self::read_episode`]).
    pub fn check_record(&self, episode: EpisodeIndex) -> Result<()> {
        let pos = *self.position.get(&episode).ok_or_else(|| {
            DataError::invalid(
                Origin::file(self.root.join(keys::INFO_PATH)).episode(episode),
                "no such episode in this dataset",
            )
        })?;
        if let Some((at, reason)) = &self.segment_problems[pos] {
            return Err(DataError::invalid(at.clone(), reason.clone()));
        }
        self.read_episode(episode).map(|_| ())
    }

    /// The dataset folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `meta/info.json`.
    pub fn info(&self) -> &Info {
        &self.info
    }

    /// `meta/stats.json`, when present.
    pub fn stats(&self) -> Option<&Stats> {
        self.stats.as_ref()
    }

    /// Episodes in ascending index order.
    pub fn episodes(&self) -> &[EpisodeEntry] {
        &self.episodes
    }

    /// One episode's entry.
    pub fn episode(&self, episode: EpisodeIndex) -> Result<&EpisodeEntry> {
        self.position.get(&episode).map(|&p| &self.episodes[p]).ok_or_else(|| {
            DataError::invalid(
                Origin::file(self.root.join(keys::INFO_PATH)).episode(episode),
                "no such episode in this dataset",
            )
        })
    }

    /// Instructions by task index.
    pub fn tasks(&self) -> &BTreeMap<TaskIndex, String> {
        &self.tasks
    }

    /// Whether `meta/segments.parquet` exists.
    pub fn has_segments(&self) -> bool {
        self.has_sidecar
    }

    /// Segments of an episode, ordered.
    pub fn segments(&self, episode: EpisodeIndex) -> &[Segment] {
        self.position.get(&episode).map_or(&[], |&p| &self.segments[p])
    }

    /// The executor's proposed chunks (`meta/proposals.parquet`), read on the first call;
    /// `None` when the dataset records none.
    pub fn proposals(&self) -> Result<Option<Arc<ProposalTable>>> {
        if let Some(table) = self.proposals.get() {
            return Ok(table.clone());
        }
        let path = self.root.join(keys::PROPOSALS_PATH);
        let table = if path.is_file() { Some(Arc::new(read_proposals(&path)?)) } else { None };
        Ok(self.proposals.get_or_init(|| table).clone())
    }

    /// Camera feature keys (image and video), sorted.
    pub fn cameras(&self) -> &[String] {
        &self.cameras
    }

    /// How `camera` is stored; `None` for a key that is not a camera feature.
    pub fn camera_storage(&self, camera: &str) -> Option<CameraStorage> {
        let feature = self.info.features.get(camera)?;
        match feature.dtype {
            Dtype::Image => Some(CameraStorage::Image),
            Dtype::Video => {
                let text = |key: &str| {
                    feature
                        .info
                        .as_ref()
                        .and_then(|i| i.get(key))
                        .and_then(|v| v.as_str())
                        .unwrap_or_default()
                        .to_string()
                };
                Some(CameraStorage::Video { codec: text("video.codec"), pixel_format: text("video.pix_fmt") })
            }
            _ => None,
        }
    }

    /// The mp4 holding `episode` of the video camera `camera`.
    pub fn video_file(&self, episode: EpisodeIndex, camera: &str) -> Result<&Path> {
        Ok(&self.video_span(episode, camera)?.path)
    }

    fn video_span(&self, episode: EpisodeIndex, camera: &str) -> Result<&VideoSpan> {
        self.episode(episode)?.videos.get(camera).ok_or_else(|| {
            DataError::invalid(
                Origin::file(self.root.join(keys::INFO_PATH)).episode(episode).field(camera),
                "not a video camera of this dataset",
            )
        })
    }

    /// Codec, pixel format and size of the video stream that holds `episode` of `camera`,
    /// as the file itself says.
    pub fn video_stream(&self, episode: EpisodeIndex, camera: &str) -> Result<video::StreamInfo> {
        let span = self.video_span(episode, camera)?;
        self.videos.stream_info(&span.path).map_err(|e| {
            DataError::invalid(Origin::file(&span.path).episode(episode).field(camera), e.to_string())
        })
    }

    /// Width of `observation.state`.
    pub fn state_dim(&self) -> usize {
        self.info.features[keys::OBS_STATE].numel()
    }

    /// Width of `action`.
    pub fn action_dim(&self) -> usize {
        self.info.features[keys::ACTION].numel()
    }

    /// Width of `observation.environment_state`; 0 when the dataset records none.
    pub fn environment_dim(&self) -> usize {
        self.info.features.get(keys::OBS_ENV_STATE).map_or(0, |f| f.numel())
    }

    /// Length and segments of every episode, as labelling needs them.
    pub fn records(&self) -> Vec<RecordMeta> {
        self.episodes
            .iter()
            .zip(&self.segments)
            .map(|(e, s)| RecordMeta { episode: e.index, length: e.length, segments: s.clone() })
            .collect()
    }

    /// The data file holding `episode`, as a path.
    pub fn data_file(&self, episode: EpisodeIndex) -> Result<&Path> {
        let entry = self.episode(episode)?;
        Ok(&self.files[entry.file].path)
    }

    fn file_metadata(&self, file: usize, episode: EpisodeIndex) -> Result<&ArrowReaderMetadata> {
        let data_file = &self.files[file];
        let loaded = data_file.metadata.get_or_init(|| self.load_file_metadata(&data_file.path));
        loaded.as_ref().map_err(|reason| {
            DataError::invalid(Origin::file(&data_file.path).episode(episode), reason.clone())
        })
    }

    /// Reads a footer and checks the file's schema against `info.json`. Errors are kept as
    /// text so every later access to the file reports the same cause.
    fn load_file_metadata(&self, path: &Path) -> std::result::Result<ArrowReaderMetadata, String> {
        let file = File::open(path).map_err(|e| DataError::io(path, e).to_string())?;
        let metadata =
            ArrowReaderMetadata::load(&file, ArrowReaderOptions::new()).map_err(|e| e.to_string())?;
        let schema = metadata.schema();
        for (name, feature) in &self.info.features {
            if feature.dtype == Dtype::Video {
                continue;
            }
            let field = schema
                .field_with_name(name)
                .map_err(|_| format!("field `{name}`: declared in info.json but absent from the file"))?;
            let dt = field.data_type();
            let ok = match feature.dtype {
                Dtype::Float32 | Dtype::Float64 => is_float_vector(dt, feature.numel()),
                Dtype::Int64 | Dtype::Int32 => {
                    matches!(dt, DataType::Int64 | DataType::Int32) && feature.numel() == 1
                }
                Dtype::Bool => matches!(dt, DataType::Boolean),
                Dtype::String => matches!(dt, DataType::Utf8 | DataType::LargeUtf8),
                Dtype::Image => is_image_struct(dt),
                Dtype::Video | Dtype::Language => true,
            };
            if !ok {
                return Err(format!(
                    "field `{name}`: info.json declares {} {:?} but the file stores {}",
                    feature.dtype,
                    feature.shape,
                    describe(dt)
                ));
            }
        }
        Ok(metadata)
    }

    /// Reads the named columns of every row of an episode, as stored.
    pub fn read_columns(
        &self,
        episode: EpisodeIndex,
        columns: &[&str],
    ) -> Result<Vec<arrow_array::RecordBatch>> {
        self.read_rows(episode, None, columns)
    }

    /// Reads the rows of `episode` at the given in-episode positions (all rows when `None`),
    /// projected to `columns`.
    fn read_rows(
        &self,
        episode: EpisodeIndex,
        rows: Option<&[usize]>,
        columns: &[&str],
    ) -> Result<Vec<arrow_array::RecordBatch>> {
        let entry = self.episode(episode)?;
        let path = &self.files[entry.file].path;
        let metadata = self.file_metadata(entry.file, episode)?.clone();
        let at = || Origin::file(path).episode(episode);
        let start = entry.row_start;
        let end = start + entry.length as usize;

        // Keep the row groups overlapping the episode, then select rows relative to them.
        let mut groups = Vec::new();
        let mut first_row_of_groups = None;
        let mut offset = 0usize;
        for (g, group) in metadata.metadata().row_groups().iter().enumerate() {
            let n = group.num_rows() as usize;
            if offset < end && offset + n > start {
                groups.push(g);
                first_row_of_groups.get_or_insert(offset);
            }
            offset += n;
        }
        if offset < end {
            return Err(DataError::invalid(
                at(),
                format!("episode rows {start}..{end} extend past the file's {offset} rows"),
            ));
        }
        let base = first_row_of_groups.unwrap_or(0);
        let mut wanted: Vec<usize> = match rows {
            Some(rows) => rows.iter().map(|&r| start + r).collect(),
            None => (start..end).collect(),
        };
        wanted.sort_unstable();
        wanted.dedup();
        let mut selectors = Vec::new();
        let mut cursor = base;
        for row in wanted {
            if row > cursor {
                selectors.push(RowSelector::skip(row - cursor));
            }
            selectors.push(RowSelector::select(1));
            cursor = row + 1;
        }
        let selection: RowSelection = merge_selectors(selectors).into();

        let schema = metadata.schema().clone();
        let roots: Vec<usize> = columns
            .iter()
            .map(|c| {
                schema
                    .index_of(c)
                    .map_err(|_| DataError::invalid(at().field(*c), "column absent from the data file"))
            })
            .collect::<Result<_>>()?;
        let file = File::open(path).map_err(|e| DataError::io(path, e))?;
        let builder = ParquetRecordBatchReaderBuilder::new_with_metadata(file, metadata);
        let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
        let reader = builder
            .with_row_groups(groups)
            .with_row_selection(selection)
            .with_projection(mask)
            .with_batch_size(8192)
            .build()
            .map_err(|source| DataError::Parquet { at: at(), source })?;
        reader
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|source| DataError::Arrow { at: at(), source })
    }

    /// Statistics of `observation.state` and `action` over every episode, computed from the data
    /// (for datasets without `meta/stats.json`, such as LeRobot v2.1, or to refresh it).
    pub fn compute_stats(&self) -> Result<Stats> {
        use rayon::prelude::*;
        let frames: Vec<EpisodeFrames> =
            collect_in_order(self.episodes.par_iter().map(|e| self.read_episode(e.index)))?;
        let state: Vec<f32> = frames.iter().flat_map(|f| f.state.iter().copied()).collect();
        let action: Vec<f32> = frames.iter().flat_map(|f| f.action.iter().copied()).collect();
        Ok(Stats(BTreeMap::from([
            (keys::OBS_STATE.to_string(), FeatureStats::compute(&state, self.state_dim())),
            (keys::ACTION.to_string(), FeatureStats::compute(&action, self.action_dim())),
        ])))
    }

    /// Reads and checks the numeric columns of one episode.
    pub fn read_episode(&self, episode: EpisodeIndex) -> Result<EpisodeFrames> {
        let entry = self.episode(episode)?;
        let path = self.files[entry.file].path.clone();
        let at = |field: &str| Origin::file(&path).episode(episode).field(field);
        let (state_dim, action_dim, environment_dim) =
            (self.state_dim(), self.action_dim(), self.environment_dim());
        let mut columns = vec![keys::FRAME_INDEX, keys::EPISODE_INDEX, keys::OBS_STATE, keys::ACTION];
        if environment_dim > 0 {
            columns.push(keys::OBS_ENV_STATE);
        }
        let batches = self.read_rows(episode, None, &columns)?;
        let mut frames = EpisodeFrames {
            episode,
            frame_index: Vec::with_capacity(entry.length as usize),
            state: Vec::with_capacity(entry.length as usize * state_dim),
            action: Vec::with_capacity(entry.length as usize * action_dim),
            environment: Vec::with_capacity(entry.length as usize * environment_dim),
            state_dim,
            action_dim,
            environment_dim,
        };
        let mut episode_column = Vec::new();
        for batch in &batches {
            let rows_before = frames.frame_index.len();
            let col = |name: &str| {
                batch
                    .column_by_name(name)
                    .cloned()
                    .ok_or_else(|| DataError::invalid(at(name), "column missing"))
            };
            extend_ints(&col(keys::FRAME_INDEX)?, &mut frames.frame_index)
                .map_err(|r| DataError::invalid(at(keys::FRAME_INDEX), r))?;
            extend_ints(&col(keys::EPISODE_INDEX)?, &mut episode_column)
                .map_err(|r| DataError::invalid(at(keys::EPISODE_INDEX), r))?;
            extend_float_vectors(&col(keys::OBS_STATE)?, state_dim, &mut frames.state)
                .map_err(|r| DataError::invalid(at(keys::OBS_STATE), offset_row_message(r, rows_before)))?;
            extend_float_vectors(&col(keys::ACTION)?, action_dim, &mut frames.action)
                .map_err(|r| DataError::invalid(at(keys::ACTION), offset_row_message(r, rows_before)))?;
            if environment_dim > 0 {
                extend_float_vectors(&col(keys::OBS_ENV_STATE)?, environment_dim, &mut frames.environment)
                    .map_err(|r| {
                        DataError::invalid(at(keys::OBS_ENV_STATE), offset_row_message(r, rows_before))
                    })?;
            }
        }
        if frames.len() != entry.length as usize {
            return Err(DataError::invalid(
                at(keys::FRAME_INDEX),
                format!("{} rows, but the episodes metadata gives length {}", frames.len(), entry.length),
            ));
        }
        if let Some(row) = episode_column.iter().position(|&e| e != episode.get()) {
            return Err(DataError::invalid(
                at(keys::EPISODE_INDEX),
                format!("row {row} belongs to episode {}, not this one", episode_column[row]),
            ));
        }
        if let Some(w) = frames.frame_index.windows(2).position(|w| w[1] <= w[0]) {
            return Err(DataError::invalid(
                at(keys::FRAME_INDEX),
                format!(
                    "not increasing: row {} has frame_index {} after {}",
                    w + 1,
                    frames.frame_index[w + 1],
                    frames.frame_index[w]
                ),
            ));
        }
        for (field, values, dim) in [
            (keys::OBS_STATE, &frames.state, state_dim),
            (keys::ACTION, &frames.action, action_dim),
            (keys::OBS_ENV_STATE, &frames.environment, environment_dim),
        ] {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(DataError::invalid(
                    at(field),
                    format!("non-finite value {} at frame {}, dimension {}", values[i], i / dim, i % dim),
                ));
            }
        }
        Ok(frames)
    }

    /// Every camera's image at the given frames of an episode, decoded to RGB8 whatever
    /// the storage: `result[camera][i]` is `cameras()[camera]` at `frames[i]`.
    pub fn read_camera_images(
        &self,
        episode: EpisodeIndex,
        frames: &[usize],
    ) -> Result<Vec<Vec<CameraImage>>> {
        let entry = self.episode(episode)?;
        self.check_frames(entry, frames)?;
        let stored_as_images: Vec<&str> = self
            .cameras
            .iter()
            .filter(|c| self.camera_storage(c) == Some(CameraStorage::Image))
            .map(String::as_str)
            .collect();
        let mut encoded = self.read_png_columns(episode, frames, &stored_as_images)?.into_iter();
        let mut out = Vec::with_capacity(self.cameras.len());
        for camera in &self.cameras {
            if let Some(span) = entry.videos.get(camera) {
                out.push(self.decode_video(episode, camera, span, frames)?);
                continue;
            }
            let at =
                || Origin::file(self.data_file(episode).unwrap_or(&self.root)).episode(episode).field(camera);
            let pngs = encoded.next().expect("one PNG column per image camera");
            out.push(
                pngs.iter()
                    .map(|bytes| {
                        decode_png(camera, bytes)
                            .map_err(|source| DataError::Image { at: at(), source: Box::new(source) })
                    })
                    .collect::<Result<_>>()?,
            );
        }
        Ok(out)
    }

    /// Frames `frames` of `episode` from the camera's mp4: timestamp `from_timestamp + t / fps`
    /// as LeRobot computes it, within its tolerance.
    fn decode_video(
        &self,
        episode: EpisodeIndex,
        camera: &str,
        span: &VideoSpan,
        frames: &[usize],
    ) -> Result<Vec<CameraImage>> {
        let fps = f64::from(self.info.fps);
        let timestamps: Vec<f64> = frames.iter().map(|&t| span.from_timestamp + t as f64 / fps).collect();
        let decoded = self.videos.frames(&span.path, &timestamps, video::TOLERANCE_S).map_err(|e| {
            let frame = match &e {
                video::VideoError::Missing { requested, .. } => timestamps
                    .iter()
                    .position(|t| t == requested)
                    .map(|i| format!("frame {}: ", frames[i]))
                    .unwrap_or_default(),
                video::VideoError::Ffmpeg(_) => String::new(),
            };
            DataError::invalid(Origin::file(&span.path).episode(episode).field(camera), format!("{frame}{e}"))
        })?;
        // info.json's [height, width, channels] is what LeRobot and the model expect.
        let shape = &self.info.features[camera].shape;
        decoded
            .into_iter()
            .zip(frames)
            .map(|(f, &t)| {
                if shape.len() >= 2 && (shape[0], shape[1]) != (f.height as usize, f.width as usize) {
                    return Err(DataError::invalid(
                        Origin::file(&span.path).episode(episode).field(camera),
                        format!(
                            "frame {t} is {}×{}, info.json declares {}×{} (width × height)",
                            f.width, f.height, shape[1], shape[0]
                        ),
                    ));
                }
                Ok(CameraImage { camera: camera.to_string(), height: f.height, width: f.width, rgb: f.rgb })
            })
            .collect()
    }

    fn check_frames(&self, entry: &EpisodeEntry, frames: &[usize]) -> Result<()> {
        match frames.iter().find(|&&f| f >= entry.length as usize) {
            Some(&bad) => Err(DataError::invalid(
                Origin::file(&self.files[entry.file].path).episode(entry.index),
                format!("frame {bad} outside the episode (length {})", entry.length),
            )),
            None => Ok(()),
        }
    }

    /// The encoded (PNG) images of every camera at the given frames of an episode:
    /// `result[camera][i]` is the image of `cameras()[camera]` at `frames[i]`. Cameras
    /// stored as video have no encoded images: [`Self::read_camera_images`] decodes them.
    pub fn read_images(&self, episode: EpisodeIndex, frames: &[usize]) -> Result<Vec<Vec<Vec<u8>>>> {
        let entry = self.episode(episode)?;
        if let Some(video) = self.cameras.iter().find(|c| entry.videos.contains_key(*c)) {
            return Err(DataError::invalid(
                Origin::file(self.root.join(keys::INFO_PATH)).episode(episode).field(video.clone()),
                "stored as video: there are no encoded images to read (decode with read_camera_images)",
            ));
        }
        self.check_frames(entry, frames)?;
        let cameras: Vec<&str> = self.cameras.iter().map(String::as_str).collect();
        self.read_png_columns(episode, frames, &cameras)
    }

    fn read_png_columns(
        &self,
        episode: EpisodeIndex,
        frames: &[usize],
        cameras: &[&str],
    ) -> Result<Vec<Vec<Vec<u8>>>> {
        if cameras.is_empty() || frames.is_empty() {
            return Ok(vec![Vec::new(); cameras.len()]);
        }
        let entry = self.episode(episode)?;
        let mut columns: Vec<&str> = cameras.to_vec();
        columns.push(keys::EPISODE_INDEX);
        let batches = self.read_rows(episode, Some(frames), &columns)?;
        let path = &self.files[entry.file].path;
        for batch in &batches {
            let mut owners = Vec::new();
            if let Some(column) = batch.column_by_name(keys::EPISODE_INDEX) {
                extend_ints(column, &mut owners).map_err(|r| {
                    DataError::invalid(Origin::file(path).episode(episode).field(keys::EPISODE_INDEX), r)
                })?;
            }
            if let Some(other) = owners.iter().find(|&&e| e != episode.get()) {
                return Err(DataError::invalid(
                    Origin::file(path).episode(episode).field(keys::EPISODE_INDEX),
                    format!(
                        "image rows belong to episode {other}: the episodes metadata points at the wrong rows"
                    ),
                ));
            }
        }
        let mut unique: Vec<usize> = frames.to_vec();
        unique.sort_unstable();
        unique.dedup();
        let mut out = Vec::with_capacity(cameras.len());
        for &camera in cameras {
            let mut bytes = Vec::with_capacity(unique.len());
            for batch in &batches {
                let column = batch.column_by_name(camera).cloned().ok_or_else(|| {
                    DataError::invalid(Origin::file(path).episode(episode).field(camera), "column missing")
                })?;
                extend_image_bytes(&column, &mut bytes)
                    .map_err(|r| DataError::invalid(Origin::file(path).episode(episode).field(camera), r))?;
            }
            // Rows come back sorted and deduplicated; map them back to the requested order.
            let ordered =
                frames.iter().map(|f| bytes[unique.binary_search(f).unwrap_or_default()].clone()).collect();
            out.push(ordered);
        }
        Ok(out)
    }
}

fn offset_row_message(reason: String, rows_before: usize) -> String {
    if rows_before == 0 { reason } else { format!("{reason} (rows counted from {rows_before})") }
}

fn merge_selectors(selectors: Vec<RowSelector>) -> Vec<RowSelector> {
    let mut merged: Vec<RowSelector> = Vec::with_capacity(selectors.len());
    for s in selectors {
        match merged.last_mut() {
            Some(last) if last.skip == s.skip => last.row_count += s.row_count,
            _ => merged.push(s),
        }
    }
    merged
}

type Meta = (Vec<EpisodeEntry>, Vec<DataFile>, BTreeMap<TaskIndex, String>);

fn read_v3_meta(root: &Path, info: &Info) -> Result<Meta> {
    let episodes_dir = root.join(keys::EPISODES_DIR);
    let mut meta_files = files_below(&episodes_dir, &|p| p.extension().is_some_and(|e| e == "parquet"))?;
    if meta_files.is_empty() {
        return Err(DataError::MissingFile { path: episodes_dir.join("chunk-000/file-000.parquet") });
    }
    meta_files.sort();
    struct Row {
        index: EpisodeIndex,
        length: i64,
        tasks: Vec<String>,
        chunk: i64,
        file: i64,
        from: i64,
        videos: BTreeMap<String, VideoSpan>,
    }
    let video_keys = video_keys(info);
    let video_path = video_path_template(root, info, &video_keys)?;
    let video_columns: Vec<[String; 3]> = video_keys
        .iter()
        .map(|k| ["chunk_index", "file_index", "from_timestamp"].map(|c| format!("videos/{k}/{c}")))
        .collect();
    let mut rows = Vec::new();
    for path in &meta_files {
        let mut columns = vec![
            "episode_index",
            "tasks",
            "length",
            "data/chunk_index",
            "data/file_index",
            "dataset_from_index",
            "dataset_to_index",
        ];
        columns.extend(video_columns.iter().flatten().map(String::as_str));
        for batch in read_parquet(path, Some(&columns))? {
            let int = |name: &str| -> Result<Vec<i64>> {
                let col = batch.column_by_name(name).ok_or_else(|| {
                    DataError::invalid(
                        Origin::file(path).field(name),
                        "column missing from the episodes metadata",
                    )
                })?;
                let mut out = Vec::new();
                extend_ints(col, &mut out)
                    .map_err(|r| DataError::invalid(Origin::file(path).field(name), r))?;
                Ok(out)
            };
            let (index, length, chunk, file, from, to) = (
                int("episode_index")?,
                int("length")?,
                int("data/chunk_index")?,
                int("data/file_index")?,
                int("dataset_from_index")?,
                int("dataset_to_index")?,
            );
            let mut spans: Vec<(Vec<i64>, Vec<i64>, Vec<f64>)> = Vec::with_capacity(video_keys.len());
            for [chunk, file, from] in &video_columns {
                let column = batch.column_by_name(from).ok_or_else(|| {
                    DataError::invalid(
                        Origin::file(path).field(from.as_str()),
                        "column missing from the episodes metadata",
                    )
                })?;
                let mut starts = Vec::new();
                extend_f64s(column, &mut starts)
                    .map_err(|r| DataError::invalid(Origin::file(path).field(from.as_str()), r))?;
                spans.push((int(chunk)?, int(file)?, starts));
            }
            let tasks = batch
                .column_by_name("tasks")
                .map(string_lists)
                .transpose()
                .map_err(|r| DataError::invalid(Origin::file(path).field("tasks"), r))?
                .unwrap_or_else(|| vec![Vec::new(); batch.num_rows()]);
            for r in 0..batch.num_rows() {
                if to[r] - from[r] != length[r] || length[r] <= 0 {
                    return Err(DataError::invalid(
                        Origin::file(path).episode(EpisodeIndex(index[r])).field("length"),
                        format!(
                            "length {} but dataset_from_index..dataset_to_index = {}..{}",
                            length[r], from[r], to[r]
                        ),
                    ));
                }
                let videos = video_keys
                    .iter()
                    .zip(&spans)
                    .map(|(key, (chunks, files, starts))| {
                        let rel = expand_path_template(
                            &video_path.replace("{video_key}", key),
                            &[("chunk_index", chunks[r] as u64), ("file_index", files[r] as u64)],
                        );
                        (key.clone(), VideoSpan { path: root.join(rel), from_timestamp: starts[r] })
                    })
                    .collect();
                rows.push(Row {
                    index: EpisodeIndex(index[r]),
                    length: length[r],
                    tasks: tasks[r].clone(),
                    chunk: chunk[r],
                    file: file[r],
                    from: from[r],
                    videos,
                });
            }
        }
    }
    rows.sort_by_key(|r| r.index);
    if let Some(w) = rows.windows(2).find(|w| w[0].index == w[1].index) {
        return Err(DataError::invalid(
            Origin::file(&episodes_dir).episode(w[0].index),
            "episode listed twice",
        ));
    }
    // An episode's rows start at its global index minus the first global index of its file.
    let mut file_ids: BTreeMap<(i64, i64), (usize, i64)> = BTreeMap::new();
    for r in &rows {
        let next = file_ids.len();
        let e = file_ids.entry((r.chunk, r.file)).or_insert((next, r.from));
        e.1 = e.1.min(r.from);
    }
    let mut files: Vec<(usize, DataFile)> = file_ids
        .iter()
        .map(|(&(chunk, file), &(id, _))| {
            let rel = expand_path_template(
                &info.data_path,
                &[("chunk_index", chunk as u64), ("file_index", file as u64)],
            );
            (id, DataFile { path: root.join(rel), metadata: OnceLock::new() })
        })
        .collect();
    files.sort_by_key(|(id, _)| *id);
    let episodes = rows
        .into_iter()
        .map(|r| {
            let (file, first) = file_ids[&(r.chunk, r.file)];
            EpisodeEntry {
                index: r.index,
                length: r.length,
                tasks: r.tasks,
                file,
                row_start: (r.from - first) as usize,
                videos: r.videos,
            }
        })
        .collect();
    let tasks_path = root.join(keys::TASKS_PARQUET_PATH);
    let mut tasks = BTreeMap::new();
    for batch in read_parquet(&tasks_path, None)? {
        let mut index = Vec::new();
        let col = batch.column_by_name("task_index").ok_or_else(|| {
            DataError::invalid(Origin::file(&tasks_path).field("task_index"), "column missing")
        })?;
        extend_ints(col, &mut index)
            .map_err(|r| DataError::invalid(Origin::file(&tasks_path).field("task_index"), r))?;
        // pandas stores the index (the task text) as a column named `task` or `__index_level_0__`.
        let text = ["task", "__index_level_0__"]
            .iter()
            .find_map(|n| batch.column_by_name(n))
            .and_then(string_values)
            .ok_or_else(|| {
                DataError::invalid(Origin::file(&tasks_path).field("task"), "no string column `task`")
            })?;
        for (&i, text) in index.iter().zip(text) {
            tasks.insert(TaskIndex(i), text.unwrap_or_default());
        }
    }
    Ok((episodes, files.into_iter().map(|(_, f)| f).collect(), tasks))
}

/// `info.json`'s `video_path`, which a dataset with video features must have.
fn video_path_template(root: &Path, info: &Info, video_keys: &[String]) -> Result<String> {
    match (&info.video_path, video_keys.first()) {
        (None, Some(key)) => Err(DataError::invalid(
            Origin::file(root.join(keys::INFO_PATH)).field("video_path"),
            format!("null, but `{key}` is a video feature"),
        )),
        (path, _) => Ok(path.clone().unwrap_or_default()),
    }
}

/// The video features of `info`, sorted.
fn video_keys(info: &Info) -> Vec<String> {
    info.features.iter().filter(|(_, f)| f.dtype == Dtype::Video).map(|(k, _)| k.clone()).collect()
}

fn string_lists(column: &arrow_array::ArrayRef) -> std::result::Result<Vec<Vec<String>>, String> {
    let (values, offsets): (_, Vec<usize>) = if let Some(list) = column.as_list_opt::<i32>() {
        (list.values().clone(), list.value_offsets().iter().map(|&o| o as usize).collect())
    } else if let Some(list) = column.as_list_opt::<i64>() {
        (list.values().clone(), list.value_offsets().iter().map(|&o| o as usize).collect())
    } else {
        return Err(format!("type {}, expected list<string>", describe(column.data_type())));
    };
    let values = string_values(&values).ok_or("list items are not strings")?;
    Ok(offsets
        .windows(2)
        .map(|w| values[w[0]..w[1]].iter().map(|v| v.clone().unwrap_or_default()).collect())
        .collect())
}

#[derive(serde::Deserialize)]
struct V21Episode {
    episode_index: i64,
    #[serde(default)]
    tasks: Vec<String>,
    length: i64,
}

#[derive(serde::Deserialize)]
struct V21Task {
    task_index: i64,
    task: String,
}

fn read_jsonl<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            serde_json::from_str(l).map_err(|source| DataError::Json { path: path.to_path_buf(), source })
        })
        .collect()
}

fn read_v21_meta(root: &Path, info: &Info) -> Result<Meta> {
    let episodes_path = root.join(keys::EPISODES_JSONL_PATH);
    let mut listed: Vec<V21Episode> = read_jsonl(&episodes_path)?;
    listed.sort_by_key(|e| e.episode_index);
    let chunks = info.chunks_size.max(1);
    let video_keys = video_keys(info);
    let video_path = video_path_template(root, info, &video_keys)?;
    let mut files = Vec::with_capacity(listed.len());
    let mut episodes = Vec::with_capacity(listed.len());
    for (file, e) in listed.into_iter().enumerate() {
        if e.length <= 0 {
            return Err(DataError::invalid(
                Origin::file(&episodes_path).episode(EpisodeIndex(e.episode_index)).field("length"),
                format!("length {}", e.length),
            ));
        }
        let index = e.episode_index as u64;
        let rel = expand_path_template(
            &info.data_path,
            &[("episode_chunk", index / chunks), ("episode_index", index)],
        );
        files.push(DataFile { path: root.join(rel), metadata: OnceLock::new() });
        // v2.1 keeps one mp4 per episode and camera, starting at the episode's first frame.
        let videos = video_keys
            .iter()
            .map(|key| {
                let rel = expand_path_template(
                    &video_path.replace("{video_key}", key),
                    &[("episode_chunk", index / chunks), ("episode_index", index)],
                );
                (key.clone(), VideoSpan { path: root.join(rel), from_timestamp: 0.0 })
            })
            .collect();
        episodes.push(EpisodeEntry {
            index: EpisodeIndex(e.episode_index),
            length: e.length,
            tasks: e.tasks,
            file,
            row_start: 0,
            videos,
        });
    }
    let tasks = read_jsonl::<V21Task>(&root.join(keys::TASKS_JSONL_PATH))?
        .into_iter()
        .map(|t| (TaskIndex(t.task_index), t.task))
        .collect();
    Ok((episodes, files, tasks))
}
