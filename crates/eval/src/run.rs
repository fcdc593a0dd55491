//! `sparkvla eval sim` and `sparkvla eval merge`: episodes over workers, results appended
//! as they finish, resumption, and the report files.

use crate::closed_loop::{self, Baseline, PlannerChoice, Policy};
use crate::condition::Condition;
use crate::config::SuiteConfig;
use crate::error::{EvalError, Result};
use crate::policy::TrainedModels;
use crate::report::{self, Coverage, Report};
use crate::results::{self, EpisodeKey, EpisodeResult, RESULTS, ResultsWriter};
use crate::sim::Sim;
use crate::task::Split;
use crate::workers;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use sparkvla_data::lock::OutputLock;
use std::collections::{BTreeMap, HashSet};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};

/// The settings file an evaluation directory keeps, checked again on resume.
pub const SETTINGS: &str = "eval-settings.json";
/// The settings of a merged directory: one per policy it holds.
pub const MERGED_SETTINGS: &str = "merged-settings.json";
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

    // One evaluation per directory: a second is refused before it reads or writes anything.
    let _lock = OutputLock::directory(out)?;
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
    let (earlier, mut writer) = ResultsWriter::resume(&results_path)?;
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
    write_report_with(out, results, horizon, None)
}

fn write_report_with(
    out: &Path,
    results: &[EpisodeResult],
    horizon: usize,
    partial: Option<Coverage>,
) -> Result<Report> {
    let report = Report { partial, ..Report::new(results) };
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

/// What `eval merge` published.
#[derive(Debug)]
pub struct Merged {
    /// One result per policy and episode.
    pub results: Vec<EpisodeResult>,
    /// Their report.
    pub report: Report,
    /// Episodes the inputs' settings call for.
    pub expected: usize,
}

/// `eval merge`: the results of several directories (shards, or policies) in one, with its
/// report. The inputs must have been run on the same episodes with the same suite settings
/// (and, per policy, the same policy); every episode their settings call for must be
/// there, unless `allow_partial`, which marks the report with its coverage. The inputs are
/// only read: a shard still running keeps its file, and its unfinished line is left out.
pub fn merge(inputs: &[PathBuf], out: &Path, horizon: usize, allow_partial: bool) -> Result<Merged> {
    let mut settings = Vec::new();
    let mut present = Vec::new();
    for dir in inputs {
        let read = |path: &Path| -> Result<String> {
            std::fs::read_to_string(path).map_err(|e| EvalError::io(path, e))
        };
        let format = |path: &Path, e: serde_json::Error| EvalError::Format {
            path: path.to_owned(),
            reason: e.to_string(),
        };
        let (single, merged) = (dir.join(SETTINGS), dir.join(MERGED_SETTINGS));
        if single.is_file() {
            let s: Settings = serde_json::from_str(&read(&single)?).map_err(|e| format(&single, e))?;
            settings.push((single, s));
        } else if merged.is_file() {
            let list: Vec<Settings> =
                serde_json::from_str(&read(&merged)?).map_err(|e| format(&merged, e))?;
            settings.extend(list.into_iter().map(|s| (merged.clone(), s)));
        } else if allow_partial && !dir.join(RESULTS).exists() {
            // A shard that never started: its episodes are counted missing below.
            continue;
        } else {
            return Err(EvalError::Invalid(format!(
                "{} holds no {SETTINGS}: not an `eval sim` or `eval merge` folder, or a shard that never started (--allow-partial merges without it)",
                dir.display()
            )));
        }
        present.push(dir.clone());
    }
    check_mergeable(&settings)?;
    let results = results::gather(&present)?;
    let present: HashSet<(&str, &EpisodeKey)> = results.iter().map(|r| (r.policy.as_str(), &r.key)).collect();
    let mut expected = 0;
    let mut missing = Vec::new();
    let mut policies = HashSet::new();
    for (_, s) in &settings {
        if !policies.insert(s.policy.as_str()) {
            continue;
        }
        for key in closed_loop::episode_keys(&s.conditions, s.split, s.cases, s.rollouts, (0, 1)) {
            expected += 1;
            if !present.contains(&(s.policy.as_str(), &key)) {
                missing.push((s.policy.clone(), key));
            }
        }
    }
    if let Some((policy, key)) = missing.first()
        && !allow_partial
    {
        return Err(EvalError::Invalid(format!(
            "{} of {expected} episodes are missing from the inputs (first: {policy} {} case {} rollout {}); merge every shard, or pass --allow-partial to publish a report marked partial",
            missing.len(),
            key.condition.name(),
            key.case,
            key.rollout
        )));
    }
    let _lock = OutputLock::directory(out)?;
    results::publish(&results, out)?;
    // The merged folder's settings, one per policy over all its episodes, so it can be
    // merged again (with other policies, or other merges).
    let mut merged_settings: Vec<Settings> = Vec::new();
    for (_, s) in &settings {
        if !merged_settings.iter().any(|m| m.policy == s.policy) {
            merged_settings.push(Settings { shard: (0, 1), ..s.clone() });
        }
    }
    let path = out.join(MERGED_SETTINGS);
    let text = serde_json::to_string_pretty(&merged_settings).expect("settings serialise");
    std::fs::write(&path, text).map_err(|e| EvalError::io(&path, e))?;
    let partial = (!missing.is_empty()).then_some(Coverage { present: expected - missing.len(), expected });
    let report = write_report_with(out, &results, horizon, partial)?;
    Ok(Merged { results, report, expected })
}

/// Refuses settings that do not belong in one table, naming the first key that differs:
/// every input must cover the same episodes under the same suite settings, and the shards
/// of one policy must have run the same policy.
fn check_mergeable(settings: &[(PathBuf, Settings)]) -> Result<()> {
    let Some((first_path, first)) = settings.first() else {
        return Err(EvalError::Invalid("no inputs to merge".into()));
    };
    let flat = |s: &Settings| {
        let mut keys = BTreeMap::new();
        flatten("", &serde_json::to_value(s).expect("settings serialise"), &mut keys);
        keys
    };
    // Between policies only the episodes and the suite must agree; between the shards of
    // one policy everything but the shard (a server's address is where, not what).
    let across_policies = |key: &str| !["policy", "bundle", "remote", "shard"].contains(&key);
    let within_a_policy = |key: &str| !["remote", "shard"].contains(&key);
    for (path, other) in &settings[1..] {
        let (reference, reference_path) = match settings.iter().find(|(_, s)| s.policy == other.policy) {
            Some((p, s)) if p != path => (s, p),
            _ => (first, first_path),
        };
        let same_policy = reference.policy == other.policy;
        let (a, b) = (flat(reference), flat(other));
        let differing = a
            .keys()
            .chain(b.keys())
            .filter(|k| if same_policy { within_a_policy(k) } else { across_policies(k) })
            .find(|k| a.get(*k) != b.get(*k));
        if let Some(key) = differing {
            let show = |v: Option<&serde_json::Value>| v.map_or("absent".into(), |v| v.to_string());
            return Err(EvalError::Invalid(format!(
                "{} and {} were run with different `{key}` ({} against {}); merge evaluations of the same episodes and suite settings",
                reference_path.display(),
                path.display(),
                show(a.get(key)),
                show(b.get(key))
            )));
        }
    }
    Ok(())
}

/// `value`'s leaves by dotted path (`suite.confirm_window`); arrays are leaves.
fn flatten(prefix: &str, value: &serde_json::Value, out: &mut BTreeMap<String, serde_json::Value>) {
    match value {
        serde_json::Value::Object(map) => {
            for (k, v) in map {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                flatten(&key, v, out);
            }
        }
        leaf => {
            out.insert(prefix.to_owned(), leaf.clone());
        }
    }
}
