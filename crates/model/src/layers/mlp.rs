//! Feed-forward blocks: Gemma's gated GeGLU and the plain two-layer GELU MLP of
//! SigLIP and the selector heads. Both use the tanh approximation of GELU, as
//! the reference checkpoints were trained with it.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::gelu_approximate;
use burn::tensor::{Device, Tensor};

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
        let gate = gelu_approximate(self.gate_proj.forward(x.clone()));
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
}

/// `fc2(gelu_tanh(fc1(x)))` with biases (SigLIP's MLP; also the selector's small MLPs).
#[derive(Module, Debug)]
pub struct GeluMlp {
    /// `[d_input → d_hidden]`
    pub fc1: Linear,
    /// `[d_hidden → d_output]`
    pub fc2: Linear,
}

impl GeluMlpConfig {
    /// Builds the MLP with burn's default initialisation.
    pub fn init(&self, device: &Device) -> GeluMlp {
        GeluMlp {
            fc1: LinearConfig::new(self.d_input, self.d_hidden).init(device),
            fc2: LinearConfig::new(self.d_hidden, self.d_output).init(device),
        }
    }
}

impl GeluMlp {
    /// # Shapes
    /// - `x`: `[..., d_input]`
    /// - output: `[..., d_output]`
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        self.fc2.forward(gelu_approximate(self.fc1.forward(x)))
    }
}
