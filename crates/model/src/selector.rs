//! The stop-aware action-prefix selector: vision tower → anchor-guided pruning →
//! shallow backbone pass (`m_t`) → unified scorer over `[STOP, prefix 1..H]`.
//!
//! The anchor is a per-subtask quantity: [`Selector::anchor`] turns the planner's
//! penultimate states of the subtasks so far into `α_k` once, and every decision
//! of that subtask reuses it through [`SelectorInput::anchor`].
//!
//! Shape legend: `b` batch, `c` cameras, `k` subtasks so far, `H` horizon,
//! `d_a` action width, `d_s` state width, `d` backbone width.

use burn::config::Config;
use burn::module::{Lora, Module, ParamGroup};
use burn::tensor::{Bool, Device, Tensor};

use crate::anchor::{Anchor, AnchorConfig};
use crate::backbone::Backbone;
use crate::context::{Commands, Context, ContextConfig};
use crate::layers::{GeluMlp, GeluMlpConfig};
use crate::planner::Planner;
use crate::pruning::{Pruning, PruningConfig};
use crate::scorer::{Scorer, ScorerConfig};
use crate::vision::{Vision, VisionConfig};

/// LoRA on the context layers.
#[derive(Config, Debug, PartialEq)]
pub struct LoraConfig {
    /// Rank. Default: 16 (paper).
    #[config(default = 16)]
    pub rank: usize,
    /// Scaling numerator; adapters add `alpha / rank · A B`. Default: 16 (paper).
    #[config(default = 16.0)]
    pub alpha: f64,
}

/// Configuration of the whole selector.
#[derive(Config, Debug, PartialEq)]
pub struct SelectorConfig {
    /// SigLIP tower.
    pub vision: VisionConfig,
    /// `MLP_anchor` and history attention.
    pub anchor: AnchorConfig,
    /// Coordinate module and `W_v`.
    pub pruning: PruningConfig,
    /// Shallow backbone pass and `MLP_s`.
    pub context: ContextConfig,
    /// Scoring head.
    pub scorer: ScorerConfig,
    /// Adapters on the context layers.
    pub lora: LoraConfig,
    /// Cameras per observation.
    pub cameras: usize,
    /// Width of the simulator state the privileged probe reads as one more context token
    /// (`observation.environment_state`). Default: 0, the policy, which sees only the
    /// cameras, the state and the command.
    #[config(default = 0)]
    pub environment_dim: usize,
}

impl SelectorConfig {
    /// Builds every part with fresh weights (the frozen parts are loaded afterwards).
    pub fn init(&self, device: &Device) -> Selector {
        Selector {
            vision: self.vision.init(device),
            anchor: self.anchor.init(device),
            pruning: self.pruning.init(device),
            context: self.context.init(device),
            scorer: self.scorer.init(device),
            environment: self.environment_mlp(device),
        }
    }

    /// `MLP_e` of the privileged probe, `[d_e → d → d]`; `None` for the policy.
    fn environment_mlp(&self, device: &Device) -> Option<GeluMlp> {
        let d = self.context.backbone.hidden_size;
        (self.environment_dim > 0).then(|| GeluMlpConfig::new(self.environment_dim, d, d).init(device))
    }

    /// Chunk horizon `H`.
    pub fn horizon(&self) -> usize {
        self.scorer.horizon
    }
}

/// The selector.
#[derive(Module, Debug)]
pub struct Selector {
    /// Frozen SigLIP tower (shared with the planner by [`Selector::from_planner`]).
    pub vision: Vision,
    /// Anchor MLP and history attention.
    pub anchor: Anchor,
    /// Coordinate module and `W_v`.
    pub pruning: Pruning,
    /// `MLP_s` and backbone layers `1..ℓ_m`.
    pub context: Context,
    /// Unified scorer.
    pub scorer: Scorer,
    /// `MLP_e` of the privileged probe (simulator state → one context token); `None` for
    /// the policy.
    pub environment: Option<GeluMlp>,
}

