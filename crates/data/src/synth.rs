//! Synthetic data: small LeRobot datasets with annotated segments (fixtures, the README's
//! pipeline, loader benchmarks) and paper-sized label metadata (label benchmarks).
//!
//! Everything is a pure function of the seed, through the same counter hash as the labels.

use crate::error::{DataError, Origin, Result};
use crate::ids::{EpisodeIndex, FrameIndex, SegmentIndex};
use crate::keys;
use crate::labels::jitter::splitmix64;
use crate::lerobot::{CameraSpec, DatasetSpec, DatasetWriter, Episode, SegmentSpec};
use crate::loader::encode_png;
use crate::record::{RecordKind, RecordMeta, Segment};
use std::path::{Path, PathBuf};

/// Subtask commands the synthetic tasks are made of.
pub const COMMANDS: [&str; 8] = [
    "pick up the red block",
    "place the red block in the left compartment",
    "open the top drawer",
    "put the green cup in the top drawer",
    "close the top drawer",
    "pick up the blue bowl",
    "place the blue bowl in the right compartment",
    "push the yellow box to the centre",
];

/// Which record kinds a synthetic dataset holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SynthKind {
    /// Demonstrations only; every segment succeeds.
    Demo,
    /// Rollouts only; some end in a failed segment.
    Rollout,
    /// Alternating demonstrations and rollouts.
    Mixed,
}

/// Shape of a synthetic dataset.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthConfig {
    /// Number of records.
    pub episodes: usize,
    /// Record kinds.
    pub kind: SynthKind,
    /// Side of the square camera images.
    pub image_size: u32,
    /// Number of cameras.
    pub cameras: usize,
    /// Width of the state.
    pub state_dim: usize,
    /// Width of the action.
    pub action_dim: usize,
    /// Subtasks per record, at most.
    pub max_subtasks: usize,
    /// Frames per subtask, range.
    pub subtask_frames: (i64, i64),
    /// Probability that a rollout's last subtask fails.
    pub failure_rate: f64,
    /// Frames per second.
    pub fps: u32,
    /// Factor on every state and action value, for mixes of datasets whose ranges differ
    /// (a robot recorded in other units). Default: 1.
    pub scale: f32,
    /// Seed.
    pub seed: u64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            episodes: 8,
            kind: SynthKind::Mixed,
            image_size: 64,
            cameras: 2,
            state_dim: 8,
            action_dim: 7,
            max_subtasks: 3,
            subtask_frames: (20, 40),
            failure_rate: 0.4,
            fps: 20,
            scale: 1.0,
            seed: 7,
        }
    }
}

struct Draws(u64);

impl Draws {
    fn next(&mut self) -> u64 {
        self.0 = splitmix64(self.0);
        self.0
    }

    fn range(&mut self, lo: i64, hi: i64) -> i64 {
        lo + (self.next() % (hi - lo + 1) as u64) as i64
    }

    fn chance(&mut self, p: f64) -> bool {
        ((self.next() >> 11) as f64 / (1u64 << 53) as f64) < p
    }
}

/// Camera feature keys of a synthetic dataset.
pub fn camera_keys(cameras: usize) -> Vec<String> {
    let names = ["agentview", "wrist"];
    (0..cameras)
        .map(|c| {
            format!(
                "{}{}",
                keys::OBS_IMAGES_PREFIX,
                names.get(c).map_or_else(|| format!("camera{c}"), |n| n.to_string())
            )
        })
        .collect()
}

/// The spec of a synthetic dataset.
pub fn spec(config: &SynthConfig) -> DatasetSpec {
    let cameras = camera_keys(config.cameras)
        .into_iter()
        .map(|key| CameraSpec { key, height: config.image_size, width: config.image_size, video: None })
        .collect();
    let mut spec = DatasetSpec::new(config.fps, config.state_dim, config.action_dim, cameras);
    spec.robot_type = "synthetic".into();
    spec
}

