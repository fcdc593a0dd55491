//! The closed loop of the supplement's Algorithm 2, and the baselines run in the same
//! harness with the same executor, cases and step budget.
//!
//! Per subtask `k`: the planner gives `c_k` (and its anchor); at every decision boundary the
//! executor proposes a chunk `A_t` from a fresh observation, the policy picks STOP or a
//! prefix `n`; a prefix runs `n` actions and the loop re-observes; a STOP (confirmed by the
//! configured window for learned policies) moves to subtask `k + 1`. The episode ends after
//! the last subtask's STOP or at the step bound.

use crate::condition::{Condition, RANDOMIZATION_DELAY, Randomizer};
use crate::config::{SuiteConfig, Unconfirmed};
use crate::error::{EvalError, Result};
use crate::executor::{Executor, ExecutorNoise, ScriptedExecutor, hold};
use crate::policy::TrainedModels;
use crate::results::{DecisionRecord, EpisodeKey, EpisodeResult};
use crate::rng::Rng;
use crate::sim::{ACTION_DIM, Observation, Sim};
use crate::skill;
use crate::task::{Progress, Split, Task};
use burn::tensor::Tensor;
use sparkvla_model::selector::{AnchorCache, Decision, SelectorObjective, logit};
use std::time::Instant;

/// Which policy ends subtasks and sizes prefixes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Baseline {
    /// The unified stop-aware selector (the method).
    Selector,
    /// A fixed prefix of `n` actions, ended by the goal predicate (an oracle stop).
    FixedOracle(usize),
    /// A fixed prefix of `n` actions, ended by an independent binary stop head trained on
    /// the same labels and context features (`train.selector.objective = "stop-head"`;
    /// the paper's Table 3 (a)).
    FixedStopHead(usize),
    /// The scripted expert: the noise-free executor replanned every step with oracle stops,
    /// a reference for how solvable the cases are.
    Expert,
}

impl Baseline {
    /// Parses `selector`, `expert`, `fixed-N-oracle` or `fixed-N-stop-head`.
    pub fn parse(text: &str) -> std::result::Result<Self, String> {
        let fixed = |suffix: &str| {
            text.strip_prefix("fixed-")
                .and_then(|rest| rest.strip_suffix(suffix))
                .and_then(|n| n.parse::<usize>().ok())
                .filter(|&n| n > 0)
        };
        match text {
            "selector" => Ok(Self::Selector),
            "expert" => Ok(Self::Expert),
            _ => fixed("-oracle").map(Self::FixedOracle).or_else(|| fixed("-stop-head").map(Self::FixedStopHead)).ok_or_else(
                || {
                    format!(
                        "unknown baseline {text:?} (expected selector, expert, fixed-N-oracle or fixed-N-stop-head, e.g. fixed-25-oracle)"
                    )
                },
            ),
        }
    }

    /// The name in results and reports.
    pub fn name(&self) -> String {
        match self {
            Self::Selector => "selector".into(),
            Self::FixedOracle(n) => format!("fixed-{n}-oracle"),
            Self::FixedStopHead(n) => format!("fixed-{n}-stop-head"),
            Self::Expert => "expert".into(),
        }
    }

    /// Whether the policy needs a selector checkpoint.
    pub fn needs_checkpoint(&self) -> bool {
        matches!(self, Self::Selector | Self::FixedStopHead(_))
    }

    /// The training objective the policy's checkpoint must have.
    pub fn objective(&self) -> Option<SelectorObjective> {
        match self {
            Self::Selector => Some(SelectorObjective::Unified),
            Self::FixedStopHead(_) => Some(SelectorObjective::StopHead),
            Self::FixedOracle(_) | Self::Expert => None,
        }
    }
}

/// Where the subtask commands come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlannerChoice {
    /// The checkpoint's planner generates each command from the observation.
    Trained,
    /// The task's own command list (ablations, and policies without a model).
    Oracle,
}

/// One policy ready to run episodes: the baseline and, for learned ones, the models.
#[derive(Debug)]
pub struct Policy {
    /// What decides.
    pub baseline: Baseline,
    /// Where commands come from.
    pub planner: PlannerChoice,
    /// The models of a learned policy.
    pub models: Option<TrainedModels>,
    /// Chunk length proposed by the executor (`H`).
    pub horizon: usize,
}

impl Policy {
    /// The policy's name in results: the baseline, with the planner where it is the oracle
    /// for a learned policy (so runs with either planner merge into one report).
    pub fn name(&self) -> String {
        match (&self.baseline, self.planner) {
            (baseline @ (Baseline::Selector | Baseline::FixedStopHead(_)), PlannerChoice::Oracle) => {
                format!("{}+oracle-planner", baseline.name())
            }
            (baseline, _) => baseline.name(),
        }
    }
}

