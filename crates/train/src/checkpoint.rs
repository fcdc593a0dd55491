//! Checkpoints of one phase: `PHASE/checkpoints/step-XXXXXXX/` holding the model
//! weights (safetensors), the optimizer state (burnpack) and `trainer.json` (step,
//! sampler position, the schedule's step), plus a `last` file naming the newest.
//!
//! A checkpoint is written into a temporary sibling directory and renamed into
//! place, then `last` is replaced the same way: a crash or a failing write leaves the
//! previous checkpoint and `last` as they were.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sparkvla_data::sampler::SamplerState;

use crate::config::Phase;
use crate::error::{Result, TrainError};

/// Model weights of a checkpoint.
pub const WEIGHTS: &str = "model.safetensors";
/// Optimizer state of a checkpoint.
pub const OPTIMIZER: &str = "optimizer.bpk";
/// Trainer state of a checkpoint.
pub const TRAINER: &str = "trainer.json";
/// The file naming the newest checkpoint of a phase.
pub const LAST: &str = "last";

/// Everything besides tensors needed to continue exactly.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainerState {
    /// The phase.
    pub phase: Phase,
    /// Optimizer steps done (the schedule's position).
    pub step: u64,
    /// Total optimizer steps of the phase.
    pub steps: u64,
    /// Where the sampler is.
    pub sampler: SamplerState,
    /// The run's seed. Initialisation is the only draw from a random generator; the
    /// sampler and the boundary jitter are counter-based hashes of `(seed, epoch, step)`,
    /// so the seed and `sampler` are the whole random state.
    pub seed: u64,
    /// Samples consumed so far.
    pub samples: u64,
    /// For the selector: the planner checkpoint it was built on, relative to the run when
    /// it is the run's own (read it with [`TrainerState::planner`]).
    pub planner_weights: Option<PathBuf>,
}

impl TrainerState {
    /// The planner checkpoint this selector state was built on, `checkpoint` being where the
    /// state was read: a planner of the same run is recorded relative to the run, so a run
    /// moved or copied elsewhere still names its own planner.
    pub fn planner(&self, checkpoint: &Path) -> Result<Option<PathBuf>> {
        match &self.planner_weights {
            Some(planner) if planner.is_relative() => Ok(Some(run_dir_of(checkpoint)?.join(planner))),
            other => Ok(other.clone()),
        }
    }
}

/// How a selector checkpoint of the run in `run` records the (canonical) planner checkpoint
/// `planner`: relative to the run where it lies inside it, absolute otherwise.
pub fn planner_record(run: &Path, planner: &Path) -> PathBuf {
    std::fs::canonicalize(run)
        .ok()
        .and_then(|run| planner.strip_prefix(run).ok().map(Path::to_owned))
        .unwrap_or_else(|| planner.to_owned())
}

/// The checkpoints directory of a phase directory.
pub fn checkpoints_dir(phase_dir: &Path) -> PathBuf {
    phase_dir.join("checkpoints")
}

/// Directory name of the checkpoint after `step` optimizer steps.
pub fn step_name(step: u64) -> String {
    format!("step-{step:07}")
}

/// Writes a checkpoint: `fill` puts its files into the (temporary) directory it is
/// given; then the directory is moved into place and `last` updated. Returns the
/// checkpoint's final path.
pub fn write(
    phase_dir: &Path,
    state: &TrainerState,
    fill: impl FnOnce(&Path) -> Result<()>,
) -> Result<PathBuf> {
    let root = checkpoints_dir(phase_dir);
    std::fs::create_dir_all(&root).map_err(|e| TrainError::io(&root, e))?;
    let name = step_name(state.step);
    let staging = root.join(format!(".{name}.partial"));
    if staging.exists() {
        std::fs::remove_dir_all(&staging).map_err(|e| TrainError::io(&staging, e))?;
    }
    let result = (|| {
        std::fs::create_dir(&staging).map_err(|e| TrainError::io(&staging, e))?;
        fill(&staging)?;
        let json = serde_json::to_vec_pretty(state).expect("trainer state serialises");
        let trainer = staging.join(TRAINER);
        std::fs::write(&trainer, json).map_err(|e| TrainError::io(&trainer, e))?;
        // On disk before the rename makes them visible, so a power cut cannot leave a
        // checkpoint that `last` names with empty files.
        sync_all(&staging)?;
        let target = root.join(&name);
        if target.exists() {
            std::fs::remove_dir_all(&target).map_err(|e| TrainError::io(&target, e))?;
        }
        std::fs::rename(&staging, &target).map_err(|e| TrainError::io(&target, e))?;
        let pointer = root.join(format!(".{LAST}.partial"));
        std::fs::write(&pointer, format!("{name}\n")).map_err(|e| TrainError::io(&pointer, e))?;
        sync_file(&pointer)?;
        std::fs::rename(&pointer, root.join(LAST)).map_err(|e| TrainError::io(root.join(LAST), e))?;
        Ok(target)
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&staging);
    }
    result
}

