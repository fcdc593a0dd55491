//! `sparkvla collect`: scripted demonstrations and executor rollouts recorded as LeRobot
//! v3.0 datasets with their subtask segments.
//!
//! A segment's boundary `τ` is the first frame whose observation satisfies the subtask's
//! goal predicate; the next subtask starts at that frame. Demonstrations are the scripted
//! expert acting at every step with the ground-truth state; failed ones are not written.
//! Rollouts are the noisy executor run in fixed prefixes, moved on by an oracle that stops
//! late or early at the configured rates, so the pool holds late stops, undone goals and
//! failed subtasks (`τ` absent).
//!
//! Beside the actions taken, each episode records what a second executor (same noise, its
//! own draws) proposes for each segment's command at every frame where that segment has
//! decision samples under the given label configuration (`meta/proposals.parquet`): the
//! chunks the selector scores in the loop, for `train.selector.chunk = "proposal"`.
//!
//! A share of the episodes (`CollectOptions::perturbed`) is recorded under the evaluation's
//! perturbations, each drawn on its own per episode: the first subtask done before the
//! recording starts (as under Dyn. Obs.; its segment is done at its onset), and an object
//! moved 10 steps into each subtask (as under Dyn. Rand.), which the expert and the executor
//! then work around. Without them the planner never sees a scene ahead of its history, nor
//! the selector a scene changed under a chunk.

use crate::closed_loop::warm_start;
use crate::condition::{RANDOMIZATION_DELAY, Randomizer};
use crate::config::SuiteConfig;
use crate::error::{EvalError, Result};
use crate::executor::{Executor, ScriptedExecutor, hold};
use crate::rng::Rng;
use crate::sim::{ACTION_DIM, Observation, STATE_DIM, Sim, World};
use crate::skill;
use crate::task::{Family, Split, Task};
use crate::workers;
use sparkvla_data::RecordKind;
use sparkvla_data::labels::{LabelConfig, decision_range};
use sparkvla_data::lerobot::{CameraSpec, DatasetSpec, DatasetWriter, Episode, SegmentSpec};
use sparkvla_data::loader::encode_png;
use sparkvla_data::proposals::Proposal;
use sparkvla_data::video::VideoCodec;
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
    /// The codec of cameras stored as video; `None` stores PNG images.
    pub video: Option<VideoCodec>,
    /// Worker threads.
    pub workers: usize,
    /// The suite settings.
    pub suite: SuiteConfig,
    /// The labels these episodes will be built into: proposals are recorded for their
    /// horizon at their decision frames.
    pub labels: LabelConfig,
    /// Chance, per episode and perturbation, that the episode is recorded under the
    /// evaluation's warm start and under its dynamic randomization (0 for neither).
    pub perturbed: f64,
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

/// The dataset layout of the suite at `image_size`, its cameras stored as `video` or PNG.
pub fn dataset_spec(image_size: u32, video: Option<VideoCodec>) -> DatasetSpec {
    let cameras = CAMERA_KEYS
        .iter()
        .map(|key| CameraSpec { key: (*key).to_string(), height: image_size, width: image_size, video })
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
    if !(0.0..=1.0).contains(&options.perturbed) {
        return Err(EvalError::Invalid(format!("--perturbed must be in [0, 1], not {}", options.perturbed)));
    }
    let mut writer = DatasetWriter::create(out, dataset_spec(options.image_size, options.video))?;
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
    proposals: Vec<Proposal>,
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

    fn finish(mut self, task: &Task, segments: Vec<SegmentSpec>, kind: RecordKind) -> Episode {
        self.proposals.retain(|p| (p.segment as usize) < segments.len());
        Episode {
            task: task.instruction.clone(),
            state: self.state,
            action: self.action,
            environment_state: self.environment,
            images: self.images.into(),
            segments,
            kind: Some(kind),
            proposals: self.proposals,
        }
    }
}

/// What the executor proposes for each segment's command at the frames where that segment
/// has decision samples. Its own executor and draws, so an episode records the same
/// actions whether or not its proposals are recorded.
struct Proposer<'a> {
    executor: ScriptedExecutor,
    labels: &'a LabelConfig,
}

/// The subtask being recorded: its command, onset and boundary if reached.
struct Running<'a> {
    command: &'a str,
    onset: i64,
    tau: Option<i64>,
}

