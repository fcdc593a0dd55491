//! `results.jsonl`: one JSON line per finished episode, appended as episodes finish, so an
//! interrupted evaluation resumes without redoing them and shards merge by concatenation.

use crate::condition::{Condition, Perturbation};
use crate::error::{EvalError, Result};
use crate::task::{Family, Split, Task};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

/// The results file of an evaluation directory.
pub const RESULTS: &str = "results.jsonl";

/// Which episode: a condition's case and rollout.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct EpisodeKey {
    /// The condition.
    pub condition: Condition,
    /// Case index (the held-out task).
    pub case: usize,
    /// Rollout of the case (the executor's and the perturbations' draws).
    pub rollout: usize,
    /// The split the case is drawn from (results written before splits were recorded are
    /// `test`).
    #[serde(default = "Split::held_out")]
    pub split: Split,
}

/// One decision of the closed loop.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DecisionRecord {
    /// Control step at the decision.
    pub step: usize,
    /// Subtask in progress.
    pub subtask: usize,
    /// 0 = STOP, else the prefix length.
    pub chosen: usize,
    /// Whether the subtask's goal predicate held at the decision (the stop ground truth).
    pub done: bool,
    /// Metres from the fingertip point to what the subtask works towards now (its object
    /// or handle, then its target), for the Fig. 3 pattern.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub focus_distance: Option<f32>,
    /// The selector's softmax over `[STOP, 1..H]`, for the timeline episodes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub softmax: Option<Vec<f32>>,
}

/// One finished episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// Which episode.
    #[serde(flatten)]
    pub key: EpisodeKey,
    /// The policy that ran it.
    pub policy: String,
    /// Task family.
    pub family: Family,
    /// The user instruction.
    pub instruction: String,
    /// Subtasks of the task.
    pub subtasks: usize,
    /// Goal predicates reached in order.
    pub reached: usize,
    /// All goals in order, and the placements still holding at the end.
    pub success: bool,
    /// Control steps used.
    pub steps: usize,
    /// The episode's seed.
    pub seed: u64,
    /// Commands the planner gave, in order.
    pub commands: Vec<String>,
    /// Step at which each committed subtask ended.
    pub switches: Vec<usize>,
    /// Every decision.
    pub decisions: Vec<DecisionRecord>,
    /// Time spent deciding (selector forward passes), seconds.
    pub decision_seconds: f64,
    /// Objects moved by dynamic randomization.
    pub perturbations: Vec<Perturbation>,
    /// Why the episode ended in an error, if it did (counted as a failure).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

impl EpisodeResult {
    /// An empty result for `task`.
    pub fn new(key: EpisodeKey, policy: String, task: &Task, seed: u64) -> Self {
        Self {
            key,
            policy,
            family: task.family,
            instruction: task.instruction.clone(),
            subtasks: task.subtasks.len(),
            reached: 0,
            success: false,
            steps: 0,
            seed,
            commands: Vec::new(),
            switches: Vec::new(),
            decisions: Vec::new(),
            decision_seconds: 0.0,
            perturbations: Vec::new(),
            error: None,
        }
    }

    /// The record of an episode that failed with `error`.
    pub fn failed(key: EpisodeKey, policy: String, seed: u64, error: String) -> Self {
        let task = key.condition.task(key.split, key.case);
        let mut result = Self::new(key, policy, &task, seed);
        result.error = Some(error);
        result
    }
}

/// Reads the complete results in `path` without changing it: a last line without its
/// newline (an interrupted write, or one an `eval sim` still running is making) is left
/// out, whatever bytes it was cut after; any other bad line is an error naming it.
pub fn read(path: &Path) -> Result<Vec<EpisodeResult>> {
    Ok(read_complete(path)?.0)
}

