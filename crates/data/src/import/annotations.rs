//! Subtask annotations from other conventions, written or merged into the
//! `meta/segments.parquet` sidecar (`sparkvla import segments`):
//!
//! - RoboCerebra `task_description.txt`: `Step: <text>` followed by an inclusive, 0-based
//!   `[start, end]` frame range, or the older `Step: <text> <end>` (start = previous end + 1);
//! - LeRobot's `language_persistent` column: rows with `style = "subtask"`, each stamped with
//!   its start time in seconds; a subtask lasts until the next one starts, the last one until
//!   the episode ends;
//! - LeRobot's legacy per-frame `subtask_index` with `meta/subtasks.parquet` (row position =
//!   index): each run of one index is a subtask.
//!
//! These sources record completed subtasks only, so every imported segment is successful
//! with `τ` at its last frame.

use crate::error::{DataError, Origin, Result};
use crate::files::files_below;
use crate::ids::{EpisodeIndex, FrameIndex, SegmentIndex};
use crate::keys;
use crate::lerobot::Dataset;
use crate::lerobot::columns::string_values;
use crate::parquet_io::read_parquet;
use crate::record::{RecordKind, Segment};
use crate::segments::{read_segments, write_segments};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, ArrayRef};
use arrow_schema::DataType;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Column of LeRobot's persistent language rows.
pub const LANGUAGE_PERSISTENT: &str = "language_persistent";
/// Per-frame column of the legacy subtask convention.
pub const SUBTASK_INDEX: &str = "subtask_index";
/// Table of the legacy subtask convention.
pub const SUBTASKS_PATH: &str = "meta/subtasks.parquet";

/// One step of a RoboCerebra task description.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Step {
    /// The subtask text.
    pub command: String,
    /// First frame, when the file gives a range.
    pub start: Option<i64>,
    /// Last frame of the step (inclusive).
    pub end: i64,
    /// Line of the `Step:` in the file, from 1.
    pub line: usize,
}

/// A parsed `task_description.txt`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TaskDescription {
    /// The `Task:` line.
    pub task: Option<String>,
    /// Steps in file order.
    pub steps: Vec<Step>,
}

fn parse_range(line: &str) -> Option<(i64, i64)> {
    let inner = line.trim().strip_prefix('[')?.strip_suffix(']')?;
    let (a, b) = inner.split_once(',')?;
    Some((a.trim().parse().ok()?, b.trim().parse().ok()?))
}

/// Parses a RoboCerebra task description; `path` names the file in errors.
pub fn parse_task_description(path: &Path, text: &str) -> Result<TaskDescription> {
    let lines: Vec<&str> = text.lines().collect();
    let mut task = None;
    let mut steps: Vec<Step> = Vec::new();
    let mut i = 0;
    while i < lines.len() {
        let line = lines[i].trim();
        if let Some(rest) = line.strip_prefix("Task:") {
            task = Some(rest.trim().to_string());
        } else if let Some(rest) = line.strip_prefix("Step:") {
            let rest = rest.trim();
            let next = lines[i + 1..].iter().position(|l| !l.trim().is_empty()).map(|k| i + 1 + k);
            if let Some((start, end)) = next.and_then(|n| parse_range(lines[n])) {
                steps.push(Step { command: rest.to_string(), start: Some(start), end, line: i + 1 });
                i = next.unwrap_or(i);
            } else {
                let (command, end) = rest
                    .rsplit_once(char::is_whitespace)
                    .and_then(|(c, e)| Some((c, e.parse::<i64>().ok()?)))
                    .ok_or_else(|| {
                        DataError::invalid(
                            Origin::file(path).field(format!("line {}", i + 1)),
                            "a Step needs a following `[start, end]` line or a trailing end frame",
                        )
                    })?;
                steps.push(Step { command: command.trim().to_string(), start: None, end, line: i + 1 });
            }
        }
        i += 1;
    }
    if steps.is_empty() {
        return Err(DataError::invalid(Origin::file(path), "no `Step:` lines"));
    }
    Ok(TaskDescription { task, steps })
}

