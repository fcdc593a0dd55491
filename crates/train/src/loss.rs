//! The stop-aware ranking objective (paper Algorithm 3, DESIGN §6):
//!
//! - `L_rank = Σ_b Σ_{(i,j) ∈ P_b} w_rank_b · BCE(s_i − s_j, y_ij) / max(Σ_b |P_b| w_rank_b, 1)`,
//!   `P_b = {i < j : v_i v_j = 1, ρ_i ≠ ρ_j}`, `y_ij = 1[ρ_i > ρ_j]`;
//! - `u_b = s_0 − logsumexp(s_n : n ≥ 1, v_n = 1)` (valid prefixes only);
//! - `L_stop = Σ_b w_stop_b · BCE(u_b, y_stop_b) / max(Σ_b w_stop_b, 1)`;
//! - `L = L_rank + λ_stop L_stop`.
//!
//! The pairs are computed densely as a masked `[b, H+1, H+1]` matrix, and every BCE
//! is written with log-sigmoids, `BCE(x, y) = −y log σ(x) − (1 − y) log σ(−x)`, which
//! stays finite for any finite score.
//!
//! The paper's main text normalises the rank term per sample by `|P_b|`; its
//! supplement's Algorithm 3 (and DESIGN) by the weight sum over all pairs of the
//! batch, which is what this implements. Its Algorithm 3 writes the logsumexp over
//! every prefix; DESIGN restricts it to valid ones, as here, so candidates past the
//! episode end never move `u`.

use burn::tensor::activation::log_sigmoid;
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use sparkvla_data::labels::Priorities;

/// Targets of one batch, from the data crate's materialised priorities.
#[derive(Clone, Debug)]
pub struct SelectorTargets {
    /// `ρ_0 … ρ_H`: `[b, H + 1]`.
    pub rho: Tensor<2, Int>,
    /// `v_0 … v_H`: `[b, H + 1]`.
    pub valid: Tensor<2, Bool>,
    /// `y_stop`: `[b]`, 0 or 1.
    pub y_stop: Tensor<1>,
    /// `w_rank`: `[b]`.
    pub w_rank: Tensor<1>,
    /// `w_stop`: `[b]`.
    pub w_stop: Tensor<1>,
}

impl SelectorTargets {
    /// Stacks the priorities of a batch.
    ///
    /// # Panics
    /// If the batch is empty, the samples differ in horizon, or a sample has no valid
    /// prefix (the data crate always makes prefix 1 valid).
    pub fn from_priorities<'a>(batch: impl IntoIterator<Item = &'a Priorities>, device: &Device) -> Self {
        let batch: Vec<&Priorities> = batch.into_iter().collect();
        assert!(!batch.is_empty(), "an empty batch has no loss");
        let candidates = batch[0].rho.len();
        let mut rho = Vec::with_capacity(batch.len() * candidates);
        let mut valid: Vec<bool> = Vec::with_capacity(batch.len() * candidates);
        for sample in &batch {
            assert_eq!(sample.rho.len(), candidates, "samples of one batch share the horizon");
            assert!(sample.valid.iter().skip(1).any(|&v| v), "a sample needs a valid prefix");
            rho.extend(sample.rho.iter().map(|&r| i64::from(r)));
            valid.extend(&sample.valid);
        }
        let scalar = |f: fn(&Priorities) -> f32| {
            Tensor::<1>::from_data(
                TensorData::new(batch.iter().map(|p| f(p)).collect(), [batch.len()]),
                device,
            )
        };
        let shape = [batch.len(), candidates];
        Self {
            rho: Tensor::from_data(TensorData::new(rho, shape), device),
            valid: Tensor::from_data(TensorData::new(valid, shape), device),
            y_stop: scalar(|p| if p.targets.y_stop { 1.0 } else { 0.0 }),
            w_rank: scalar(|p| p.targets.w_rank),
            w_stop: scalar(|p| p.targets.w_stop),
        }
    }
}

/// The objective and its two terms, each a one-element tensor.
#[derive(Clone, Debug)]
pub struct SelectorLoss {
    /// `L = L_rank + λ_stop L_stop`.
    pub total: Tensor<1>,
    /// `L_rank`.
    pub rank: Tensor<1>,
    /// `L_stop`.
    pub stop: Tensor<1>,
}

