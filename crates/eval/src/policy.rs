//! The trained models in the loop: the planner that writes each subtask command and the
//! selector that scores `[STOP, prefix 1..H]` for the executor's chunk.

use crate::collect::CAMERA_KEYS;
use crate::error::{EvalError, Result};
use crate::sim::{ACTION_DIM, Observation, STATE_DIM};
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use sparkvla_data::loader::CameraImage;
use sparkvla_data::stats::QuantileNormalizer;
use sparkvla_model::bundle::{POLICY_JSON, PolicyBundle};
use sparkvla_model::context::Commands;
use sparkvla_model::planner::Planner;
use sparkvla_model::preset::ModelPreset;
use sparkvla_model::selector::{AnchorCache, Selector, SelectorInput, SelectorObjective};
use sparkvla_model::tokenizer::CommandTokenizer;
use sparkvla_model::transform;
use std::path::{Path, PathBuf};

/// A policy bundle's models on a device: the planner that writes each subtask command and
/// the selector that scores the executor's chunk, with the tokenizer and the normaliser of
/// the data they were trained on.
pub struct TrainedModels {
    /// The bundle's folder.
    pub policy: PathBuf,
    /// The training step of the checkpoint it was made from.
    pub step: u64,
    /// What its scores were trained for.
    pub objective: SelectorObjective,
    selector: Selector,
    planner: Planner,
    tokenizer: CommandTokenizer,
    preset: ModelPreset,
    state_norm: QuantileNormalizer,
    action_norm: QuantileNormalizer,
    device: Device,
}

impl std::fmt::Debug for TrainedModels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrainedModels").field("policy", &self.policy).field("step", &self.step).finish()
    }
}

impl TrainedModels {
    /// Loads the policy bundle in `policy` on `device`, refusing one that does not fit the
    /// suite's robot and cameras.
    pub fn load(policy: &Path, device: &Device) -> Result<Self> {
        let bundle = PolicyBundle::load(policy, device)?;
        let manifest = &bundle.manifest;
        let suite_cameras: Vec<String> = CAMERA_KEYS.iter().map(|k| k.to_string()).collect();
        if manifest.state_dim != STATE_DIM
            || manifest.action_dim != ACTION_DIM
            || manifest.cameras != suite_cameras
        {
            return Err(EvalError::Invalid(format!(
                "{}: the policy takes {} state and {} action dims and the cameras {:?}; the suite has {STATE_DIM}, {ACTION_DIM} and {:?}",
                policy.join(POLICY_JSON).display(),
                manifest.state_dim,
                manifest.action_dim,
                manifest.cameras,
                suite_cameras
            )));
        }
        Ok(Self {
            policy: policy.to_owned(),
            step: manifest.step,
            objective: manifest.objective,
            state_norm: bundle.stats.state(),
            action_norm: bundle.stats.actions(),
            selector: bundle.selector,
            planner: bundle.planner,
            tokenizer: bundle.tokenizer,
            preset: bundle.preset,
            device: device.clone(),
        })
    }

    /// The chunk horizon `H`.
    pub fn horizon(&self) -> usize {
        self.preset.horizon
    }

    /// Image side the model takes.
    pub fn image_size(&self) -> u32 {
        self.preset.vision.image_size as u32
    }

    fn pixels(&self, observation: &Observation) -> Result<Tensor<5>> {
        let images: Vec<CameraImage> = observation
            .images
            .iter()
            .zip(CAMERA_KEYS)
            .map(|(rgb, key)| CameraImage {
                camera: key.to_string(),
                height: observation.image_size,
                width: observation.image_size,
                rgb: rgb.clone(),
            })
            .collect();
        Ok(transform::pixels(&[&images], self.preset.cameras, self.preset.vision.image_size, &self.device)?)
    }

    fn normalised_state(&self, observation: &Observation) -> Vec<f32> {
        let mut state = observation.state.to_vec();
        self.state_norm.normalize(&mut state);
        state
    }

    fn prompt(&self, observation: &Observation, instruction: &str, history: &[String]) -> Result<Vec<u32>> {
        let state = self.normalised_state(observation);
        Ok(self.tokenizer.prompt(instruction, history, &state, self.preset.planner.state_bins)?)
    }

    /// The planner's command for the next subtask and its anchor source `α̂` (`[1, d]`).
    pub fn plan(
        &self,
        observation: &Observation,
        instruction: &str,
        history: &[String],
    ) -> Result<(String, Tensor<2>)> {
        let prompt = self.prompt(observation, instruction, history)?;
        let ids = Tensor::<2, Int>::from_data(
            TensorData::new(prompt.iter().map(|&t| i64::from(t)).collect::<Vec<_>>(), [1, prompt.len()]),
            &self.device,
        );
        let generation = self.planner.generate(
            self.pixels(observation)?,
            ids,
            self.tokenizer.eos,
            self.preset.planner.max_command_tokens,
        );
        let command = self.tokenizer.decode(&generation.tokens)?;
        Ok((command, generation.penultimate))
    }

    /// The anchor source of a given command (the oracle planner's): the planner's
    /// penultimate state at the command's `<eos>`, teacher-forced.
    pub fn anchor_source(
        &self,
        observation: &Observation,
        instruction: &str,
        history: &[String],
        command: &str,
    ) -> Result<Tensor<2>> {
        let prompt = self.prompt(observation, instruction, history)?;
        let command = self.tokenizer.command(command)?;
        Ok(self.planner.anchor_sources(self.pixels(observation)?, &[prompt], &[command], self.tokenizer.pad))
    }

    /// Starts the next subtask of an episode from its anchor source: the fused anchor `α_k`
    /// (`[1, d]`) of the subtasks so far, which every decision of the subtask reuses.
    pub fn begin_subtask(&self, anchors: &mut AnchorCache, source: Tensor<2>) -> Tensor<2> {
        anchors.begin_subtask(&self.selector, source)
    }

    /// Scores `s_0 … s_H` of one decision.
    pub fn scores(
        &self,
        observation: &Observation,
        command: &str,
        anchor: Tensor<2>,
        chunk: &[[f32; ACTION_DIM]],
    ) -> Result<Vec<f32>> {
        let horizon = self.preset.horizon;
        if chunk.len() != horizon {
            return Err(EvalError::Invalid(format!(
                "a chunk of {} actions for a selector of H = {horizon}",
                chunk.len()
            )));
        }
        let mut actions: Vec<f32> = chunk.iter().flatten().copied().collect();
        self.action_norm.normalize(&mut actions);
        let state = self.normalised_state(observation);
        let command = self.tokenizer.command(command)?;
        let output = self.selector.forward(SelectorInput {
            images: self.pixels(observation)?,
            state: Tensor::from_data(TensorData::new(state, [1, STATE_DIM]), &self.device),
            commands: Commands::from_ids(&[command], self.tokenizer.pad, &self.device),
            anchor,
            actions: Tensor::from_data(TensorData::new(actions, [1, horizon, ACTION_DIM]), &self.device),
            valid: Tensor::<2, Bool>::from_data(
                TensorData::new(vec![true; horizon + 1], [1, horizon + 1]),
                &self.device,
            ),
            environment: None,
        });
        Ok(output.scores.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 scores"))
    }
}
