//! The decision-sample loader: turns sample ids into everything the selector consumes at one
//! decision point, assembled in parallel with rayon for the trainer to turn into tensors.
//!
//! Shapes, with `H` the horizon, `d_a` / `d_s` the action / state widths, `C` cameras:
//! `chunk [H, d_a]` (zero past the record's end, see `chunk_valid [H]`), `state [d_s]`,
//! `images [C]` of `[h, w, 3]` RGB8. The chunk is the recorded actions or the executor's
//! proposal for the sample's command ([`ChunkSource`]).

pub use crate::camera::{CameraImage, decode_png, encode_png};
use crate::error::{DataError, Origin, Result, collect_in_order};
use crate::ids::{DatasetIndex, EpisodeIndex, SampleId};
use crate::keys;
use crate::labels::jitter::{Stream, below, counter_hash, splitmix64};
use crate::labels::{DecisionSampleRef, LabelConfig, LabelSet, Priorities};
use crate::lerobot::{Dataset, EpisodeFrames};
use crate::proposals::ProposalTable;
use crate::stats::{NormStats, QuantileNormalizer};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// The frame where the current subtask started, from which the anchor is computed.
#[derive(Clone, Debug, PartialEq)]
pub struct OnsetFrame {
    /// Frame index of the onset.
    pub frame: i64,
    /// State at the onset, `[d_s]`.
    pub state: Vec<f32>,
    /// Camera images at the onset.
    pub images: Vec<CameraImage>,
    /// Simulator state at the onset, normalised like [`DecisionSample::environment`] and
    /// empty when it is; an auxiliary target of the planner phase, never an input.
    pub environment: Vec<f32>,
}

/// Everything the selector needs at one decision point.
#[derive(Clone, Debug, PartialEq)]
pub struct DecisionSample {
    /// Which sample.
    pub sample: DecisionSampleRef,
    /// Its labels for the requested epoch.
    pub labels: Priorities,
    /// Proposed chunk `a_t … a_{t+H−1}`, `[H, d_a]` row-major.
    pub chunk: Vec<f32>,
    /// Whether each chunk row is a recorded action, `[H]` (`v_1..v_H`).
    pub chunk_valid: Vec<bool>,
    /// State `s_t`, `[d_s]`.
    pub state: Vec<f32>,
    /// Simulator state at `t` (`observation.environment_state`, normalised like the state),
    /// `[d_e]`; empty when the dataset records none. Never a policy input: an auxiliary
    /// target and the privileged probe's extra feature.
    pub environment: Vec<f32>,
    /// Camera images at `t`.
    pub images: Vec<CameraImage>,
    /// The global instruction of the record.
    pub instruction: String,
    /// The current subtask command `c_k`.
    pub command: String,
    /// Commands of the earlier subtasks `c_1 … c_{k−1}`.
    pub history: Vec<String>,
    /// The onset frame of the current subtask.
    pub onset: OnsetFrame,
}

/// Where a sample's chunk `a_t … a_{t+H−1}` comes from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ChunkSource {
    /// The recorded actions from `t` on (after a boundary: the next subtask's).
    #[default]
    Recorded,
    /// What the executor proposed at `t` for the sample's own command
    /// (`meta/proposals.parquet`), as the policy sees it in the loop.
    Proposal,
    /// One of the two, drawn per sample and epoch at even odds: neither chunk's cue can
    /// decide a sample alone (after a boundary the recorded chunk is the next subtask's
    /// motion, which the loop never shows), so the scores must also read the scene.
    Mixed,
}

/// Options of [`DecisionLoader`].
#[derive(Clone, Debug, PartialEq)]
pub struct LoaderConfig {
    /// Quantile-normalise state and actions. Default true.
    pub normalize: bool,
    /// One normaliser for every dataset (a run's training mix); `None` uses each dataset's
    /// own `stats.json`. Default `None`.
    pub shared_stats: Option<NormStats>,
    /// Decode camera images (false leaves `images` empty, for label-only work). Default true.
    pub decode_images: bool,
    /// Episodes of numeric data kept in memory. Default 256.
    pub episode_cache: usize,
    /// Onset frames whose decoded camera images are kept: every decision sample of a
    /// segment shows its onset, so the segment's later samples decode only frame `t`.
    /// 0 keeps none. Default 1,024 (every camera of an onset counts once: at 224² with two
    /// cameras, 300 KB each).
    pub onset_cache: usize,
    /// Where chunks come from. Default recorded.
    pub chunk: ChunkSource,
    /// Resize camera frames to this side (bilinear) where they differ; `None` keeps them
    /// as stored. Default `None`.
    pub image_size: Option<u32>,
    /// Training augmentation of the inputs. Default none.
    pub augmentation: Augmentation,
}

