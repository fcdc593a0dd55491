//! Feed-forward blocks: Gemma's gated GeGLU and the plain two-layer GELU MLP of
//! SigLIP and the selector heads. The pretrained blocks use the tanh approximation
//! of GELU, as their checkpoints were trained with it; the selector's own heads,
//! trained from scratch, use the exact (erf) GELU, which burn runs as one fused
//! op with its own backward. The tanh form is written with one sigmoid:
//! `½(1 + tanh z) = σ(2z)`, so `gelu_tanh(x) = x·σ(2√(2/π)(x + 0.044715x³))`. That is
//! the same function in fewer element-wise passes than the textbook form, and a
//! single sigmoid node instead of a power and a tanh under autodiff.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::{gelu, sigmoid};
use burn::tensor::{Device, Tensor};

/// `2√(2/π)`.
const TWO_SQRT_2_OVER_PI: f64 = 2.0 * core::f64::consts::FRAC_2_SQRT_PI * core::f64::consts::FRAC_1_SQRT_2;

/// GELU, tanh approximation (PyTorch's `gelu(approximate="tanh")`).
///
/// # Shapes
/// - `x`: any → same
pub fn gelu_tanh<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let cube = x.clone() * x.clone() * x.clone();
    let inner = (cube * 0.044715 + x.clone()) * TWO_SQRT_2_OVER_PI;
    x * sigmoid(inner)
}

/// Configuration of [`GeGlu`].
#[derive(Config, Debug)]
pub struct GeGluConfig {
    /// Model width.
    pub d_model: usize,
    /// Hidden width of the gate and up projections.
    pub d_hidden: usize,
}

/// `down(gelu_tanh(gate(x)) · up(x))`, without biases (Gemma's MLP).
#[derive(Module, Debug)]
pub struct GeGlu {
    /// `[d_model → d_hidden]`
    pub gate_proj: Linear,
    /// `[d_model → d_hidden]`
    pub up_proj: Linear,
    /// `[d_hidden → d_model]`
    pub down_proj: Linear,
}

impl GeGluConfig {
    /// Builds the block with burn's default initialisation.
    pub fn init(&self, device: &Device) -> GeGlu {
        let linear = |i, o| LinearConfig::new(i, o).with_bias(false).init(device);
        GeGlu {
            gate_proj: linear(self.d_model, self.d_hidden),
            up_proj: linear(self.d_model, self.d_hidden),
            down_proj: linear(self.d_hidden, self.d_model),
        }
    }
}

impl GeGlu {
    /// # Shapes
    /// - `x`: `[batch, seq, d_model]`
    /// - output: `[batch, seq, d_model]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let gate = gelu_tanh(self.gate_proj.forward(x.clone()));
        self.down_proj.forward(gate * self.up_proj.forward(x))
    }
}

/// Configuration of [`GeluMlp`].
#[derive(Config, Debug)]
pub struct GeluMlpConfig {
    /// Input width.
    pub d_input: usize,
    /// Hidden width.
    pub d_hidden: usize,
    /// Output width.
    pub d_output: usize,
    /// Use the tanh approximation of GELU (pretrained SigLIP); otherwise the exact
    /// erf form. Default: false.
    #[config(default = false)]
    pub tanh_approximation: bool,
}

/// `fc2(gelu_tanh(fc1(x)))` with biases (SigLIP's MLP; also the selector's small MLPs).
#[derive(Module, Debug)]
pub struct GeluMlp {
    /// `[d_input → d_hidden]`
    pub fc1: Linear,
    /// `[d_hidden → d_output]`
    pub fc2: Linear,
    /// See [`GeluMlpConfig::tanh_approximation`].
    pub tanh_approximation: bool,
}

impl GeluMlpConfig {
    /// Builds the MLP with burn's default initialisation.
    pub fn init(&self, device: &Device) -> GeluMlp {
        GeluMlp {
            fc1: LinearConfig::new(self.d_input, self.d_hidden).init(device),
            fc2: LinearConfig::new(self.d_hidden, self.d_output).init(device),
            tanh_approximation: self.tanh_approximation,
        }
    }
}

impl GeluMlp {
    /// # Shapes
    /// - `x`: `[..., d_input]`
    /// - output: `[..., d_output]`
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let hidden = self.fc1.forward(x);
        let hidden = if self.tanh_approximation { gelu_tanh(hidden) } else { gelu(hidden) };
        self.fc2.forward(hidden)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, device, random};

    #[test]
    fn sigmoid_form_equals_the_tanh_form() {
        let device = device();
        let x = random([4, 64], 3, &device) * 6.0;
        assert_close(&gelu_tanh(x.clone()), &burn::tensor::activation::gelu_approximate(x), 1e-5);
    }
}
