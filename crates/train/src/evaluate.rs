//! `sparkvla eval offline`: a policy bundle (or a selector checkpoint) scored on every
//! sample of a held-out label set against the annotated boundaries (`Δ = 0`).

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use serde::Serialize;
use sparkvla_data::plot::Histogram;
use sparkvla_data::stats::{NORM_STATS, NormStats};
use sparkvla_model::bundle::PolicyBundle;
use sparkvla_model::planner::Planner;
use sparkvla_model::selector::SelectorVision;
use sparkvla_model::tokenizer::CommandTokenizer;
use sparkvla_model::weights::load_selector_weights;
use sparkvla_model::{ModelPreset, Selector};

use crate::checkpoint::{self, TrainerState};
use crate::config::{Phase, RunConfig};
use crate::corpus::Corpus;
use crate::diagnostics::Diagnostics;
use crate::error::{Result, TrainError};
use crate::export::POLICY_DIR;
use crate::generation::{GenerationReport, generate_commands};
use crate::offline::OfflineMetrics;
use crate::phases::{AnchorSources, PlannerSource, SelectorScoring, evaluate_selector, selector_structure};
use crate::trainer::CONFIG;

/// What `eval offline` reports.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct OfflineReport {
    /// The selector checkpoint.
    pub checkpoint: PathBuf,
    /// Its optimizer step.
    pub step: u64,
    /// The policy bundle scored, when it was one (a checkpoint's own, or one exported).
    pub policy: Option<PathBuf>,
    /// The labels scored.
    pub labels: PathBuf,
    /// How they were scored (objective, λ_stop, chunk).
    pub scoring: SelectorScoring,
    /// The metrics.
    pub metrics: OfflineMetrics,
    /// Mean loss on the labels.
    pub loss: f64,
    /// Where the pruning looks and whether the command is read.
    pub diagnostics: Diagnostics,
    /// The frozen planner's greedy commands on the same labels.
    pub planner: GenerationReport,
}

impl OfflineReport {
    /// The report as Markdown.
    pub fn markdown(&self) -> String {
        format!(
            "# Offline evaluation\n\n{}checkpoint `{}` (step {}), labels `{}`, annotated boundaries (Δ = 0); objective `{}`, λ_stop {}, `{}` chunks\n\n{}| loss | {:.4} |\n\n## Diagnostics\n\n{}\n## Planner\n\n{}",
            self.policy.as_ref().map_or(String::new(), |p| format!("policy `{}` of ", p.display())),
            self.checkpoint.display(),
            self.step,
            self.labels.display(),
            config_name(&self.scoring.objective),
            self.scoring.lambda_stop,
            config_name(&self.scoring.chunk),
            self.metrics.markdown(),
            self.loss,
            self.diagnostics.markdown(),
            self.planner.markdown()
        )
    }

    /// The prefix-length histogram.
    pub fn histogram(&self) -> Histogram {
        let counts = self.metrics.prefix_histogram.clone();
        Histogram {
            title: format!("chosen candidates on {} samples", self.metrics.samples),
            x_label: "candidate (STOP, then prefix length n)".into(),
            bins: (0..counts.len()).map(|n| if n == 0 { "STOP".into() } else { n.to_string() }).collect(),
            counts,
        }
    }
}

/// A configuration value as its TOML spelling (`stop-head`, `recorded`).
fn config_name<T: Serialize>(value: &T) -> String {
    serde_json::to_value(value).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default()
}

/// How `eval offline` reads the labels.
#[derive(Clone, Copy, Debug)]
pub struct OfflineOptions {
    /// Samples per forward pass.
    pub batch: usize,
    /// Episodes kept decoded while scoring.
    pub episode_cache: usize,
}

/// The models of an offline evaluation with what it needs to score them: from a policy
/// bundle, or from a selector checkpoint through the bundle it carries where it has one.
struct Scored {
    checkpoint: PathBuf,
    step: u64,
    policy: Option<PathBuf>,
    preset: ModelPreset,
    tokenizer: CommandTokenizer,
    stats: NormStats,
    planner: Planner,
    selector: Selector,
    scoring: SelectorScoring,
}

