//! A policy bundle at run time, for one observation at a time: the planner's next command
//! and anchor source at a subtask's onset, and the selector's scores `s_0..s_H` of a
//! proposed chunk at each re-observation. Everything that runs a policy goes through it
//! (the closed loop, `bench rollout`, the policy server), with the bundle's normaliser and
//! the transform the training batcher uses.

use std::path::{Path, PathBuf};

use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use sparkvla_data::loader::CameraImage;
use sparkvla_data::stats::QuantileNormalizer;

use crate::bundle::{PolicyBundle, PolicyManifest};
use crate::context::Commands;
use crate::error::ModelError;
use crate::planner::Planner;
use crate::preset::ModelPreset;
use crate::selector::{AnchorCache, Selector, SelectorInput};
use crate::tokenizer::CommandTokenizer;
use crate::transform;

/// A loaded policy bundle, ready to plan and score.
pub struct PolicyRuntime {
    dir: PathBuf,
    manifest: PolicyManifest,
    selector: Selector,
    planner: Planner,
    tokenizer: CommandTokenizer,
    preset: ModelPreset,
    state_norm: QuantileNormalizer,
    action_norm: QuantileNormalizer,
    device: Device,
}

impl std::fmt::Debug for PolicyRuntime {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PolicyRuntime").field("dir", &self.dir).field("step", &self.manifest.step).finish()
    }
}

impl PolicyRuntime {
    /// Loads the bundle in `dir` on `device`.
    pub fn load(dir: &Path, device: &Device) -> Result<Self, ModelError> {
        let bundle = PolicyBundle::load(dir, device)?;
        Ok(Self {
            dir: bundle.dir,
            state_norm: bundle.stats.state(),
            action_norm: bundle.stats.actions(),
            manifest: bundle.manifest,
            selector: bundle.selector,
            planner: bundle.planner,
            tokenizer: bundle.tokenizer,
            preset: bundle.preset,
            device: device.clone(),
        })
    }

    /// The bundle's folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Its `policy.json`.
    pub fn manifest(&self) -> &PolicyManifest {
        &self.manifest
    }

    /// The chunk horizon `H`.
    pub fn horizon(&self) -> usize {
        self.preset.horizon
    }

    /// Side of the square images the model takes.
    pub fn image_size(&self) -> usize {
        self.preset.vision.image_size
    }

    /// The planner's command for the next subtask, greedily, and its anchor source `α̂`
    /// (`[1, d]`). `images` are the bundle's cameras in order; `state` is raw (the bundle
    /// normalises it).
    pub fn plan(
        &self,
        images: &[CameraImage],
        state: &[f32],
        instruction: &str,
        history: &[String],
    ) -> Result<(String, Tensor<2>), ModelError> {
        let prompt = self.prompt(state, instruction, history)?;
        let ids = Tensor::<2, Int>::from_data(
            TensorData::new(prompt.iter().map(|&t| i64::from(t)).collect::<Vec<_>>(), [1, prompt.len()]),
            &self.device,
        );
        let generation = self.planner.generate(
            self.pixels(images)?,
            ids,
            self.tokenizer.eos,
            self.preset.planner.max_command_tokens,
        );
        let command = self.tokenizer.decode(&generation.tokens)?;
        Ok((command, generation.penultimate))
    }

    /// The anchor source of a given command (an oracle's): the planner's penultimate state
    /// at the command's `<eos>`, teacher-forced.
    pub fn anchor_source(
        &self,
        images: &[CameraImage],
        state: &[f32],
        instruction: &str,
        history: &[String],
        command: &str,
    ) -> Result<Tensor<2>, ModelError> {
        let prompt = self.prompt(state, instruction, history)?;
        let command = self.tokenizer.command(command)?;
        Ok(self.planner.anchor_sources(self.pixels(images)?, &[prompt], &[command], self.tokenizer.pad))
    }

    /// Starts the next subtask of an episode from its anchor source: the fused anchor `α_k`
    /// (`[1, d]`) of the subtasks so far, which every decision of the subtask reuses.
    pub fn begin_subtask(&self, anchors: &mut AnchorCache, source: Tensor<2>) -> Tensor<2> {
        anchors.begin_subtask(&self.selector, source)
    }

    /// Scores `s_0 … s_H` of one decision on the raw chunk `chunk` (`H × action_dim` values,
    /// row-major); a non-finite score is an error.
    pub fn scores(
        &self,
        images: &[CameraImage],
        state: &[f32],
        command: &str,
        anchor: Tensor<2>,
        chunk: &[f32],
    ) -> Result<Vec<f32>, ModelError> {
        let (horizon, action_dim) = (self.preset.horizon, self.preset.action_dim);
        if chunk.len() != horizon * action_dim {
            return Err(ModelError::Input {
                field: "chunk".into(),
                message: format!(
                    "needs {horizon} × {action_dim} values (model.horizon × model.action_dim), not {}",
                    chunk.len()
                ),
            });
        }
        let mut actions = chunk.to_vec();
        self.action_norm.normalize(&mut actions);
        let state = self.normalised_state(state)?;
        let command = self.tokenizer.command(command)?;
        let output = self.selector.forward(SelectorInput {
            images: self.pixels(images)?,
            state: Tensor::from_data(TensorData::new(state, [1, self.preset.state_dim]), &self.device),
            commands: Commands::from_ids(&[command], self.tokenizer.pad, &self.device),
            anchor,
            actions: Tensor::from_data(TensorData::new(actions, [1, horizon, action_dim]), &self.device),
            valid: Tensor::<2, Bool>::from_data(
                TensorData::new(vec![true; horizon + 1], [1, horizon + 1]),
                &self.device,
            ),
            environment: None,
        });
        let scores = output.scores.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 scores");
        match scores.iter().find(|s| !s.is_finite()) {
            Some(bad) => Err(ModelError::Input {
                field: "scores".into(),
                message: format!("hold a non-finite value ({bad}): the inputs or the weights are broken"),
            }),
            None => Ok(scores),
        }
    }

    fn pixels(&self, images: &[CameraImage]) -> Result<Tensor<5>, ModelError> {
        transform::pixels(&[images], self.preset.cameras, self.preset.vision.image_size, &self.device)
    }

    fn normalised_state(&self, state: &[f32]) -> Result<Vec<f32>, ModelError> {
        if state.len() != self.preset.state_dim {
            return Err(ModelError::Input {
                field: "model.state_dim".into(),
                message: format!("is {}, the state has {} values", self.preset.state_dim, state.len()),
            });
        }
        let mut state = state.to_vec();
        self.state_norm.normalize(&mut state);
        Ok(state)
    }

    fn prompt(&self, state: &[f32], instruction: &str, history: &[String]) -> Result<Vec<u32>, ModelError> {
        let state = self.normalised_state(state)?;
        self.tokenizer.prompt(instruction, history, &state, self.preset.planner.state_bins)
    }
}
