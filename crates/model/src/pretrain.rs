//! Action pretraining: the small stand-in for π0.5's VLA pretraining. The planner's
//! vision tower, projector and backbone read `[images at t; MLP_s(s_t); Embed(c_k)]`
//! as one bidirectional prefix and a head regresses the next actions of the
//! command's recorded chunk from the last command token.
//!
//! A planner trained from scratch on commands learns almost nothing about the images
//! (the instruction and the history nearly determine the next command); predicting
//! where the hand goes next for `c_k` needs the command's object and target found in
//! the frame. The planner and the selector then start from these weights, as the
//! paper's start from a pretrained VLA.
//!
//! Optionally a second head regresses the simulator state recorded beside the frame
//! (`observation.environment_state`: where every object is, how far each drawer is
//! open, what is held) from the same readout. It is an auxiliary target only, never an
//! input: it asks the tower to see what decides whether a subtask is complete, which
//! the next actions alone show only near the end of a segment.
//!
//! Shape legend: `b` batch, `c` cameras, `n` vision tokens per image, `L` command
//! tokens, `A` predicted actions, `d_a` action width, `d_s` state width, `d_e`
//! environment-state width, `d` backbone width.

use burn::config::Config;
use burn::module::Module;
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::backbone::BackboneInput;
use crate::context::Commands;
use crate::layers::{GeluMlp, GeluMlpConfig, prefix_lm_mask};
use crate::planner::{Planner, PlannerConfig};

/// Configuration of [`ActionPretrain`].
#[derive(Config, Debug, PartialEq)]
pub struct ActionPretrainConfig {
    /// The planner whose vision tower, projector and backbone are pretrained.
    pub planner: PlannerConfig,
    /// State width `d_s`.
    pub state_dim: usize,
    /// Action width `d_a`.
    pub action_dim: usize,
    /// Actions `A` predicted from each observation. Default: 10 (half a second at 20 Hz).
    #[config(default = 10)]
    pub actions: usize,
    /// Width `d_e` of the simulator state regressed as an auxiliary target. Default: 0 (no
    /// such head).
    #[config(default = 0)]
    pub environment_dim: usize,
}

/// The planner with a state encoder and an action head.
#[derive(Module, Debug)]
pub struct ActionPretrain {
    /// The planner being pretrained (its LM head is not used here).
    pub planner: Planner,
    /// `MLP_s`: `[d_s → d → d]`.
    pub state_mlp: GeluMlp,
    /// Action head: `[d → d → A·d_a]`.
    pub action_head: GeluMlp,
    /// Simulator-state head `[d → d → d_e]`, when the auxiliary target is on.
    pub environment_head: Option<GeluMlp>,
    /// Actions `A` per prediction.
    pub actions: usize,
}

/// What [`ActionPretrain::forward`] predicts.
#[derive(Debug)]
pub struct PretrainOutput {
    /// The next actions, `[b, A, d_a]`, in the normalised action space.
    pub actions: Tensor<3>,
    /// The simulator state, `[b, d_e]` normalised, when the model has that head.
    pub environment: Option<Tensor<2>>,
}

impl ActionPretrainConfig {
    /// Builds the module around `planner` (fresh or loaded) with fresh heads.
    pub fn init_with(&self, planner: Planner, device: &Device) -> ActionPretrain {
        let d = self.planner.backbone.hidden_size;
        ActionPretrain {
            planner,
            state_mlp: GeluMlpConfig::new(self.state_dim, d, d).init(device),
            action_head: GeluMlpConfig::new(d, d, self.actions * self.action_dim).init(device),
            environment_head: (self.environment_dim > 0)
                .then(|| GeluMlpConfig::new(d, d, self.environment_dim).init(device)),
            actions: self.actions,
        }
    }

    /// Builds the module with every weight fresh.
    pub fn init(&self, device: &Device) -> ActionPretrain {
        self.init_with(self.planner.init(device), device)
    }
}

