//! `sparkvla eval sim` and `sparkvla eval merge`: closed-loop evaluation in the MuJoCo suite.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::{Args, ValueEnum};
use sparkvla_eval::closed_loop::{Baseline, PlannerChoice};
use sparkvla_eval::condition::Condition;
use sparkvla_eval::config::SuiteConfig;
use sparkvla_eval::run::{self, DEFAULT_HORIZON, SimOptions};
use sparkvla_eval::task::Split;
use sparkvla_model::device::DeviceKind;
use sparkvla_train::export::resolve_policy;

use crate::progress;

/// `sparkvla eval sim`.
#[derive(Debug, Args)]
pub struct SimArgs {
    /// A policy bundle (`sparkvla export`); needed by the selector and stop-head policies.
    #[arg(long, conflicts_with = "checkpoint")]
    policy: Option<PathBuf>,
    /// A selector checkpoint, its phase directory or its run directory (newest checkpoint):
    /// the policy bundle inside it.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// A `sparkvla serve` to drive instead (`ws://host:port`): the loop runs here, the models
    /// there; the decisions are the bundle's in process.
    #[arg(long, conflicts_with_all = ["policy", "checkpoint"])]
    remote: Option<String>,
    /// The suite (only `robocerebra-mini`).
    #[arg(long, default_value = "robocerebra-mini")]
    suite: String,
    /// `all` or a comma-separated list of ideal, dynamic-randomization, dynamic-observation,
    /// memory-exploration, memory-execution, mix.
    #[arg(long, default_value = "all")]
    conditions: String,
    /// Cases per condition.
    #[arg(long, default_value_t = 10)]
    cases: usize,
    /// Where the cases come from: `test` (held out, for reported figures) or `val` (for
    /// choosing settings).
    #[arg(long, default_value = "test")]
    split: String,
    /// Rollouts per case.
    #[arg(long, default_value_t = 1)]
    rollouts: usize,
    /// Output directory; rerunning into it resumes.
    #[arg(long)]
    out: PathBuf,
    /// `i/n`: run every n-th episode starting at i (merge shards with `eval merge`).
    #[arg(long, default_value = "0/1")]
    shard: String,
    /// The policy: `selector`, `fixed-N-oracle` (fixed prefix, goal-predicate stop) or
    /// `expert` (the scripted expert, for solvability).
    #[arg(long, default_value = "selector")]
    baseline: String,
    /// Where the selector's commands come from.
    #[arg(long, value_enum, default_value_t = PlannerArg::Trained)]
    planner: PlannerArg,
    /// Suite settings.
    #[arg(long, default_value = "configs/eval.toml")]
    config: PathBuf,
    /// Parallel episodes (default: all cores).
    #[arg(long)]
    workers: Option<usize>,
    /// Device of the models.
    #[arg(long, default_value = "flex")]
    device: DeviceKind,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum PlannerArg {
    Trained,
    Oracle,
}

/// `sparkvla eval merge`.
#[derive(Debug, Args)]
pub struct MergeArgs {
    /// Evaluation directories (shards, or runs of different policies).
    #[arg(long, num_args = 1.., required = true)]
    inputs: Vec<PathBuf>,
    /// The merged directory.
    #[arg(long)]
    out: PathBuf,
    /// Chunk horizon for the prefix histograms.
    #[arg(long, default_value_t = DEFAULT_HORIZON)]
    horizon: usize,
    /// Publish even when episodes the inputs' settings call for are missing; the report
    /// says "partial: N of M episodes".
    #[arg(long)]
    allow_partial: bool,
}

fn parse_shard(text: &str) -> anyhow::Result<(usize, usize)> {
    let parsed =
        text.split_once('/').and_then(|(i, n)| Some((i.trim().parse().ok()?, n.trim().parse().ok()?)));
    match parsed {
        Some((i, n)) if n > 0 && i < n => Ok((i, n)),
        _ => bail!("--shard {text:?}: expected i/n with 0 ≤ i < n, e.g. 0/4"),
    }
}

/// The policy bundle `--policy` names, or the one inside `--checkpoint`'s selector checkpoint.
pub fn policy_of(policy: Option<&Path>, checkpoint: Option<&Path>) -> anyhow::Result<Option<PathBuf>> {
    Ok(match (policy, checkpoint) {
        (Some(policy), _) => Some(policy.to_owned()),
        (None, Some(checkpoint)) => Some(resolve_policy(checkpoint)?),
        (None, None) => None,
    })
}

/// Runs `sparkvla eval sim`.
pub fn sim(args: SimArgs) -> anyhow::Result<()> {
    super::collect::check_suite(&args.suite)?;
    let conditions = Condition::parse_list(&args.conditions).map_err(anyhow::Error::msg)?;
    let baseline = Baseline::parse(&args.baseline).map_err(anyhow::Error::msg)?;
    let options = SimOptions {
        policy: policy_of(args.policy.as_deref(), args.checkpoint.as_deref())?,
        remote: args.remote.clone(),
        baseline,
        planner: match args.planner {
            PlannerArg::Trained => PlannerChoice::Trained,
            PlannerArg::Oracle => PlannerChoice::Oracle,
        },
        conditions,
        split: match Split::parse(&args.split) {
            Some(split) => split,
            None => bail!("unknown split {:?} (expected val or test)", args.split),
        },
        cases: args.cases,
        rollouts: args.rollouts,
        shard: parse_shard(&args.shard)?,
        workers: args.workers.unwrap_or_else(super::cores),
        device: args.device.device()?,
        suite: SuiteConfig::load(&args.config)?,
    };
    let bar = progress::bar(0, "episodes", "episodes");
    let summary = run::evaluate(&args.out, &options, &|done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })
    .with_context(|| format!("evaluating into {}", args.out.display()))?;
    bar.finish_and_clear();
    println!("{}", summary.report.markdown());
    println!(
        "eval sim: {} episodes run, {} resumed; report in {}",
        summary.ran,
        summary.resumed,
        args.out.join("report.md").display()
    );
    Ok(())
}

/// Runs `sparkvla eval merge`.
pub fn merge(args: MergeArgs) -> anyhow::Result<()> {
    let merged = run::merge(&args.inputs, &args.out, args.horizon, args.allow_partial)?;
    println!("{}", merged.report.markdown());
    let coverage = match merged.report.partial {
        Some(c) => format!("partial: {} of {} episodes", c.present, c.expected),
        None => format!("all {} the settings call for", merged.expected),
    };
    println!(
        "eval merge: {} episodes ({coverage}); report in {}",
        merged.results.len(),
        args.out.join("report.md").display()
    );
    Ok(())
}