/// Segments of one episode from a task description, checked against the episode length.
pub fn robocerebra_segments(
    path: &Path,
    description: &TaskDescription,
    episode: EpisodeIndex,
    length: i64,
    kind: RecordKind,
) -> Result<Vec<Segment>> {
    let mut segments = Vec::with_capacity(description.steps.len());
    let mut previous_end: Option<i64> = None;
    for (k, step) in description.steps.iter().enumerate() {
        let at = || Origin::file(path).episode(episode).field(format!("line {}", step.line));
        let onset = step.start.unwrap_or(previous_end.map_or(0, |e| e + 1));
        if let Some(prev) = previous_end
            && step.end <= prev
        {
            return Err(DataError::invalid(
                at(),
                format!("end frame {} does not increase (previous step ends at {prev})", step.end),
            ));
        }
        if onset < 0 || step.end >= length || onset > step.end {
            return Err(DataError::invalid(
                at(),
                format!(
                    "step [{onset}, {}] is outside the episode (frames 0..{length}) or reversed",
                    step.end
                ),
            ));
        }
        segments.push(Segment {
            episode,
            index: SegmentIndex(k as i64),
            command: step.command.clone(),
            onset: FrameIndex(onset),
            tau: Some(FrameIndex(step.end)),
            success: true,
            kind,
        });
        previous_end = Some(step.end);
    }
    Ok(segments)
}

/// Orders paths as people number folders: `case2` before `case10`.
pub fn natural_order(a: &str, b: &str) -> std::cmp::Ordering {
    fn chunks(s: &str) -> Vec<(bool, &str)> {
        let mut out = Vec::new();
        let mut start = 0;
        let bytes = s.as_bytes();
        for i in 1..=bytes.len() {
            if i == bytes.len() || bytes[i].is_ascii_digit() != bytes[start].is_ascii_digit() {
                out.push((bytes[start].is_ascii_digit(), &s[start..i]));
                start = i;
            }
        }
        out
    }
    let (ca, cb) = (chunks(a), chunks(b));
    for ((da, xa), (db, xb)) in ca.iter().zip(&cb) {
        let order = if *da && *db {
            let (ta, tb) = (xa.trim_start_matches('0'), xb.trim_start_matches('0'));
            ta.len().cmp(&tb.len()).then_with(|| ta.cmp(tb))
        } else {
            xa.cmp(xb)
        };
        if order != std::cmp::Ordering::Equal {
            return order;
        }
    }
    ca.len().cmp(&cb.len()).then_with(|| a.cmp(b))
}

/// Segments from RoboCerebra task descriptions: one file for `episode`, or a folder whose
/// `task_description.txt` files (sorted by path) map to the episodes in order.
pub fn from_robocerebra(
    dataset: &Dataset,
    input: &Path,
    episode: Option<EpisodeIndex>,
    kind: RecordKind,
) -> Result<Vec<Segment>> {
    let files: Vec<(PathBuf, EpisodeIndex)> = if input.is_dir() {
        let mut files = files_below(input, &|p| p.file_name().is_some_and(|n| n == "task_description.txt"))?;
        files.sort_by(|a, b| natural_order(&a.to_string_lossy(), &b.to_string_lossy()));
        if files.len() != dataset.episodes().len() {
            return Err(DataError::invalid(
                Origin::file(input),
                format!(
                    "{} task_description.txt files for {} episodes; they are matched in order",
                    files.len(),
                    dataset.episodes().len()
                ),
            ));
        }
        files.into_iter().zip(dataset.episodes().iter().map(|e| e.index)).collect()
    } else {
        let episode = match (episode, dataset.episodes()) {
            (Some(e), _) => e,
            (None, [only]) => only.index,
            (None, _) => {
                return Err(DataError::invalid(
                    Origin::file(input),
                    "name the episode of this file (--episode) when the dataset has several",
                ));
            }
        };
        vec![(input.to_path_buf(), episode)]
    };
    let mut segments = Vec::new();
    for (path, episode) in files {
        let text = std::fs::read_to_string(&path).map_err(|e| DataError::io(&path, e))?;
        let description = parse_task_description(&path, &text)?;
        let length = dataset.episode(episode)?.length;
        segments.extend(robocerebra_segments(&path, &description, episode, length, kind)?);
    }
    Ok(segments)
}

