//! One connection's episode: the commands so far, the anchor history, and the STOP
//! confirmation window, as the closed loop keeps them.

use burn::tensor::Tensor;
use rmpv::Value;
use sparkvla_data::loader::CameraImage;
use sparkvla_model::ModelError;
use sparkvla_model::runtime::PolicyRuntime;
use sparkvla_model::selector::{AnchorCache, Decision, DecisionRule, SelectorObjective, logit};

use crate::protocol::{Frame, RequestError, float_array, map};

/// The key of a state array in a request (LeRobot's feature name).
pub const STATE: &str = "observation.state";
/// The key of the executor's proposed chunk `[H, action_dim]`.
pub const CHUNK: &str = "chunk";
/// The key of the task instruction (`prompt` is read too, openpi's name).
pub const INSTRUCTION: &str = "instruction";
/// The key of an explicit command history (optional; the session keeps its own).
pub const HISTORY: &str = "history";
/// The key of a given command in a plan request (an oracle's; optional): the server takes it
/// instead of planning and keeps its anchor. Also the command in replies.
pub const COMMAND: &str = "command";
/// The key naming the request (`plan`, `decide` or `score`; inferred from the keys without it).
pub const REQUEST: &str = "request";
/// openpi's control key (`episode_start`, `episode_end`).
pub const CONTROL: &str = "__ctrl__";

/// How a session turns scores into what the robot does, as `configs/eval.toml` sets the loop.
#[derive(Clone, Debug, PartialEq)]
pub struct DecisionSettings {
    /// How the unified selector's scores decide.
    pub rule: DecisionRule,
    /// The STOP probability at which the rule (and a stop head) stops.
    pub threshold: f32,
    /// The longest prefix the unified selector runs; the fixed prefix of a stop-head policy.
    pub max_prefix: usize,
    /// Consecutive STOPs that end a subtask.
    pub confirmations: usize,
    /// Control steps between an unconfirmed STOP and the next decision.
    pub unconfirmed_actions: usize,
    /// Whether those steps hold the hand still (otherwise they run the chunk's first actions).
    pub hold_while_unconfirmed: bool,
}