impl ActionPretrain {
    /// Predicted actions (and simulator state) for each observation and command.
    ///
    /// # Shapes
    /// - `pixels`: `[b, c, 3, image, image]` in `[-1, 1]`
    /// - `state`: `[b, d_s]` normalised
    /// - `commands.ids`: `[b, L]`
    /// - output: actions `[b, A, d_a]`, environment `[b, d_e]`
    pub fn forward(&self, pixels: Tensor<5>, state: Tensor<2>, commands: &Commands) -> PretrainOutput {
        let device = pixels.device();
        let images = self.planner.image_embeddings(pixels); // [b, c·n, d]
        let [b, image_tokens, d] = images.dims();
        let longest = commands.ids.dims()[1];
        assert_eq!(commands.lengths.len(), b, "one command length per batch row");
        let backbone = &self.planner.language_model;
        let state = self.state_mlp.forward(state).unsqueeze_dim::<3>(1); // [b, 1, d]
        let command = backbone.embed(commands.ids.clone()); // [b, L, d]
        let x = Tensor::cat(vec![images, state, command], 1); // [b, c·n + 1 + L, d]
        let lengths: Vec<usize> = commands.lengths.iter().map(|len| image_tokens + 1 + len).collect();
        let blocked = prefix_lm_mask(&lengths, &lengths, image_tokens + 1 + longest, &device);
        let out = backbone.forward(BackboneInput::new(x).blocked(blocked)).last; // [b, seq, d]
        let last: Vec<i64> = lengths.iter().map(|&len| len as i64 - 1).collect();
        let last = Tensor::<1, Int>::from_data(TensorData::new(last, [b]), &device);
        let read = out.gather(1, last.reshape([b, 1, 1]).expand([b, 1, d])).reshape([b, d]);
        let action_dim = self.action_head.fc2.weight.dims()[1] / self.actions;
        let environment = self.environment_head.as_ref().map(|head| head.forward(read.clone()));
        let actions = self.action_head.forward(read).reshape([b, self.actions, action_dim]);
        PretrainOutput { actions, environment }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{device, random};

    fn config() -> ActionPretrainConfig {
        let preset = crate::ModelPreset::from_file(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/mini.toml"),
        )
        .unwrap();
        ActionPretrainConfig::new(preset.planner_config(), preset.state_dim, preset.action_dim)
            .with_actions(3)
    }

    #[test]
    fn predicts_actions_and_trains_the_vision_tower() {
        let device = device();
        let config = config();
        let model = config.init(&device);
        let size = config.planner.vision.image_size;
        let pixels = random([2, 2, 3, size, size], 1, &device);
        let state = random([2, config.state_dim], 2, &device);
        let commands = Commands::from_ids(&[vec![3, 4, 5], vec![6]], 0, &device);
        let out = model.forward(pixels, state, &commands);
        assert_eq!(out.actions.dims(), [2, 3, config.action_dim]);
        assert!(out.environment.is_none());
        let grads = out.actions.powi_scalar(2).sum().backward();
        let patch = &model.planner.vision_tower.embeddings.patch_embedding.weight;
        let grad = patch.grad(&grads).expect("the vision tower learns from the actions");
        assert!(grad.abs().sum().into_scalar::<f32>() > 0.0);
    }

    #[test]
    fn the_environment_head_trains_the_vision_tower_too() {
        let device = device();
        let config = config().with_environment_dim(5);
        let model = config.init(&device);
        let size = config.planner.vision.image_size;
        let pixels = random([2, 2, 3, size, size], 5, &device);
        let state = random([2, config.state_dim], 6, &device);
        let out = model.forward(pixels, state, &Commands::from_ids(&[vec![3], vec![4, 5]], 0, &device));
        let environment = out.environment.expect("the head is configured");
        assert_eq!(environment.dims(), [2, 5]);
        let grads = environment.powi_scalar(2).sum().backward();
        let patch = &model.planner.vision_tower.embeddings.patch_embedding.weight;
        assert!(patch.grad(&grads).expect("a gradient").abs().sum().into_scalar::<f32>() > 0.0);
    }

    #[test]
    fn padding_after_a_short_command_changes_nothing() {
        let device = device();
        let config = config();
        let model = config.init(&device);
        let size = config.planner.vision.image_size;
        let pixels = random([1, 2, 3, size, size], 3, &device);
        let state = random([1, config.state_dim], 4, &device);
        let alone =
            model.forward(pixels.clone(), state.clone(), &Commands::from_ids(&[vec![7, 8]], 0, &device));
        let padded = Commands::from_ids(&[vec![7, 8], vec![1, 2, 3, 4, 5]], 0, &device);
        let pair = model.forward(
            Tensor::cat(vec![pixels.clone(), pixels], 0),
            Tensor::cat(vec![state.clone(), state], 0),
            &padded,
        );
        crate::testing::assert_close(&alone.actions, &pair.actions.narrow(0, 0, 1), 1e-4);
    }
}