/// Finite float values of a column; `None` for another type, a null or a non-finite value.
fn floats_of(column: &ArrayRef) -> Option<Vec<f64>> {
    if column.logical_null_count() > 0 {
        return None;
    }
    let values: Vec<f64> = match column.data_type() {
        DataType::Float32 => {
            column.as_primitive::<Float32Type>().values().iter().map(|&v| f64::from(v)).collect()
        }
        DataType::Float64 => column.as_primitive::<Float64Type>().values().to_vec(),
        _ => return None,
    };
    values.iter().all(|v| v.is_finite()).then_some(values)
}

/// Segments from LeRobot's `language_persistent` rows with `style = "subtask"`.
pub fn from_language_persistent(dataset: &Dataset, kind: RecordKind) -> Result<Vec<Segment>> {
    let info_path = dataset.root().join(keys::INFO_PATH);
    if !dataset.info().features.contains_key(LANGUAGE_PERSISTENT) {
        return Err(DataError::invalid(
            Origin::file(&info_path).field(LANGUAGE_PERSISTENT),
            "the dataset has no such feature",
        ));
    }
    let fps = f64::from(dataset.info().fps);
    let mut segments = Vec::new();
    for entry in dataset.episodes() {
        let path = dataset.data_file(entry.index)?.to_path_buf();
        let at = || Origin::file(&path).episode(entry.index).field(LANGUAGE_PERSISTENT);
        let mut starts: BTreeMap<i64, String> = BTreeMap::new();
        for batch in dataset.read_columns(entry.index, &[LANGUAGE_PERSISTENT])? {
            let column = batch.column(0);
            let list = column.as_list_opt::<i32>().ok_or_else(|| {
                DataError::invalid(at(), format!("type {}, expected list<struct>", column.data_type()))
            })?;
            let rows = list
                .values()
                .as_struct_opt()
                .ok_or_else(|| DataError::invalid(at(), "list items are not structs"))?;
            let field = |name: &str| {
                rows.column_by_name(name)
                    .ok_or_else(|| DataError::invalid(at(), format!("rows have no `{name}` field")))
            };
            let style = string_values(field("style")?)
                .ok_or_else(|| DataError::invalid(at(), "`style` is not a string"))?;
            let content = string_values(field("content")?)
                .ok_or_else(|| DataError::invalid(at(), "`content` is not a string"))?;
            let stamp = floats_of(field("timestamp")?)
                .ok_or_else(|| DataError::invalid(at(), "`timestamp` is not a finite, non-null float"))?;
            for i in 0..rows.len() {
                if style[i].as_deref() != Some("subtask") {
                    continue;
                }
                let frame = (stamp[i] * fps).round() as i64;
                let text = content[i].clone().unwrap_or_default();
                if let Some(existing) = starts.get(&frame)
                    && *existing != text
                {
                    return Err(DataError::invalid(
                        at(),
                        format!("two subtasks start at frame {frame}: {existing:?} and {text:?}"),
                    ));
                }
                starts.insert(frame, text);
            }
        }
        segments.extend(runs_to_segments(
            &path,
            entry.index,
            entry.length,
            starts.into_iter().collect(),
            kind,
        )?);
    }
    Ok(segments)
}

/// Segments from consecutive `(onset, command)` starts: each lasts until the next begins.
fn runs_to_segments(
    path: &Path,
    episode: EpisodeIndex,
    length: i64,
    starts: Vec<(i64, String)>,
    kind: RecordKind,
) -> Result<Vec<Segment>> {
    let mut segments = Vec::with_capacity(starts.len());
    for (k, (onset, command)) in starts.iter().enumerate() {
        if *onset < 0 || *onset >= length {
            return Err(DataError::invalid(
                Origin::file(path).episode(episode),
                format!("subtask {command:?} starts at frame {onset}, outside the episode (length {length})"),
            ));
        }
        let end = starts.get(k + 1).map_or(length - 1, |(next, _)| next - 1);
        segments.push(Segment {
            episode,
            index: SegmentIndex(k as i64),
            command: command.clone(),
            onset: FrameIndex(*onset),
            tau: Some(FrameIndex(end)),
            success: true,
            kind,
        });
    }
    Ok(segments)
}