impl Scored {
    fn open(source: &Path, episode_cache: usize, device: &Device) -> Result<Self> {
        if PolicyBundle::is_bundle(source) {
            return Self::from_bundle(source, None, episode_cache, device);
        }
        let (dir, state) = checkpoint::resolve_state(source, Phase::Selector)?;
        let inside = dir.join(POLICY_DIR);
        // A bundle older than the loss fields is scored from its run, which has them.
        if PolicyBundle::is_bundle(&inside) && PolicyBundle::read_manifest(&inside)?.lambda_stop.is_some() {
            return Self::from_bundle(&inside, Some(dir), episode_cache, device);
        }
        // The privileged probe, and checkpoints written before they carried a bundle.
        Self::from_run(dir, &state, device)
    }

    fn from_bundle(
        dir: &Path,
        checkpoint: Option<PathBuf>,
        episode_cache: usize,
        device: &Device,
    ) -> Result<Self> {
        let bundle = PolicyBundle::load(dir, device)?;
        let manifest = &bundle.manifest;
        // A bundle older than the loss fields, on its own: the defaults of a run
        // configuration, which the report states.
        let scoring = SelectorScoring {
            objective: manifest.objective,
            lambda_stop: manifest.lambda_stop.unwrap_or(1.0),
            chunk: manifest.chunk.unwrap_or_default(),
            episode_cache,
        };
        Ok(Self {
            checkpoint: checkpoint.unwrap_or_else(|| PathBuf::from(&manifest.source_checkpoint)),
            step: manifest.step,
            policy: Some(dir.to_owned()),
            preset: bundle.preset,
            tokenizer: bundle.tokenizer,
            stats: bundle.stats,
            planner: bundle.planner,
            selector: bundle.selector,
            scoring,
        })
    }

    fn from_run(dir: PathBuf, state: &TrainerState, device: &Device) -> Result<Self> {
        let run = checkpoint::run_dir_of(&dir)?;
        let config = RunConfig::load_saved(&run.join(CONFIG), &[])?;
        let planner_dir = state.planner(&dir)?.ok_or_else(|| {
            TrainError::checkpoint(&dir, "names no planner (trainer.json: planner_weights)")
        })?;
        let planner_source = PlannerSource::resolve(&planner_dir)?;
        let planner = planner_source.load(&config.model, device)?;
        let mut selector = selector_structure(&config, &planner, device);
        let with_vision = config.train.selector.vision == SelectorVision::Trained;
        load_selector_weights(&mut selector, &dir.join(checkpoint::WEIGHTS), with_vision)?;
        Ok(Self {
            step: state.step,
            policy: None,
            stats: NormStats::read(&run.join(NORM_STATS))?,
            scoring: SelectorScoring::of_run(&config),
            preset: config.model,
            tokenizer: planner_source.tokenizer,
            planner,
            selector,
            checkpoint: dir,
        })
    }
}

/// Scores `source` (a policy bundle, or a selector checkpoint, phase or run directory) on
/// every sample of the labels in `labels`. `progress` gets the samples per batch.
pub fn evaluate_offline(
    source: &Path,
    labels: &Path,
    options: OfflineOptions,
    device: &Device,
    mut progress: impl FnMut(usize, usize),
) -> Result<OfflineReport> {
    let scored = Scored::open(source, options.episode_cache, device)?;
    let (preset, batch, cache) = (&scored.preset, options.batch, options.episode_cache);
    // Held-out labels are normalised as the training mix was.
    let corpus = Corpus::open(labels, preset)?.with_stats(scored.stats.clone());
    let anchors =
        AnchorSources::compute(&scored.planner, &corpus, &scored.tokenizer, preset, batch, cache, device)?;
    let ids = corpus.spread(corpus.labels.table.len());
    let total = ids.len();
    let (metrics, loss, diagnostics) = evaluate_selector(
        &scored.selector,
        &corpus,
        &ids,
        &anchors,
        &scored.tokenizer,
        (preset, &scored.scoring),
        batch,
        device,
        true,
        |n| progress(n, total),
    )?;
    let diagnostics = diagnostics.expect("asked for");
    let planner =
        generate_commands(&scored.planner, &corpus, &scored.tokenizer, preset, cache, device, |_| {})?;
    Ok(OfflineReport {
        checkpoint: scored.checkpoint,
        step: scored.step,
        policy: scored.policy,
        labels: labels.to_owned(),
        scoring: scored.scoring,
        metrics,
        loss,
        diagnostics,
        planner,
    })
}