/// One synthetic episode.
pub fn episode(config: &SynthConfig, index: usize) -> Result<Episode> {
    let mut draws = Draws(config.seed ^ splitmix64(index as u64));
    let kind = match config.kind {
        SynthKind::Demo => RecordKind::Demo,
        SynthKind::Rollout => RecordKind::Rollout,
        SynthKind::Mixed if index.is_multiple_of(2) => RecordKind::Demo,
        SynthKind::Mixed => RecordKind::Rollout,
    };
    let subtasks = draws.range(1, config.max_subtasks.max(1) as i64) as usize;
    let first_command = draws.range(0, COMMANDS.len() as i64 - 1) as usize;
    let fails = kind == RecordKind::Rollout && draws.chance(config.failure_rate);
    let mut segments = Vec::with_capacity(subtasks);
    let mut onset = 0;
    for k in 0..subtasks {
        let frames = draws.range(config.subtask_frames.0, config.subtask_frames.1);
        let failed = fails && k + 1 == subtasks;
        segments.push(SegmentSpec {
            command: COMMANDS[(first_command + k) % COMMANDS.len()].to_string(),
            onset,
            tau: (!failed).then_some(onset + frames - 1),
        });
        onset += frames;
    }
    // A few frames of settling after the last subtask, as recordings have.
    let length = (onset + draws.range(0, 5)) as usize;
    let (ds, da) = (config.state_dim, config.action_dim);
    let phase = draws.range(0, 628) as f32 / 100.0;
    let mut state = Vec::with_capacity(length * ds);
    let mut action = Vec::with_capacity(length * da);
    for t in 0..length {
        let x = t as f32 / config.fps as f32;
        let scale = config.scale;
        state.extend(
            (0..ds).map(|d| scale * (x * (1.0 + d as f32 * 0.3) + phase).sin() * (1.0 + d as f32 * 0.1)),
        );
        action.extend((0..da).map(|d| scale * 0.2 * (x * (1.0 + d as f32 * 0.3) + phase).cos()));
    }
    let size = config.image_size;
    let mut images = Vec::with_capacity(config.cameras);
    for camera in 0..config.cameras {
        let mut frames = Vec::with_capacity(length);
        for t in 0..length {
            let subtask = segments.iter().rposition(|s| s.onset <= t as i64).unwrap_or(0);
            let mut done = [false; COMMANDS.len()];
            for segment in &segments {
                if segment.tau.is_some_and(|tau| (t as i64) > tau) {
                    done[COMMANDS.iter().position(|c| *c == segment.command).unwrap_or(0)] = true;
                }
            }
            // The gripper (the square) reaches the right edge exactly at the subtask's
            // boundary, one pixel per frame: how far it has to go is how many actions remain.
            let travel = size as i64 - size as i64 / 4;
            let segment = &segments[subtask];
            let x = match segment.tau {
                Some(tau) => travel - (tau - t as i64).clamp(0, travel),
                None => (t as i64 - segment.onset) % (travel + 1),
            };
            // The background shows the subtask being performed; after the last boundary
            // the scene settles into a neutral grey.
            let performing = segments
                .iter()
                .find(|s| s.onset <= t as i64 && s.tau.is_none_or(|tau| t as i64 <= tau))
                .map(|s| COMMANDS.iter().position(|c| *c == s.command).unwrap_or(0));
            let scene = Scene { t, performing, camera, gripper_x: x as usize, done: &done };
            let png = encode_png(size, size, &render(size, &scene)).map_err(|source| DataError::Image {
                at: Origin::file(format!("synthetic episode {index}")),
                source: Box::new(source),
            })?;
            frames.push(png);
        }
        images.push(frames);
    }
    let task = segments.iter().map(|s| s.command.as_str()).collect::<Vec<_>>().join(", then ");
    Ok(Episode {
        task,
        state,
        action,
        environment_state: Vec::new(),
        images,
        segments,
        kind: Some(kind),
        proposals: Vec::new(),
    })
}

/// What one synthetic frame shows.
struct Scene<'a> {
    t: usize,
    /// Command index of the subtask in progress; `None` once the last one is complete.
    performing: Option<usize>,
    camera: usize,
    /// Left edge of the square, which tracks the current subtask's progress.
    gripper_x: usize,
    /// Per command: whether a subtask with that command is complete.
    done: &'a [bool; COMMANDS.len()],
}

