//! Unified candidate scorer (paper Eq. 6–9): one full-attention transformer over
//! `[e_α, e_m, e_0, e_1 … e_H]` with
//! - `e_α = W_α LN(α_k)`, `e_m = W_m LN(m_t)` (context tokens),
//! - `e_0` a learned STOP embedding,
//! - `e_n = MLP_a(a_{t+n-1}) + p_n` (the terminal action of prefix `n` plus a
//!   learned length embedding),
//!
//! and `s_i = MLP_score(h_i)` for the candidates `i = 0..H`. Invalid candidates
//! are hidden as keys, so they cannot influence any valid score; their own scores
//! are meaningless and [`crate::selector::decide`] treats them as −∞.
//!
//! Shape legend: `b` batch, `H` horizon, `d_a` action width, `d` context width,
//! `d_r` scoring width; the sequence has `H + 3` tokens.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::{Bool, Device, Tensor};

use crate::layers::{GeluMlp, GeluMlpConfig, blocked_keys, merge_heads, scaled_dot_product, split_heads};

/// Context tokens in front of the candidates.
const CONTEXT_TOKENS: usize = 2;

/// Configuration of [`Scorer`].
#[derive(Config, Debug, PartialEq)]
pub struct ScorerConfig {
    /// Width `d` of the anchor and the hidden feature.
    pub d_context: usize,
    /// Action width `d_a`.
    pub action_dim: usize,
    /// Chunk horizon `H`.
    pub horizon: usize,
    /// Scoring width `d_r`. Default: 1024 (paper).
    #[config(default = 1024)]
    pub d_model: usize,
    /// Transformer layers. Default: 2 (paper).
    #[config(default = 2)]
    pub num_layers: usize,
    /// Attention heads. Default: 8 (paper).
    #[config(default = 8)]
    pub num_heads: usize,
    /// Feed-forward width. Default: 4096 (paper).
    #[config(default = 4096)]
    pub d_ff: usize,
    /// LayerNorm epsilon. Default: 1e-5.
    #[config(default = 1e-5)]
    pub layer_norm_eps: f64,
}

/// Pre-LN transformer layer with full self-attention.
#[derive(Module, Debug)]
pub struct ScorerLayer {
    /// Norm before attention.
    pub norm1: LayerNorm,
    /// Query projection.
    pub q_proj: Linear,
    /// Key projection.
    pub k_proj: Linear,
    /// Value projection.
    pub v_proj: Linear,
    /// Output projection.
    pub out_proj: Linear,
    /// Norm before the feed-forward block.
    pub norm2: LayerNorm,
    /// Feed-forward block.
    pub mlp: GeluMlp,
    /// Attention heads.
    pub num_heads: usize,
}

/// The scoring head.
#[derive(Module, Debug)]
pub struct Scorer {
    /// LayerNorm of `α_k`.
    pub anchor_norm: LayerNorm,
    /// `W_α`: `[d → d_r]`.
    pub anchor_proj: Linear,
    /// LayerNorm of `m_t`.
    pub hidden_norm: LayerNorm,
    /// `W_m`: `[d → d_r]`.
    pub hidden_proj: Linear,
    /// `e_0`: `[d_r]`.
    pub stop_embedding: Param<Tensor<1>>,
    /// `MLP_a`: `[d_a → d_r → d_r]`.
    pub action_mlp: GeluMlp,
    /// `p_1 … p_H`: `[H, d_r]`.
    pub length_embedding: Param<Tensor<2>>,
    /// Transformer layers.
    pub layers: Vec<ScorerLayer>,
    /// Norm after the last layer.
    pub final_norm: LayerNorm,
    /// `MLP_score`: `[d_r → d_r → 1]`.
    pub score_mlp: GeluMlp,
}

