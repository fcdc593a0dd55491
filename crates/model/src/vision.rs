//! SigLIP vision tower (ViT), following HF `SiglipVisionModel` without the pooling
//! head — the configuration PaliGemma and π0.5 use.
//!
//! Key traits: non-overlapping patch convolution, learned absolute position
//! embedding, pre-LN encoder layers with gelu-tanh MLPs, a final LayerNorm.
//! Field names mirror the HF module tree, so weights load with the prefix
//! remapping of [`crate::weights`].
//!
//! Shape legend: `b` batch, `c` cameras, `n` tokens per image (`g × g` grid),
//! `d_v` vision width.

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Embedding, EmbeddingConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

use crate::layers::{GeluMlp, GeluMlpConfig, merge_heads, scaled_dot_product, split_heads};

/// Configuration of the SigLIP vision tower. Defaults are So400m/14 at 224².
#[derive(Config, Debug, PartialEq)]
pub struct VisionConfig {
    /// Token width `d_v`. Default: 1152.
    #[config(default = 1152)]
    pub hidden_size: usize,
    /// MLP hidden width. Default: 4304.
    #[config(default = 4304)]
    pub intermediate_size: usize,
    /// Encoder layers. Default: 27.
    #[config(default = 27)]
    pub num_hidden_layers: usize,
    /// Attention heads. Default: 16.
    #[config(default = 16)]
    pub num_attention_heads: usize,
    /// Input channels. Default: 3.
    #[config(default = 3)]
    pub num_channels: usize,
    /// Square input resolution in pixels. Default: 224.
    #[config(default = 224)]
    pub image_size: usize,
    /// Square patch size in pixels. Default: 14.
    #[config(default = 14)]
    pub patch_size: usize,
    /// LayerNorm epsilon. Default: 1e-6.
    #[config(default = 1e-6)]
    pub layer_norm_eps: f64,
}

impl VisionConfig {
    /// Side of the token grid, `image_size / patch_size`.
    pub fn grid_side(&self) -> usize {
        self.image_size / self.patch_size
    }

    /// Tokens per image `n = g²`.
    pub fn tokens_per_image(&self) -> usize {
        self.grid_side() * self.grid_side()
    }

    /// Parameter count, computed from the configuration alone.
    pub fn num_params(&self) -> usize {
        let d = self.hidden_size;
        let patch = self.num_channels * self.patch_size * self.patch_size * d + d;
        let layer = 4 * (d * d + d)
            + 2 * (2 * d)
            + (d * self.intermediate_size + self.intermediate_size)
            + (self.intermediate_size * d + d);
        patch + self.tokens_per_image() * d + self.num_hidden_layers * layer + 2 * d
    }

    /// Builds the tower with burn's default initialisation (weights are loaded afterwards).
    pub fn init(&self, device: &Device) -> Vision {
        let d = self.hidden_size;
        let layers = (0..self.num_hidden_layers)
            .map(|_| EncoderLayer {
                layer_norm1: LayerNormConfig::new(d).with_epsilon(self.layer_norm_eps).init(device),
                self_attn: VisionAttention {
                    q_proj: LinearConfig::new(d, d).init(device),
                    k_proj: LinearConfig::new(d, d).init(device),
                    v_proj: LinearConfig::new(d, d).init(device),
                    out_proj: LinearConfig::new(d, d).init(device),
                    num_heads: self.num_attention_heads,
                },
                layer_norm2: LayerNormConfig::new(d).with_epsilon(self.layer_norm_eps).init(device),
                mlp: GeluMlpConfig::new(d, self.intermediate_size, d)
                    .with_tanh_approximation(true)
                    .init(device),
            })
            .collect();
        Vision {
            embeddings: VisionEmbeddings {
                patch_embedding: Conv2dConfig::new(
                    [self.num_channels, d],
                    [self.patch_size, self.patch_size],
                )
                .with_stride([self.patch_size, self.patch_size])
                .init(device),
                position_embedding: EmbeddingConfig::new(self.tokens_per_image(), d).init(device),
            },
            encoder: VisionEncoder { layers },
            post_layernorm: LayerNormConfig::new(d).with_epsilon(self.layer_norm_eps).init(device),
        }
    }
}

