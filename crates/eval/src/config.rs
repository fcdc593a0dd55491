//! The suite and closed-loop settings (`configs/eval.toml`), typed and checked up front.

use crate::error::{EvalError, Result};
use crate::executor::ExecutorNoise;
use serde::{Deserialize, Serialize};
use sparkvla_model::DecisionRule;
use std::path::Path;

/// Everything `collect` and `eval sim` take from the configuration file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SuiteConfig {
    /// Control steps allowed per subtask; the episode bound is this × the subtask count
    /// (RoboCerebra: 150).
    pub steps_per_subtask: usize,
    /// Frames recorded after a demonstration's last subtask, as recordings have.
    pub settle_frames: usize,
    /// The longest prefix the unified selector runs: its best candidate among
    /// `1..=max_prefix`, while STOP is still weighed against every prefix, as trained. At
    /// the horizon or above, no limit.
    pub max_prefix: usize,
    /// The scripted executor's noise in closed-loop evaluation and rollouts.
    pub executor: ExecutorNoise,
    /// The STOP confirmation of the learned policies.
    pub stop: StopConfig,
    /// How rollouts (the `--kind rollout` pool) decide when to move on.
    pub rollout: RolloutConfig,
    /// Per condition: episodes whose decisions keep the selector's full softmax for the
    /// timeline plots (the first cases of each condition).
    pub timeline_cases: usize,
}

/// The confirmation window of a STOP (supplement, "Closed-Loop Inference Details").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StopConfig {
    /// Consecutive STOP decisions that end a subtask (1 = the first STOP ends it).
    pub confirmations: usize,
    /// While a STOP is unconfirmed, this many control steps pass before the selector
    /// decides again on a fresh observation.
    pub unconfirmed_actions: usize,
    /// What those steps do.
    pub while_unconfirmed: Unconfirmed,
    /// How the unified selector's scores become STOP or a prefix.
    pub rule: DecisionRule,
    /// The STOP probability in `(0, 1)` at which the stop-probability rule and the stop-head
    /// baseline (`σ(s_0)`) stop; the argmax has none and needs 0.5 here.
    pub threshold: f32,
}

/// What runs while a STOP waits for its confirmation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Unconfirmed {
    /// The first actions of the chunk proposed at that decision: the second look sees the
    /// scene moved on (a release finished, or the selector goes on), and an executor that
    /// keeps acting after its goal undoes it if the window reaches its next grasp (in this
    /// suite, from the third action after the goal).
    Execute,
    /// The hand holds still and the gripper keeps its state, so the window only watches:
    /// an object settling or moved shows before the STOP is confirmed.
    Hold,
}

/// The oracle-with-mistakes that ends subtasks in recorded rollouts.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RolloutConfig {
    /// Fixed prefix lengths; each rollout draws one.
    pub prefixes: Vec<usize>,
    /// Probability of moving on at a decision where the subtask is done (below 1: late
    /// stops).
    pub stop_when_done: f64,
    /// Probability of moving on at a decision where it is not (early stops, failures).
    pub stop_when_not_done: f64,
}

impl Default for SuiteConfig {
    fn default() -> Self {
        Self {
            steps_per_subtask: 150,
            settle_frames: 5,
            max_prefix: 20,
            executor: ExecutorNoise { perception: 0.003, bias: 0.06, walk: 0.02 },
            stop: StopConfig {
                confirmations: 2,
                unconfirmed_actions: 1,
                while_unconfirmed: Unconfirmed::Execute,
                rule: DecisionRule::StopProbability,
                threshold: 0.8,
            },
            rollout: RolloutConfig {
                prefixes: vec![10, 25, 50],
                stop_when_done: 0.7,
                stop_when_not_done: 0.02,
            },
            timeline_cases: 2,
        }
    }
}

impl SuiteConfig {
    /// Reads and checks a configuration file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| EvalError::io(path, e))?;
        let config: Self = toml::from_str(&text)
            .map_err(|e| EvalError::Format { path: path.to_owned(), reason: e.to_string() })?;
        config.validate().map_err(|reason| EvalError::Format { path: path.to_owned(), reason })?;
        Ok(config)
    }

    /// Checks every value; the error names the key.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let positive = [
            ("steps_per_subtask", self.steps_per_subtask),
            ("stop.confirmations", self.stop.confirmations),
            ("stop.unconfirmed_actions", self.stop.unconfirmed_actions),
            ("max_prefix", self.max_prefix),
        ];
        for (key, value) in positive {
            if value == 0 {
                return Err(format!("`{key}` must be at least 1"));
            }
        }
        let threshold = self.stop.threshold;
        if !(threshold > 0.0 && threshold < 1.0) {
            return Err(format!(
                "`stop.threshold` is a probability strictly between 0 and 1, not {threshold}"
            ));
        }
        if self.stop.rule == DecisionRule::Argmax && threshold != 0.5 {
            return Err(format!(
                "`stop.threshold` = {threshold} needs `stop.rule = \"stop-probability\"`: the argmax has no threshold"
            ));
        }
        let noise = self.executor;
        for (key, value) in [
            ("executor.perception", noise.perception),
            ("executor.bias", noise.bias),
            ("executor.walk", noise.walk),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(format!("`{key}` must be a non-negative number, not {value}"));
            }
        }
        if self.rollout.prefixes.is_empty() || self.rollout.prefixes.contains(&0) {
            return Err("`rollout.prefixes` needs at least one length, each at least 1".into());
        }
        for (key, p) in [
            ("rollout.stop_when_done", self.rollout.stop_when_done),
            ("rollout.stop_when_not_done", self.rollout.stop_when_not_done),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("`{key}` is a probability, not {p}"));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_config_is_the_default() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/eval.toml");
        assert_eq!(SuiteConfig::load(&path).unwrap(), SuiteConfig::default());
    }

    #[test]
    fn bad_values_name_their_key() {
        let mut config = SuiteConfig::default();
        config.stop.confirmations = 0;
        assert!(config.validate().unwrap_err().contains("stop.confirmations"));
        let mut config = SuiteConfig::default();
        config.rollout.stop_when_done = 1.5;
        assert!(config.validate().unwrap_err().contains("rollout.stop_when_done"));
        let mut config = SuiteConfig::default();
        config.stop.threshold = 1.0;
        assert!(config.validate().unwrap_err().contains("stop.threshold"));
        config.stop.threshold = 0.3;
        config.validate().unwrap();
        config.stop.rule = DecisionRule::Argmax;
        assert!(config.validate().unwrap_err().contains("stop.rule"));
        let mut config = SuiteConfig::default();
        config.max_prefix = 0;
        assert!(config.validate().unwrap_err().contains("max_prefix"));
    }
}