impl ScorerConfig {
    /// Builds the head with burn's default initialisation and small learned embeddings.
    pub fn init(&self, device: &Device) -> Scorer {
        assert!(self.d_model % self.num_heads == 0, "scoring width must split into heads");
        let d_r = self.d_model;
        let norm = |d| LayerNormConfig::new(d).with_epsilon(self.layer_norm_eps).init(device);
        let small = Initializer::Normal { mean: 0.0, std: 0.02 };
        Scorer {
            anchor_norm: norm(self.d_context),
            anchor_proj: LinearConfig::new(self.d_context, d_r).init(device),
            hidden_norm: norm(self.d_context),
            hidden_proj: LinearConfig::new(self.d_context, d_r).init(device),
            stop_embedding: small.init([d_r], device),
            action_mlp: GeluMlpConfig::new(self.action_dim, d_r, d_r).init(device),
            length_embedding: small.init([self.horizon, d_r], device),
            layers: (0..self.num_layers)
                .map(|_| ScorerLayer {
                    norm1: norm(d_r),
                    q_proj: LinearConfig::new(d_r, d_r).init(device),
                    k_proj: LinearConfig::new(d_r, d_r).init(device),
                    v_proj: LinearConfig::new(d_r, d_r).init(device),
                    out_proj: LinearConfig::new(d_r, d_r).init(device),
                    norm2: norm(d_r),
                    mlp: GeluMlpConfig::new(d_r, self.d_ff, d_r).init(device),
                    num_heads: self.num_heads,
                })
                .collect(),
            final_norm: norm(d_r),
            score_mlp: GeluMlpConfig::new(d_r, d_r, 1).init(device),
        }
    }

    /// Parameter count, from the configuration alone.
    pub fn num_params(&self) -> usize {
        let (d, d_r) = (self.d_context, self.d_model);
        let linear = |i: usize, o: usize| i * o + o;
        let layer = 4 * d_r + 4 * linear(d_r, d_r) + linear(d_r, self.d_ff) + linear(self.d_ff, d_r);
        2 * (2 * d + linear(d, d_r))
            + d_r
            + linear(self.action_dim, d_r)
            + linear(d_r, d_r)
            + self.horizon * d_r
            + self.num_layers * layer
            + 2 * d_r
            + linear(d_r, d_r)
            + linear(d_r, 1)
    }
}

impl ScorerLayer {
    /// # Shapes
    /// - `x`: `[b, H + 3, d_r]`; `blocked`: `[b, 1, H + 3, H + 3]` → `[b, H + 3, d_r]`
    fn forward(&self, x: Tensor<3>, blocked: &Tensor<4, Bool>) -> Tensor<3> {
        let d_r = x.dims()[2];
        let head_dim = d_r / self.num_heads;
        let normed = self.norm1.forward(x.clone());
        let q = split_heads(self.q_proj.forward(normed.clone()), self.num_heads); // [b, heads, H + 3, head_dim]
        let k = split_heads(self.k_proj.forward(normed.clone()), self.num_heads);
        let v = split_heads(self.v_proj.forward(normed), self.num_heads);
        let attended = scaled_dot_product(q, k, v, Some(blocked.clone()), (head_dim as f64).powf(-0.5));
        let x = x + self.out_proj.forward(merge_heads(attended));
        x.clone() + self.mlp.forward(self.norm2.forward(x))
    }
}