impl Proposer<'_> {
    /// Proposals at the frame about to be recorded, for the finished segments whose
    /// decision range reaches it and for the running one (whose range ends at a boundary
    /// it may not have reached yet).
    fn propose(
        &mut self,
        recorder: &mut Recorder,
        done: &[SegmentSpec],
        running: Option<Running<'_>>,
        observation: &Observation,
        world: &World,
    ) {
        let t = recorder.len();
        let reaches = |onset: i64, tau: Option<i64>| t <= decision_range(i64::MAX, onset, tau, self.labels).1;
        let mut wanted: Vec<(usize, &str)> = done
            .iter()
            .enumerate()
            .filter(|(_, s)| reaches(s.onset, s.tau))
            .map(|(k, s)| (k, s.command.as_str()))
            .collect();
        if let Some(running) = running
            && running.tau.is_none_or(|tau| reaches(running.onset, Some(tau)))
        {
            wanted.push((done.len(), running.command));
        }
        for (segment, command) in wanted {
            let chunk = self.executor.propose(command, observation, world, self.labels.horizon);
            recorder.proposals.push(Proposal {
                segment: segment as i64,
                frame: t,
                actions: chunk.into_iter().flatten().collect(),
            });
        }
    }
}

/// Records collection episode `i`; `None` for a demonstration the expert did not finish.
fn record(sim: &mut Sim, options: &CollectOptions, i: usize) -> Result<Option<Episode>> {
    let (family, seed) = case_of(options.split, i);
    let task = Task::generate(family, seed);
    sim.reset(&task.layout);
    let mut perturbations = Rng::stream(seed, 2);
    let warm = perturbations.chance(options.perturbed);
    let mut randomizer = perturbations.chance(options.perturbed).then(|| Randomizer::new(seed));
    if warm && !warm_start(sim, &task, &options.suite) {
        return Ok(None);
    }
    // Once per subtask, `RANDOMIZATION_DELAY` frames after its onset.
    let mut perturb = |sim: &mut Sim, k: usize, since_onset: i64, step: i64| {
        if let Some(randomizer) = randomizer.as_mut()
            && since_onset == RANDOMIZATION_DELAY as i64
        {
            randomizer.perturb(sim, task.subtasks[k].related_object(), step as usize, k);
        }
    };
    let horizon = options.suite.steps_per_subtask * task.subtasks.len();
    let mut recorder = Recorder::default();
    let mut segments = Vec::with_capacity(task.subtasks.len());
    let mut onset = 0;
    let mut proposer = Proposer {
        executor: ScriptedExecutor::new(options.suite.executor, seed ^ 0x9e37_79b9_7f4a_7c15),
        labels: &options.labels,
    };
    match options.kind {
        RecordKind::Demo => {
            for (k, subtask) in task.subtasks.iter().enumerate() {
                let command = subtask.command();
                // A subtask done before it starts (a warm start) has its boundary at its onset.
                let done_at_onset = subtask.done(&sim.world()).then_some(onset);
                // At least one frame per subtask, so consecutive segments never share an onset.
                while recorder.len() == onset || !subtask.done(&sim.world()) {
                    if recorder.len() as usize >= horizon {
                        return Ok(None);
                    }
                    let observation = sim.observe()?;
                    let world = sim.world();
                    // Nothing is left to do for a subtask already done.
                    let action =
                        if done_at_onset.is_some() { hold(&world) } else { skill::act(subtask, &world) };
                    let running = Running { command: &command, onset, tau: done_at_onset };
                    proposer.propose(&mut recorder, &segments, Some(running), &observation, &world);
                    recorder.frame(&observation, &world, &action)?;
                    sim.step(&action);
                    perturb(sim, k, recorder.len() - onset, recorder.len());
                }
                let tau = done_at_onset.unwrap_or(recorder.len());
                segments.push(SegmentSpec { command, onset, tau: Some(tau) });
                onset = recorder.len();
            }
        }
        RecordKind::Rollout => {
            let mut rng = Rng::stream(seed, 1);
            let config = &options.suite.rollout;
            let prefix = config.prefixes[rng.index(config.prefixes.len())];
            let mut executor = ScriptedExecutor::new(options.suite.executor, seed ^ 0x7011);
            for (k, subtask) in task.subtasks.iter().enumerate() {
                let command = subtask.command();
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
                    let chunk = executor.propose(&command, &observation, &world, prefix);
                    for (step, action) in chunk.iter().enumerate() {
                        let observation = if step == 0 { observation.clone() } else { sim.observe()? };
                        let world = sim.world();
                        if tau.is_none() && subtask.done(&world) {
                            tau = Some(recorder.len());
                        }
                        let running = Running { command: &command, onset, tau };
                        proposer.propose(&mut recorder, &segments, Some(running), &observation, &world);
                        recorder.frame(&observation, &world, action)?;
                        sim.step(action);
                        perturb(sim, k, recorder.len() - onset, recorder.len());
                        if recorder.len() as usize >= horizon {
                            break;
                        }
                    }
                }
                segments.push(SegmentSpec { command, onset, tau });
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
        let world = sim.world();
        proposer.propose(&mut recorder, &segments, None, &observation, &world);
        recorder.frame(&observation, &world, &withdraw)?;
        sim.step(&withdraw);
    }
    // A segment must start inside the recording; one that would start at its end is cut.
    let length = recorder.len();
    segments.retain(|s| s.onset < length);
    Ok(Some(recorder.finish(&task, segments, options.kind)))
}
