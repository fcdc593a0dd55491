//! Subtask planner: a PaliGemma-style VLM (SigLIP → linear projector → Gemma with a
//! tied LM head) that greedily generates the next subtask command `c_k` from
//! `[images; instruction; command history; state]`, and hands back the
//! penultimate-layer state of the last generated token — the raw anchor source.
//!
//! The prompt (images and text) is one bidirectional prefix and generated tokens
//! attend causally, as PaliGemma's prefix-LM. Rotary positions count from 1, as
//! PaliGemma does. Generation runs one observation at a time (closed-loop use).
//!
//! Shape legend: `b` batch, `c` cameras, `n` tokens per image, `d_v` vision
//! width, `d` backbone width, `s` prompt tokens.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Int, Tensor};

use crate::backbone::{Backbone, BackboneConfig, BackboneInput, Generation, GenerationOptions};
use crate::layers::prefix_lm_mask;
use crate::vision::{Vision, VisionConfig};

/// PaliGemma numbers rotary positions from 1 (`cache_position + 1`).
pub const FIRST_POSITION: usize = 1;

/// Configuration of [`Planner`].
#[derive(Config, Debug, PartialEq)]
pub struct PlannerConfig {
    /// SigLIP tower.
    pub vision: VisionConfig,
    /// Gemma backbone.
    pub backbone: BackboneConfig,
    /// Most tokens generated for one command. Default: 32.
    #[config(default = 32)]
    pub max_command_tokens: usize,
    /// Bins per state dimension in the prompt. Default: 256 (π0.5).
    #[config(default = 256)]
    pub state_bins: usize,
}

impl PlannerConfig {
    /// Builds the planner with fresh weights.
    pub fn init(&self, device: &Device) -> Planner {
        Planner {
            vision_tower: self.vision.init(device),
            multi_modal_projector: Projector {
                linear: LinearConfig::new(self.vision.hidden_size, self.backbone.hidden_size).init(device),
            },
            language_model: self.backbone.init(device),
        }
    }
}

/// Vision-to-text projection.
#[derive(Module, Debug)]
pub struct Projector {
    /// `[d_v → d]` with bias.
    pub linear: Linear,
}

/// The planner VLM.
#[derive(Module, Debug)]
pub struct Planner {
    /// SigLIP tower.
    pub vision_tower: Vision,
    /// Projector to the backbone width.
    pub multi_modal_projector: Projector,
    /// Gemma decoder; its embedding is also the LM head.
    pub language_model: Backbone,
}

impl Planner {
    /// Image tokens in the backbone's input space.
    ///
    /// # Shapes
    /// - `pixels`: `[b, c, 3, image, image]` in `[-1, 1]`
    /// - output: `[b, c·n, d]`
    pub fn image_embeddings(&self, pixels: Tensor<5>) -> Tensor<3> {
        let tokens = self.vision_tower.forward_cameras(pixels); // [b, c, n, d_v]
        let [b, c, n, d_v] = tokens.dims();
        // PaliGemma divides the projected features by √d and the decoder multiplies every
        // input by √d; only text embeddings keep the factor, so the two cancel here.
        self.multi_modal_projector.linear.forward(tokens.reshape([b, c * n, d_v]))
    }

    /// Prompt embeddings `[images; text]`.
    ///
    /// # Shapes
    /// - `pixels`: `[b, c, 3, image, image]`; `prompt`: `[b, s]` → `[b, c·n + s, d]`
    pub fn prompt_embeddings(&self, pixels: Tensor<5>, prompt: Tensor<2, Int>) -> Tensor<3> {
        Tensor::cat(vec![self.image_embeddings(pixels), self.language_model.embed(prompt)], 1)
    }

    /// Teacher-forced logits of `command` after the prompt, for planner training.
    /// Commands are right-padded; `command_lengths` counts real tokens.
    ///
    /// # Shapes
    /// - `pixels`: `[b, c, 3, image, image]`; `prompt`: `[b, s]`; `command`: `[b, L]`
    /// - output: `[b, L, vocab]`, row `j` predicting `command[j]` (from the token before it)
    pub fn command_logits(
        &self,
        pixels: Tensor<5>,
        prompt: Tensor<2, Int>,
        command: Tensor<2, Int>,
        command_lengths: &[usize],
    ) -> Tensor<3> {
        let prefix = self.prompt_embeddings(pixels, prompt);
        let [b, p, _] = prefix.dims();
        let l = command.dims()[1];
        let x = Tensor::cat(vec![prefix, self.language_model.embed(command)], 1); // [b, p + L, d]
        let prefixes = vec![p; b];
        let lengths: Vec<usize> = command_lengths.iter().map(|len| p + len).collect();
        let blocked = prefix_lm_mask(&prefixes, &lengths, p + l, &x.device());
        let out = self
            .language_model
            .forward(BackboneInput::new(x).first_position(FIRST_POSITION).blocked(blocked));
        // Position p - 1 (the prompt's last token) predicts the first command token.
        self.language_model.logits(out.last.narrow(1, p - 1, l))
    }

    /// Greedy generation of the next command with a KV cache, one observation; the
    /// prompt is a bidirectional prefix and positions count from 1, as PaliGemma.
    ///
    /// # Shapes
    /// - `pixels`: `[1, c, 3, image, image]`; `prompt`: `[1, s]`
    pub fn generate(
        &self,
        pixels: Tensor<5>,
        prompt: Tensor<2, Int>,
        eos: u32,
        max_tokens: usize,
    ) -> Generation {
        let options = GenerationOptions {
            first_position: FIRST_POSITION,
            bidirectional_prompt: true,
            eos: Some(eos),
            max_tokens,
        };
        self.language_model.generate_greedy(self.prompt_embeddings(pixels, prompt), &options)
    }
}
