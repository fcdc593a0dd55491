//! `sparkvla eval offline`: a selector checkpoint scored on every sample of a
//! held-out label set against the annotated boundaries (`Δ = 0`).

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use serde::Serialize;
use sparkvla_data::stats::{NORM_STATS, NormStats};
use sparkvla_model::selector::SelectorVision;
use sparkvla_model::weights::load_selector_weights;

use crate::checkpoint;
use crate::config::{Phase, RunConfig};
use crate::corpus::Corpus;
use crate::diagnostics::Diagnostics;
use crate::error::{Result, TrainError};
use crate::generation::{GenerationReport, generate_commands};
use crate::offline::OfflineMetrics;
use crate::phases::{AnchorSources, PlannerSource, evaluate_selector, selector_structure};
use crate::trainer::CONFIG;
use sparkvla_data::plot::Histogram;

/// What `eval offline` reports.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct OfflineReport {
    /// The selector checkpoint.
    pub checkpoint: PathBuf,
    /// Its optimizer step.
    pub step: u64,
    /// The labels scored.
    pub labels: PathBuf,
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
            "# Offline evaluation\n\ncheckpoint `{}` (step {}), labels `{}`, annotated boundaries (Δ = 0)\n\n{}| loss | {:.4} |\n\n## Diagnostics\n\n{}\n## Planner\n\n{}",
            self.checkpoint.display(),
            self.step,
            self.labels.display(),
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

/// Scores the selector checkpoint (or the run / phase directory's newest) on
/// every sample of the labels in `labels`. `progress` gets the samples per batch.
pub fn evaluate_offline(
    checkpoint: &Path,
    labels: &Path,
    batch: usize,
    device: &Device,
    mut progress: impl FnMut(usize, usize),
) -> Result<OfflineReport> {
    let (dir, state) = checkpoint::resolve_state(checkpoint, Phase::Selector)?;
    let run = checkpoint::run_dir_of(&dir)?;
    let config = RunConfig::load(&run.join(CONFIG), &[])?;
    let planner_dir = state
        .planner_weights
        .clone()
        .ok_or_else(|| TrainError::checkpoint(&dir, "names no planner (trainer.json: planner_weights)"))?;
    let planner_source = PlannerSource::resolve(&planner_dir)?;
    // Held-out labels are normalised as the run's training mix was.
    let corpus = Corpus::open(labels, &config.model)?.with_stats(NormStats::read(&run.join(NORM_STATS))?);
    let planner = planner_source.load(&config.model, device)?;
    let anchors = AnchorSources::compute(
        &planner,
        &corpus,
        &planner_source.tokenizer,
        &config.model,
        batch,
        config.data.episode_cache,
        device,
    )?;
    let mut selector = selector_structure(&config, &planner, device);
    let with_vision = config.train.selector.vision == SelectorVision::Trained;
    load_selector_weights(&mut selector, &dir.join(checkpoint::WEIGHTS), with_vision)?;
    let ids = corpus.spread(corpus.labels.table.len());
    let total = ids.len();
    let (metrics, loss, diagnostics) = evaluate_selector(
        &selector,
        &corpus,
        &ids,
        &anchors,
        &planner_source.tokenizer,
        &config,
        batch,
        device,
        true,
        |n| progress(n, total),
    )?;
    let diagnostics = diagnostics.expect("asked for");
    let planner = generate_commands(
        &planner,
        &corpus,
        &planner_source.tokenizer,
        &config.model,
        config.data.episode_cache,
        device,
        |_| {},
    )?;
    Ok(OfflineReport {
        checkpoint: dir,
        step: state.step,
        labels: labels.to_owned(),
        metrics,
        loss,
        diagnostics,
        planner,
    })
}
