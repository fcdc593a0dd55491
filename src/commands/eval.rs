//! `sparkvla eval`: offline metrics of a policy bundle (or a selector checkpoint) on
//! held-out labels, and the closed loop in the MuJoCo suite (`eval_sim`).

use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use sparkvla_data::lock::OutputLock;
use sparkvla_model::bundle::PolicyBundle;
use sparkvla_model::device::DeviceKind;
use sparkvla_train::Phase;
use sparkvla_train::checkpoint::{resolve_state, run_dir_of, step_name};
use sparkvla_train::evaluate::{OfflineOptions, evaluate_offline};

use crate::progress;

/// `sparkvla eval …`.
#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// Stop accuracy, ranking accuracy, covering and overshoot on held-out labels.
    Offline(OfflineArgs),
    /// Closed-loop success on the robocerebra-mini conditions, with the baselines.
    Sim(super::eval_sim::SimArgs),
    /// Merge the results of several `eval sim` directories (shards or policies).
    Merge(super::eval_sim::MergeArgs),
}

/// `sparkvla eval offline`.
#[derive(Debug, Args)]
pub struct OfflineArgs {
    /// A policy bundle (`sparkvla export`); needs `--out`.
    #[arg(long, conflicts_with = "checkpoint", required_unless_present = "checkpoint")]
    policy: Option<PathBuf>,
    /// A selector checkpoint, its phase directory or its run directory (newest checkpoint):
    /// the policy bundle inside it (the run itself for the privileged probe and for
    /// checkpoints older than bundles).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Held-out labels (`sparkvla labels build --out DIR`).
    #[arg(long)]
    labels: PathBuf,
    /// Output directory (default with `--checkpoint`: `RUN/eval/offline-step-XXXXXXX`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Samples per forward pass.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Episodes kept decoded while scoring (memory against decoding time).
    #[arg(long, default_value_t = 256)]
    episode_cache: usize,
    /// Device.
    #[arg(long, default_value = "flex")]
    device: DeviceKind,
}

/// Runs `sparkvla eval …`.
pub fn run(command: EvalCommand) -> anyhow::Result<()> {
    match command {
        EvalCommand::Offline(args) => offline(args),
        EvalCommand::Sim(args) => super::eval_sim::sim(args),
        EvalCommand::Merge(args) => super::eval_sim::merge(args),
    }
}

fn offline(args: OfflineArgs) -> anyhow::Result<()> {
    let source = match (&args.policy, &args.checkpoint) {
        (Some(policy), _) => policy,
        (None, Some(checkpoint)) => checkpoint,
        (None, None) => unreachable!("clap requires one of them"),
    };
    if args.batch == 0 {
        bail!("--batch must be at least 1");
    }
    // The output is known and held before the scoring starts.
    let out = match &args.out {
        Some(out) => out.clone(),
        None if PolicyBundle::is_bundle(source) => {
            bail!("a policy bundle needs --out DIR: nothing is written into a bundle")
        }
        None => {
            let (dir, state) = resolve_state(source, Phase::Selector)?;
            run_dir_of(&dir)?.join("eval").join(format!("offline-{}", step_name(state.step)))
        }
    };
    let _lock = OutputLock::directory(&out)?;
    let device = args.device.device()?;
    let bar = progress::bar(0, "scoring", "samples");
    let options = OfflineOptions { batch: args.batch, episode_cache: args.episode_cache };
    let report = evaluate_offline(source, &args.labels, options, &device, |n, total| {
        bar.set_length(total as u64);
        bar.inc(n as u64);
    })?;
    bar.finish_and_clear();
    let write = |name: &str, text: String| {
        let path = out.join(name);
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))
    };
    write("metrics.json", serde_json::to_string_pretty(&report)?)?;
    let markdown = report.markdown();
    write("report.md", markdown.clone())?;
    write("prefix_histogram.svg", report.histogram().to_svg())?;
    println!("{markdown}");
    let m = &report.metrics;
    println!(
        "offline: {} samples, Stop Acc. {:.1} % (majority class {:.1} %), pairwise {:.1} %; report in {}",
        m.samples,
        100.0 * m.stop_accuracy,
        100.0 * m.majority_rate,
        100.0 * m.pairwise_accuracy,
        out.display()
    );
    Ok(())
}
