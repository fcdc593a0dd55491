//! `sparkvla eval sim` and `sparkvla eval merge`: episodes over workers, results appended
//! as they finish, resumption, and the report files.

use crate::closed_loop::{self, Baseline, PlannerChoice, Policy};
use crate::condition::Condition;
use crate::config::SuiteConfig;
use crate::error::{EvalError, Result};
use crate::policy::TrainedModels;
use crate::report::{self, Report};
use crate::results::{self, EpisodeKey, EpisodeResult, RESULTS, ResultsWriter};
use crate::sim::Sim;
use crate::task::Split;
use crate::workers;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use std::collections::HashSet;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};

/// The settings file an evaluation directory keeps, checked again on resume.
pub const SETTINGS: &str = "eval-settings.json";
/// Image side and chunk horizon of policies without a model (the mini preset's).
pub const DEFAULT_IMAGE_SIZE: u32 = 64;
/// Chunk horizon of policies without a model.
pub const DEFAULT_HORIZON: usize = 50;

/// What one `eval sim` runs.
#[derive(Clone, Debug)]
pub struct SimOptions {
    /// Policy bundle (the learned policies need it or `remote`).
    pub policy: Option<PathBuf>,
    /// A policy server's URL (`ws://host:port`) to drive instead of a bundle in process.
    pub remote: Option<String>,
    /// The policy.
    pub baseline: Baseline,
    /// Where commands come from.
    pub planner: PlannerChoice,
    /// Conditions, in order.
    pub conditions: Vec<Condition>,
    /// The split the cases come from: `test` (held out) or `val` (for choosing settings).
    pub split: Split,
    /// Cases per condition.
    pub cases: usize,
    /// Rollouts per case.
    pub rollouts: usize,
    /// `(i, n)`: this run does episodes `i, i + n, …`.
    pub shard: (usize, usize),
    /// Worker threads.
    pub workers: usize,
    /// Device of the models.
    pub device: Device,
    /// Suite settings.
    pub suite: SuiteConfig,
}

/// What an evaluation directory records about its run, so a resume cannot mix settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Settings {
    policy: String,
    /// The policy bundle's folder.
    bundle: Option<PathBuf>,
    /// The policy server, where the run drove one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    remote: Option<String>,
    conditions: Vec<Condition>,
    #[serde(default = "Split::held_out")]
    split: Split,
    cases: usize,
    rollouts: usize,
    shard: (usize, usize),
    suite: SuiteConfig,
}

/// What `evaluate` did.
#[derive(Debug)]
pub struct SimSummary {
    /// Episodes run now.
    pub ran: usize,
    /// Episodes found done from an earlier run.
    pub resumed: usize,
    /// Every result of the directory.
    pub results: Vec<EpisodeResult>,
    /// Their report.
    pub report: Report,
}