/// One batch of decisions.
#[derive(Debug)]
pub struct SelectorInput {
    /// Camera images scaled to `[-1, 1]`: `[b, c, 3, image, image]`.
    pub images: Tensor<5>,
    /// Normalised state `[b, d_s]`.
    pub state: Tensor<2>,
    /// The current subtask command.
    pub commands: Commands,
    /// Cached fused anchor `α_k`: `[b, d]`.
    pub anchor: Tensor<2>,
    /// Proposed chunk, normalised: `[b, H, d_a]`.
    pub actions: Tensor<3>,
    /// Candidate validity `v_0 … v_H`: `[b, H + 1]`.
    pub valid: Tensor<2, Bool>,
    /// Normalised simulator state `[b, d_e]`, exactly when the selector is the privileged
    /// probe.
    pub environment: Option<Tensor<2>>,
}

/// Scores and the intermediate quantities a caller may want to inspect.
#[derive(Debug)]
pub struct SelectorOutput {
    /// `s_0 … s_H`: `[b, H + 1]`.
    pub scores: Tensor<2>,
    /// Pruning coordinates `[b, c, K, 2]`.
    pub coordinates: Tensor<4>,
    /// `m_t`: `[b, d]`.
    pub hidden: Tensor<2>,
}

impl Selector {
    /// A selector on top of a (loaded) planner: the vision tower, the embedding and
    /// the first `ℓ_m` decoder layers are the planner's tensors (shared, not copied);
    /// the heads are fresh.
    pub fn from_planner(config: &SelectorConfig, planner: &Planner, device: &Device) -> Self {
        let backbone = &planner.language_model;
        assert!(config.context.layers <= backbone.layers.len(), "the planner has fewer layers than ℓ_m");
        let mut context = config.context.init(device);
        context.backbone = Backbone {
            embed_tokens: backbone.embed_tokens.clone(),
            layers: backbone.layers[..config.context.layers].to_vec(),
            norm: backbone.norm.clone(),
            head_dim: backbone.head_dim,
            rope_theta: backbone.rope_theta,
        };
        Selector {
            vision: planner.vision_tower.clone(),
            anchor: config.anchor.init(device),
            pruning: config.pruning.init(device),
            context,
            scorer: config.scorer.init(device),
            environment: config.environment_mlp(device),
        }
    }

    /// Fused anchors from planner penultimate states.
    ///
    /// # Shapes
    /// - `planner_states`: `[b, k, d]`, subtasks in order, right-padded
    /// - `lengths`: pool length per row (the current subtask is the last)
    /// - output: `[b, d]`
    pub fn anchor(&self, planner_states: Tensor<3>, lengths: &[usize]) -> Tensor<2> {
        self.anchor.fuse(self.anchor.raw(planner_states), lengths)
    }

    /// Scores one batch of decisions.
    pub fn forward(&self, input: SelectorInput) -> SelectorOutput {
        let visual = self.vision.forward_cameras(input.images.clone()); // [b, c, n, d_v]
        self.forward_visual(visual, input)
    }

    /// As [`Selector::forward`], from precomputed (frozen) vision tokens `[b, c, n, d_v]`
    /// (`input.images` is not read).
    ///
    /// # Panics
    /// If `input.environment` is given to the policy or missing for the privileged probe.
    pub fn forward_visual(&self, visual: Tensor<4>, input: SelectorInput) -> SelectorOutput {
        let SelectorInput { state, commands, anchor, actions, valid, environment, .. } = input;
        let pruned = self.pruning.forward(anchor.clone(), visual); // tokens [b, c·K, d]
        let tokens = match (&self.environment, environment) {
            (None, None) => pruned.tokens,
            (Some(mlp), Some(environment)) => {
                let token = mlp.forward(environment).unsqueeze_dim::<3>(1); // [b, 1, d]
                Tensor::cat(vec![pruned.tokens, token], 1) // [b, c·K + 1, d]
            }
            (None, Some(_)) => panic!("simulator state given to a selector that is not the privileged probe"),
            (Some(_), None) => panic!("the privileged probe needs the simulator state"),
        };
        let hidden = self.context.forward(tokens, state, &commands); // [b, d]
        let scores = self.scorer.forward(anchor, hidden.clone(), actions, valid);
        SelectorOutput { scores, coordinates: pruned.coordinates, hidden }
    }