/// Perturbations of a training sample's inputs, drawn per sample and epoch.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Augmentation {
    /// Each camera of a sample is translated by up to this many pixels along each axis
    /// (frame `t` and the onset alike, as one camera mounted off), edges repeated. 0 keeps
    /// the frames as recorded.
    pub image_shift: u32,
    /// Std of Gaussian noise added to every normalised state value (`s_t` and the onset's
    /// alike); 0 keeps the states as recorded. Needs normalisation.
    pub state_noise: f32,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        Self {
            normalize: true,
            shared_stats: None,
            decode_images: true,
            episode_cache: 256,
            onset_cache: 1024,
            chunk: ChunkSource::Recorded,
            image_size: None,
            augmentation: Augmentation::default(),
        }
    }
}

struct Normalizers {
    state: QuantileNormalizer,
    action: QuantileNormalizer,
    environment: Option<QuantileNormalizer>,
}

/// Assembles [`DecisionSample`]s from the datasets a label set was built from.
pub struct DecisionLoader<'a> {
    datasets: &'a [Dataset],
    labels: &'a LabelSet,
    config: LoaderConfig,
    normalizers: Vec<Option<Normalizers>>,
    /// Per dataset, with [`ChunkSource::Proposal`].
    proposals: Vec<Arc<ProposalTable>>,
    cache: Mutex<HashMap<(DatasetIndex, EpisodeIndex), Arc<EpisodeFrames>>>,
    /// Camera images at `(dataset, episode, onset frame)`, resized as samples carry them.
    onsets: Mutex<HashMap<(DatasetIndex, EpisodeIndex, i64), Arc<Vec<CameraImage>>>>,
}

impl std::fmt::Debug for DecisionLoader<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DecisionLoader")
            .field("datasets", &self.datasets.len())
            .field("config", &self.config)
            .finish()
    }
}

impl<'a> DecisionLoader<'a> {
    /// A loader over `datasets`, in the order the label set lists them.
    pub fn new(datasets: &'a [Dataset], labels: &'a LabelSet, config: LoaderConfig) -> Result<Self> {
        if datasets.len() != labels.manifest.datasets.len() {
            return Err(DataError::Config {
                key: "datasets".into(),
                reason: format!(
                    "{} datasets given, the labels were built from {}",
                    datasets.len(),
                    labels.manifest.datasets.len()
                ),
            });
        }
        for (d, (dataset, summary)) in datasets.iter().zip(&labels.manifest.datasets).enumerate() {
            let frames: u64 = dataset.episodes().iter().map(|e| e.length as u64).sum();
            if dataset.episodes().len() as u64 != summary.records || frames != summary.frames {
                return Err(DataError::Config {
                    key: format!("datasets[{d}]"),
                    reason: format!(
                        "{} has {} records and {frames} frames, the labels were built from {} and {} ({}); rebuild the labels",
                        dataset.root().display(),
                        dataset.episodes().len(),
                        summary.records,
                        summary.frames,
                        summary.path
                    ),
                });
            }
        }
        let normalizers = datasets
            .iter()
            .map(|dataset| {
                if !config.normalize {
                    return Ok(None);
                }
                if let Some(shared) = &config.shared_stats {
                    return Ok(Some(Normalizers {
                        state: shared.state(),
                        action: shared.actions(),
                        environment: shared.environment(),
                    }));
                }
                let path = dataset.root().join(keys::STATS_PATH);
                let stats = dataset.stats().ok_or_else(|| DataError::MissingFile { path: path.clone() })?;
                Ok(Some(Normalizers {
                    state: stats.feature(keys::OBS_STATE, &path)?.checked_normalizer(
                        dataset.state_dim(),
                        &path,
                        keys::OBS_STATE,
                    )?,
                    action: stats.feature(keys::ACTION, &path)?.checked_normalizer(
                        dataset.action_dim(),
                        &path,
                        keys::ACTION,
                    )?,
                    environment: stats
                        .0
                        .get(keys::OBS_ENV_STATE)
                        .map(|f| f.checked_normalizer(dataset.environment_dim(), &path, keys::OBS_ENV_STATE))
                        .transpose()?,
                }))
            })
            .collect::<Result<_>>()?;
        let proposals = match config.chunk {
            ChunkSource::Recorded => Vec::new(),
            ChunkSource::Proposal | ChunkSource::Mixed => datasets
                .iter()
                .map(|dataset| proposal_table(dataset, labels.manifest.config.horizon))
                .collect::<Result<_>>()?,
        };
        Ok(Self {
            datasets,
            labels,
            config,
            normalizers,
            proposals,
            cache: Mutex::new(HashMap::new()),
            onsets: Mutex::new(HashMap::new()),
        })
    }

    /// The label configuration (horizon, jitter) of the label set.
    pub fn label_config(&self) -> &LabelConfig {
        &self.labels.manifest.config
    }