/// Segments from the legacy per-frame `subtask_index` and `meta/subtasks.parquet`.
pub fn from_subtask_index(dataset: &Dataset, kind: RecordKind) -> Result<Vec<Segment>> {
    let table_path = dataset.root().join(SUBTASKS_PATH);
    let mut names: BTreeMap<i64, String> = BTreeMap::new();
    for batch in read_parquet(&table_path, None)? {
        // pandas keeps the subtask text as the index: a `subtask` or `__index_level_0__` column.
        let column =
            ["subtask", "__index_level_0__"].iter().find_map(|n| batch.column_by_name(n)).ok_or_else(
                || DataError::invalid(Origin::file(&table_path).field("subtask"), "no subtask text column"),
            )?;
        let text = string_values(column).ok_or_else(|| {
            DataError::invalid(Origin::file(&table_path).field("subtask"), "not a string column")
        })?;
        // An explicit subtask_index column maps indices to rows; without one, the row position is the index.
        let indices: Vec<i64> = match batch.column_by_name(SUBTASK_INDEX) {
            Some(column) if column.logical_null_count() > 0 => {
                return Err(DataError::invalid(
                    Origin::file(&table_path).field(SUBTASK_INDEX),
                    "null indices",
                ));
            }
            Some(column) => match column.data_type() {
                DataType::Int64 => column.as_primitive::<Int64Type>().values().to_vec(),
                DataType::Int32 => {
                    column.as_primitive::<Int32Type>().values().iter().map(|&v| i64::from(v)).collect()
                }
                other => {
                    return Err(DataError::invalid(
                        Origin::file(&table_path).field(SUBTASK_INDEX),
                        format!("type {other}, expected int64"),
                    ));
                }
            },
            None => (names.len() as i64..).take(text.len()).collect(),
        };
        for (index, name) in indices.into_iter().zip(text) {
            if names.insert(index, name.unwrap_or_default()).is_some() {
                return Err(DataError::invalid(
                    Origin::file(&table_path).field(SUBTASK_INDEX),
                    format!("subtask_index {index} appears twice"),
                ));
            }
        }
    }
    let mut segments = Vec::new();
    for entry in dataset.episodes() {
        let path = dataset.data_file(entry.index)?.to_path_buf();
        let at = || Origin::file(&path).episode(entry.index).field(SUBTASK_INDEX);
        let mut per_frame = Vec::new();
        for batch in dataset.read_columns(entry.index, &[SUBTASK_INDEX])? {
            let column = batch.column(0);
            match column.data_type() {
                DataType::Int64 => per_frame.extend(column.as_primitive::<Int64Type>().iter()),
                DataType::Int32 => {
                    per_frame.extend(column.as_primitive::<Int32Type>().iter().map(|v| v.map(i64::from)))
                }
                other => return Err(DataError::invalid(at(), format!("type {other}, expected int64"))),
            }
        }
        let mut starts: Vec<(i64, String)> = Vec::new();
        let mut current = None;
        for (frame, value) in per_frame.iter().enumerate() {
            let Some(index) = *value else {
                return Err(DataError::invalid(at(), format!("null at frame {frame}")));
            };
            if current != Some(index) {
                let name = names.get(&index).ok_or_else(|| {
                    DataError::invalid(
                        at(),
                        format!(
                            "frame {frame}: subtask_index {index} is not a row of {} ({} rows)",
                            table_path.display(),
                            names.len()
                        ),
                    )
                })?;
                starts.push((frame as i64, name.clone()));
                current = Some(index);
            }
        }
        segments.extend(runs_to_segments(&path, entry.index, entry.length, starts, kind)?);
    }
    Ok(segments)
}

/// How imported segments meet an existing sidecar.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SidecarMode {
    /// Fail if the dataset already has a sidecar.
    Create,
    /// Keep existing segments of episodes the import does not cover; replace the others.
    Merge,
    /// Replace the sidecar.
    Replace,
}

/// What [`write_sidecar`] wrote.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SidecarSummary {
    /// Segments in the new sidecar.
    pub segments: usize,
    /// Episodes annotated.
    pub episodes: usize,
    /// Segments kept from the previous sidecar.
    pub kept: usize,
}

