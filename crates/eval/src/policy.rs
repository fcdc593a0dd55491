//! The trained models in the loop: the planner that writes each subtask command and the
//! selector that scores `[STOP, prefix 1..H]` for the executor's chunk.

use crate::collect::CAMERA_KEYS;
use crate::error::{EvalError, Result};
use crate::sim::{ACTION_DIM, Observation, STATE_DIM};
use burn::tensor::{Device, Tensor};
use sparkvla_data::loader::CameraImage;
use sparkvla_model::bundle::{POLICY_JSON, PolicyManifest};
use sparkvla_model::runtime::PolicyRuntime;
use sparkvla_model::selector::{AnchorCache, SelectorObjective};
use sparkvla_serve::PolicyClient;
use std::path::Path;

/// A policy's models in the suite: the planner that writes each subtask command and the
/// selector that scores the executor's chunk, fed from the simulator's observations — a
/// bundle loaded in process, or a `sparkvla serve` reached over its websocket.
pub struct TrainedModels {
    /// Where the policy comes from: the bundle's folder, or the server's URL.
    pub source: String,
    /// The training step of the checkpoint it was made from.
    pub step: u64,
    /// What its scores were trained for.
    pub objective: SelectorObjective,
    horizon: usize,
    image_size: usize,
    backend: Backend,
}

enum Backend {
    Local(PolicyRuntime),
    /// The server keeps the anchors; the loop keeps the STOP window, as in process.
    Remote(PolicyClient),
}

impl std::fmt::Debug for TrainedModels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrainedModels").field("source", &self.source).field("step", &self.step).finish()
    }
}

impl TrainedModels {
    /// Loads the policy bundle in `policy` on `device`, refusing one that does not fit the
    /// suite's robot and cameras.
    pub fn load(policy: &Path, device: &Device) -> Result<Self> {
        let runtime = PolicyRuntime::load(policy, device)?;
        let source = policy.join(POLICY_JSON).display().to_string();
        Self::new(policy.display().to_string(), runtime.manifest().clone(), Backend::Local(runtime), &source)
    }

    /// Connects to a policy server at `url` (`ws://host:port`).
    pub fn connect(url: &str) -> Result<Self> {
        let client = PolicyClient::connect(url)?;
        Self::new(url.to_owned(), client.manifest().clone(), Backend::Remote(client), url)
    }

    fn new(source: String, manifest: PolicyManifest, backend: Backend, named: &str) -> Result<Self> {
        let suite_cameras: Vec<String> = CAMERA_KEYS.iter().map(|k| k.to_string()).collect();
        if manifest.state_dim != STATE_DIM
            || manifest.action_dim != ACTION_DIM
            || manifest.cameras != suite_cameras
        {
            return Err(EvalError::Invalid(format!(
                "{named}: the policy takes {} state and {} action dims and the cameras {:?}; the suite has {STATE_DIM}, {ACTION_DIM} and {:?}",
                manifest.state_dim, manifest.action_dim, manifest.cameras, suite_cameras
            )));
        }
        Ok(Self {
            source,
            step: manifest.step,
            objective: manifest.objective,
            horizon: manifest.horizon,
            image_size: manifest.image_size,
            backend,
        })
    }

    /// The chunk horizon `H`.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// Image side the model takes.
    pub fn image_size(&self) -> u32 {
        self.image_size as u32
    }

    /// Starts an episode (a server forgets the last one's commands and anchors).
    pub fn start_episode(&self) -> Result<()> {
        match &self.backend {
            Backend::Local(_) => Ok(()),
            Backend::Remote(client) => Ok(client.start_episode()?),
        }
    }

    /// Starts the next subtask at its onset observation: the planner's command, or `command`
    /// as given (the oracle's), and the fused anchor `α_k` (`[1, d]`) of the subtasks so far
    /// that every decision of the subtask reuses (kept by the server when remote: `None`).
    pub fn begin_subtask(
        &self,
        anchors: &mut AnchorCache,
        observation: &Observation,
        instruction: &str,
        history: &[String],
        command: Option<&str>,
    ) -> Result<(String, Option<Tensor<2>>)> {
        let images = images(observation);
        let state = &observation.state;
        match &self.backend {
            Backend::Local(runtime) => {
                let (command, source) = match command {
                    Some(command) => (
                        command.to_owned(),
                        runtime.anchor_source(&images, state, instruction, history, command)?,
                    ),
                    None => runtime.plan(&images, state, instruction, history)?,
                };
                Ok((command, Some(runtime.begin_subtask(anchors, source))))
            }
            // The server's session keeps the same history: the commands it planned or was given.
            Backend::Remote(client) => Ok((client.plan(&images, state, instruction, command)?, None)),
        }
    }

    /// Scores `s_0 … s_H` of one decision, with the subtask's anchor where in process.
    pub fn scores(
        &self,
        observation: &Observation,
        command: &str,
        anchor: Option<&Tensor<2>>,
        chunk: &[[f32; ACTION_DIM]],
    ) -> Result<Vec<f32>> {
        let actions: Vec<f32> = chunk.iter().flatten().copied().collect();
        let images = images(observation);
        match (&self.backend, anchor) {
            (Backend::Local(runtime), Some(anchor)) => {
                Ok(runtime.scores(&images, &observation.state, command, anchor.clone(), &actions)?)
            }
            (Backend::Local(_), None) => {
                Err(EvalError::Invalid("a decision before its subtask began".into()))
            }
            (Backend::Remote(client), _) => Ok(client.scores(&images, &observation.state, &actions)?),
        }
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
