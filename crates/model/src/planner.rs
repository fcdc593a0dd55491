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
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::backbone::{Backbone, BackboneConfig, BackboneInput, KvCache};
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

/// A generated command.
#[derive(Clone, Debug)]
pub struct Generation {
    /// Generated token ids, ending with the end-of-sequence id unless the length cap hit.
    pub tokens: Vec<u32>,
    /// Penultimate-layer state (the input of the last layer) at the last generated
    /// token, with the prompt and the whole command in view: `[1, d]`.
    pub anchor_source: Tensor<2>,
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

    /// Greedy generation with a KV cache, one observation.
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
        let embeds = self.prompt_embeddings(pixels, prompt);
        self.generate_from(embeds, eos, max_tokens)
    }

    /// Greedy generation after already-embedded prompt `[1, p, d]`.
    pub fn generate_from(&self, prompt: Tensor<3>, eos: u32, max_tokens: usize) -> Generation {
        assert_eq!(prompt.dims()[0], 1, "generation runs one observation at a time");
        assert!(max_tokens > 0, "at least one token must be generated");
        let device = prompt.device();
        let penultimate = self.language_model.layers.len() - 1;
        let mut cache = KvCache::default();
        let mut position = FIRST_POSITION;
        let p = prompt.dims()[1];
        let out = self.language_model.forward_cached(prompt, position, None, &mut cache);
        position += p;
        let mut logits = self.language_model.logits(out.last.narrow(1, p - 1, 1)); // [1, 1, vocab]
        let mut tokens = Vec::new();
        loop {
            let next = argmax_last(&logits);
            tokens.push(next);
            // Feed the token even when it ends the command: its state, seeing the whole
            // command, is the anchor source.
            let ids = Tensor::<2, Int>::from_data(TensorData::new(vec![next as i64], [1, 1]), &device);
            let out = self.language_model.forward_cached(
                self.language_model.embed(ids),
                position,
                None,
                &mut cache,
            );
            position += 1;
            if next == eos || tokens.len() == max_tokens {
                let anchor_source =
                    out.hidden_states[penultimate].clone().reshape([1, self.language_model.width()]);
                return Generation { tokens, anchor_source };
            }
            logits = self.language_model.logits(out.last);
        }
    }
}

fn argmax_last(logits: &Tensor<3>) -> u32 {
    let values = logits.to_data().convert::<f32>().try_to_vec::<f32>().expect("f32 logits");
    let mut best = 0;
    for (i, &v) in values.iter().enumerate() {
        if v > values[best] {
            best = i;
        }
    }
    best as u32
}
