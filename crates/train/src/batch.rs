//! From loaded decision samples to the tensors of one step: camera images, states,
//! chunks, validity, command ids and planner prompts.

use burn::tensor::{Bool, Device, Tensor, TensorData};
use sparkvla_data::loader::{CameraImage, DecisionSample};
use sparkvla_model::tokenizer::CommandTokenizer;
use sparkvla_model::transform::{self, matrix};

use crate::error::{Result, TrainError};

/// Camera images as the vision tower takes them (the runtime's transform).
///
/// # Shapes
/// - `rows`: `b` rows of `c` images, each `[size, size, 3]` → `[b, c, 3, size, size]`
pub fn pixels(rows: &[&[CameraImage]], cameras: usize, size: usize, device: &Device) -> Result<Tensor<5>> {
    Ok(transform::pixels(rows, cameras, size, device)?)
}

/// The selector tensors of a batch besides images and anchors.
#[derive(Debug)]
pub struct DecisionTensors {
    /// `[b, d_s]`.
    pub state: Tensor<2>,
    /// `[b, H, d_a]`.
    pub actions: Tensor<3>,
    /// `v_0 … v_H`: `[b, H + 1]`.
    pub valid: Tensor<2, Bool>,
    /// Ids of each sample's command, `<eos>` last.
    pub commands: Vec<Vec<u32>>,
}

/// Builds [`DecisionTensors`]; `horizon`, `state_dim`, `action_dim` are the model's.
pub fn decision_tensors(
    samples: &[DecisionSample],
    tokenizer: &CommandTokenizer,
    (horizon, state_dim, action_dim): (usize, usize, usize),
    device: &Device,
) -> Result<DecisionTensors> {
    let b = samples.len();
    let mut valid: Vec<bool> = Vec::with_capacity(b * (horizon + 1));
    let mut commands = Vec::with_capacity(b);
    for sample in samples {
        if sample.state.len() != state_dim || sample.chunk.len() != horizon * action_dim {
            return Err(TrainError::config(
                "model.state_dim / model.action_dim",
                format!(
                    "the model takes states of {state_dim} and chunks of {horizon}×{action_dim}; {} has {} and {}",
                    sample.sample.sample_id,
                    sample.state.len(),
                    sample.chunk.len()
                ),
            ));
        }
        valid.extend(&sample.labels.valid);
        commands.push(tokenizer.command(&sample.command)?);
    }
    let states: Vec<&[f32]> = samples.iter().map(|s| s.state.as_slice()).collect();
    let chunks: Vec<&[f32]> = samples.iter().map(|s| s.chunk.as_slice()).collect();
    Ok(DecisionTensors {
        state: matrix(&states, state_dim, device),
        actions: matrix(&chunks, horizon * action_dim, device).reshape([b, horizon, action_dim]),
        valid: Tensor::from_data(TensorData::new(valid, [b, horizon + 1]), device),
        commands,
    })
}

/// The normalised simulator state of every sample at `t`, `[b, d_e]`, for the auxiliary
/// pretraining target and the privileged probe.
pub fn environment(samples: &[DecisionSample], environment_dim: usize, device: &Device) -> Result<Tensor<2>> {
    environment_rows(samples, |s| s.environment.as_slice(), environment_dim, device)
}

/// The normalised simulator state at every sample's segment onset, `[b, d_e]`, for the
/// planner phase's auxiliary target.
pub fn onset_environment(
    samples: &[DecisionSample],
    environment_dim: usize,
    device: &Device,
) -> Result<Tensor<2>> {
    environment_rows(samples, |s| s.onset.environment.as_slice(), environment_dim, device)
}

fn environment_rows(
    samples: &[DecisionSample],
    row: impl Fn(&DecisionSample) -> &[f32],
    environment_dim: usize,
    device: &Device,
) -> Result<Tensor<2>> {
    if let Some(sample) = samples.iter().find(|&s| row(s).len() != environment_dim) {
        return Err(TrainError::config(
            "model.environment_dim",
            format!(
                "is {environment_dim}, {} has {} values of `observation.environment_state` \
                 (its dataset records none, or the run's norm_stats.json has no entry for it)",
                sample.sample.sample_id,
                row(sample).len()
            ),
        ));
    }
    let rows: Vec<&[f32]> = samples.iter().map(&row).collect();
    Ok(matrix(&rows, environment_dim, device))
}

/// The planner's prompt for the subtask a sample belongs to, at its onset frame:
/// instruction, the commands so far, and the onset state.
pub fn onset_prompt(
    sample: &DecisionSample,
    tokenizer: &CommandTokenizer,
    state_bins: usize,
) -> Result<Vec<u32>> {
    Ok(tokenizer.prompt(&sample.instruction, &sample.history, &sample.onset.state, state_bins)?)
}