    /// Selector-phase training set-up: the vision tower and the backbone base are
    /// frozen, LoRA adapters go on q/k/v/o and gate/up/down of the context layers,
    /// and everything else (anchor, pruning, `MLP_s`, scorer) stays trainable.
    pub fn with_lora(self, lora: &LoraConfig) -> Self {
        let projections =
            ParamGroup::from_regex(r"\.(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)\.weight$")
                .expect("static pattern");
        let mut context = self.context;
        context.backbone.layers =
            context.backbone.layers.apply_lora(Lora::new(lora.rank, lora.alpha).set_param_group(projections));
        context.backbone.embed_tokens = context.backbone.embed_tokens.no_grad();
        context.backbone.norm = context.backbone.norm.no_grad();
        Self { vision: self.vision.no_grad(), context, ..self }
    }
}

/// The anchor history of one episode: raw anchors of the subtasks so far and the
/// fused anchor of the current one, computed once when the subtask starts and
/// reused by every decision until STOP.
#[derive(Clone, Debug, Default)]
pub struct AnchorCache {
    raw: Vec<Tensor<2>>,
    current: Option<Tensor<2>>,
}

impl AnchorCache {
    /// Starts subtask `k = len + 1` from the planner's penultimate state `[1, d]` at
    /// its last command token, returning (and caching) `α_k` `[1, d]`.
    pub fn begin_subtask(&mut self, selector: &Selector, planner_state: Tensor<2>) -> Tensor<2> {
        self.raw.push(selector.anchor.raw(planner_state));
        let pool =
            Tensor::stack::<3>(self.raw.clone(), 1).reshape([1, self.raw.len(), self.raw[0].dims()[1]]);
        let fused = selector.anchor.fuse(pool, &[self.raw.len()]);
        self.current = Some(fused.clone());
        fused
    }

    /// `α_k` of the current subtask, if one has begun.
    pub fn current(&self) -> Option<&Tensor<2>> {
        self.current.as_ref()
    }

    /// Subtasks begun so far.
    pub fn len(&self) -> usize {
        self.raw.len()
    }

    /// Whether no subtask has begun.
    pub fn is_empty(&self) -> bool {
        self.raw.is_empty()
    }
}

/// What the selector chose at one decision.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Decision {
    /// End the current subtask.
    Stop,
    /// Execute the first `n` actions of the chunk, `1 ≤ n ≤ H`, then re-observe.
    Prefix(usize),
}

/// How a decision is read from the scores `s_0..s_H`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DecisionRule {
    /// The paper's: the argmax over `[STOP, prefix 1..H]`. STOP then wins whenever `s_0`
    /// beats the best single prefix, even where the prefixes together hold most of the
    /// softmax mass.
    #[default]
    Argmax,
    /// STOP when the probability the stop loss trains, `σ(s_0 − logsumexp(valid s_1..H))`,
    /// reaches a threshold (1/2 in [`Self::decide`]: STOP against all prefixes together);
    /// otherwise the best prefix.
    StopProbability,
}

impl DecisionRule {
    /// The decision over valid candidates (invalid scores count as −∞). Ties go to the
    /// earlier candidate, so STOP wins a tie with any prefix (under [`Self::StopProbability`],
    /// a margin of exactly 0).
    ///
    /// # Panics
    /// If `scores` and `valid` differ in length, or `valid[0]` (STOP) is false.
    pub fn decide(self, scores: &[f32], valid: &[bool]) -> Decision {
        self.decide_at(scores, valid, 0.5)
    }

