//! The trained models in the loop: the planner that writes each subtask command and the
//! selector that scores `[STOP, prefix 1..H]` for the executor's chunk.

use crate::error::{EvalError, Result};
use crate::sim::{ACTION_DIM, Observation, STATE_DIM};
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use sparkvla_data::loader::CameraImage;
use sparkvla_data::stats::{NORM_STATS, NormStats, QuantileNormalizer};
use sparkvla_model::context::Commands;
use sparkvla_model::planner::Planner;
use sparkvla_model::preset::ModelPreset;
use sparkvla_model::selector::{Selector, SelectorInput};
use sparkvla_model::tokenizer::CommandTokenizer;
use sparkvla_model::weights::load_trainable;
use sparkvla_train::checkpoint;
use sparkvla_train::config::{Phase, RunConfig, SelectorObjective};
use sparkvla_train::phases::{PlannerSource, selector_structure};
use sparkvla_train::trainer::CONFIG;
use std::path::{Path, PathBuf};

/// A selector checkpoint with its planner, tokenizer and the normalisation of the data it
/// was trained on.
pub struct TrainedModels {
    /// The checkpoint directory.
    pub checkpoint: PathBuf,
    /// Its training step.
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
        f.debug_struct("TrainedModels")
            .field("checkpoint", &self.checkpoint)
            .field("step", &self.step)
            .finish()
    }
}

impl TrainedModels {
    /// Loads the selector checkpoint (or a run / phase directory's newest) on `device`.
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let (dir, state) = checkpoint::resolve_state(path, Phase::Selector)?;
        let run = checkpoint::run_dir_of(&dir)?;
        let config = RunConfig::load(&run.join(CONFIG), &[])?;
        let planner_dir = state.planner_weights.clone().ok_or_else(|| {
            EvalError::Invalid(format!("{}: trainer.json names no planner (planner_weights)", dir.display()))
        })?;
        if config.train.selector.privileged {
            return Err(EvalError::Invalid(format!(
                "{}: a privileged probe (train.selector.privileged) reads the simulator state; it bounds the features offline and is not a policy",
                dir.display()
            )));
        }
        let source = PlannerSource::resolve(&planner_dir)?;
        let preset = config.model.clone();
        if preset.state_dim != STATE_DIM || preset.action_dim != ACTION_DIM || preset.cameras != 2 {
            return Err(EvalError::Invalid(format!(
                "{}: the model takes {} state, {} action dims and {} cameras; the suite has {STATE_DIM}, {ACTION_DIM} and 2",
                dir.display(),
                preset.state_dim,
                preset.action_dim,
                preset.cameras
            )));
        }
        // The normaliser the run trained with: its whole training mix's statistics.
        let stats = NormStats::read(&run.join(NORM_STATS))?;
        let (state_norm, action_norm) = (stats.state(), stats.actions());
        let planner = source.load(&preset, device)?;
        let mut selector = selector_structure(&config, &planner, device);
        load_trainable(&mut selector, &dir.join(checkpoint::WEIGHTS))?;
        Ok(Self {
            checkpoint: dir,
            step: state.step,
            objective: config.train.selector.objective,
            selector,
            planner,
            tokenizer: source.tokenizer,
            preset,
            state_norm,
            action_norm,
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
            .zip(crate::collect::CAMERA_KEYS)
            .map(|(rgb, key)| CameraImage {
                camera: key.to_string(),
                height: observation.image_size,
                width: observation.image_size,
                rgb: rgb.clone(),
            })
            .collect();
        Ok(sparkvla_train::batch::pixels(
            &[&images],
            self.preset.cameras,
            self.preset.vision.image_size,
            &self.device,
        )?)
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

    /// The fused anchor `α_k` of the subtasks so far, from their anchor sources in order.
    pub fn anchor(&self, sources: &[Tensor<2>]) -> Tensor<2> {
        let pool = Tensor::cat(sources.to_vec(), 0).unsqueeze_dim::<3>(0); // [1, k, d]
        self.selector.anchor(pool, &[sources.len()])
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
