//! Policy bundles of selector checkpoints ([`sparkvla_model::bundle`]): one inside every
//! selector checkpoint (`step-N/policy/`), and `sparkvla export` for a folder of its own.

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use sparkvla_data::stats::NormStats;
use sparkvla_model::bundle::{
    self, BUILD_REVISION, BundleContents, BundlePlanner, FORMAT_VERSION, PlannerWeights, PolicyBundle,
    PolicyManifest, SelectorWeights,
};
use sparkvla_model::selector::{Selector, SelectorVision};
use sparkvla_model::weights::load_selector_weights;

use crate::checkpoint::{self, TrainerState};
use crate::config::{Phase, PlannerMode, RunConfig};
use crate::corpus::Corpus;
use crate::error::{Result, TrainError};
use crate::phases::{PlannerSource, selector_structure};
use crate::trainer::CONFIG;

/// The bundle's folder inside a selector checkpoint.
pub const POLICY_DIR: &str = "policy";

/// What a selector run's bundles share: everything but the selector's weights.
#[derive(Debug)]
pub struct BundleSource {
    config: RunConfig,
    planner: PlannerSource,
    stats: NormStats,
    cameras: Vec<String>,
    labels_hash: String,
}

impl BundleSource {
    /// The bundle source of a run training on `corpus` (normalised by the run's statistics)
    /// with `planner`. The privileged probe is not a policy and has none.
    pub fn new(config: &RunConfig, corpus: &Corpus, planner: PlannerSource) -> Result<Option<Self>> {
        if config.train.selector.privileged {
            return Ok(None);
        }
        let stats = corpus.stats.clone().ok_or_else(|| {
            TrainError::config(&corpus.dir, "a policy bundle needs the run's statistics (norm_stats.json)")
        })?;
        let cameras = corpus.datasets.first().map(|d| d.cameras().to_vec()).unwrap_or_default();
        let labels =
            serde_json::to_string(&corpus.labels.manifest.config).expect("a label config serialises");
        Ok(Some(Self {
            config: config.clone(),
            planner,
            stats,
            cameras,
            labels_hash: bundle::fingerprint(&labels),
        }))
    }

    /// Writes the bundle of `selector` (as trained, adapters unmerged, or `merged`) at `out`;
    /// `checkpoint` and `step` name its source.
    pub fn write(
        &self,
        selector: &Selector,
        checkpoint: &Path,
        step: u64,
        merged: bool,
        out: &Path,
    ) -> Result<()> {
        let preset = &self.config.model;
        let selector_weights = match (merged, self.config.train.selector.vision) {
            (true, _) => SelectorWeights::Merged,
            (false, SelectorVision::Trained) => SelectorWeights::TrainableWithVision,
            (false, SelectorVision::Frozen) => SelectorWeights::Trainable,
        };
        let planner_file = self.planner.checkpoint.join(checkpoint::WEIGHTS);
        let manifest = PolicyManifest {
            format_version: FORMAT_VERSION,
            preset: preset.name.clone(),
            objective: self.config.train.selector.objective,
            lambda_stop: Some(self.config.train.selector.lambda_stop),
            chunk: Some(self.config.train.selector.chunk),
            cameras: self.cameras.clone(),
            image_size: preset.vision.image_size,
            horizon: preset.horizon,
            state_dim: preset.state_dim,
            action_dim: preset.action_dim,
            planner_weights: match self.planner.mode {
                PlannerMode::Full => PlannerWeights::Full,
                PlannerMode::Lora => PlannerWeights::Lora,
            },
            selector_weights,
            labels_hash: self.labels_hash.clone(),
            git_revision: BUILD_REVISION.to_owned(),
            source_checkpoint: checkpoint.display().to_string(),
            step,
        };
        let contents = BundleContents {
            manifest,
            preset,
            tokenizer: &self.planner.tokenizer,
            stats: &self.stats,
            planner: BundlePlanner::File(&planner_file),
            selector,
        };
        Ok(bundle::write_bundle(out, &contents)?)
    }
}

/// The policy bundle `path` names: a bundle itself, or the bundle inside a selector
/// checkpoint (a checkpoint, phase or run directory; the newest checkpoint).
pub fn resolve_policy(path: &Path) -> Result<PathBuf> {
    if PolicyBundle::is_bundle(path) {
        return Ok(path.to_owned());
    }
    let (dir, _) = checkpoint::resolve_state(path, Phase::Selector)?;
    let inside = dir.join(POLICY_DIR);
    if PolicyBundle::is_bundle(&inside) {
        return Ok(inside);
    }
    Err(TrainError::checkpoint(
        &dir,
        format!(
            "holds no policy bundle (written before checkpoints carried one); make it with `sparkvla export --checkpoint {} --out POLICY`",
            dir.display()
        ),
    ))
}

/// `sparkvla export`: the bundle of a selector checkpoint (or the newest of a phase or run
/// directory) at `out`, with LoRA folded into the selector where `merged`. A checkpoint
/// that carries its bundle is copied (hard links where possible); an older one is bundled
/// from its run, whose labels must still be where training read them. Returns the
/// checkpoint.
pub fn export_policy(path: &Path, out: &Path, merged: bool, device: &Device) -> Result<PathBuf> {
    let (dir, state) = checkpoint::resolve_state(path, Phase::Selector)?;
    let inside = dir.join(POLICY_DIR);
    if PolicyBundle::is_bundle(&inside) {
        if merged {
            PolicyBundle::load(&inside, device)?.write_merged(out)?;
        } else {
            bundle::copy_bundle(&inside, out)?;
        }
        return Ok(dir);
    }
    let run = checkpoint::run_dir_of(&dir)?;
    let config = RunConfig::load_saved(&run.join(CONFIG), &[])?;
    if config.train.selector.privileged {
        return Err(TrainError::checkpoint(
            &dir,
            "is the privileged probe (train.selector.privileged): it reads the simulator state and is not a policy",
        ));
    }
    let planner_dir = planned_on(&dir, &state)?;
    let planner_source = PlannerSource::resolve(&planner_dir)?;
    let corpus = Corpus::open(&config.data.labels, &config.model)?
        .with_stats(NormStats::read(&run.join(sparkvla_data::stats::NORM_STATS))?);
    let planner = planner_source.load(&config.model, device)?;
    let mut selector = selector_structure(&config, &planner, device);
    let with_vision = config.train.selector.vision == SelectorVision::Trained;
    load_selector_weights(&mut selector, &dir.join(checkpoint::WEIGHTS), with_vision)?;
    let source = BundleSource::new(&config, &corpus, planner_source)?.expect("not the probe");
    source.write(&selector, &dir, state.step, merged, out)?;
    Ok(dir)
}

/// The planner checkpoint a selector checkpoint was trained on.
fn planned_on(dir: &Path, state: &TrainerState) -> Result<PathBuf> {
    state
        .planner(dir)?
        .ok_or_else(|| TrainError::checkpoint(dir, "names no planner (trainer.json: planner_weights)"))
}
