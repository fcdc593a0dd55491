//! Rotary position embedding in the "rotate half" layout HF Gemma uses: the
//! head dimension is split into two halves that rotate as (x₁, x₂) pairs.

use burn::tensor::{Device, Tensor, TensorData};

/// Frequencies of one attention head's rotary embedding.
#[derive(Clone, Debug)]
pub struct Rope {
    inverse_frequencies: Vec<f32>,
}

impl Rope {
    /// `inv_freq[i] = theta^(-2i / head_dim)` for `i < head_dim / 2`.
    pub fn new(head_dim: usize, theta: f64) -> Self {
        assert!(head_dim % 2 == 0, "rotary embedding needs an even head_dim, got {head_dim}");
        let inverse_frequencies =
            (0..head_dim / 2).map(|i| (1.0 / theta.powf(2.0 * i as f64 / head_dim as f64)) as f32).collect();
        Self { inverse_frequencies }
    }

    /// Cosine and sine tables for positions `start..start + len`.
    ///
    /// # Shapes
    /// - both outputs: `[1, 1, len, head_dim]`
    pub fn tables(&self, start: usize, len: usize, device: &Device) -> (Tensor<4>, Tensor<4>) {
        let half = self.inverse_frequencies.len();
        let head_dim = 2 * half;
        let mut cos = Vec::with_capacity(len * head_dim);
        let mut sin = Vec::with_capacity(len * head_dim);
        for position in start..start + len {
            // Angles are formed in f32 like the reference, so long sequences round the same way.
            let angles: Vec<f32> = self.inverse_frequencies.iter().map(|f| position as f32 * f).collect();
            for _ in 0..2 {
                cos.extend(angles.iter().map(|a| a.cos()));
                sin.extend(angles.iter().map(|a| a.sin()));
            }
        }
        let shape = [1, 1, len, head_dim];
        (
            Tensor::from_data(TensorData::new(cos, shape), device),
            Tensor::from_data(TensorData::new(sin, shape), device),
        )
    }

    /// Rotates queries or keys.
    ///
    /// # Shapes
    /// - `x`: `[batch, heads, seq, head_dim]`
    /// - `cos`, `sin`: `[1, 1, seq, head_dim]` from [`Rope::tables`]
    /// - output: `[batch, heads, seq, head_dim]`
    pub fn apply(x: Tensor<4>, cos: &Tensor<4>, sin: &Tensor<4>) -> Tensor<4> {
        let half = x.dims()[3] / 2;
        let first = x.clone().narrow(3, 0, half);
        let second = x.clone().narrow(3, half, half);
        let rotated = Tensor::cat(vec![second.neg(), first], 3);
        x * cos.clone() + rotated * sin.clone()
    }
}