/// A scene tinted by the subtask in progress, with a square that travels right as that
/// subtask progresses, and along the top edge one lamp per command that lights once a
/// subtask with that command is complete: like a real camera, it shows what is being done,
/// how far along it is and which goals are reached, so a selector can learn how many
/// actions remain and when to stop.
fn render(size: u32, scene: &Scene<'_>) -> Vec<u8> {
    let Scene { t, performing, camera, gripper_x, done } = *scene;
    let s = size as usize;
    let mut rgb = vec![0u8; s * s * 3];
    let base = match performing {
        Some(command) => [(20 + 28 * command) as u8, (90 + 30 * camera) as u8, (200 - 22 * command) as u8],
        None => [128, 128, 128],
    };
    let square = s / 4;
    let (cx, cy) = (gripper_x.min(s - square), (t * 3 / 2) % (s - square));
    for y in 0..s {
        for x in 0..s {
            let inside = (cx..cx + square).contains(&x) && (cy..cy + square).contains(&y);
            let shade = ((x + y) / 4) as u8;
            let px = &mut rgb[(y * s + x) * 3..(y * s + x) * 3 + 3];
            let lamp_width = s / COMMANDS.len();
            let lamp = (y < lamp_width.max(2) && x % lamp_width.max(1) > 0).then(|| x / lamp_width.max(1));
            if let Some(lamp) = lamp.filter(|&l| l < COMMANDS.len()) {
                px.copy_from_slice(if done[lamp] { &[250, 250, 250] } else { &[10, 10, 10] });
            } else if inside {
                px.copy_from_slice(&[230, 200, 40]);
            } else {
                px.copy_from_slice(&[base[0].wrapping_add(shade), base[1], base[2].wrapping_sub(shade)]);
            }
        }
    }
    rgb
}

/// Writes a synthetic dataset to `root`; `on_episode` is called after each episode.
pub fn write_dataset(root: &Path, config: &SynthConfig, on_episode: &dyn Fn()) -> Result<PathBuf> {
    let mut writer = DatasetWriter::create(root, spec(config))?;
    for i in 0..config.episodes {
        writer.add_episode(&episode(config, i)?)?;
        on_episode();
    }
    writer.finish()
}

/// Record counts of the paper's selector data (supplement, "Training Data Construction").
pub const PAPER_DEMO_RECORDS: usize = 6_660;
/// Rollout records of the paper's selector data.
pub const PAPER_ROLLOUT_RECORDS: usize = 5_630;

/// Label metadata the size of the paper's data: 6,660 single-subtask demonstrations of
/// RoboCerebra-like length (≈ 86 frames) and 5,630 multi-subtask rollouts, a share of which
/// end in a failed subtask; about 2.05 M decision samples with the default label config (the
/// paper reports 2.03 M).
pub fn paper_scale_records(seed: u64) -> Vec<(RecordKind, RecordMeta)> {
    let mut draws = Draws(seed);
    let mut records = Vec::with_capacity(PAPER_DEMO_RECORDS + PAPER_ROLLOUT_RECORDS);
    for i in 0..PAPER_DEMO_RECORDS {
        let length = draws.range(40, 131);
        let segment = Segment {
            episode: EpisodeIndex(i as i64),
            index: SegmentIndex(0),
            command: String::new(),
            onset: FrameIndex(0),
            tau: Some(FrameIndex(length - 1)),
            success: true,
            kind: RecordKind::Demo,
        };
        records.push((
            RecordKind::Demo,
            RecordMeta { episode: EpisodeIndex(i as i64), length, segments: vec![segment] },
        ));
    }
    for i in 0..PAPER_ROLLOUT_RECORDS {
        let episode = EpisodeIndex((PAPER_DEMO_RECORDS + i) as i64);
        let subtasks = draws.range(1, 3);
        let fails = draws.chance(0.3);
        let mut segments = Vec::new();
        let mut onset = 0;
        for k in 0..subtasks {
            let failed = fails && k + 1 == subtasks;
            let frames = if failed { draws.range(100, 400) } else { draws.range(40, 100) };
            segments.push(Segment {
                episode,
                index: SegmentIndex(k),
                command: String::new(),
                onset: FrameIndex(onset),
                tau: (!failed).then_some(FrameIndex(onset + frames - 1)),
                success: !failed,
                kind: RecordKind::Rollout,
            });
            onset += frames;
        }
        let length = onset + draws.range(0, 10);
        records.push((RecordKind::Rollout, RecordMeta { episode, length, segments }));
    }
    records
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synthetic_episodes_have_valid_segments() {
        let config =
            SynthConfig { episodes: 20, kind: SynthKind::Rollout, image_size: 16, ..SynthConfig::default() };
        let mut failures = 0;
        for i in 0..config.episodes {
            let e = episode(&config, i).unwrap();
            let length = (e.state.len() / config.state_dim) as i64;
            assert_eq!(e.images[0].len() as i64, length);
            failures += e.segments.iter().filter(|s| s.tau.is_none()).count();
            for w in e.segments.windows(2) {
                assert!(w[1].onset > w[0].tau.unwrap());
            }
            assert!(e.segments.iter().all(|s| s.tau.is_none_or(|tau| tau < length)));
        }
        assert!(failures > 0, "rollouts include failures");
    }
}