/// `BCE(x, y)` with logits, in log-sigmoid form.
fn binary_cross_entropy<const D: usize>(logits: Tensor<D>, targets: Tensor<D>) -> Tensor<D> {
    let positive = log_sigmoid(logits.clone()) * targets.clone();
    let negative = log_sigmoid(logits.neg()) * targets.neg().add_scalar(1.0);
    (positive + negative).neg()
}

/// Algorithm 3 on a batch of scores.
///
/// # Shapes
/// - `scores`: `[b, H + 1]`, `s_0` (STOP) first
/// - every output: `[1]`
pub fn selector_loss(scores: Tensor<2>, targets: &SelectorTargets, lambda_stop: f64) -> SelectorLoss {
    let [b, candidates] = scores.dims();
    assert_eq!(targets.rho.dims(), [b, candidates], "targets and scores differ in shape");
    let device = scores.device();
    let square = [b, candidates, candidates];

    // Pairs (i, j), i < j, both valid, with different priorities.
    let upper: Vec<bool> = (0..candidates).flat_map(|i| (0..candidates).map(move |j| i < j)).collect();
    let upper = Tensor::<2, Bool>::from_data(TensorData::new(upper, [candidates, candidates]), &device);
    let valid_i = targets.valid.clone().unsqueeze_dim::<3>(2).expand(square);
    let valid_j = targets.valid.clone().unsqueeze_dim::<3>(1).expand(square);
    // Priorities are small integers, exact as floats.
    let rho = targets.rho.clone().float();
    let rho_i = rho.clone().unsqueeze_dim::<3>(2).expand(square);
    let rho_j = rho.unsqueeze_dim::<3>(1).expand(square);
    let pairs = upper
        .unsqueeze::<3>()
        .expand(square)
        .bool_and(valid_i)
        .bool_and(valid_j)
        .bool_and(rho_i.clone().not_equal(rho_j.clone())); // [b, H+1, H+1]
    let y = rho_i.greater(rho_j).float();

    let s_i = scores.clone().unsqueeze_dim::<3>(2).expand(square);
    let s_j = scores.clone().unsqueeze_dim::<3>(1).expand(square);
    let not_pairs = pairs.clone().bool_not();
    let w_rank = targets.w_rank.clone().reshape([b, 1, 1]).expand(square);
    let pair_weight = w_rank.mask_fill(not_pairs.clone(), 0.0); // [b, H+1, H+1]
    let rank_terms = binary_cross_entropy(s_i - s_j, y).mask_fill(not_pairs, 0.0) * pair_weight.clone();
    let rank = rank_terms.sum() / pair_weight.sum().clamp_min(1.0);

    // u = s_0 − logsumexp over valid prefixes.
    let horizon = candidates - 1;
    let prefixes = scores.clone().narrow(1, 1, horizon); // [b, H]
    let invalid = targets.valid.clone().narrow(1, 1, horizon).bool_not();
    let masked = prefixes.mask_fill(invalid, f32::NEG_INFINITY);
    let peak = masked.clone().max_dim(1).detach(); // [b, 1]; constant shift, no gradient needed
    let logsumexp = (masked - peak.clone()).exp().sum_dim(1).log() + peak; // [b, 1]
    let u = scores.narrow(1, 0, 1) - logsumexp; // [b, 1]
    let stop_terms = binary_cross_entropy(u.reshape([b]), targets.y_stop.clone()) * targets.w_stop.clone();
    let stop = stop_terms.sum() / targets.w_stop.clone().sum().clamp_min(1.0);

    let total = rank.clone() + stop.clone() * lambda_stop;
    SelectorLoss { total, rank, stop }
}

/// The stop-head baseline's loss: `Σ_b w_stop_b · BCE(s_0_b, y_stop_b) / max(Σ_b w_stop_b, 1)`,
/// with `s_0` alone as the logit (no ranking term, no prefix scores). `rank` is zero.
///
/// # Shapes
/// - `scores`: `[b, H + 1]`, `s_0` first
/// - every output: `[1]`
pub fn stop_head_loss(scores: Tensor<2>, targets: &SelectorTargets) -> SelectorLoss {
    let [b, _] = scores.dims();
    let logit = scores.narrow(1, 0, 1).reshape([b]);
    let terms = binary_cross_entropy(logit.clone(), targets.y_stop.clone()) * targets.w_stop.clone();
    let stop = terms.sum() / targets.w_stop.clone().sum().clamp_min(1.0);
    let rank = logit.sum() * 0.0;
    SelectorLoss { total: stop.clone(), rank, stop }
}