/// Runs one episode of `condition`'s case `case`, rollout `rollout`.
pub fn run_episode(
    sim: &mut Sim,
    policy: &Policy,
    key: &EpisodeKey,
    config: &SuiteConfig,
    keep_softmax: bool,
) -> Result<EpisodeResult> {
    let condition = key.condition;
    let task = condition.task(key.split, key.case);
    let seed = episode_seed(key);
    sim.reset(&task.layout);
    if condition.skips_first_subtask() && !warm_start(sim, &task, config) {
        return Err(EvalError::Invalid(format!(
            "dynamic observation: the scripted expert did not finish {:?} of case {:?} in {} steps",
            task.subtasks[0], task.instruction, config.steps_per_subtask
        )));
    }
    let noise = if policy.baseline == Baseline::Expert { ExecutorNoise::NONE } else { config.executor };
    let mut executor = ScriptedExecutor::new(noise, seed);
    let mut randomizer = condition.randomizes().then(|| Randomizer::new(seed));
    let confirmations = if policy.baseline.objective().is_some() { config.stop.confirmations } else { 1 };
    let budget = config.steps_per_subtask * task.subtasks.len();

    let mut result = EpisodeResult::new(key.clone(), policy.name(), &task, seed);
    let mut progress = Progress::default();
    progress.update(&task.subtasks, &sim.world());
    let mut steps = 0usize;
    let mut anchors = AnchorCache::default();
    if let Some(models) = &policy.models {
        models.start_episode()?;
    }
    let mut history: Vec<String> = Vec::new();
    'subtasks: for (k, subtask) in task.subtasks.iter().enumerate() {
        let onset = steps;
        let mut perturbed = false;
        // The onset observation serves the planner and the subtask's first decision.
        let mut fresh = Some(sim.observe()?);
        let observation = fresh.as_ref().expect("just observed");
        let (command, anchor) = match (&policy.models, policy.planner) {
            (Some(models), PlannerChoice::Trained) => {
                models.begin_subtask(&mut anchors, observation, &task.instruction, &history, None)?
            }
            (Some(models), PlannerChoice::Oracle) => {
                let command = subtask.command();
                models.begin_subtask(
                    &mut anchors,
                    observation,
                    &task.instruction,
                    &history,
                    Some(&command),
                )?
            }
            (None, _) => (subtask.command(), None),
        };
        history.push(command.clone());
        result.commands.push(command.clone());
        let mut stops = 0;
        loop {
            if steps >= budget {
                break 'subtasks;
            }
            let observation = match fresh.take() {
                Some(observation) => observation,
                None => sim.observe()?,
            };
            let world = sim.world();
            let chunk = executor.propose(&command, &observation, &world, policy.horizon);
            let (choice, softmax) = match (&policy.baseline, &policy.models) {
                (Baseline::Selector, Some(models)) => {
                    let scores =
                        timed_scores(models, &observation, &command, anchor.as_ref(), &chunk, &mut result)?;
                    let choice =
                        config.stop.rule.decide_limited(&scores, config.stop.threshold, config.max_prefix);
                    (choice, keep_softmax.then(|| softmax(&scores)))
                }
                (Baseline::FixedStopHead(n), Some(models)) => {
                    let scores =
                        timed_scores(models, &observation, &command, anchor.as_ref(), &chunk, &mut result)?;
                    let stop = scores[0] >= logit(config.stop.threshold);
                    (if stop { Decision::Stop } else { Decision::Prefix((*n).min(chunk.len())) }, None)
                }
                (Baseline::Selector | Baseline::FixedStopHead(_), None) => {
                    return Err(EvalError::Invalid(format!(
                        "the {} policy needs a checkpoint",
                        policy.baseline.name()
                    )));
                }
                (Baseline::FixedOracle(n), _) => (
                    if subtask.done(&world) {
                        Decision::Stop
                    } else {
                        Decision::Prefix((*n).min(chunk.len()))
                    },
                    None,
                ),
                (Baseline::Expert, _) => {
                    (if subtask.done(&world) { Decision::Stop } else { Decision::Prefix(1) }, None)
                }
            };
            result.decisions.push(DecisionRecord {
                step: steps,
                subtask: k,
                chosen: match choice {
                    Decision::Stop => 0,
                    Decision::Prefix(n) => n,
                },
                done: subtask.done(&world),
                focus_distance: Some(skill::focus_distance(subtask, &world) as f32),
                softmax,
            });
            let held;
            let actions = match choice {
                Decision::Stop => {
                    stops += 1;
                    if stops >= confirmations {
                        break;
                    }
                    let wait = config.stop.unconfirmed_actions.min(chunk.len());
                    match config.stop.while_unconfirmed {
                        Unconfirmed::Execute => &chunk[..wait],
                        Unconfirmed::Hold => {
                            held = vec![hold(&world); wait];
                            &held[..]
                        }
                    }
                }
                Decision::Prefix(n) => {
                    stops = 0;
                    &chunk[..n]
                }
            };
            for action in actions {
                sim.step(action);
                steps += 1;
                if let Some(randomizer) = randomizer.as_mut()
                    && !perturbed
                    && steps - onset == RANDOMIZATION_DELAY
                {
                    perturbed = true;
                    if let Some(p) = randomizer.perturb(sim, subtask.related_object(), steps, k) {
                        result.perturbations.push(p);
                    }
                }
                progress.update(&task.subtasks, &sim.world());
                if steps >= budget {
                    break;
                }
            }
        }
        result.switches.push(steps);
    }
    let world = sim.world();
    result.steps = steps;
    result.reached = progress.reached;
    result.success = progress.success(&task.subtasks, &world);
    Ok(result)
}

