//! The trained models in the loop: the planner that writes each subtask command and the
//! selector that scores `[STOP, prefix 1..H]` for the executor's chunk.

use crate::collect::CAMERA_KEYS;
use crate::error::{EvalError, Result};
use crate::sim::{ACTION_DIM, Observation, STATE_DIM};
use burn::tensor::{Device, Tensor};
use sparkvla_data::loader::CameraImage;
use sparkvla_model::bundle::POLICY_JSON;
use sparkvla_model::runtime::PolicyRuntime;
use sparkvla_model::selector::{AnchorCache, SelectorObjective};
use std::path::{Path, PathBuf};

/// A policy bundle's models in the suite: the planner that writes each subtask command and
/// the selector that scores the executor's chunk, fed from the simulator's observations.
pub struct TrainedModels {
    /// The bundle's folder.
    pub policy: PathBuf,
    /// The training step of the checkpoint it was made from.
    pub step: u64,
    /// What its scores were trained for.
    pub objective: SelectorObjective,
    runtime: PolicyRuntime,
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
        let runtime = PolicyRuntime::load(policy, device)?;
        let manifest = runtime.manifest();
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
        Ok(Self { policy: policy.to_owned(), step: manifest.step, objective: manifest.objective, runtime })
    }

    /// The chunk horizon `H`.
    pub fn horizon(&self) -> usize {
        self.runtime.horizon()
    }

    /// Image side the model takes.
    pub fn image_size(&self) -> u32 {
        self.runtime.image_size() as u32
    }

    /// The planner's command for the next subtask and its anchor source `α̂` (`[1, d]`).
    pub fn plan(
        &self,
        observation: &Observation,
        instruction: &str,
        history: &[String],
    ) -> Result<(String, Tensor<2>)> {
        Ok(self.runtime.plan(&images(observation), &observation.state, instruction, history)?)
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
        Ok(self.runtime.anchor_source(
            &images(observation),
            &observation.state,
            instruction,
            history,
            command,
        )?)
    }

    /// Starts the next subtask of an episode from its anchor source: the fused anchor `α_k`
    /// (`[1, d]`) of the subtasks so far, which every decision of the subtask reuses.
    pub fn begin_subtask(&self, anchors: &mut AnchorCache, source: Tensor<2>) -> Tensor<2> {
        self.runtime.begin_subtask(anchors, source)
    }

    /// Scores `s_0 … s_H` of one decision.
    pub fn scores(
        &self,
        observation: &Observation,
        command: &str,
        anchor: Tensor<2>,
        chunk: &[[f32; ACTION_DIM]],
    ) -> Result<Vec<f32>> {
        let actions: Vec<f32> = chunk.iter().flatten().copied().collect();
        Ok(self.runtime.scores(&images(observation), &observation.state, command, anchor, &actions)?)
    }
}

/// The suite's two camera images as the bundle's cameras.
fn images(observation: &Observation) -> Vec<CameraImage> {
    observation
        .images
        .iter()
        .zip(CAMERA_KEYS)
        .map(|(rgb, key)| CameraImage {
            camera: key.to_string(),
            height: observation.image_size,
            width: observation.image_size,
            rgb: rgb.clone(),
        })
        .collect()
}