/// The complete results of `path` and the bytes they take; none when there is no file.
fn read_complete(path: &Path) -> Result<(Vec<EpisodeResult>, u64)> {
    let file = match File::open(path) {
        Ok(file) => file,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok((Vec::new(), 0)),
        Err(e) => return Err(EvalError::io(path, e)),
    };
    let mut results = Vec::new();
    let mut complete_bytes = 0u64;
    let mut reader = BufReader::new(file);
    let mut line = Vec::new();
    for number in 1.. {
        line.clear();
        let read = reader.read_until(b'\n', &mut line).map_err(|e| EvalError::io(path, e))?;
        if read == 0 || !line.ends_with(b"\n") {
            // The end, or a line cut by an interruption (possibly inside a character).
            break;
        }
        let bad = |reason: String| EvalError::Format {
            path: path.to_owned(),
            reason: format!("line {number}: {reason}"),
        };
        let text = std::str::from_utf8(&line).map_err(|e| bad(e.to_string()))?;
        results.push(serde_json::from_str(text.trim_end()).map_err(|e| bad(e.to_string()))?);
        complete_bytes += read as u64;
    }
    Ok((results, complete_bytes))
}

/// Appends results to a file, one flushed line each.
#[derive(Debug)]
pub struct ResultsWriter {
    path: PathBuf,
    file: File,
}

impl ResultsWriter {
    /// Opens `path` for appending, creating it. Only the process that holds the directory's
    /// lock may: it first cuts a line an interrupted writer left unfinished, so its own
    /// lines start on a line of their own. Returns the complete results already there.
    pub fn resume(path: &Path) -> Result<(Vec<EpisodeResult>, Self)> {
        let (results, complete_bytes) = read_complete(path)?;
        let file =
            OpenOptions::new().create(true).append(true).open(path).map_err(|e| EvalError::io(path, e))?;
        if file.metadata().map_err(|e| EvalError::io(path, e))?.len() > complete_bytes {
            file.set_len(complete_bytes).map_err(|e| EvalError::io(path, e))?;
        }
        Ok((results, Self { path: path.to_owned(), file }))
    }

    /// Writes one result.
    pub fn write(&mut self, result: &EpisodeResult) -> Result<()> {
        let mut line = serde_json::to_string(result).expect("results serialise");
        line.push('\n');
        self.file.write_all(line.as_bytes()).map_err(|e| EvalError::io(&self.path, e))?;
        self.file.flush().map_err(|e| EvalError::io(&self.path, e))
    }
}

/// The results of several evaluation directories (shards, or policies), one per policy
/// and episode, in key order: a repeated one must be identical apart from timing. Nothing
/// is changed in the inputs, and a line a running shard has not finished is left out.
pub fn gather(inputs: &[PathBuf]) -> Result<Vec<EpisodeResult>> {
    let mut merged: BTreeMap<(String, EpisodeKey), (PathBuf, EpisodeResult)> = BTreeMap::new();
    for dir in inputs {
        // A folder without a results file yet (a shard that started no episode) adds none.
        let path = dir.join(RESULTS);
        for result in read(&path)? {
            let key = (result.policy.clone(), result.key.clone());
            if let Some((first, earlier)) = merged.get(&key) {
                let mut a = earlier.clone();
                let mut b = result.clone();
                a.decision_seconds = 0.0;
                b.decision_seconds = 0.0;
                if a != b {
                    return Err(EvalError::Invalid(format!(
                        "{} and {} disagree on {} {} case {} rollout {}",
                        first.display(),
                        path.display(),
                        result.policy,
                        result.key.condition.name(),
                        result.key.case,
                        result.key.rollout
                    )));
                }
                continue;
            }
            merged.insert(key, (path.clone(), result));
        }
    }
    Ok(merged.into_values().map(|(_, r)| r).collect())
}

