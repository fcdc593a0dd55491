//! Synthetic MCAP recordings with real ROS 2 CDR payloads, for tests and `bench import`:
//! `JointState` state, `Float64MultiArray` actions, JPEG `CompressedImage` or raw `Image`
//! cameras, and `String` subtask events.

use super::map::{CameraStream, EpisodeRule, EventRules, McapMap, VectorStream};
use super::messages::{
    CompressedImage, Float64MultiArray, Header, Image, JointState, StringMsg, Time, encode_cdr,
};
use crate::codec::Rgb8Image;
use crate::record::RecordKind;
use mcap::records::MessageHeader;
use std::collections::BTreeMap;
use std::io::Cursor;

/// Shape of a synthetic recording.
#[derive(Clone, Debug)]
pub struct RecordingSpec {
    /// Length in seconds.
    pub seconds: f64,
    /// Rate of state and action messages.
    pub control_hz: f64,
    /// Rate of each camera.
    pub camera_hz: f64,
    /// Cameras (named `cam0`, `cam1`, …).
    pub cameras: usize,
    /// Camera image side in pixels.
    pub image_size: u32,
    /// JPEG `CompressedImage` when true, raw `rgb8` `Image` otherwise.
    pub compressed: bool,
    /// Seconds per subtask; each subtask is announced with `start: <command>` and closed with `done`.
    pub subtask_seconds: f64,
    /// Joints of the state (the action has one fewer value plus a gripper, the same width).
    pub joints: usize,
    /// Chunk compression.
    pub compression: Option<mcap::Compression>,
    /// Log time of the first message, in ns.
    pub start_ns: u64,
}

impl Default for RecordingSpec {
    fn default() -> Self {
        Self {
            seconds: 4.0,
            control_hz: 20.0,
            camera_hz: 30.0,
            cameras: 2,
            image_size: 32,
            compressed: true,
            subtask_seconds: 1.5,
            joints: 7,
            compression: Some(mcap::Compression::Zstd),
            start_ns: 1_700_000_000_000_000_000,
        }
    }
}

/// The value of joint `j` at control step `i`; tests check imported frames against it.
pub fn joint_value(i: usize, j: usize) -> f64 {
    (i as f64 * 0.05 + j as f64).sin()
}

/// The value of action dimension `d` at control step `i`.
pub fn action_value(i: usize, d: usize) -> f64 {
    0.01 * i as f64 - d as f64
}

/// A camera frame whose first pixel encodes the frame number, for checking resampling.
pub fn camera_frame(size: u32, k: usize, camera: usize) -> Rgb8Image {
    Rgb8Image::from_fn(size, size, |x, y| {
        if x < size / 2 && y < size / 2 {
            [(k % 256) as u8, (camera * 80) as u8, 0]
        } else {
            // Texture, so compressed frames are as large as camera frames are.
            let noise =
                crate::labels::jitter::splitmix64(u64::from(x) | u64::from(y) << 16 | (k as u64) << 32);
            [
                (x * 7) as u8 ^ (noise as u8 & 0x3f),
                (y * 5) as u8 ^ ((noise >> 8) as u8 & 0x3f),
                (noise >> 16) as u8,
            ]
        }
    })
}

/// The commands of the synthetic subtasks.
pub fn command(k: usize) -> String {
    format!("subtask number {k}")
}

/// Topic of camera `c`.
pub fn camera_topic(c: usize) -> String {
    format!("/camera/cam{c}/image")
}

/// A map that imports recordings of `spec` at 20 fps.
pub fn map_for(spec: &RecordingSpec, image_size: u32) -> McapMap {
    McapMap {
        fps: 20,
        tolerance_ms: 50.0,
        max_gap_frames: 5,
        kind: RecordKind::Demo,
        robot_type: "synthetic".into(),
        instruction: None,
        instruction_topic: Some("/instruction".into()),
        episode: EpisodeRule::PerFile,
        state: VectorStream { topic: "/joint_states".into(), field: None, joints: None },
        action: VectorStream { topic: "/action".into(), field: Some("data".into()), joints: None },
        cameras: (0..spec.cameras)
            .map(|c| CameraStream {
                name: format!("cam{c}"),
                topic: camera_topic(c),
                width: image_size,
                height: image_size,
            })
            .collect(),
        events: EventRules {
            topic: "/subtask".into(),
            start_prefix: "start:".into(),
            success: vec!["done".into()],
            failure: vec!["failed".into()],
        },
    }
}

/// A message to write: topic, log time, CDR payload.
pub type TimedMessage = (String, u64, Vec<u8>);

fn stamp(t: u64) -> Header {
    Header {
        stamp: Time { sec: (t / 1_000_000_000) as i32, nanosec: (t % 1_000_000_000) as u32 },
        frame_id: "base".into(),
    }
}

