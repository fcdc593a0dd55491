//! `sparkvla import mcap`: MCAP recordings (ROS 2 CDR or JSON channels, zstd/lz4 chunks) to a
//! LeRobot v3.0 dataset with the segments sidecar.
//!
//! Per file: read every message of a mapped topic (checking schema, encoding and time order),
//! cut episodes, lay a clock at the map's fps over the span where every required stream has
//! data, take the nearest message of each stream per frame, turn the event strings into
//! segments, and hand the episode to [`DatasetWriter`].

use super::annotations::natural_order;
use super::images::{decode_compressed, decode_raw};
use super::map::{EpisodeRule, Event, McapMap, VectorStream};
use super::messages::{
    CompressedImage, Encoding, Float32MultiArray, Float64MultiArray, Image, JointState, MessageType,
    StringMsg, decode, decode_with_bytes,
};
use crate::error::{DataError, Origin, Result, collect_in_order};
use crate::keys;
use crate::lerobot::{CameraSpec, DatasetSpec, DatasetWriter, Episode, SegmentSpec};
use crate::video::VideoCodec;
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// What an import did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ImportReport {
    /// MCAP files read.
    pub files: usize,
    /// Bytes of MCAP read.
    pub bytes: u64,
    /// Messages of mapped topics decoded.
    pub messages: u64,
    /// Episodes written.
    pub episodes: usize,
    /// Frames written.
    pub frames: usize,
    /// Segments written.
    pub segments: usize,
    /// Segments still open when their episode ended (written as unsuccessful).
    pub unfinished_segments: usize,
    /// (Stream, frame) pairs where the stream's nearest message was further than the tolerance.
    pub frames_beyond_tolerance: usize,
    /// Per file and topic, where that happened.
    pub tolerance_notes: Vec<String>,
    /// Episodes not written, with the reason.
    pub rejected: Vec<String>,
    /// Files whose reading stopped at damage, with where.
    pub truncated: Vec<String>,
}