/// What can go wrong answering a request.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// The request is malformed (answered with a text frame; the session goes on).
    #[error(transparent)]
    Request(#[from] RequestError),
    /// The model refused the inputs.
    #[error(transparent)]
    Model(#[from] ModelError),
}

/// One connection's state.
#[derive(Debug, Default)]
pub struct Session {
    anchors: AnchorCache,
    history: Vec<String>,
    current: Option<(String, Tensor<2>)>,
    stops: usize,
}

impl Session {
    /// Answers one request frame.
    pub fn answer(
        &mut self,
        frame: &Frame,
        runtime: &PolicyRuntime,
        settings: &DecisionSettings,
    ) -> Result<Value, SessionError> {
        if frame.get(CONTROL).is_some() {
            return match frame.text(CONTROL)?.as_str() {
                "episode_start" | "episode_end" | "reset" => {
                    *self = Self::default();
                    Ok(map(vec![("ok", Value::Boolean(true))]))
                }
                _ => Err(RequestError::new(CONTROL, "expected episode_start, episode_end or reset").into()),
            };
        }
        let kind = match frame.get(REQUEST) {
            Some(_) => frame.text(REQUEST)?,
            None if frame.get(CHUNK).is_some() => "decide".into(),
            None if frame.get(INSTRUCTION).is_some() || frame.get("prompt").is_some() => "plan".into(),
            None => {
                return Err(RequestError::new(
                    REQUEST,
                    "missing, and the frame has neither `chunk` (decide) nor `instruction` (plan)",
                )
                .into());
            }
        };
        match kind.as_str() {
            "plan" => self.plan(frame, runtime),
            "decide" => self.decide(frame, runtime, settings),
            "score" => {
                let scores = self.scores(frame, runtime)?.1;
                Ok(map(vec![("scores", float_array(&scores, &[scores.len()]))]))
            }
            other => {
                Err(RequestError::new(REQUEST, format!("unknown request {other:?} (plan, decide or score)"))
                    .into())
            }
        }
    }

    /// At a subtask's onset: the next command and its anchor, kept for the decisions.
    fn plan(&mut self, frame: &Frame, runtime: &PolicyRuntime) -> Result<Value, SessionError> {
        let images = images(frame, runtime)?;
        let state = state(frame, runtime)?;
        let instruction = match frame.get(INSTRUCTION) {
            Some(_) => frame.text(INSTRUCTION)?,
            None => frame.text("prompt").map_err(|_| RequestError::new(INSTRUCTION, "missing"))?,
        };
        if let Some(history) = frame.texts(HISTORY)? {
            // An explicit history restarts the episode's memory from it.
            self.history = history;
            self.anchors = AnchorCache::default();
        }
        let (command, source) = match frame.get(COMMAND) {
            Some(_) => {
                let command = frame.text(COMMAND)?;
                let source = runtime.anchor_source(&images, &state, &instruction, &self.history, &command)?;
                (command, source)
            }
            None => runtime.plan(&images, &state, &instruction, &self.history)?,
        };
        let anchor = runtime.begin_subtask(&mut self.anchors, source);
        self.history.push(command.clone());
        self.current = Some((command.clone(), anchor));
        self.stops = 0;
        Ok(map(vec![
            ("command", Value::from(command.as_str())),
            ("subtask", Value::from(self.history.len() as u64)),
        ]))
    }

    /// At a re-observation: STOP, a prefix of the chunk, or a wait while a STOP awaits its
    /// confirmation.
    fn decide(
        &mut self,
        frame: &Frame,
        runtime: &PolicyRuntime,
        settings: &DecisionSettings,
    ) -> Result<Value, SessionError> {
        let (command, scores) = self.scores(frame, runtime)?;
        let horizon = runtime.horizon();
        let decision = match runtime.manifest().objective {
            SelectorObjective::Unified => {
                settings.rule.decide_limited(&scores, settings.threshold, settings.max_prefix)
            }
            SelectorObjective::StopHead if scores[0] >= logit(settings.threshold) => Decision::Stop,
            SelectorObjective::StopHead => Decision::Prefix(settings.max_prefix.min(horizon)),
        };
        let (stop, prefix, hold) = match decision {
            Decision::Stop => {
                self.stops += 1;
                if self.stops >= settings.confirmations {
                    self.current = None;
                    self.stops = 0;
                    (true, 0, 0)
                } else if settings.hold_while_unconfirmed {
                    (false, 0, settings.unconfirmed_actions)
                } else {
                    (false, settings.unconfirmed_actions.min(horizon), 0)
                }
            }
            Decision::Prefix(n) => {
                self.stops = 0;
                (false, n, 0)
            }
        };
        Ok(map(vec![
            ("stop", Value::Boolean(stop)),
            ("prefix", Value::from(prefix as u64)),
            ("hold", Value::from(hold as u64)),
            ("scores", float_array(&scores, &[scores.len()])),
            ("command", Value::from(command.as_str())),
        ]))
    }

    /// The current subtask's command and the selector's scores of the frame's chunk.
    fn scores(&self, frame: &Frame, runtime: &PolicyRuntime) -> Result<(String, Vec<f32>), SessionError> {
        let Some((command, anchor)) = self.current.clone() else {
            return Err(RequestError::new(
                REQUEST,
                "a decision before any plan: send a plan request at the subtask's onset",
            )
            .into());
        };
        let images = images(frame, runtime)?;
        let state = state(frame, runtime)?;
        let (horizon, action_dim) = (runtime.horizon(), runtime.manifest().action_dim);
        let chunk = frame.array(CHUNK)?;
        if chunk.shape != [horizon, action_dim] {
            return Err(RequestError::new(
                CHUNK,
                format!("shape {:?}, expected [{horizon}, {action_dim}]", chunk.shape),
            )
            .into());
        }
        let chunk = chunk.floats(CHUNK)?;
        let scores = runtime.scores(&images, &state, &command, anchor, &chunk)?;
        Ok((command, scores))
    }
}

/// The bundle's cameras from the frame, each a `uint8` array `[S, S, 3]`.
fn images(frame: &Frame, runtime: &PolicyRuntime) -> Result<Vec<CameraImage>, RequestError> {
    let cameras = &runtime.manifest().cameras;
    for key in frame.keys() {
        if key.starts_with("observation.images.") && !cameras.iter().any(|c| c == key) {
            return Err(RequestError::new(key, format!("unknown camera; the policy takes {cameras:?}")));
        }
    }
    let size = runtime.image_size();
    cameras
        .iter()
        .map(|camera| {
            let array = frame.array(camera)?;
            if !matches!(array.dtype.as_str(), "|u1" | "<u1" | "u1") {
                return Err(RequestError::new(
                    camera,
                    format!("dtype {}, expected uint8 (|u1)", array.dtype),
                ));
            }
            if array.shape != [size, size, 3] {
                return Err(RequestError::new(
                    camera,
                    format!("shape {:?}, expected [{size}, {size}, 3]", array.shape),
                ));
            }
            Ok(CameraImage {
                camera: camera.clone(),
                height: size as u32,
                width: size as u32,
                rgb: array.data,
            })
        })
        .collect()
}

/// The raw state `[state_dim]`.
fn state(frame: &Frame, runtime: &PolicyRuntime) -> Result<Vec<f32>, RequestError> {
    let dim = runtime.manifest().state_dim;
    let array = frame.array(STATE)?;
    if array.shape != [dim] {
        return Err(RequestError::new(STATE, format!("shape {:?}, expected [{dim}]", array.shape)));
    }
    array.floats(STATE)
}