/// Checks `segments` against the dataset's episodes and writes them as the sidecar.
pub fn write_sidecar(dataset: &Dataset, segments: Vec<Segment>, mode: SidecarMode) -> Result<SidecarSummary> {
    let path = dataset.root().join(keys::SEGMENTS_PATH);
    let mut by_episode: BTreeMap<EpisodeIndex, Vec<Segment>> = BTreeMap::new();
    for segment in segments {
        by_episode.entry(segment.episode).or_default().push(segment);
    }
    let mut kept = 0;
    if path.exists() {
        match mode {
            SidecarMode::Create => {
                return Err(DataError::invalid(
                    Origin::file(&path),
                    "the dataset already has a segments sidecar (merge into it or replace it)",
                ));
            }
            SidecarMode::Merge => {
                let covered: std::collections::BTreeSet<EpisodeIndex> = by_episode.keys().copied().collect();
                for segment in read_segments(&path)? {
                    if !covered.contains(&segment.episode) {
                        kept += 1;
                        by_episode.entry(segment.episode).or_default().push(segment);
                    }
                }
            }
            SidecarMode::Replace => {}
        }
    }
    let mut all = Vec::new();
    for (episode, mut segments) in by_episode {
        let length = dataset.episode(episode)?.length;
        segments.sort_by_key(|s| (s.index, s.onset));
        for (k, segment) in segments.iter().enumerate() {
            segment
                .check(length, segments.get(k + 1))
                .map_err(|reason| DataError::invalid(Origin::file(&path).episode(episode), reason))?;
        }
        all.extend(segments);
    }
    let episodes = all.iter().map(|s| s.episode).collect::<std::collections::BTreeSet<_>>().len();
    write_segments(&path, &all)?;
    Ok(SidecarSummary { segments: all.len(), episodes, kept })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_robocerebra_step_forms_parse() {
        let text = "Task: tidy up\nStep: pick up the bowl\n[0, 40]\nRelated Objects: bowl\n\nStep: place it in the basket\n\n[41, 90]\n";
        let d = parse_task_description(Path::new("t.txt"), text).unwrap();
        assert_eq!(d.task.as_deref(), Some("tidy up"));
        assert_eq!(d.steps[0], Step { command: "pick up the bowl".into(), start: Some(0), end: 40, line: 2 });
        assert_eq!((d.steps[1].start, d.steps[1].end), (Some(41), 90));

        let old = "Task: x\nStep: open the drawer 25\nStep: close the drawer 60\n";
        let d = parse_task_description(Path::new("t.txt"), old).unwrap();
        let segments =
            robocerebra_segments(Path::new("t.txt"), &d, EpisodeIndex(3), 61, RecordKind::Demo).unwrap();
        assert_eq!((segments[1].onset, segments[1].tau), (FrameIndex(26), Some(FrameIndex(60))));
        assert_eq!(segments[0].command, "open the drawer");
    }

    #[test]
    fn case_folders_sort_by_number() {
        let mut names = vec!["cases/case10/t", "cases/case2/t", "cases/case1/t", "cases/case02b/t"];
        names.sort_by(|a, b| natural_order(a, b));
        assert_eq!(names, vec!["cases/case1/t", "cases/case2/t", "cases/case02b/t", "cases/case10/t"]);
    }

    #[test]
    fn steps_outside_the_episode_are_named() {
        let d = parse_task_description(
            Path::new("case/task_description.txt"),
            "Step: a\n[0, 10]\nStep: b\n[11, 99]\n",
        )
        .unwrap();
        let err = robocerebra_segments(
            Path::new("case/task_description.txt"),
            &d,
            EpisodeIndex(2),
            50,
            RecordKind::Demo,
        )
        .unwrap_err()
        .to_string();
        for part in ["case/task_description.txt", "episode 2", "line 3", "[11, 99]", "outside the episode"] {
            assert!(err.contains(part), "{part} missing: {err}");
        }
        let decreasing = parse_task_description(Path::new("t"), "Step: a 30\nStep: b 20\n").unwrap();
        assert!(
            robocerebra_segments(Path::new("t"), &decreasing, EpisodeIndex(0), 50, RecordKind::Demo)
                .unwrap_err()
                .to_string()
                .contains("does not increase")
        );
        assert!(parse_task_description(Path::new("t"), "Step: no end here\n").is_err());
    }
}
