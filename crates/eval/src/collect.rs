//! `sparkvla collect`: scripted demonstrations and executor rollouts recorded as LeRobot
//! v3.0 datasets with their subtask segments.
//!
//! A segment's boundary `τ` is the first frame whose observation satisfies the subtask's
//! goal predicate; the next subtask starts at that frame. Demonstrations are the scripted
//! expert acting at every step with the ground-truth state; failed ones are not written.
//! Rollouts are the noisy executor run in fixed prefixes, moved on by an oracle that stops
//! late or early at the configured rates, so the pool holds late stops, undone goals and
//! failed subtasks (`τ` absent).

use crate::config::SuiteConfig;
use crate::error::{EvalError, Result};
use crate::executor::{Executor, ScriptedExecutor};
use crate::rng::Rng;
use crate::sim::{ACTION_DIM, Observation, STATE_DIM, Sim, World};
use crate::skill;
use crate::task::{Family, Split, Task};
use crate::workers;
use sparkvla_data::RecordKind;
use sparkvla_data::lerobot::{CameraSpec, DatasetSpec, DatasetWriter, Episode, SegmentSpec};
use sparkvla_data::loader::encode_png;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Camera feature keys, in observation order.
pub const CAMERA_KEYS: [&str; 2] = ["observation.images.agentview", "observation.images.wrist"];

/// What to collect.
#[derive(Clone, Debug)]
pub struct CollectOptions {
    /// Which cases.
    pub split: Split,
    /// Demonstrations or rollouts.
    pub kind: RecordKind,
    /// Episodes to write (failed demonstrations are replaced by the next cases).
    pub episodes: usize,
    /// Image side in pixels (the preset's `model.vision.image_size`).
    pub image_size: u32,
    /// Worker threads.
    pub workers: usize,
    /// The suite settings.
    pub suite: SuiteConfig,
}

/// What a collection wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct CollectSummary {
    /// The dataset root.
    pub root: PathBuf,
    /// Episodes written.
    pub episodes: usize,
    /// Frames written.
    pub frames: usize,
    /// Cases tried (demonstrations the expert failed are skipped).
    pub attempted: usize,
    /// Segments whose subtask completed, of all written.
    pub segments_done: usize,
    /// Segments written.
    pub segments: usize,
}

/// The dataset layout of the suite at `image_size`.
pub fn dataset_spec(image_size: u32) -> DatasetSpec {
    let cameras = CAMERA_KEYS
        .iter()
        .map(|key| CameraSpec { key: (*key).to_string(), height: image_size, width: image_size })
        .collect();
    let mut spec = DatasetSpec::new(20, STATE_DIM, ACTION_DIM, cameras);
    spec.robot_type = "robocerebra-mini-gripper".into();
    spec.state_names =
        ["x", "y", "z", "rx", "ry", "rz", "finger_left", "finger_right"].map(String::from).to_vec();
    spec.action_names = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"].map(String::from).to_vec();
    spec.environment_names = crate::sim::environment_names();
    spec
}

/// The case of collection episode `i`: families in turn.
pub fn case_of(split: Split, i: usize) -> (Family, u64) {
    let family = Family::ALL[i % Family::ALL.len()];
    (family, split.seed(family, i / Family::ALL.len()))
}

/// Records `options.episodes` episodes into a new dataset at `out`; `progress` is called
/// once per case tried.
pub fn collect(out: &Path, options: &CollectOptions, progress: &(dyn Fn() + Sync)) -> Result<CollectSummary> {
    if options.episodes == 0 {
        return Err(EvalError::Invalid("--episodes must be at least 1".into()));
    }
    let mut writer = DatasetWriter::create(out, dataset_spec(options.image_size))?;
    let mut summary = CollectSummary {
        root: out.to_owned(),
        episodes: 0,
        frames: 0,
        attempted: 0,
        segments_done: 0,
        segments: 0,
    };
    // Failed demonstrations are dropped, so cases are tried in rounds until enough succeed.
    let mut first = 0;
    while summary.episodes < options.episodes {
        let wanted = options.episodes - summary.episodes;
        let batch: Vec<usize> = (first..first + wanted + wanted / 10 + 1).collect();
        first += batch.len();
        let mut finished: BTreeMap<usize, Option<Episode>> = BTreeMap::new();
        workers::run(
            &batch,
            options.workers,
            || Ok((Sim::new(options.image_size, true)?, ())),
            |sim, (), i| record(sim, options, i),
            |i, episode| {
                progress();
                finished.insert(i, episode?);
                Ok(())
            },
        )?;
        // Written in case order, whatever order the workers finished in.
        for (_, episode) in finished {
            if summary.episodes == options.episodes {
                break;
            }
            summary.attempted += 1;
            let Some(episode) = episode else { continue };
            summary.frames += episode.action.len() / ACTION_DIM;
            summary.segments += episode.segments.len();
            summary.segments_done += episode.segments.iter().filter(|s| s.tau.is_some()).count();
            writer.add_episode(&episode)?;
            summary.episodes += 1;
        }
    }
    writer.finish()?;
    Ok(summary)
}

