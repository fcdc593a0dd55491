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
use burn::module::{Lora, Module, ParamGroup};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::backbone::{
    Backbone, BackboneConfig, BackboneInput, BackboneOutput, Generation, GenerationOptions,
};
use crate::layers::{GeluMlp, GeluMlpConfig, prefix_lm_mask};
use crate::selector::LoraConfig;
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

    /// Teacher-forced logits of each command after its prompt, for planner training.
    /// Row `i` is laid out as `[images; prompts[i]; commands[i]; padding]`, so prompts
    /// and commands of any lengths batch together and positions stay contiguous, as
    /// in generation.
    ///
    /// # Shapes
    /// - `pixels`: `[b, c, 3, image, image]`; `prompts`, `commands`: `b` id lists
    /// - output: `[b, L, vocab]` with `L` the longest command; entry `[i, j]` predicts
    ///   `commands[i][j]` (entries past a command's end are padding)
    pub fn command_logits(
        &self,
        pixels: Tensor<5>,
        prompts: &[Vec<u32>],
        commands: &[Vec<u32>],
        pad: u32,
    ) -> Tensor<3> {
        self.command_logits_and_readout(pixels, prompts, commands, pad).0
    }

    /// [`Planner::command_logits`], and the last layer's state at each prompt's last
    /// token: the state that predicts the command's first word, with the images and the
    /// prompt in view and no command token yet. An auxiliary head on it asks the scene
    /// the command depends on to be read where the command is decided.
    ///
    /// # Shapes
    /// - `pixels`: `[b, c, 3, image, image]`; `prompts`, `commands`: `b` id lists
    /// - output: logits `[b, L, vocab]` as [`Planner::command_logits`], readout `[b, d]`
    pub fn command_logits_and_readout(
        &self,
        pixels: Tensor<5>,
        prompts: &[Vec<u32>],
        commands: &[Vec<u32>],
        pad: u32,
    ) -> (Tensor<3>, Tensor<2>) {
        let (out, layout) = self.teacher_forced(pixels, prompts, commands, pad, false);
        let b = prompts.len();
        let longest_command = commands.iter().map(Vec::len).max().unwrap_or(1);
        let d = self.language_model.width();
        let mut targets = Vec::with_capacity(b * longest_command);
        for (prompt, command) in prompts.iter().zip(commands) {
            // The token before command[j] predicts it; padding entries repeat the last one.
            let first = layout.image_tokens + prompt.len() - 1;
            targets.extend((0..longest_command).map(|j| (first + j.min(command.len() - 1)) as i64));
        }
        let targets =
            Tensor::<2, Int>::from_data(TensorData::new(targets, [b, longest_command]), &layout.device);
        let predicting = out.last.gather(1, targets.unsqueeze_dim::<3>(2).expand([b, longest_command, d])); // [b, L, d]
        let readout = predicting.clone().narrow(1, 0, 1).reshape([b, d]);
        (self.language_model.logits(predicting), readout)
    }

    /// Teacher-forced raw anchor sources: the penultimate-layer state at each command's
    /// last token (its `<eos>`), with the prompt and the whole command in view — what
    /// [`Planner::generate`] returns as [`Generation::penultimate`] once it has
    /// generated that command. The selector phase computes its anchors this way from
    /// the annotated commands.
    ///
    /// # Shapes
    /// - `pixels`: `[b, c, 3, image, image]`; `prompts`, `commands`: `b` id lists
    /// - output: `[b, d]`
    pub fn anchor_sources(
        &self,
        pixels: Tensor<5>,
        prompts: &[Vec<u32>],
        commands: &[Vec<u32>],
        pad: u32,
    ) -> Tensor<2> {
        assert!(self.language_model.layers.len() >= 2, "the penultimate layer needs at least two layers");
        let (out, layout) = self.teacher_forced(pixels, prompts, commands, pad, true);
        let b = prompts.len();
        let d = self.language_model.width();
        let last: Vec<i64> = prompts
            .iter()
            .zip(commands)
            .map(|(p, c)| (layout.image_tokens + p.len() + c.len() - 1) as i64)
            .collect();
        let last = Tensor::<2, Int>::from_data(TensorData::new(last, [b, 1]), &layout.device);
        let penultimate = out.hidden_states[self.language_model.layers.len() - 1].clone(); // [b, s, d]
        penultimate.gather(1, last.unsqueeze_dim::<3>(2).expand([b, 1, d])).reshape([b, d])
    }

    /// One prefix-LM pass over `[images; prompt; command; padding]` rows.
    fn teacher_forced(
        &self,
        pixels: Tensor<5>,
        prompts: &[Vec<u32>],
        commands: &[Vec<u32>],
        pad: u32,
        keep_hidden_states: bool,
    ) -> (BackboneOutput, Layout) {
        let b = prompts.len();
        assert_eq!(commands.len(), b, "one command per prompt");
        assert!(
            prompts.iter().chain(commands).all(|ids| !ids.is_empty()),
            "prompts and commands need a token"
        );
        let device = pixels.device();
        let images = self.image_embeddings(pixels); // [b, c·n, d]
        let image_tokens = images.dims()[1];
        let text_len = prompts.iter().zip(commands).map(|(p, c)| p.len() + c.len()).max().unwrap_or(1);
        let mut ids = Vec::with_capacity(b * text_len);
        for (prompt, command) in prompts.iter().zip(commands) {
            let row: Vec<i64> = prompt.iter().chain(command).map(|&t| i64::from(t)).collect();
            ids.extend(row.iter().copied().chain(std::iter::repeat_n(i64::from(pad), text_len - row.len())));
        }
        let ids = Tensor::<2, Int>::from_data(TensorData::new(ids, [b, text_len]), &device);
        let x = Tensor::cat(vec![images, self.language_model.embed(ids)], 1); // [b, c·n + T, d]
        let prefixes: Vec<usize> = prompts.iter().map(|p| image_tokens + p.len()).collect();
        let lengths: Vec<usize> =
            prompts.iter().zip(commands).map(|(p, c)| image_tokens + p.len() + c.len()).collect();
        let blocked = prefix_lm_mask(&prefixes, &lengths, image_tokens + text_len, &device);
        let mut input = BackboneInput::new(x).first_position(FIRST_POSITION).blocked(blocked);
        if keep_hidden_states {
            input = input.keep_hidden_states();
        }
        let out = self.language_model.forward(input);
        (out, Layout { image_tokens, device })
    }

    /// Planner-phase LoRA: adapters on q/k/v/o and gate/up/down of every decoder
    /// layer; the vision tower, projector, embedding and norms are frozen.
    pub fn with_lora(self, lora: &LoraConfig) -> Self {
        let projections =
            ParamGroup::from_regex(r"\.(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)\.weight$")
                .expect("static pattern");
        let mut language_model = self.language_model;
        language_model.layers =
            language_model.layers.apply_lora(Lora::new(lora.rank, lora.alpha).set_param_group(projections));
        language_model.embed_tokens = language_model.embed_tokens.no_grad();
        language_model.norm = language_model.norm.no_grad();
        Self {
            vision_tower: self.vision_tower.no_grad(),
            multi_modal_projector: self.multi_modal_projector.no_grad(),
            language_model,
        }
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

/// Where the text of a teacher-forced row starts, and the device it ran on.
struct Layout {
    image_tokens: usize,
    device: Device,
}

/// Configuration of [`PlannerWithEnvironmentHead`].
#[derive(Config, Debug, PartialEq)]
pub struct PlannerWithEnvironmentHeadConfig {
    /// The planner.
    pub planner: PlannerConfig,
    /// Width `d_e` of the simulator state the head regresses. Default: 0 (no head; the
    /// planner alone).
    #[config(default = 0)]
    pub environment_dim: usize,
}

/// The planner as its training phase holds it: with an optional head that regresses the
/// simulator state at the segment's onset from [`Planner::command_logits_and_readout`]'s
/// readout. The head is a training target's reader; the loop and the selector use the
/// planner alone.
#[derive(Module, Debug)]
pub struct PlannerWithEnvironmentHead {
    /// The planner being trained.
    pub planner: Planner,
    /// `[d → d → d_e]`, when the auxiliary target is on.
    pub environment_head: Option<GeluMlp>,
}

impl PlannerWithEnvironmentHeadConfig {
    /// Wraps `planner` (fresh or loaded) with a fresh head.
    pub fn init_with(&self, planner: Planner, device: &Device) -> PlannerWithEnvironmentHead {
        let d = self.planner.backbone.hidden_size;
        PlannerWithEnvironmentHead {
            planner,
            environment_head: (self.environment_dim > 0)
                .then(|| GeluMlpConfig::new(d, d, self.environment_dim).init(device)),
        }
    }
}

impl PlannerWithEnvironmentHead {
    /// Teacher-forced command logits and, with the head, the predicted onset state.
    ///
    /// # Shapes
    /// - `pixels`: `[b, c, 3, image, image]`; `prompts`, `commands`: `b` id lists
    /// - output: logits `[b, L, vocab]`, environment `[b, d_e]` normalised
    pub fn forward(
        &self,
        pixels: Tensor<5>,
        prompts: &[Vec<u32>],
        commands: &[Vec<u32>],
        pad: u32,
    ) -> (Tensor<3>, Option<Tensor<2>>) {
        match &self.environment_head {
            Some(head) => {
                let (logits, readout) =
                    self.planner.command_logits_and_readout(pixels, prompts, commands, pad);
                (logits, Some(head.forward(readout)))
            }
            None => (self.planner.command_logits(pixels, prompts, commands, pad), None),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, device, random};

    fn config() -> PlannerConfig {
        crate::ModelPreset::from_file(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/mini.toml"),
        )
        .unwrap()
        .planner_config()
    }

    #[test]
    fn the_readout_is_the_state_that_predicts_the_first_command_token() {
        let device = device();
        let config = config();
        let planner = config.init(&device);
        let side = config.vision.image_size;
        let pixels = random([2, 2, 3, side, side], 3, &device);
        let prompts = vec![vec![3, 4, 5], vec![6, 7]];
        let commands = vec![vec![8, 9], vec![10, 11, 12]];
        let (logits, readout) = planner.command_logits_and_readout(pixels.clone(), &prompts, &commands, 0);
        assert_eq!(readout.dims(), [2, config.backbone.hidden_size]);
        let first = planner.language_model.logits(readout.unsqueeze_dim::<3>(1)); // [2, 1, vocab]
        let expected = logits.clone().narrow(1, 0, 1);
        assert_close(&first, &expected, 1e-5);
        let alone = planner.command_logits(pixels, &prompts, &commands, 0);
        assert_close(&alone, &logits, 1e-5);
    }

    #[test]
    fn the_environment_head_trains_the_vision_tower() {
        let device = device();
        let config = config();
        let side = config.vision.image_size;
        let model = PlannerWithEnvironmentHeadConfig::new(config.clone())
            .with_environment_dim(5)
            .init_with(config.init(&device), &device);
        let pixels = random([2, 2, 3, side, side], 4, &device);
        let (_, environment) = model.forward(pixels, &[vec![3, 4], vec![5]], &[vec![6], vec![7, 8]], 0);
        let environment = environment.expect("the head is configured");
        assert_eq!(environment.dims(), [2, 5]);
        let grads = environment.powi_scalar(2).sum().backward();
        let patch = model.planner.vision_tower.embeddings.patch_embedding.weight.grad(&grads);
        assert!(patch.is_some_and(|g| g.abs().sum().into_scalar::<f32>() > 0.0));
    }
}