    /// [`Self::decide`] with the STOP probability `threshold` of [`Self::StopProbability`]
    /// in `(0, 1)` (the argmax has no threshold and ignores it).
    ///
    /// # Panics
    /// As [`Self::decide`].
    pub fn decide_at(self, scores: &[f32], valid: &[bool], threshold: f32) -> Decision {
        assert_eq!(scores.len(), valid.len(), "one validity flag per candidate");
        assert!(valid.first().copied().unwrap_or(false), "STOP is always a valid candidate");
        let mut best: Option<usize> = None;
        for (i, (&score, &ok)) in scores.iter().zip(valid).enumerate().skip(1) {
            if ok && best.is_none_or(|b| score > scores[b]) {
                best = Some(i);
            }
        }
        let Some(best) = best else { return Decision::Stop };
        let stop = match self {
            Self::Argmax => scores[0] >= scores[best],
            Self::StopProbability => {
                let max = scores[best];
                let mass: f32 = scores
                    .iter()
                    .zip(valid)
                    .skip(1)
                    .filter(|(_, ok)| **ok)
                    .map(|(s, _)| (s - max).exp())
                    .sum();
                // Prefixes all at −∞ hold no mass: STOP, as the argmax's tie rule has it.
                max == f32::NEG_INFINITY || scores[0] - max - mass.ln() >= logit(threshold)
            }
        };
        if stop { Decision::Stop } else { Decision::Prefix(best) }
    }

    /// [`Self::decide_at`] over every candidate with the prefix limited to `max_prefix`:
    /// STOP is decided against all `H` prefixes, as trained; otherwise the best prefix no
    /// longer than `max_prefix` runs (the closed loop's `max_prefix`).
    ///
    /// # Panics
    /// If `scores` is empty or `max_prefix` is 0.
    pub fn decide_limited(self, scores: &[f32], threshold: f32, max_prefix: usize) -> Decision {
        assert!(max_prefix >= 1, "a prefix has at least one action");
        match self.decide_at(scores, &vec![true; scores.len()], threshold) {
            Decision::Prefix(n) if n > max_prefix => {
                let allowed = &scores[1..=max_prefix.min(scores.len() - 1)];
                let best =
                    allowed.iter().enumerate().fold(0, |b, (i, s)| if *s > allowed[b] { i } else { b });
                Decision::Prefix(best + 1)
            }
            decision => decision,
        }
    }
}

/// `ln(p / (1 − p))`: the logit at which a sigmoid reaches `p`.
pub fn logit(p: f32) -> f32 {
    (p / (1.0 - p)).ln()
}

/// The paper's decision: [`DecisionRule::Argmax`].
///
/// # Panics
/// If `scores` and `valid` differ in length, or `valid[0]` (STOP) is false.
pub fn decide(scores: &[f32], valid: &[bool]) -> Decision {
    DecisionRule::Argmax.decide(scores, valid)
}

/// [`decide`] for every row of a batch.
///
/// # Shapes
/// - `scores`: `[b, H + 1]`; `valid`: `[b, H + 1]`
pub fn decide_batch(scores: &Tensor<2>, valid: &Tensor<2, Bool>) -> Vec<Decision> {
    let [b, candidates] = scores.dims();
    let scores = scores.to_data().convert::<f32>().try_to_vec::<f32>().expect("f32 scores");
    // Through integers: GPU backends store booleans as integers, flex natively.
    let valid: Vec<bool> = valid
        .clone()
        .int()
        .to_data()
        .convert::<i64>()
        .try_to_vec::<i64>()
        .expect("validity")
        .into_iter()
        .map(|v| v != 0)
        .collect();
    (0..b)
        .map(|i| {
            decide(
                &scores[i * candidates..(i + 1) * candidates],
                &valid[i * candidates..(i + 1) * candidates],
            )
        })
        .collect()
}

/// The selector phase's objective.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SelectorObjective {
    /// The stop-aware ranking loss of Algorithm 3 over `[STOP, 1..H]`.
    Unified,
    /// The baseline of the paper's Table 3 (a): only `s_0`, read as an independent binary
    /// stop logit on the same context features, trained with the same stop labels and
    /// weights; the prefix scores are not trained (a fixed horizon runs instead).
    StopHead,
}