    /// Loads samples in parallel; the result keeps the order of `draws` (`(id, epoch)`).
    pub fn load(&self, draws: &[(SampleId, u64)]) -> Result<Vec<DecisionSample>> {
        collect_in_order(draws.par_iter().map(|&(id, epoch)| self.load_one(id, epoch)))
    }

    fn episode(&self, dataset: DatasetIndex, episode: EpisodeIndex) -> Result<Arc<EpisodeFrames>> {
        let key = (dataset, episode);
        if let Some(frames) = self.cache.lock().unwrap_or_else(|p| p.into_inner()).get(&key) {
            return Ok(frames.clone());
        }
        let frames = Arc::new(self.datasets[dataset.get() as usize].read_episode(episode)?);
        let mut cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
        // A full cache is dropped whole: cheaper than LRU bookkeeping, and episodes are re-read
        // by page rather than by sample.
        if cache.len() >= self.config.episode_cache {
            cache.clear();
        }
        cache.insert(key, frames.clone());
        Ok(frames)
    }

    fn keep_onset(&self, key: (DatasetIndex, EpisodeIndex, i64), images: &[CameraImage]) {
        if self.config.onset_cache == 0 {
            return;
        }
        let mut onsets = self.onsets.lock().unwrap_or_else(|p| p.into_inner());
        // Dropped whole when full, as the episode cache is.
        if onsets.len() >= self.config.onset_cache {
            onsets.clear();
        }
        onsets.insert(key, Arc::new(images.to_vec()));
    }

    /// Loads one sample.
    pub fn load_one(&self, id: SampleId, epoch: u64) -> Result<DecisionSample> {
        let table = &self.labels.table;
        let row = table.find(id).ok_or_else(|| DataError::Config {
            key: "sample".into(),
            reason: format!("{id} is not in the label set"),
        })?;
        let sample = table.row(row);
        let config = self.label_config();
        let labels = sample.priorities(config, epoch, None);
        let dataset = &self.datasets[sample.dataset_index.get() as usize];
        let frames = self.episode(sample.dataset_index, sample.episode_index)?;
        let (t, h) = (sample.t as usize, config.horizon);
        if t >= frames.len() || sample.onset_frame as usize >= frames.len() {
            return Err(DataError::invalid(
                Origin::file(dataset.root()).episode(sample.episode_index),
                format!(
                    "{} (t {}) is past the episode's {} frames: the labels do not match this dataset",
                    sample.sample_id,
                    t,
                    frames.len()
                ),
            ));
        }
        let da = frames.action_dim;
        let mut chunk = vec![0.0; h * da];
        // Validity follows the recording either way: the labels rank only prefixes that end
        // inside it.
        let chunk_valid: Vec<bool> = (0..h).map(|n| t + n < frames.len()).collect();
        let recorded = match self.config.chunk {
            ChunkSource::Recorded => true,
            ChunkSource::Proposal => false,
            ChunkSource::Mixed => {
                below(counter_hash(config.seed, Stream::ChunkSource, epoch, sample.sample_id.get()), 2) == 0
            }
        };
        if recorded {
            for n in (0..h).filter(|&n| chunk_valid[n]) {
                chunk[n * da..(n + 1) * da].copy_from_slice(frames.action_at(t + n));
            }
        } else {
            let table = &self.proposals[sample.dataset_index.get() as usize];
            let proposed = table
                .get(sample.episode_index.get(), sample.segment_index.get(), sample.t)
                .ok_or_else(|| {
                    DataError::invalid(
                        Origin::file(dataset.root().join(keys::PROPOSALS_PATH)).episode(sample.episode_index),
                        format!(
                            "no chunk for segment {} at frame {} ({}): the proposals were recorded for other decision frames than these labels have; collect again with the labels' configuration",
                            sample.segment_index.get(),
                            sample.t,
                            sample.sample_id
                        ),
                    )
                })?;
            chunk.copy_from_slice(proposed);
        }
        let onset_frame = sample.onset_frame as usize;
        let mut state = frames.state_at(t).to_vec();
        let mut onset_state = frames.state_at(onset_frame).to_vec();
        let mut environment = frames.environment_at(t).to_vec();
        let mut onset_environment = frames.environment_at(onset_frame).to_vec();
        if let Some(norm) = &self.normalizers[sample.dataset_index.get() as usize] {
            match &norm.environment {
                Some(environment_norm) if environment_norm.dim() == environment.len() => {
                    environment_norm.normalize(&mut environment);
                    environment_norm.normalize(&mut onset_environment);
                }
                // Without a normaliser of its width the simulator state is dropped: raw, it
                // would be a different input scale in every run.
                _ => {
                    environment.clear();
                    onset_environment.clear();
                }
            }
            norm.state.normalize(&mut state);
            norm.state.normalize(&mut onset_state);
            let noise = self.config.augmentation.state_noise;
            if noise > 0.0 {
                let bits = counter_hash(config.seed, Stream::StateNoise, epoch, sample.sample_id.get());
                let d = state.len();
                for (i, value) in state.iter_mut().chain(onset_state.iter_mut()).enumerate() {
                    *value += noise * standard_normal(bits, (i % d) as u64);
                }
            }
            norm.action.normalize(&mut chunk);
            for (n, valid) in chunk_valid.iter().enumerate() {
                if !valid {
                    chunk[n * da..(n + 1) * da].fill(0.0);
                }
            }
        }
        let (images, onset_images) = if self.config.decode_images {
            let mut now = Vec::with_capacity(dataset.cameras().len());
            let mut onset = Vec::with_capacity(dataset.cameras().len());
            let fit = |image: CameraImage| match self.config.image_size {
                Some(side) => image.fit_square(side),
                None => image,
            };
            let key = (sample.dataset_index, sample.episode_index, sample.onset_frame);
            let kept = self.onsets.lock().unwrap_or_else(|p| p.into_inner()).get(&key).cloned();
            let asked: &[usize] = if kept.is_some() { &[t] } else { &[t, onset_frame] };
            for mut frames in dataset.read_camera_images(sample.episode_index, asked)? {
                if kept.is_none() {
                    onset.push(fit(frames.pop().expect("two frames asked")));
                }
                now.push(fit(frames.pop().expect("frame t asked")));
            }
            match kept {
                Some(images) => onset = images.as_ref().clone(),
                None => self.keep_onset(key, &onset),
            }
            let shift = self.config.augmentation.image_shift;
            if shift > 0 {
                let id = sample.sample_id.get();
                for (camera, (now, onset)) in now.iter_mut().zip(&mut onset).enumerate() {
                    let (dx, dy) = camera_shift(config.seed, epoch, id, camera, shift);
                    *now = now.shifted(dx, dy);
                    *onset = onset.shifted(dx, dy);
                }
            }
            (now, onset)
        } else {
            (Vec::new(), Vec::new())
        };
        let segments = dataset.segments(sample.episode_index);
        let k = segments.iter().position(|s| s.index == sample.segment_index).ok_or_else(|| {
            DataError::invalid(
                Origin::file(dataset.root().join(keys::SEGMENTS_PATH)).episode(sample.episode_index),
                format!("no segment {}", sample.segment_index.get()),
            )
        })?;
        let entry = dataset.episode(sample.episode_index)?;
        Ok(DecisionSample {
            sample,
            labels,
            chunk,
            chunk_valid,
            state,
            environment,
            images,
            instruction: entry.tasks.first().cloned().unwrap_or_default(),
            command: segments[k].command.clone(),
            history: segments[..k].iter().map(|s| s.command.clone()).collect(),
            onset: OnsetFrame {
                frame: sample.onset_frame,
                state: onset_state,
                images: onset_images,
                environment: onset_environment,
            },
        })
    }
}