impl Scorer {
    /// Scores STOP and every prefix length.
    ///
    /// # Shapes
    /// - `anchor`: `[b, d]` (`α_k`); `hidden`: `[b, d]` (`m_t`)
    /// - `actions`: `[b, H, d_a]` (the proposed chunk, normalised)
    /// - `valid`: `[b, H + 1]` (`v_0 … v_H`; `v_0` is always true)
    /// - output: `[b, H + 1]` scores `s_0 … s_H`
    pub fn forward(
        &self,
        anchor: Tensor<2>,
        hidden: Tensor<2>,
        actions: Tensor<3>,
        valid: Tensor<2, Bool>,
    ) -> Tensor<2> {
        let [b, horizon, d_a] = actions.dims();
        let d_r = self.stop_embedding.dims()[0];
        // Actions past the episode end are zeroed: hidden keys get zero attention, but a
        // NaN in their values would still poison the weighted sum.
        let beyond_end =
            valid.clone().narrow(1, 1, horizon).bool_not().unsqueeze_dim::<3>(2).expand([b, horizon, d_a]);
        let actions = actions.mask_fill(beyond_end, 0.0);
        let e_alpha = self.anchor_proj.forward(self.anchor_norm.forward(anchor)).unsqueeze_dim::<3>(1); // [b, 1, d_r]
        let e_m = self.hidden_proj.forward(self.hidden_norm.forward(hidden)).unsqueeze_dim::<3>(1); // [b, 1, d_r]
        let e_stop = self.stop_embedding.val().reshape([1, 1, d_r]).expand([b, 1, d_r]); // [b, 1, d_r]
        let e_prefix = self.action_mlp.forward(actions) + self.length_embedding.val().unsqueeze::<3>(); // [b, H, d_r]
        let mut x = Tensor::cat(vec![e_alpha, e_m, e_stop, e_prefix], 1); // [b, H + 3, d_r]

        let device = x.device();
        let context_valid = Tensor::<2, Bool>::full([b, CONTEXT_TOKENS], true, &device);
        let keys = Tensor::cat(vec![context_valid, valid], 1); // [b, H + 3]
        let blocked = blocked_keys(keys, horizon + 1 + CONTEXT_TOKENS);
        for layer in &self.layers {
            x = layer.forward(x, &blocked);
        }
        let candidates = self.final_norm.forward(x.narrow(1, CONTEXT_TOKENS, horizon + 1)); // [b, H + 1, d_r]
        self.score_mlp.forward(candidates).reshape([b, horizon + 1])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{device, max_abs_diff, random};
    use burn::tensor::TensorData;

    const H: usize = 6;

    fn scorer(device: &Device) -> Scorer {
        ScorerConfig::new(12, 3, H).with_d_model(16).with_num_heads(4).with_d_ff(32).init(device)
    }

    fn valid(flags: [bool; H + 1], device: &Device) -> Tensor<2, Bool> {
        Tensor::from_data(TensorData::new(flags.to_vec(), [1, H + 1]), device)
    }

    #[test]
    fn scores_every_candidate() {
        let device = device();
        let scores = scorer(&device).forward(
            random([4, 12], 1, &device),
            random([4, 12], 2, &device),
            random([4, H, 3], 3, &device),
            Tensor::full([4, H + 1], true, &device),
        );
        assert_eq!(scores.dims(), [4, H + 1]);
    }

    #[test]
    fn invalid_candidates_cannot_move_valid_scores() {
        let device = device();
        let scorer = scorer(&device);
        let (anchor, hidden) = (random([1, 12], 4, &device), random([1, 12], 5, &device));
        let actions = random([1, H, 3], 6, &device);
        // Prefixes 5 and 6 run past the episode end.
        let mask = valid([true, true, true, true, true, false, false], &device);
        let mut changed = actions.to_data().try_to_vec::<f32>().unwrap();
        for value in &mut changed[4 * 3..] {
            *value += 10.0;
        }
        let changed = Tensor::<3>::from_data(TensorData::new(changed, [1, H, 3]), &device);
        let before = scorer.forward(anchor.clone(), hidden.clone(), actions, mask.clone()).narrow(1, 0, 5);
        let after = scorer.forward(anchor, hidden, changed, mask).narrow(1, 0, 5);
        assert!(
            max_abs_diff(&before, &after) < 1e-5,
            "valid scores moved by {}",
            max_abs_diff(&before, &after)
        );
    }

    #[test]
    fn stop_attends_to_the_proposed_actions() {
        let device = device();
        let scorer = scorer(&device);
        let (anchor, hidden) = (random([1, 12], 7, &device), random([1, 12], 8, &device));
        let all = Tensor::full([1, H + 1], true, &device);
        let stop =
            |actions| scorer.forward(anchor.clone(), hidden.clone(), actions, all.clone()).narrow(1, 0, 1);
        let a = stop(random([1, H, 3], 9, &device));
        let b = stop(random([1, H, 3], 10, &device));
        assert!(max_abs_diff(&a, &b) > 1e-4, "STOP's score ignores the chunk");
    }

    #[test]
    fn parameter_count_matches_the_module() {
        let device = device();
        let config = ScorerConfig::new(12, 3, H).with_d_model(16).with_num_heads(4).with_d_ff(32);
        assert_eq!(config.init(&device).num_params(), config.num_params());
    }
}
