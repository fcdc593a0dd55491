//! Gemma's RMSNorm: `x / rms(x) · (1 + w)`, with `w` stored as an offset from one.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::Initializer;
use burn::tensor::{Device, Tensor};

/// Configuration of [`GemmaRmsNorm`].
#[derive(Config, Debug)]
pub struct GemmaRmsNormConfig {
    /// Width of the normalised axis.
    pub d_model: usize,
    /// Added to the mean square before the square root. Default: 1e-6 (Gemma).
    #[config(default = 1e-6)]
    pub epsilon: f64,
}

/// Root-mean-square normalisation whose learned scale is `1 + weight`, so a zero
/// weight (Gemma's initialisation and the checkpoints' convention) is the identity.
#[derive(Module, Debug)]
pub struct GemmaRmsNorm {
    /// Scale offset `[d_model]`; the applied scale is `1 + weight`.
    pub weight: Param<Tensor<1>>,
    /// See [`GemmaRmsNormConfig::epsilon`].
    pub epsilon: f64,
}

impl GemmaRmsNormConfig {
    /// Builds the norm with a zero offset (identity scale).
    pub fn init(&self, device: &Device) -> GemmaRmsNorm {
        GemmaRmsNorm { weight: Initializer::Zeros.init([self.d_model], device), epsilon: self.epsilon }
    }
}

impl GemmaRmsNorm {
    /// # Shapes
    /// - `x`: `[..., d_model]`
    /// - output: `[..., d_model]`
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let mean_square = x.clone().square().mean_dim(D - 1);
        let normalised = x * (mean_square + self.epsilon).sqrt().recip();
        let scale = self.weight.val().add_scalar(1.0);
        normalised * scale.unsqueeze()
    }
}