/// The translation `(dx, dy) ∈ [−max, max]²` of one camera of a sample in an epoch.
fn camera_shift(seed: u64, epoch: u64, sample_id: u64, camera: usize, max: u32) -> (i32, i32) {
    let bits = splitmix64(counter_hash(seed, Stream::ImageShift, epoch, sample_id) ^ camera as u64);
    let span = 2 * u64::from(max) + 1;
    let offset = |bits: u64| below(bits, span) as i32 - max as i32;
    (offset(bits), offset(splitmix64(bits)))
}

/// The `index`-th standard normal draw from 64 random `bits` (Box–Muller).
fn standard_normal(bits: u64, index: u64) -> f32 {
    let a = splitmix64(bits ^ (2 * index + 1));
    let b = splitmix64(a);
    // 53-bit uniforms in (0, 1] and [0, 1).
    let u = ((a >> 11) + 1) as f64 / (1u64 << 53) as f64;
    let v = (b >> 11) as f64 / (1u64 << 53) as f64;
    ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
}

/// The proposals of `dataset`, checked to hold chunks of `horizon` actions.
fn proposal_table(dataset: &Dataset, horizon: usize) -> Result<Arc<ProposalTable>> {
    let path = dataset.root().join(keys::PROPOSALS_PATH);
    let table = dataset.proposals()?.ok_or_else(|| {
        DataError::invalid(
            Origin::file(&path),
            "missing: chunks from the executor's proposals need a dataset that records them (`sparkvla collect` does); train on the recorded chunks instead",
        )
    })?;
    let expected = horizon * dataset.action_dim();
    if table.width() != expected {
        return Err(DataError::invalid(
            Origin::file(&path).field("actions"),
            format!(
                "chunks of {} values, the labels' horizon {horizon} × {} actions needs {expected}",
                table.width(),
                dataset.action_dim()
            ),
        ));
    }
    Ok(table)
}