/// Runs the episodes of `options` not yet in `out/results.jsonl`, appending each as it
/// finishes, then writes the report. `progress(done, total)` follows the episodes.
pub fn evaluate(out: &Path, options: &SimOptions, progress: &dyn Fn(usize, usize)) -> Result<SimSummary> {
    if options.cases == 0 || options.rollouts == 0 || options.conditions.is_empty() {
        return Err(EvalError::Invalid(
            "--cases, --rollouts and --conditions must each name at least one".into(),
        ));
    }
    if options.split == Split::Train {
        return Err(EvalError::Invalid(
            "--split train: the train cases are the ones `collect` records; evaluate on val or test".into(),
        ));
    }
    if options.shard.1 == 0 || options.shard.0 >= options.shard.1 {
        return Err(EvalError::Invalid(format!(
            "--shard {}/{}: expected i/n with i < n",
            options.shard.0, options.shard.1
        )));
    }
    if options.baseline.needs_checkpoint() && options.policy.is_none() && options.remote.is_none() {
        return Err(EvalError::Invalid(format!(
            "the {} policy needs --policy (or --checkpoint, or --remote)",
            options.baseline.name()
        )));
    }
    // The models are loaded once here to fail early and to size images and chunks.
    let load = || -> Result<Option<TrainedModels>> {
        match (&options.remote, &options.policy) {
            (Some(url), _) => TrainedModels::connect(url).map(Some),
            (None, Some(policy)) => TrainedModels::load(policy, &options.device).map(Some),
            (None, None) => Ok(None),
        }
    };
    let probe = load()?;
    if let (Some(models), Some(wanted)) = (&probe, options.baseline.objective())
        && models.objective != wanted
    {
        return Err(EvalError::Invalid(format!(
            "{} was trained with train.selector.objective = {:?}; the {} policy needs {:?}",
            models.source,
            models.objective,
            options.baseline.name(),
            wanted
        )));
    }
    let image_size = probe.as_ref().map_or(DEFAULT_IMAGE_SIZE, TrainedModels::image_size);
    let horizon = probe.as_ref().map_or(DEFAULT_HORIZON, TrainedModels::horizon);
    let planner = if options.baseline.needs_checkpoint() { options.planner } else { PlannerChoice::Oracle };
    let name = Policy { baseline: options.baseline.clone(), planner, models: None, horizon }.name();

    std::fs::create_dir_all(out).map_err(|e| EvalError::io(out, e))?;
    let settings = Settings {
        policy: name.clone(),
        bundle: if options.remote.is_some() { None } else { options.policy.clone() },
        remote: options.remote.clone(),
        conditions: options.conditions.clone(),
        split: options.split,
        cases: options.cases,
        rollouts: options.rollouts,
        shard: options.shard,
        suite: options.suite.clone(),
    };
    check_settings(&out.join(SETTINGS), &settings)?;

    let results_path = out.join(RESULTS);
    let earlier = results::read(&results_path)?;
    let finished: HashSet<EpisodeKey> =
        earlier.iter().filter(|r| r.policy == name).map(|r| r.key.clone()).collect();
    let keys: Vec<EpisodeKey> = closed_loop::episode_keys(
        &options.conditions,
        options.split,
        options.cases,
        options.rollouts,
        options.shard,
    );
    let total = keys.len();
    let todo: Vec<usize> = (0..keys.len()).filter(|&i| !finished.contains(&keys[i])).collect();
    let resumed = total - todo.len();
    progress(resumed, total);

    let mut writer = ResultsWriter::append(&results_path)?;
    let mut done = resumed;
    let mut probe = probe;
    let init = std::sync::Mutex::new(&mut probe);
    // A finished directory only gets its report again: no renderer, no models.
    if !todo.is_empty() {
        workers::run(
            &todo,
            options.workers,
            || {
                // The first worker takes the models loaded above; the others load their
                // own, outside the lock.
                let taken = init.lock().unwrap_or_else(|p| p.into_inner()).take();
                let models = match taken {
                    Some(models) => Some(models),
                    None => load()?,
                };
                let policy = Policy { baseline: options.baseline.clone(), planner, models, horizon };
                Ok((Sim::new(image_size, true)?, policy))
            },
            |sim, policy, i| {
                let key = &keys[i];
                let keep = key.case < options.suite.timeline_cases && key.rollout == 0;
                let outcome = catch_unwind(AssertUnwindSafe(|| {
                    closed_loop::run_episode(sim, policy, key, &options.suite, keep)
                }));
                let seed = closed_loop::episode_seed(key);
                match outcome {
                    Ok(Ok(result)) => Ok(result),
                    // The machine's fault, not the policy's: the run stops, a resume redoes it.
                    Ok(Err(e @ (EvalError::Render(_) | EvalError::Mujoco(_) | EvalError::Io { .. }))) => {
                        Err(e)
                    }
                    Ok(Err(e)) => Ok(EpisodeResult::failed(key.clone(), policy.name(), seed, e.to_string())),
                    Err(panic) => Ok(EpisodeResult::failed(
                        key.clone(),
                        policy.name(),
                        seed,
                        format!("panic: {}", panic_text(&panic)),
                    )),
                }
            },
            |_, result: Result<EpisodeResult>| {
                writer.write(&result?)?;
                done += 1;
                progress(done, total);
                Ok(())
            },
        )?;
    }
    drop(writer);
    let results = results::read(&results_path)?;
    let report = write_report(out, &results, horizon)?;
    Ok(SimSummary { ran: todo.len(), resumed, results, report })
}

fn check_settings(path: &Path, settings: &Settings) -> Result<()> {
    match std::fs::read_to_string(path) {
        Ok(text) => {
            let earlier: Settings = serde_json::from_str(&text)
                .map_err(|e| EvalError::Format { path: path.to_owned(), reason: e.to_string() })?;
            if &earlier != settings {
                return Err(EvalError::Invalid(format!(
                    "{} holds an evaluation with other settings ({}); use another --out to run these",
                    path.parent().unwrap_or(path).display(),
                    path.display()
                )));
            }
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let text = serde_json::to_string_pretty(settings).expect("settings serialise");
            std::fs::write(path, text).map_err(|e| EvalError::io(path, e))
        }
        Err(e) => Err(EvalError::io(path, e)),
    }
}

fn panic_text(panic: &Box<dyn std::any::Any + Send>) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| (*s).to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(no message)".into())
}

/// Writes `report.md`, `report.json`, one prefix histogram per policy and the timelines of
/// the episodes that kept their softmax.
pub fn write_report(out: &Path, results: &[EpisodeResult], horizon: usize) -> Result<Report> {
    let report = Report::new(results);
    let write = |name: &str, text: &str| {
        let path = out.join(name);
        std::fs::write(&path, text).map_err(|e| EvalError::io(&path, e))
    };
    let mut markdown = String::from("# robocerebra-mini closed-loop evaluation\n\n");
    markdown.push_str(&report.markdown());
    let mut figures = Vec::new();
    for policy in report.cells.keys() {
        let name = format!("prefix-lengths-{policy}.svg");
        write(&name, &report.histogram(policy, horizon).to_svg())?;
        figures.push(name);
    }
    for result in results {
        if let Some(svg) = report::timeline_svg(result) {
            let name = format!(
                "timeline-{}-{}-case{}-rollout{}.svg",
                result.policy,
                result.key.condition.name(),
                result.key.case,
                result.key.rollout
            );
            write(&name, &svg)?;
            figures.push(name);
        }
    }
    if !figures.is_empty() {
        markdown.push_str("\nFigures:\n\n");
        for name in &figures {
            markdown.push_str(&format!("- [{name}]({name})\n"));
        }
    }
    write("report.md", &markdown)?;
    write("report.json", &serde_json::to_string_pretty(&report).expect("report serialises"))?;
    Ok(report)
}

/// `eval merge`: the results of several directories (shards, or policies) in one, with
/// its report.
pub fn merge(inputs: &[PathBuf], out: &Path, horizon: usize) -> Result<(Vec<EpisodeResult>, Report)> {
    let results = results::merge(inputs, out)?;
    let report = write_report(out, &results, horizon)?;
    Ok((results, report))
}