/// The MCAP files named by `input`: the file itself, or every `*.mcap` of a folder in natural
/// order (`ep2` before `ep10`).
pub fn mcap_files(input: &Path) -> Result<Vec<PathBuf>> {
    if input.is_dir() {
        let mut files: Vec<PathBuf> = std::fs::read_dir(input)
            .map_err(|e| DataError::io(input, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
            .collect();
        files.sort_by(|a, b| natural_order(&a.to_string_lossy(), &b.to_string_lossy()));
        if files.is_empty() {
            return Err(DataError::invalid(Origin::file(input), "no .mcap files in this folder"));
        }
        Ok(files)
    } else if input.exists() {
        Ok(vec![input.to_path_buf()])
    } else {
        Err(DataError::MissingFile { path: input.to_path_buf() })
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Role {
    State,
    Action,
    Camera(usize),
    Events,
    Episodes,
    Instruction,
}

impl Role {
    fn accepts(self, kind: MessageType) -> bool {
        use MessageType as M;
        match self {
            Role::State | Role::Action => {
                matches!(kind, M::JointState | M::Float64MultiArray | M::Float32MultiArray)
            }
            Role::Camera(_) => matches!(kind, M::Image | M::CompressedImage),
            Role::Events | Role::Episodes | Role::Instruction => kind == M::String,
        }
    }
}

/// The messages of one topic of one file, in file order (which is time order).
struct Stream {
    kind: MessageType,
    encoding: Encoding,
    times: Vec<u64>,
    payloads: Vec<Vec<u8>>,
}

struct FileMessages {
    streams: HashMap<String, Stream>,
    first_time: Option<u64>,
}

/// Formats a log time for errors: seconds from the file's first message, and the raw value.
fn at_time(time: u64, first: Option<u64>) -> String {
    let first = first.unwrap_or(time);
    format!("at {:.3} s (log_time {time})", time.saturating_sub(first) as f64 / 1e9)
}

/// Imports MCAP recordings into a new dataset at `out`.
pub struct McapImporter<'a> {
    map: &'a McapMap,
    fps: u32,
    video: Option<VideoCodec>,
    on_file: Option<&'a (dyn Fn(u64) + Sync)>,
}

impl std::fmt::Debug for McapImporter<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapImporter").field("fps", &self.fps).finish()
    }
}

impl<'a> McapImporter<'a> {
    /// An importer with the map's clock.
    pub fn new(map: &'a McapMap) -> Self {
        Self { map, fps: map.fps, video: None, on_file: None }
    }

    /// Stores the cameras as video with `codec` instead of PNG images.
    pub fn video(mut self, codec: VideoCodec) -> Self {
        self.video = Some(codec);
        self
    }

    /// Overrides the map's fps.
    pub fn fps(mut self, fps: u32) -> Self {
        self.fps = fps;
        self
    }

    /// Called with the byte size of each file once it is read.
    pub fn on_file(mut self, callback: &'a (dyn Fn(u64) + Sync)) -> Self {
        self.on_file = Some(callback);
        self
    }

    fn roles(&self) -> BTreeMap<String, Role> {
        let map = self.map;
        let mut roles = BTreeMap::from([
            (map.state.topic.clone(), Role::State),
            (map.action.topic.clone(), Role::Action),
            (map.events.topic.clone(), Role::Events),
        ]);
        for (i, camera) in map.cameras.iter().enumerate() {
            roles.insert(camera.topic.clone(), Role::Camera(i));
        }
        if let EpisodeRule::Topic { topic, .. } = &map.episode {
            roles.insert(topic.clone(), Role::Episodes);
        }
        if let Some(topic) = &map.instruction_topic {
            roles.insert(topic.clone(), Role::Instruction);
        }
        roles
    }

    /// Reads `files` (in order) into a dataset at `out`.
    pub fn import(&self, files: &[PathBuf], out: &Path) -> Result<ImportReport> {
        McapMap { fps: self.fps, ..self.map.clone() }.validate()?;
        let map = self.map;
        let state_dim_unknown = DatasetSpec::new(self.fps, 0, 0, Vec::new());
        let mut writer: Option<DatasetWriter> = None;
        let mut report = ImportReport::default();
        let roles = self.roles();
        // Latched instructions carry over from one episode (and file) to the next.
        let mut last_instruction: Option<String> = None;
        for path in files {
            let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
            report.files += 1;
            report.bytes += bytes.len() as u64;
            let (messages, truncated) = self.read_messages(path, &bytes, &roles)?;
            let truncated_here = truncated.is_some();
            if let Some(note) = truncated {
                report.truncated.push(note);
            }
            report.messages += messages.streams.values().map(|s| s.times.len() as u64).sum::<u64>();
            for topic in roles.iter().filter(|(_, r)| **r != Role::Instruction).map(|(t, _)| t) {
                if !messages.streams.contains_key(topic) {
                    return Err(DataError::invalid(
                        Origin::file(path).field(topic.clone()),
                        "mapped topic has no messages in this file",
                    ));
                }
            }
            let spans = self.episode_spans(path, &messages)?;
            // Each event belongs to the first episode whose span holds it; one in no span is
            // an error rather than silently dropped.
            let mut events: Vec<Vec<(u64, String)>> = vec![Vec::new(); spans.len()];
            for (t, text) in self.strings(path, &messages, &map.events.topic)? {
                let Some(k) = spans.iter().position(|&(lo, hi)| (lo..=hi).contains(&t)) else {
                    return Err(DataError::invalid(
                        Origin::file(path).field(map.events.topic.clone()),
                        format!("event {text:?} {} falls in no episode", at_time(t, messages.first_time)),
                    ));
                };
                events[k].push((t, text));
            }
            for (span, events) in spans.into_iter().zip(events) {
                match self.build_episode(path, &messages, span, events, &mut last_instruction)? {
                    Built::Episode(episode, stats) => {
                        if writer.is_none() {
                            let spec = DatasetSpec {
                                robot_type: map.robot_type.clone(),
                                state_names: dimension_names(
                                    &episode.state_names,
                                    episode.state_dim,
                                    "state",
                                ),
                                action_names: dimension_names(
                                    &episode.action_names,
                                    episode.action_dim,
                                    "action",
                                ),
                                cameras: map
                                    .cameras
                                    .iter()
                                    .map(|c| CameraSpec {
                                        key: format!("{}{}", keys::OBS_IMAGES_PREFIX, c.name),
                                        height: c.height,
                                        width: c.width,
                                        video: self.video,
                                    })
                                    .collect(),
                                ..state_dim_unknown.clone()
                            };
                            writer = Some(DatasetWriter::create(out, spec)?);
                        }
                        let Some(w) = writer.as_mut() else { unreachable!("the writer was just created") };
                        for (topic, dim, names, expected) in [
                            (
                                &map.state.topic,
                                episode.state_dim,
                                &episode.state_names,
                                &w.spec().state_names,
                            ),
                            (
                                &map.action.topic,
                                episode.action_dim,
                                &episode.action_names,
                                &w.spec().action_names,
                            ),
                        ] {
                            if dim != expected.len() {
                                return Err(DataError::invalid(
                                    Origin::file(path).field(topic.clone()),
                                    format!("{dim} values per message, earlier files had {}", expected.len()),
                                ));
                            }
                            if let Some(names) = names.as_ref().filter(|n| *n != expected) {
                                return Err(DataError::invalid(
                                    Origin::file(path).field(topic.clone()),
                                    format!(
                                        "joint names {names:?} differ from earlier episodes' {expected:?}"
                                    ),
                                ));
                            }
                        }
                        report.frames += episode.episode.state.len() / episode.state_dim.max(1);
                        report.segments += episode.episode.segments.len();
                        report.unfinished_segments += stats.unfinished;
                        report.frames_beyond_tolerance +=
                            stats.beyond_tolerance.iter().map(|n| n.frames).sum::<usize>();
                        report.tolerance_notes.extend(stats.beyond_tolerance.iter().map(|n| {
                            format!(
                                "{}, topic {}: {} frames further than {} ms from a message (first {})",
                                path.display(),
                                n.topic,
                                n.frames,
                                map.tolerance_ms,
                                at_time(n.first, messages.first_time)
                            )
                        }));
                        if stats.unfinished > 0
                            && let Some(note) = report.truncated.last_mut().filter(|_| truncated_here)
                        {
                            note.push_str("; the subtask open at the damage was written as unsuccessful");
                        }
                        // The writer knows only the dataset; name the recording instead. Its errors without a
                        // field are segment rules, and segments come from the event topic.
                        w.add_episode(&episode.episode).map_err(|err| match err {
                            DataError::Invalid { at, reason } => DataError::invalid(
                                Origin {
                                    path: path.clone(),
                                    episode: None,
                                    field: at.field.or(Some(map.events.topic.clone())),
                                },
                                reason,
                            ),
                            other => other,
                        })?;
                        report.episodes += 1;
                    }
                    Built::Rejected(reason) => report.rejected.push(reason),
                }
            }
            if let Some(callback) = self.on_file {
                callback(bytes.len() as u64);
            }
        }
        match writer {
            Some(writer) => {
                writer.finish()?;
                Ok(report)
            }
            None => Err(DataError::invalid(
                Origin::file(files.first().map_or_else(PathBuf::new, Clone::clone)),
                format!(
                    "no episode could be imported ({} rejected: {})",
                    report.rejected.len(),
                    report.rejected.join("; ")
                ),
            )),
        }
    }

    fn read_messages(
        &self,
        path: &Path,
        bytes: &[u8],
        roles: &BTreeMap<String, Role>,
    ) -> Result<(FileMessages, Option<String>)> {
        let stream = mcap::MessageStream::new(bytes)
            .map_err(|e| DataError::invalid(Origin::file(path), format!("not a readable MCAP file: {e}")))?;
        let mut out = FileMessages { streams: HashMap::new(), first_time: None };
        let mut checked: HashMap<u16, Option<(MessageType, Encoding)>> = HashMap::new();
        let mut last_time = None;
        for (count, item) in stream.enumerate() {
            let message = match item {
                Ok(message) => message,
                Err(err) => {
                    let note = format!(
                        "{}: reading stopped after {count} messages{}: {err}; the intact part was imported",
                        path.display(),
                        last_time.map_or_else(String::new, |t| format!(", {}", at_time(t, out.first_time)))
                    );
                    return Ok((out, Some(note)));
                }
            };
            let channel = &message.channel;
            let Some(&role) = roles.get(&channel.topic) else { continue };
            let time = message.log_time;
            out.first_time = Some(out.first_time.map_or(time, |f| f.min(time)));
            last_time = Some(time);
            let at = || Origin::file(path).field(channel.topic.clone());
            let kinds = match checked.get(&channel.id) {
                Some(k) => *k,
                None => {
                    let schema = channel.schema.as_ref().ok_or_else(|| {
                        DataError::invalid(at(), "channel has no schema; the message type cannot be known")
                    })?;
                    let kind = MessageType::from_schema_name(&schema.name).ok_or_else(|| {
                        DataError::invalid(
                            at(),
                            format!("unknown schema {:?} (encoding {:?})", schema.name, schema.encoding),
                        )
                    })?;
                    if !role.accepts(kind) {
                        return Err(DataError::invalid(
                            at(),
                            format!("schema {} cannot feed this feature", kind.ros_name()),
                        ));
                    }
                    let encoding =
                        Encoding::from_message_encoding(&channel.message_encoding).ok_or_else(|| {
                            DataError::invalid(
                                at(),
                                format!(
                                    "message encoding {:?} is not supported (cdr, json)",
                                    channel.message_encoding
                                ),
                            )
                        })?;
                    checked.insert(channel.id, Some((kind, encoding)));
                    Some((kind, encoding))
                }
            };
            let Some((kind, encoding)) = kinds else { continue };
            let stream = out.streams.entry(channel.topic.clone()).or_insert_with(|| Stream {
                kind,
                encoding,
                times: Vec::new(),
                payloads: Vec::new(),
            });
            if let Some(&previous) = stream.times.last()
                && time < previous
            {
                return Err(DataError::invalid(
                    at(),
                    format!(
                        "timestamps go backwards: {} comes after {}",
                        at_time(time, out.first_time),
                        at_time(previous, out.first_time)
                    ),
                ));
            }
            stream.times.push(time);
            stream.payloads.push(message.data.into_owned());
        }
        Ok((out, None))
    }

    fn strings(&self, path: &Path, messages: &FileMessages, topic: &str) -> Result<Vec<(u64, String)>> {
        let Some(stream) = messages.streams.get(topic) else { return Ok(Vec::new()) };
        stream
            .times
            .iter()
            .zip(&stream.payloads)
            .map(|(&t, p)| {
                decode::<StringMsg>(stream.encoding, p).map(|m| (t, m.data)).map_err(|reason| {
                    DataError::invalid(
                        Origin::file(path).field(topic),
                        format!("{}: {reason}", at_time(t, messages.first_time)),
                    )
                })
            })
            .collect()
    }

    fn episode_spans(&self, path: &Path, messages: &FileMessages) -> Result<Vec<(u64, u64)>> {
        let all = messages.streams.values().flat_map(|s| s.times.iter().copied());
        let (lo, hi) = all.fold((u64::MAX, 0), |(lo, hi), t| (lo.min(t), hi.max(t)));
        match &self.map.episode {
            EpisodeRule::PerFile => Ok(vec![(lo, hi)]),
            EpisodeRule::Topic { topic, start, end } => {
                let mut spans = Vec::new();
                let mut open = None;
                for (t, text) in self.strings(path, messages, topic)? {
                    let at = || Origin::file(path).field(topic.clone());
                    if text.trim() == start {
                        if open.is_some() {
                            return Err(DataError::invalid(
                                at(),
                                format!(
                                    "episode start {} while an episode is open",
                                    at_time(t, messages.first_time)
                                ),
                            ));
                        }
                        open = Some(t);
                    } else if text.trim() == end {
                        let Some(s) = open.take() else {
                            return Err(DataError::invalid(
                                at(),
                                format!("episode end {} without a start", at_time(t, messages.first_time)),
                            ));
                        };
                        spans.push((s, t));
                    } else {
                        return Err(DataError::invalid(
                            at(),
                            format!(
                                "{:?} {} is neither {start:?} nor {end:?}",
                                text,
                                at_time(t, messages.first_time)
                            ),
                        ));
                    }
                }
                if let Some(s) = open {
                    spans.push((s, hi));
                }
                Ok(spans)
            }
        }
    }

    fn build_episode(
        &self,
        path: &Path,
        messages: &FileMessages,
        (span_lo, span_hi): (u64, u64),
        events: Vec<(u64, String)>,
        last_instruction: &mut Option<String>,
    ) -> Result<Built> {
        let map = self.map;
        let first = messages.first_time;
        let tolerance = (map.tolerance_ms * 1e6) as u64;
        let mut required: Vec<&str> = vec![&map.state.topic, &map.action.topic];
        required.extend(map.cameras.iter().map(|c| c.topic.as_str()));
        // The span where every required stream has data.
        let mut start = span_lo;
        let mut end = span_hi;
        let mut ranges = HashMap::new();
        for topic in &required {
            let stream = &messages.streams[*topic];
            let lo = stream.times.partition_point(|&t| t < span_lo);
            let hi = stream.times.partition_point(|&t| t <= span_hi);
            if lo == hi {
                return Ok(Built::Rejected(format!(
                    "{}, topic {topic}: no messages in the episode {}–{}",
                    path.display(),
                    at_time(span_lo, first),
                    at_time(span_hi, first)
                )));
            }
            start = start.max(stream.times[lo]);
            end = end.min(stream.times[hi - 1]);
            ranges.insert(*topic, (lo, hi));
        }
        if end < start {
            return Ok(Built::Rejected(format!(
                "{}: the streams never overlap in time in the episode {}",
                path.display(),
                at_time(span_lo, first)
            )));
        }
        let period = 1e9 / f64::from(self.fps);
        let frames = ((end - start) as f64 / period).floor() as usize + 1;
        // A day of frames at most: a corrupt log_time must not turn into a huge allocation.
        if frames as f64 > 86_400.0 * f64::from(self.fps) {
            return Ok(Built::Rejected(format!(
                "{}: the episode spans {:.0} s of data {} (more than a day; corrupt log times?)",
                path.display(),
                (end - start) as f64 / 1e9,
                at_time(start, first)
            )));
        }
        let frame_time = |i: usize| start + (i as f64 * period).round() as u64;

        // Nearest message of each stream per frame, with the gap rule.
        let mut chosen: HashMap<&str, Vec<usize>> = HashMap::new();
        let mut beyond: Vec<BeyondTolerance> = Vec::new();
        for topic in &required {
            let stream = &messages.streams[*topic];
            let (lo, hi) = ranges[topic];
            let mut picks = Vec::with_capacity(frames);
            let mut j = lo;
            let mut run = 0usize;
            for i in 0..frames {
                let t = frame_time(i);
                while j + 1 < hi && stream.times[j + 1] <= t {
                    j += 1;
                }
                let best = if j + 1 < hi && stream.times[j + 1].abs_diff(t) < stream.times[j].abs_diff(t) {
                    j + 1
                } else {
                    j
                };
                if stream.times[best].abs_diff(t) > tolerance {
                    match beyond.last_mut().filter(|b| b.topic == *topic) {
                        Some(b) => b.frames += 1,
                        None => {
                            beyond.push(BeyondTolerance { topic: topic.to_string(), frames: 1, first: t })
                        }
                    }
                    run += 1;
                    if run > map.max_gap_frames {
                        return Ok(Built::Rejected(format!(
                            "{}, topic {topic}: no message within {} ms for {run} consecutive frames up to frame {i}, {} (max_gap_frames = {})",
                            path.display(),
                            map.tolerance_ms,
                            at_time(t, first),
                            map.max_gap_frames
                        )));
                    }
                } else {
                    run = 0;
                }
                picks.push(best);
            }
            chosen.insert(*topic, picks);
        }

        let (state, state_dim, state_names) =
            self.vectors(path, messages, &map.state, &chosen[map.state.topic.as_str()])?;
        let (action, action_dim, action_names) =
            self.vectors(path, messages, &map.action, &chosen[map.action.topic.as_str()])?;
        let mut images = Vec::with_capacity(map.cameras.len());
        for camera in &map.cameras {
            let stream = &messages.streams[&camera.topic];
            let picks = &chosen[camera.topic.as_str()];
            let frames_png: Vec<Vec<u8>> = collect_in_order(picks.par_iter().map(|&m| {
                let at = || Origin::file(path).field(camera.topic.clone());
                let payload = &stream.payloads[m];
                let decoded = match stream.kind {
                    MessageType::Image => {
                        decode_with_bytes::<Image>(stream.encoding, payload).and_then(|msg| decode_raw(&msg))
                    }
                    _ => decode_with_bytes::<CompressedImage>(stream.encoding, payload)
                        .and_then(|msg| decode_compressed(&msg)),
                }
                .map_err(|reason| {
                    DataError::invalid(at(), format!("{}: {reason}", at_time(stream.times[m], first)))
                })?;
                let fitted = decoded.resized(camera.width, camera.height);
                fitted.encode_png().map_err(|source| DataError::Image { at: at(), source: Box::new(source) })
            }))?;
            images.push(frames_png);
        }

        let (segments, unfinished) = self.segments(path, messages, events, start, end, frames, tolerance)?;
        let instruction = match (&map.instruction, &map.instruction_topic) {
            (Some(text), _) => text.clone(),
            (None, Some(topic)) => {
                // The instruction in force at the episode's first frame (the latest one
                // published by then, in this file or carried from an earlier one), else the
                // first one published during the episode.
                let all = self.strings(path, messages, topic)?;
                let by_first_frame = all.iter().rev().find(|(t, _)| *t <= start.saturating_add(tolerance));
                let inside = all.iter().find(|(t, _)| (span_lo..=span_hi).contains(t));
                let chosen = by_first_frame
                    .or(inside)
                    .map(|(_, text)| text.clone())
                    .or_else(|| last_instruction.clone());
                *last_instruction = all
                    .iter()
                    .rev()
                    .find(|(t, _)| *t <= span_hi)
                    .map(|(_, text)| text.clone())
                    .or(chosen.clone());
                chosen.ok_or_else(|| {
                    DataError::invalid(
                        Origin::file(path).field(topic.clone()),
                        format!(
                            "no instruction published before or during the episode at {}",
                            at_time(span_lo, first)
                        ),
                    )
                })?
            }
            (None, None) => segments.iter().map(|s| s.command.as_str()).collect::<Vec<_>>().join(", then "),
        };
        Ok(Built::Episode(
            BuiltEpisode {
                episode: Episode {
                    task: instruction,
                    state,
                    action,
                    environment_state: Vec::new(),
                    images,
                    segments,
                    kind: Some(map.kind),
                    proposals: Vec::new(),
                },
                state_dim,
                action_dim,
                state_names,
                action_names,
            },
            EpisodeStats { unfinished, beyond_tolerance: beyond },
        ))
    }

    fn vectors(
        &self,
        path: &Path,
        messages: &FileMessages,
        spec: &VectorStream,
        picks: &[usize],
    ) -> Result<(Vec<f32>, usize, Option<Vec<String>>)> {
        let stream = &messages.streams[&spec.topic];
        let first = messages.first_time;
        let mut cache: HashMap<usize, Extracted> = HashMap::new();
        let mut out = Vec::new();
        let mut dim = None;
        let mut names: Option<Vec<String>> = None;
        for &m in picks {
            let at = || Origin::file(path).field(spec.topic.clone());
            let time = || at_time(stream.times[m], first);
            if let std::collections::hash_map::Entry::Vacant(e) = cache.entry(m) {
                let values = extract(stream, m, spec)
                    .map_err(|reason| DataError::invalid(at(), format!("{}: {reason}", time())))?;
                e.insert(values);
            }
            let (values, message_names) = &cache[&m];
            // Joint order must not change, or columns would silently swap meaning.
            match (&names, message_names) {
                (None, Some(n)) => names = Some(n.clone()),
                (Some(known), Some(n)) if known != n => {
                    return Err(DataError::invalid(
                        at(),
                        format!(
                            "{}: joint names {n:?} differ from earlier messages' {known:?} (set `joints` in the map to select and order them)",
                            time()
                        ),
                    ));
                }
                _ => {}
            }
            match dim {
                None => dim = Some(values.len()),
                Some(d) if d != values.len() => {
                    return Err(DataError::invalid(
                        at(),
                        format!("{}: {} values, earlier messages had {d}", time(), values.len()),
                    ));
                }
                Some(_) => {}
            }
            if let Some(bad) = values.iter().find(|v| !v.is_finite()) {
                return Err(DataError::invalid(at(), format!("{}: non-finite value {bad}", time())));
            }
            out.extend_from_slice(values);
        }
        let dim = dim.unwrap_or(0);
        if dim == 0 {
            return Err(DataError::invalid(
                Origin::file(path).field(spec.topic.clone()),
                "messages carry no values",
            ));
        }
        Ok((out, dim, names.filter(|n| n.len() == dim)))
    }

    /// Segments from the events of one episode; the data clock runs from `start` to `end`
    /// over `frames` frames. An event more than the tolerance outside the clock is an error.
    #[allow(clippy::too_many_arguments)]
    fn segments(
        &self,
        path: &Path,
        messages: &FileMessages,
        events: Vec<(u64, String)>,
        start: u64,
        end: u64,
        frames: usize,
        tolerance: u64,
    ) -> Result<(Vec<SegmentSpec>, usize)> {
        let rules = &self.map.events;
        let first = messages.first_time;
        let period = 1e9 / f64::from(self.fps);
        let mut segments = Vec::new();
        let mut open: Option<(String, i64)> = None;
        let at = || Origin::file(path).field(rules.topic.clone());
        for (t, text) in events {
            if t.saturating_add(tolerance) < start || t > end.saturating_add(tolerance) {
                return Err(DataError::invalid(
                    at(),
                    format!(
                        "event {text:?} {} is outside the episode's recorded data ({} to {}) by more than tolerance_ms",
                        at_time(t, first),
                        at_time(start, first),
                        at_time(end, first)
                    ),
                ));
            }
            let frame = ((t.saturating_sub(start)) as f64 / period).round().min((frames - 1) as f64) as i64;
            match rules.classify(&text) {
                None => {
                    return Err(DataError::invalid(
                        at(),
                        format!(
                            "event {text:?} {} matches no rule (start prefix {:?}, success {:?}, failure {:?})",
                            at_time(t, first),
                            rules.start_prefix,
                            rules.success,
                            rules.failure
                        ),
                    ));
                }
                Some(Event::Start(command)) => {
                    if let Some((open_command, _)) = &open {
                        return Err(DataError::invalid(
                            at(),
                            format!(
                                "subtask {command:?} starts {} while {open_command:?} is still open",
                                at_time(t, first)
                            ),
                        ));
                    }
                    open = Some((command, frame));
                }
                Some(closing) => {
                    let Some((command, onset)) = open.take() else {
                        return Err(DataError::invalid(
                            at(),
                            format!("event {text:?} {} closes no open subtask", at_time(t, first)),
                        ));
                    };
                    let tau = (closing == Event::Success).then_some(frame.max(onset));
                    segments.push(SegmentSpec { command, onset, tau });
                }
            }
        }
        let unfinished = usize::from(open.is_some());
        if let Some((command, onset)) = open {
            segments.push(SegmentSpec { command, onset, tau: None });
        }
        Ok((segments, unfinished))
    }
}

struct BuiltEpisode {
    episode: Episode,
    state_dim: usize,
    action_dim: usize,
    state_names: Option<Vec<String>>,
    action_names: Option<Vec<String>>,
}

/// Dimension names: the joint names of a JointState, else `<prefix>_<i>`.
fn dimension_names(names: &Option<Vec<String>>, dim: usize, prefix: &str) -> Vec<String> {
    names.clone().unwrap_or_else(|| (0..dim).map(|i| format!("{prefix}_{i}")).collect())
}

struct BeyondTolerance {
    topic: String,
    frames: usize,
    first: u64,
}

struct EpisodeStats {
    unfinished: usize,
    beyond_tolerance: Vec<BeyondTolerance>,
}

enum Built {
    Episode(BuiltEpisode, EpisodeStats),
    Rejected(String),
}

/// The values a message gives a vector feature, with their joint names for a JointState.
type Extracted = (Vec<f32>, Option<Vec<String>>);

fn extract(stream: &Stream, m: usize, spec: &VectorStream) -> std::result::Result<Extracted, String> {
    let payload = &stream.payloads[m];
    let field = spec.field.as_deref();
    match stream.kind {
        MessageType::JointState => {
            let msg: JointState = decode(stream.encoding, payload)?;
            let values = match field.unwrap_or("position") {
                "position" => &msg.position,
                "velocity" => &msg.velocity,
                "effort" => &msg.effort,
                other => {
                    return Err(format!("JointState has no field {other:?} (position, velocity, effort)"));
                }
            };
            match &spec.joints {
                None => Ok((values.iter().map(|&v| v as f32).collect(), Some(msg.name.clone()))),
                Some(joints) => {
                    let picked = joints
                        .iter()
                        .map(|joint| {
                            let i = msg
                                .name
                                .iter()
                                .position(|n| n == joint)
                                .ok_or_else(|| format!("joint {joint:?} not in {:?}", msg.name))?;
                            values
                                .get(i)
                                .map(|&v| v as f32)
                                .ok_or_else(|| format!("joint {joint:?} has no value"))
                        })
                        .collect::<std::result::Result<_, String>>()?;
                    Ok((picked, Some(joints.clone())))
                }
            }
        }
        MessageType::Float64MultiArray | MessageType::Float32MultiArray => {
            if let Some(other) = field.filter(|f| *f != "data") {
                return Err(format!("MultiArray has no field {other:?} (data)"));
            }
            if stream.kind == MessageType::Float64MultiArray {
                let data = decode::<Float64MultiArray>(stream.encoding, payload)?.data;
                Ok((data.into_iter().map(|v| v as f32).collect(), None))
            } else {
                Ok((decode::<Float32MultiArray>(stream.encoding, payload)?.data, None))
            }
        }
        other => Err(format!("{} cannot feed a vector feature", other.ros_name())),
    }
}