/// What the selector phase does with the vision tower it shares with the planner.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SelectorVision {
    /// Frozen: the planner's features as they are.
    Frozen,
    /// Trained with the selector's loss (for towers trained from scratch, whose planner
    /// phase needs little from the images).
    Trained,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn max_prefix_limits_the_prefix_and_not_the_stop() {
        let rule = DecisionRule::StopProbability;
        // STOP's probability σ(0 − logsumexp(−1, 3, 2, −5)) ≈ 0.04: a prefix, the best is 2.
        let scores = [0.0, -1.0, 3.0, 2.0, -5.0];
        assert_eq!(rule.decide_limited(&scores, 0.5, 4), Decision::Prefix(2));
        assert_eq!(rule.decide_limited(&scores, 0.5, 1), Decision::Prefix(1));
        // Prefix 3 is the best; with at most 2, prefix 2.
        let scores = [0.0, -1.0, 1.0, 3.0, -5.0];
        assert_eq!(rule.decide_limited(&scores, 0.5, 2), Decision::Prefix(2));
        // The limit never turns STOP into a prefix, nor a prefix into STOP.
        let scores = [9.0, -1.0, 1.0, 3.0, -5.0];
        assert_eq!(rule.decide_limited(&scores, 0.5, 1), Decision::Stop);
        let scores = [0.0, -9.0, -9.0, 3.0, -5.0];
        assert_eq!(rule.decide_limited(&scores, 0.5, 2), Decision::Prefix(1));
    }

    #[test]
    fn decide_ignores_invalid_candidates() {
        let scores = [0.1, 0.5, 9.0, 0.3];
        assert_eq!(decide(&scores, &[true, true, false, true]), Decision::Prefix(1));
        assert_eq!(decide(&scores, &[true, false, false, false]), Decision::Stop);
        assert_eq!(decide(&[1.0, 1.0, 0.0], &[true, true, true]), Decision::Stop);
        assert_eq!(decide(&[f32::NEG_INFINITY, -5.0], &[true, true]), Decision::Prefix(1));
    }

    #[test]
    fn the_stop_probability_weighs_stop_against_all_prefixes_together() {
        // STOP beats each prefix (argmax stops) but not the three together: 1 < ln 3 + 0.5.
        let scores = [1.0, 0.5, 0.5, 0.5];
        assert_eq!(DecisionRule::Argmax.decide(&scores, &[true; 4]), Decision::Stop);
        assert_eq!(DecisionRule::StopProbability.decide(&scores, &[true; 4]), Decision::Prefix(1));
        // With one of them invalid, the two left hold less than STOP: ln 2 + 0.5 < 1.3.
        let scores = [1.3, 0.5, 0.5, 0.5];
        assert_eq!(DecisionRule::StopProbability.decide(&scores, &[true, true, false, true]), Decision::Stop);
        assert_eq!(DecisionRule::StopProbability.decide(&scores, &[true; 4]), Decision::Prefix(1));
        assert_eq!(DecisionRule::StopProbability.decide(&[0.0, 9.0], &[true, false]), Decision::Stop);
        assert_eq!(DecisionRule::StopProbability.decide(&[-9.0, 0.0, 2.0], &[true; 3]), Decision::Prefix(2));
    }

    #[test]
    fn a_stop_threshold_moves_the_stop_probability_rule_only() {
        // σ(0 − ln 2) = 1/3: below 1/2, above 1/4.
        let scores = [0.0, 0.0, 0.0];
        assert_eq!(DecisionRule::StopProbability.decide(&scores, &[true; 3]), Decision::Prefix(1));
        assert_eq!(DecisionRule::StopProbability.decide_at(&scores, &[true; 3], 0.25), Decision::Stop);
        assert_eq!(DecisionRule::StopProbability.decide_at(&scores, &[true; 3], 0.4), Decision::Prefix(1));
        assert_eq!(DecisionRule::Argmax.decide_at(&scores, &[true; 3], 0.9), Decision::Stop);
        assert!((logit(0.5)).abs() < 1e-7);
    }
}