/// Frames of one episode as they are recorded.
#[derive(Default)]
struct Recorder {
    state: Vec<f32>,
    action: Vec<f32>,
    environment: Vec<f32>,
    images: [Vec<Vec<u8>>; 2],
}

impl Recorder {
    /// Records the observation, the scene it was rendered from, and the action taken.
    fn frame(&mut self, observation: &Observation, world: &World, action: &[f32; ACTION_DIM]) -> Result<()> {
        self.state.extend_from_slice(&observation.state);
        self.action.extend_from_slice(action);
        self.environment.extend_from_slice(&world.environment_state());
        let size = observation.image_size;
        for (camera, image) in observation.images.iter().enumerate() {
            let png =
                encode_png(size, size, image).map_err(|e| EvalError::Render(format!("PNG encoding: {e}")))?;
            self.images[camera].push(png);
        }
        Ok(())
    }

    fn len(&self) -> i64 {
        (self.action.len() / ACTION_DIM) as i64
    }

    fn finish(self, task: &Task, segments: Vec<SegmentSpec>, kind: RecordKind) -> Episode {
        Episode {
            task: task.instruction.clone(),
            state: self.state,
            action: self.action,
            environment_state: self.environment,
            images: self.images.into(),
            segments,
            kind: Some(kind),
        }
    }
}

/// Records collection episode `i`; `None` for a demonstration the expert did not finish.
fn record(sim: &mut Sim, options: &CollectOptions, i: usize) -> Result<Option<Episode>> {
    let (family, seed) = case_of(options.split, i);
    let task = Task::generate(family, seed);
    sim.reset(&task.layout);
    let horizon = options.suite.steps_per_subtask * task.subtasks.len();
    let mut recorder = Recorder::default();
    let mut segments = Vec::with_capacity(task.subtasks.len());
    let mut onset = 0;
    match options.kind {
        RecordKind::Demo => {
            for subtask in &task.subtasks {
                // At least one frame per subtask, so consecutive segments never share an onset.
                while recorder.len() == onset || !subtask.done(&sim.world()) {
                    if recorder.len() as usize >= horizon {
                        return Ok(None);
                    }
                    let observation = sim.observe()?;
                    let world = sim.world();
                    let action = skill::act(subtask, &world);
                    recorder.frame(&observation, &world, &action)?;
                    sim.step(&action);
                }
                segments.push(SegmentSpec { command: subtask.command(), onset, tau: Some(recorder.len()) });
                onset = recorder.len();
            }
        }
        RecordKind::Rollout => {
            let mut rng = Rng::stream(seed, 1);
            let config = &options.suite.rollout;
            let prefix = config.prefixes[rng.index(config.prefixes.len())];
            let mut executor = ScriptedExecutor::new(options.suite.executor, seed ^ 0x7011);
            for subtask in &task.subtasks {
                let mut tau = None;
                loop {
                    let world = sim.world();
                    if tau.is_none() && subtask.done(&world) {
                        tau = Some(recorder.len());
                    }
                    let p_stop =
                        if subtask.done(&world) { config.stop_when_done } else { config.stop_when_not_done };
                    // At least one chunk per subtask, so consecutive segments never share an onset.
                    let started = recorder.len() > onset;
                    if recorder.len() as usize >= horizon || (started && rng.chance(p_stop)) {
                        break;
                    }
                    let observation = sim.observe()?;
                    let chunk = executor.propose(&subtask.command(), &observation, &world, prefix);
                    for (step, action) in chunk.iter().enumerate() {
                        let observation = if step == 0 { observation.clone() } else { sim.observe()? };
                        let world = sim.world();
                        if tau.is_none() && subtask.done(&world) {
                            tau = Some(recorder.len());
                        }
                        recorder.frame(&observation, &world, action)?;
                        sim.step(action);
                        if recorder.len() as usize >= horizon {
                            break;
                        }
                    }
                }
                segments.push(SegmentSpec { command: subtask.command(), onset, tau });
                if recorder.len() as usize >= horizon {
                    break;
                }
                onset = recorder.len();
            }
        }
    }
    // The frame showing the last goal reached, and a few more as the hand withdraws.
    let withdraw = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0];
    for _ in 0..options.suite.settle_frames.max(1) {
        let observation = sim.observe()?;
        recorder.frame(&observation, &sim.world(), &withdraw)?;
        sim.step(&withdraw);
    }
    // A segment must start inside the recording; one that would start at its end is cut.
    let length = recorder.len();
    segments.retain(|s| s.onset < length);
    Ok(Some(recorder.finish(&task, segments, options.kind)))
}