/// Writes `results` as `out/results.jsonl`, whole: into a temporary file renamed into place.
pub fn publish(results: &[EpisodeResult], out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).map_err(|e| EvalError::io(out, e))?;
    let path = out.join(RESULTS);
    let temporary = out.join(format!("{RESULTS}.partial"));
    // What an interrupted merge left must not be published with this one.
    match std::fs::remove_file(&temporary) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(EvalError::io(&temporary, e)),
    }
    {
        let (_, mut writer) = ResultsWriter::resume(&temporary)?;
        for result in results {
            writer.write(result)?;
        }
    }
    std::fs::rename(&temporary, &path).map_err(|e| EvalError::io(&path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(case: usize) -> EpisodeResult {
        let key = EpisodeKey { condition: Condition::Ideal, case, rollout: 0, split: Split::Test };
        EpisodeResult::new(key, "selector".into(), &Condition::Ideal.task(Split::Test, case), 1)
    }

    fn written(path: &Path, cases: &[usize]) {
        let (_, mut writer) = ResultsWriter::resume(path).unwrap();
        for &case in cases {
            writer.write(&result(case)).unwrap();
        }
    }

    #[test]
    fn a_line_cut_by_an_interruption_is_left_out_by_readers_and_cut_by_the_next_writer() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(RESULTS);
        written(&path, &[0, 1]);
        let whole = std::fs::read(&path).unwrap();
        let line = serde_json::to_string(&result(2)).unwrap();
        // Cut inside a character as well as between them: "é" is two bytes.
        let cut_in_a_character = format!("{}\u{e9}", &line[..20]).into_bytes();
        for cut in
            [line.as_bytes()[..20].to_vec(), cut_in_a_character[..cut_in_a_character.len() - 1].to_vec()]
        {
            let mut text = whole.clone();
            text.extend_from_slice(&cut);
            std::fs::write(&path, &text).unwrap();
            assert_eq!(read(&path).unwrap(), vec![result(0), result(1)]);
            assert_eq!(std::fs::read(&path).unwrap(), text, "a reader never changes the file");
            let (earlier, writer) = ResultsWriter::resume(&path).unwrap();
            drop(writer);
            assert_eq!(earlier, vec![result(0), result(1)]);
            assert_eq!(std::fs::read(&path).unwrap(), whole, "the writer cuts the line before appending");
        }
        std::fs::write(&path, b"not json\n").unwrap();
        assert!(read(&path).unwrap_err().to_string().contains("line 1"));
        std::fs::write(&path, b"\xff\n").unwrap();
        assert!(read(&path).unwrap_err().to_string().contains("line 1"));
    }

    #[test]
    fn results_from_before_splits_were_recorded_are_test_cases() {
        let mut line = serde_json::to_value(result(3)).unwrap();
        assert_eq!(line["split"], "test");
        line.as_object_mut().unwrap().remove("split");
        let read_back: EpisodeResult = serde_json::from_value(line).unwrap();
        assert_eq!(read_back, result(3));
    }

    #[test]
    fn shards_gather_and_conflicting_duplicates_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        for (d, cases) in [(&a, [0, 2]), (&b, [1, 2])] {
            std::fs::create_dir_all(d).unwrap();
            written(&d.join(RESULTS), &cases);
        }
        // A stale temporary file of an interrupted merge is not published.
        let all = dir.path().join("all");
        std::fs::create_dir_all(&all).unwrap();
        std::fs::write(all.join(format!("{RESULTS}.partial")), b"{\"cut").unwrap();
        let merged = gather(&[a.clone(), b.clone()]).unwrap();
        publish(&merged, &all).unwrap();
        assert_eq!(read(&all.join(RESULTS)).unwrap(), merged);
        assert_eq!(merged.iter().map(|r| r.key.case).collect::<Vec<_>>(), vec![0, 1, 2]);
        let mut changed = result(2);
        changed.success = true;
        ResultsWriter::resume(&b.join(RESULTS)).unwrap().1.write(&changed).unwrap();
        assert!(gather(&[a, b]).unwrap_err().to_string().contains("disagree"));
    }
}