/// A learned policy's scores for one decision, timed into `result` (only learned decisions
/// are timed: a rule's cost is not a throughput); a non-finite score is an error.
fn timed_scores(
    models: &TrainedModels,
    observation: &Observation,
    command: &str,
    anchor: Option<&Tensor<2>>,
    chunk: &[[f32; ACTION_DIM]],
    result: &mut EpisodeResult,
) -> Result<Vec<f32>> {
    let started = Instant::now();
    let scores = models.scores(observation, command, anchor, chunk)?;
    result.decision_seconds += started.elapsed().as_secs_f64();
    Ok(scores)
}

/// Dynamic observation: the scripted expert does the first subtask before the clock starts;
/// false if it did not finish it within the subtask's step budget.
pub(crate) fn warm_start(sim: &mut Sim, task: &Task, config: &SuiteConfig) -> bool {
    let first = &task.subtasks[0];
    for _ in 0..config.steps_per_subtask {
        let world = sim.world();
        if first.done(&world) {
            return true;
        }
        sim.step(&skill::act(first, &world));
    }
    first.done(&sim.world())
}

/// The seed of one episode: its case, condition and rollout.
pub fn episode_seed(key: &EpisodeKey) -> u64 {
    // Test episodes keep the draws they had before other splits could be evaluated.
    let split: u64 = match key.split {
        Split::Test => 0,
        Split::Val => 1,
        Split::Train => 2,
    };
    let mut rng =
        Rng::stream(key.case as u64, split << 40 | (key.condition as u64) << 20 | key.rollout as u64);
    rng.next_u64()
}

fn softmax(scores: &[f32]) -> Vec<f32> {
    let max = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let exp: Vec<f32> = scores.iter().map(|s| (s - max).exp()).collect();
    let total: f32 = exp.iter().sum();
    exp.iter().map(|e| ((e / total) * 1000.0).round() / 1000.0).collect()
}

/// The cases of a run in a fixed order, and the share of them one shard runs.
pub fn episode_keys(
    conditions: &[Condition],
    split: Split,
    cases: usize,
    rollouts: usize,
    shard: (usize, usize),
) -> Vec<EpisodeKey> {
    let mut keys = Vec::new();
    for &condition in conditions {
        for case in 0..cases {
            for rollout in 0..rollouts {
                keys.push(EpisodeKey { condition, case, rollout, split });
            }
        }
    }
    keys.into_iter().enumerate().filter(|(i, _)| i % shard.1 == shard.0).map(|(_, k)| k).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn baselines_parse_back_from_their_names() {
        for baseline in
            [Baseline::Selector, Baseline::Expert, Baseline::FixedOracle(25), Baseline::FixedStopHead(10)]
        {
            assert_eq!(Baseline::parse(&baseline.name()), Ok(baseline.clone()));
        }
        assert!(Baseline::parse("fixed-0-oracle").is_err());
        assert!(Baseline::parse("fixed-ten-stop-head").is_err());
        assert_eq!(Baseline::FixedStopHead(10).objective(), Some(SelectorObjective::StopHead));
        assert!(
            Baseline::FixedStopHead(10).needs_checkpoint() && !Baseline::FixedOracle(10).needs_checkpoint()
        );
    }

    #[test]
    fn shards_split_the_episodes_without_overlap() {
        let all = episode_keys(&Condition::ALL, Split::Test, 3, 2, (0, 1));
        let mut union: Vec<EpisodeKey> =
            (0..4).flat_map(|i| episode_keys(&Condition::ALL, Split::Test, 3, 2, (i, 4))).collect();
        union.sort();
        let mut sorted = all.clone();
        sorted.sort();
        assert_eq!(union, sorted);
        assert_eq!(all.len(), 6 * 3 * 2);
    }
}