/// Patch and position embeddings.
#[derive(Module, Debug)]
pub struct VisionEmbeddings {
    /// `[d_v, channels, patch, patch]` with stride `patch`.
    pub patch_embedding: Conv2d,
    /// One learned vector per grid position, row-major.
    pub position_embedding: Embedding,
}

/// Multi-head self-attention with biases.
#[derive(Module, Debug)]
pub struct VisionAttention {
    /// Query projection.
    pub q_proj: Linear,
    /// Key projection.
    pub k_proj: Linear,
    /// Value projection.
    pub v_proj: Linear,
    /// Output projection.
    pub out_proj: Linear,
    /// Heads; the head width is `d_v / num_heads`.
    pub num_heads: usize,
}

impl VisionAttention {
    /// # Shapes
    /// - `x`: `[b, n, d_v]` → `[b, n, d_v]`
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let d = x.dims()[2];
        let head_dim = d / self.num_heads;
        let q = split_heads(self.q_proj.forward(x.clone()), self.num_heads); // [b, heads, n, head_dim]
        let k = split_heads(self.k_proj.forward(x.clone()), self.num_heads);
        let v = split_heads(self.v_proj.forward(x), self.num_heads);
        let out = scaled_dot_product(q, k, v, None, (head_dim as f64).powf(-0.5));
        self.out_proj.forward(merge_heads(out))
    }
}

/// Pre-LN transformer layer.
#[derive(Module, Debug)]
pub struct EncoderLayer {
    /// Norm before attention.
    pub layer_norm1: LayerNorm,
    /// Self-attention.
    pub self_attn: VisionAttention,
    /// Norm before the MLP.
    pub layer_norm2: LayerNorm,
    /// gelu-tanh MLP.
    pub mlp: GeluMlp,
}

/// The stack of encoder layers.
#[derive(Module, Debug)]
pub struct VisionEncoder {
    /// Layers in order.
    pub layers: Vec<EncoderLayer>,
}

/// The SigLIP vision tower.
#[derive(Module, Debug)]
pub struct Vision {
    /// Patch and position embeddings.
    pub embeddings: VisionEmbeddings,
    /// Encoder layers.
    pub encoder: VisionEncoder,
    /// Final LayerNorm, applied to every token.
    pub post_layernorm: LayerNorm,
}

impl Vision {
    /// Encodes images whose pixels are already scaled to `[-1, 1]`.
    ///
    /// # Shapes
    /// - `pixels`: `[b, channels, image, image]`
    /// - output: `[b, n, d_v]`, tokens in row-major grid order
    pub fn forward(&self, pixels: Tensor<4>) -> Tensor<3> {
        let patches = self.embeddings.patch_embedding.forward(pixels); // [b, d_v, g, g]
        let [b, d, g, _] = patches.dims();
        let tokens = patches.reshape([b, d, g * g]).swap_dims(1, 2); // [b, n, d_v]
        let positions = self.embeddings.position_embedding.weight.val().unsqueeze::<3>(); // [1, n, d_v]
        let mut x = tokens + positions;
        for layer in &self.encoder.layers {
            x = x.clone() + layer.self_attn.forward(layer.layer_norm1.forward(x));
            x = x.clone() + layer.mlp.forward(layer.layer_norm2.forward(x));
        }
        self.post_layernorm.forward(x)
    }

    /// Encodes every camera of a batch.
    ///
    /// # Shapes
    /// - `pixels`: `[b, c, channels, image, image]`
    /// - output: `[b, c, n, d_v]`
    pub fn forward_cameras(&self, pixels: Tensor<5>) -> Tensor<4> {
        let [b, c, ch, h, w] = pixels.dims();
        let tokens = self.forward(pixels.reshape([b * c, ch, h, w])); // [b·c, n, d_v]
        let [_, n, d] = tokens.dims();
        tokens.reshape([b, c, n, d])
    }
}