/// The messages of a recording, in time order.
pub fn messages(spec: &RecordingSpec) -> Result<Vec<TimedMessage>, String> {
    let mut out = Vec::new();
    let ns = |s: f64| spec.start_ns + (s * 1e9).round() as u64;
    let steps = (spec.seconds * spec.control_hz).floor() as usize;
    for i in 0..steps {
        let t = ns(i as f64 / spec.control_hz);
        let state = JointState {
            header: stamp(t),
            name: (0..spec.joints).map(|j| format!("joint{j}")).collect(),
            position: (0..spec.joints).map(|j| joint_value(i, j)).collect(),
            velocity: vec![0.0; spec.joints],
            effort: Vec::new(),
        };
        out.push(("/joint_states".to_string(), t, encode_cdr(&state)?));
        let action = Float64MultiArray {
            data: (0..spec.joints).map(|d| action_value(i, d)).collect(),
            ..Default::default()
        };
        out.push(("/action".to_string(), t, encode_cdr(&action)?));
    }
    let frames = (spec.seconds * spec.camera_hz).floor() as usize;
    for c in 0..spec.cameras {
        for k in 0..frames {
            let t = ns(k as f64 / spec.camera_hz);
            let frame = camera_frame(spec.image_size, k, c);
            let payload = if spec.compressed {
                // Quality 75, what camera drivers' JPEG streams commonly use.
                let data = frame.encode_jpeg(75).map_err(|e| e.to_string())?;
                encode_cdr(&CompressedImage { header: stamp(t), format: "jpeg".into(), data })?
            } else {
                let size = spec.image_size;
                encode_cdr(&Image {
                    header: stamp(t),
                    height: size,
                    width: size,
                    encoding: "rgb8".into(),
                    is_bigendian: 0,
                    step: size * 3,
                    data: frame.rgb,
                })?
            };
            out.push((camera_topic(c), t, payload));
        }
    }
    out.push((
        "/instruction".to_string(),
        ns(0.0),
        encode_cdr(&StringMsg { data: "do the subtasks in order".into() })?,
    ));
    let last = (steps.max(1) - 1) as f64 / spec.control_hz;
    let mut k = 0;
    let mut s = 0.0;
    while s + spec.subtask_seconds <= last + 1e-9 {
        out.push((
            "/subtask".to_string(),
            ns(s),
            encode_cdr(&StringMsg { data: format!("start: {}", command(k)) })?,
        ));
        let end = s + spec.subtask_seconds - 1.0 / spec.control_hz;
        out.push(("/subtask".to_string(), ns(end), encode_cdr(&StringMsg { data: "done".into() })?));
        s += spec.subtask_seconds;
        k += 1;
    }
    out.sort_by_key(|(_, t, _)| *t);
    Ok(out)
}

/// The ROS 2 type of each topic of a synthetic recording.
pub fn schema_of(topic: &str, compressed: bool) -> &'static str {
    match topic {
        "/joint_states" => "sensor_msgs/msg/JointState",
        "/action" => "std_msgs/msg/Float64MultiArray",
        "/subtask" | "/instruction" | "/episode" => "std_msgs/msg/String",
        _ if compressed => "sensor_msgs/msg/CompressedImage",
        _ => "sensor_msgs/msg/Image",
    }
}

/// Writes messages into an in-memory MCAP; `schema` names each topic's ROS type (`None`
/// writes the channel without a schema).
pub fn write_mcap(
    messages: &[TimedMessage],
    schema: &dyn Fn(&str) -> Option<&'static str>,
    compression: Option<mcap::Compression>,
) -> Result<Vec<u8>, mcap::McapError> {
    let mut writer = mcap::WriteOptions::new().compression(compression).create(Cursor::new(Vec::new()))?;
    let mut channels: BTreeMap<String, u16> = BTreeMap::new();
    for (sequence, (topic, time, payload)) in messages.iter().enumerate() {
        let channel = match channels.get(topic) {
            Some(&id) => id,
            None => {
                let schema_id = match schema(topic) {
                    Some(name) => writer.add_schema(name, "ros2msg", b"")?,
                    None => 0,
                };
                let id = writer.add_channel(schema_id, topic, "cdr", &BTreeMap::new())?;
                channels.insert(topic.clone(), id);
                id
            }
        };
        let header = MessageHeader {
            channel_id: channel,
            sequence: sequence as u32,
            log_time: *time,
            publish_time: *time,
        };
        writer.write_to_known_channel(&header, payload)?;
    }
    writer.finish()?;
    Ok(writer.into_inner().into_inner())
}

/// A whole synthetic recording as MCAP bytes.
pub fn recording(spec: &RecordingSpec) -> Result<Vec<u8>, String> {
    let messages = messages(spec)?;
    write_mcap(&messages, &|topic| Some(schema_of(topic, spec.compressed)), spec.compression)
        .map_err(|e| e.to_string())
}