fn sync_file(path: &Path) -> Result<()> {
    std::fs::File::open(path).and_then(|f| f.sync_all()).map_err(|e| TrainError::io(path, e))
}

/// Flushes every file of `dir`, then the directory itself.
fn sync_all(dir: &Path) -> Result<()> {
    for entry in std::fs::read_dir(dir).map_err(|e| TrainError::io(dir, e))? {
        let path = entry.map_err(|e| TrainError::io(dir, e))?.path();
        if path.is_file() {
            sync_file(&path)?;
        }
    }
    sync_file(dir)
}

/// The newest checkpoint of a phase directory, if any.
pub fn last(phase_dir: &Path) -> Result<Option<PathBuf>> {
    let root = checkpoints_dir(phase_dir);
    let pointer = root.join(LAST);
    if !pointer.exists() {
        return Ok(None);
    }
    let name = std::fs::read_to_string(&pointer).map_err(|e| TrainError::io(&pointer, e))?;
    let dir = root.join(name.trim());
    if !dir.join(TRAINER).is_file() {
        return Err(TrainError::checkpoint(
            &dir,
            format!("`{}` names it, but it has no {TRAINER}", pointer.display()),
        ));
    }
    Ok(Some(dir))
}

/// Reads a checkpoint's trainer state.
pub fn read_state(dir: &Path) -> Result<TrainerState> {
    let path = dir.join(TRAINER);
    let text = std::fs::read(&path).map_err(|e| TrainError::io(&path, e))?;
    serde_json::from_slice(&text).map_err(|e| TrainError::checkpoint(dir, format!("{TRAINER}: {e}")))
}

/// Resolves what a user names as a checkpoint: a checkpoint directory, a phase
/// directory (its `last`), or a run directory (the `phase` directory's `last`).
pub fn resolve(path: &Path, phase: Phase) -> Result<PathBuf> {
    if path.join(TRAINER).is_file() {
        return Ok(path.to_owned());
    }
    for candidate in [path.to_owned(), path.join(phase.name())] {
        if let Some(dir) = last(&candidate)? {
            return Ok(dir);
        }
    }
    Err(TrainError::checkpoint(
        path,
        format!("neither a checkpoint, a phase directory nor a run directory with a {phase} checkpoint"),
    ))
}

/// As [`resolve`], with the checkpoint's state, refusing one of another phase.
pub fn resolve_state(path: &Path, phase: Phase) -> Result<(PathBuf, TrainerState)> {
    let dir = resolve(path, phase)?;
    let state = read_state(&dir)?;
    if state.phase != phase {
        return Err(TrainError::checkpoint(&dir, format!("is a {} checkpoint, not a {phase}", state.phase)));
    }
    Ok((dir, state))
}

/// The run directory a checkpoint belongs to (`RUN/PHASE/checkpoints/step-…`).
pub fn run_dir_of(checkpoint: &Path) -> Result<PathBuf> {
    checkpoint
        .parent()
        .and_then(Path::parent)
        .and_then(Path::parent)
        .map(Path::to_owned)
        .ok_or_else(|| TrainError::checkpoint(checkpoint, "is not inside RUN/PHASE/checkpoints/"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(step: u64) -> TrainerState {
        TrainerState {
            phase: Phase::Selector,
            step,
            steps: 10,
            sampler: SamplerState::default(),
            seed: 7,
            samples: step * 4,
            planner_weights: None,
        }
    }

    #[test]
    fn last_follows_the_newest_and_a_failed_write_keeps_it() {
        let dir = tempfile::tempdir().unwrap();
        let first = write(dir.path(), &state(1), |d| {
            std::fs::write(d.join(WEIGHTS), b"one").map_err(|e| TrainError::io(d, e))
        })
        .unwrap();
        assert_eq!(last(dir.path()).unwrap().unwrap(), first);
        let failed = write(dir.path(), &state(2), |d| Err(TrainError::checkpoint(d, "disk full")));
        assert!(failed.is_err());
        assert_eq!(last(dir.path()).unwrap().unwrap(), first);
        assert_eq!(read_state(&first).unwrap(), state(1));
        assert!(!checkpoints_dir(dir.path()).join(step_name(2)).exists());
        assert_eq!(resolve(dir.path(), Phase::Selector).unwrap(), first);
    }
}
