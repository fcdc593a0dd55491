//! History-aware subtask anchor (paper Eq. 3–4): `α̂_k = MLP_anchor(h)` from the
//! planner's penultimate-layer state at the last generated command token, then one
//! self-attention layer over the anchor pool `[α̂_1 … α̂_k]`, read at `α̂_k`.
//!
//! For `k = 1` the softmax has a single key, so the fused anchor is
//! `out_proj(v_proj(α̂_1))`: a linear projection, as the paper states.
//!
//! Shape legend: `b` batch, `k` pool length (subtasks so far), `d` backbone width.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};

use crate::layers::{GeluMlp, GeluMlpConfig, blocked_keys, merge_heads, scaled_dot_product, split_heads};

/// Configuration of [`Anchor`].
#[derive(Config, Debug, PartialEq)]
pub struct AnchorConfig {
    /// Anchor width `d` (the backbone width).
    pub d_model: usize,
    /// Hidden width of `MLP_anchor`.
    pub d_hidden: usize,
    /// Heads of the history attention. Default: 8.
    #[config(default = 8)]
    pub num_heads: usize,
}

/// `MLP_anchor` and the history self-attention.
#[derive(Module, Debug)]
pub struct Anchor {
    /// `MLP_anchor`: `[d → d_hidden → d]`.
    pub mlp: GeluMlp,
    /// History attention query projection.
    pub q_proj: Linear,
    /// History attention key projection.
    pub k_proj: Linear,
    /// History attention value projection.
    pub v_proj: Linear,
    /// History attention output projection.
    pub out_proj: Linear,
    /// Attention heads.
    pub num_heads: usize,
}

impl AnchorConfig {
    /// Builds the module with burn's default initialisation.
    pub fn init(&self, device: &Device) -> Anchor {
        assert!(self.d_model % self.num_heads == 0, "anchor width must split into heads");
        let d = self.d_model;
        Anchor {
            mlp: GeluMlpConfig::new(d, self.d_hidden, d).init(device),
            q_proj: LinearConfig::new(d, d).init(device),
            k_proj: LinearConfig::new(d, d).init(device),
            v_proj: LinearConfig::new(d, d).init(device),
            out_proj: LinearConfig::new(d, d).init(device),
            num_heads: self.num_heads,
        }
    }
}

impl Anchor {
    /// Raw anchors from planner states.
    ///
    /// # Shapes
    /// - `h`: `[..., d]` → `[..., d]`
    pub fn raw<const D: usize>(&self, h: Tensor<D>) -> Tensor<D> {
        self.mlp.forward(h)
    }

    /// Fuses each raw anchor with its history.
    ///
    /// # Shapes
    /// - `pool`: `[b, k, d]` raw anchors in subtask order, right-padded
    /// - `lengths`: `b` pool lengths (≥ 1); the current anchor sits at `lengths[i] - 1`
    /// - output: `[b, d]`
    pub fn fuse(&self, pool: Tensor<3>, lengths: &[usize]) -> Tensor<2> {
        let [b, k, d] = pool.dims();
        assert_eq!(lengths.len(), b, "one pool length per batch row");
        let device = pool.device();
        let valid: Vec<bool> = lengths
            .iter()
            .flat_map(|&len| {
                assert!((1..=k).contains(&len), "anchor pool length {len} outside 1..={k}");
                (0..k).map(move |j| j < len)
            })
            .collect();
        let valid = Tensor::<2, Bool>::from_data(TensorData::new(valid, [b, k]), &device);
        let last: Vec<i64> = lengths.iter().map(|&len| len as i64 - 1).collect();
        let last = Tensor::<1, Int>::from_data(TensorData::new(last, [b]), &device);

        let current = pool.clone().gather(1, last.reshape([b, 1, 1]).expand([b, 1, d])); // [b, 1, d]
        let heads = self.num_heads;
        let head_dim = d / heads;
        let q = split_heads(self.q_proj.forward(current), heads); // [b, heads, 1, head_dim]
        let keys = split_heads(self.k_proj.forward(pool.clone()), heads); // [b, heads, k, head_dim]
        let values = split_heads(self.v_proj.forward(pool), heads);
        let attended =
            scaled_dot_product(q, keys, values, Some(blocked_keys(valid, 1)), (head_dim as f64).powf(-0.5));
        self.out_proj.forward(merge_heads(attended)).reshape([b, d])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, device, random};

    #[test]
    fn single_anchor_reduces_to_a_projection() {
        let device = device();
        let anchor = AnchorConfig::new(16, 32).with_num_heads(4).init(&device);
        let raw = random([3, 1, 16], 1, &device);
        let fused = anchor.fuse(raw.clone(), &[1, 1, 1]);
        let projected = anchor.out_proj.forward(anchor.v_proj.forward(raw.reshape([3, 16])));
        assert_close(&fused, &projected, 1e-5);
    }

    #[test]
    fn history_changes_the_fused_anchor() {
        let device = device();
        let anchor = AnchorConfig::new(16, 32).with_num_heads(4).init(&device);
        let pool = random([1, 3, 16], 2, &device);
        let other_history =
            Tensor::cat(vec![random([1, 2, 16], 3, &device), pool.clone().narrow(1, 2, 1)], 1);
        let a = anchor.fuse(pool.clone(), &[3]);
        let b = anchor.fuse(other_history, &[3]);
        let diff = crate::testing::max_abs_diff(&a, &b);
        assert!(diff > 1e-3, "the earlier anchors must influence α_k (max diff {diff})");
    }

    #[test]
    fn padding_beyond_the_pool_is_ignored() {
        let device = device();
        let anchor = AnchorConfig::new(16, 32).with_num_heads(4).init(&device);
        let pool = random([1, 4, 16], 4, &device);
        let padded_differently =
            Tensor::cat(vec![pool.clone().narrow(1, 0, 2), random([1, 2, 16], 5, &device)], 1);
        assert_close(&anchor.fuse(pool, &[2]), &anchor.fuse(padded_differently, &[2]), 1e-6);
    }
}
