//! A label set with the datasets it was built from, checked against the model preset
//! before any compute.

use std::path::{Path, PathBuf};

use sparkvla_data::Dataset;
use sparkvla_data::SampleId;
use sparkvla_data::labels::{LabelSet, Priorities};
use sparkvla_data::loader::{Augmentation, ChunkSource, DecisionLoader, DecisionSample, LoaderConfig};
use sparkvla_data::stats::NormStats;
use sparkvla_model::ModelPreset;

use crate::error::{Result, TrainError};

/// Labels and their datasets.
#[derive(Debug)]
pub struct Corpus {
    /// The label directory.
    pub dir: PathBuf,
    /// The label set.
    pub labels: LabelSet,
    /// Datasets by `dataset_index`.
    pub datasets: Vec<Dataset>,
    /// The run's normaliser (its training mix's statistics); `None` normalises each
    /// dataset with its own `stats.json`.
    pub stats: Option<NormStats>,
    /// The model's image side: camera frames of another size are resized to it.
    pub image_size: u32,
}

impl Corpus {
    /// Opens the label set in `dir` and every dataset its manifest names, and checks
    /// horizon, widths and cameras against `preset` (frames of another size than the
    /// preset's images are resized as they are read).
    pub fn open(dir: &Path, preset: &ModelPreset) -> Result<Self> {
        if !dir.join("labels.json").is_file() {
            return Err(TrainError::config(
                dir,
                "is not a label directory (no labels.json); build one with `sparkvla labels build`",
            ));
        }
        let labels = LabelSet::read(dir)?;
        let horizon = labels.manifest.config.horizon;
        if horizon != preset.horizon {
            return Err(TrainError::config(
                dir,
                format!(
                    "the labels were built with horizon {horizon}, the model's `model.horizon` is {}; rebuild the labels or change the preset",
                    preset.horizon
                ),
            ));
        }
        let mut datasets = Vec::with_capacity(labels.manifest.datasets.len());
        for summary in &labels.manifest.datasets {
            let dataset = Dataset::open(&summary.path)?;
            let mismatch = |field: &str, expected: usize, found: usize| {
                TrainError::config(
                    dataset.root(),
                    format!("has {found} for `model.{field}`, the preset has {expected}"),
                )
            };
            if dataset.state_dim() != preset.state_dim {
                return Err(mismatch("state_dim", preset.state_dim, dataset.state_dim()));
            }
            if dataset.action_dim() != preset.action_dim {
                return Err(mismatch("action_dim", preset.action_dim, dataset.action_dim()));
            }
            if dataset.cameras().len() != preset.cameras {
                return Err(mismatch("cameras", preset.cameras, dataset.cameras().len()));
            }
            for camera in dataset.cameras() {
                let shape = dataset.info().features.get(camera).map(|f| f.shape.clone()).unwrap_or_default();
                if shape.len() != 3 || shape[2] != 3 {
                    return Err(TrainError::config(
                        dataset.root(),
                        format!(
                            "camera `{camera}` has shape {shape:?}; the model takes RGB frames [height, width, 3]"
                        ),
                    ));
                }
            }
            datasets.push(dataset);
        }
        if labels.table.is_empty() {
            return Err(TrainError::config(dir, "holds no decision samples"));
        }
        Ok(Self {
            dir: dir.to_owned(),
            labels,
            datasets,
            stats: None,
            image_size: preset.vision.image_size as u32,
        })
    }

    /// A loader over the corpus, its chunks from `chunk`, its frames as recorded.
    pub fn loader(&self, episode_cache: usize, chunk: ChunkSource) -> Result<DecisionLoader<'_>> {
        self.training_loader(episode_cache, chunk, Augmentation::default())
    }

    /// A loader over the corpus whose samples' inputs are perturbed by `augmentation`, for
    /// a phase's training draws.
    pub fn training_loader(
        &self,
        episode_cache: usize,
        chunk: ChunkSource,
        augmentation: Augmentation,
    ) -> Result<DecisionLoader<'_>> {
        Ok(DecisionLoader::new(
            &self.datasets,
            &self.labels,
            LoaderConfig {
                episode_cache,
                shared_stats: self.stats.clone(),
                chunk,
                image_size: Some(self.image_size),
                augmentation,
                ..LoaderConfig::default()
            },
        )?)
    }

    /// The same corpus normalised with `stats`.
    pub fn with_stats(self, stats: NormStats) -> Self {
        Self { stats: Some(stats), ..self }
    }

    /// `count` sample ids spread evenly over the table (all of them when fewer).
    pub fn spread(&self, count: usize) -> Vec<SampleId> {
        let n = self.labels.table.len();
        let count = count.min(n).max(1);
        (0..count).map(|i| SampleId(self.labels.table.sample_id[i * n / count])).collect()
    }
}

/// Labels against the annotated boundary (`Δ = 0`), as offline evaluation scores them.
pub fn unjittered(sample: &DecisionSample, corpus: &Corpus) -> Priorities {
    sample.sample.priorities(&corpus.labels.manifest.config, 0, Some(0))
}
