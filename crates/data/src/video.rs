//! Camera frames stored as video: LeRobot's `dtype: "video"` features (AV1, H.264, HEVC in
//! mp4, any pixel format FFmpeg decodes), decoded with FFmpeg's libraries.
//!
//! Frames are located as LeRobot locates them: by timestamp, with its tolerance rule. A
//! request seeks to the keyframe at or before its first timestamp and decodes forward only as
//! far as its last, so a decision sample costs a few frames, never a whole file. RGB comes from
//! `swscale` with the settings PyAV's `to_ndarray(format="rgb24")` uses (bilinear, the
//! stream's colour space, BT.601 where unspecified), which is what LeRobot's `pyav` backend
//! returns.

use ffmpeg_next as ffmpeg;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, Once};

/// LeRobot's default `tolerance_s`: how far a decoded frame may lie from the timestamp asked
/// for.
pub const TOLERANCE_S: f64 = 1e-4;

/// Requests further apart than this (seconds) seek again rather than decode the frames
/// between them.
const SEEK_GAP_S: f64 = 1.0;

/// Decoders kept open per file for later requests.
const IDLE_PER_FILE: usize = 4;

/// One decoded frame, RGB8 `[height, width, 3]` row-major.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbFrame {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Pixels.
    pub rgb: Vec<u8>,
}

/// What went wrong in one video file: the caller adds the episode and feature.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum VideoError {
    /// FFmpeg refused the file or a packet.
    #[error("{0}")]
    Decode(String),
    /// No decoded frame lies within the tolerance of a timestamp.
    #[error(
        "no frame within {tolerance_s} s of {requested:.6} s (nearest decoded: {nearest}); the video and the data's timestamps disagree"
    )]
    Missing {
        /// The timestamp asked for, seconds from the file's start.
        requested: f64,
        /// The tolerance.
        tolerance_s: f64,
        /// The closest decoded timestamps, formatted.
        nearest: String,
    },
}

impl From<ffmpeg::Error> for VideoError {
    fn from(e: ffmpeg::Error) -> Self {
        Self::Decode(e.to_string())
    }
}

/// What a video stream holds, from its container and codec parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct StreamInfo {
    /// Codec name as FFmpeg calls it (`av1`, `h264`, `hevc`, …).
    pub codec: String,
    /// Pixel format of the decoded frames (`yuv420p`, …).
    pub pixel_format: String,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Frames in the stream, as the container counts them (0 when it does not say).
    pub frames: i64,
}

fn init() {
    static INIT: Once = Once::new();
    INIT.call_once(|| {
        // Registration cannot fail on the FFmpeg versions this builds against; logging below
        // errors would print every decoder's chatter on stderr.
        let _ = ffmpeg::init();
        ffmpeg::util::log::set_level(ffmpeg::util::log::Level::Error);
    });
}

/// An open video file with its decoder, reused across requests.
struct VideoReader {
    input: ffmpeg::format::context::Input,
    decoder: ffmpeg::decoder::Video,
    stream: usize,
    time_base: f64,
}

impl std::fmt::Debug for VideoReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoReader")
            .field("stream", &self.stream)
            .field("time_base", &self.time_base)
            .finish()
    }
}

impl VideoReader {
    fn open(path: &Path) -> Result<Self, VideoError> {
        init();
        let input = ffmpeg::format::input(&path)?;
        let stream = input
            .streams()
            .best(ffmpeg::media::Type::Video)
            .ok_or_else(|| VideoError::Decode("no video stream".into()))?;
        let index = stream.index();
        let time_base = f64::from(stream.time_base());
        let decoder =
            ffmpeg::codec::context::Context::from_parameters(stream.parameters())?.decoder().video()?;
        Ok(Self { input, decoder, stream: index, time_base })
    }

    fn info(&self) -> StreamInfo {
        let stream = self.input.stream(self.stream).expect("the stream this reader was opened on");
        let codec = self
            .decoder
            .codec()
            .map(|c| c.name().to_string())
            .unwrap_or_else(|| format!("{:?}", self.decoder.id()));
        StreamInfo {
            codec: canonical_codec(&codec),
            pixel_format: pixel_name(self.decoder.format()),
            width: self.decoder.width(),
            height: self.decoder.height(),
            frames: stream.frames(),
        }
    }

    /// Frames at `timestamps` (seconds from the file's start, ascending), each the decoded
    /// frame nearest to it, which must lie within `tolerance_s`.
    fn frames_sorted(&mut self, timestamps: &[f64], tolerance_s: f64) -> Result<Vec<RgbFrame>, VideoError> {
        let (first, last) = (timestamps[0], timestamps[timestamps.len() - 1]);
        // avformat_seek_file with the default stream takes AV_TIME_BASE (microsecond) units
        // and lands on the keyframe at or before the target.
        let target = ((first - tolerance_s).max(0.0) * f64::from(ffmpeg::ffi::AV_TIME_BASE)).floor() as i64;
        self.input.seek(target, ..target + 1)?;
        self.decoder.flush();
        let mut decoded: Vec<(f64, ffmpeg::frame::Video)> = Vec::new();
        // Every timestamp decoded, kept frames or not, for the error message.
        let mut seen: Vec<f64> = Vec::new();
        let mut frame = ffmpeg::frame::Video::empty();
        let mut done = false;
        let mut eof = false;
        let stream = self.stream;
        let mut packets = self.input.packets();
        while !done {
            if eof {
                break;
            }
            match packets.next() {
                Some((s, packet)) if s.index() == stream => self.decoder.send_packet(&packet)?,
                Some(_) => continue,
                None => {
                    self.decoder.send_eof()?;
                    eof = true;
                }
            }
            while self.decoder.receive_frame(&mut frame).is_ok() {
                let Some(pts) = frame.timestamp().or(frame.pts()) else { continue };
                let ts = pts as f64 * self.time_base;
                seen.push(ts);
                if ts > last + tolerance_s {
                    done = true;
                    break;
                }
                if ts >= first - tolerance_s {
                    decoded.push((ts, std::mem::replace(&mut frame, ffmpeg::frame::Video::empty())));
                }
            }
        }
        drop(packets);
        timestamps
            .iter()
            .map(|&requested| {
                let nearest = decoded
                    .iter()
                    .min_by(|a, b| (a.0 - requested).abs().total_cmp(&(b.0 - requested).abs()))
                    .filter(|(ts, _)| (ts - requested).abs() <= tolerance_s);
                match nearest {
                    Some((_, frame)) => to_rgb(frame),
                    None => Err(VideoError::Missing {
                        requested,
                        tolerance_s,
                        nearest: nearest_text(&seen, requested),
                    }),
                }
            })
            .collect()
    }
}

/// The two decoded timestamps on either side of `requested`, for an error message.
fn nearest_text(seen: &[f64], requested: f64) -> String {
    let before = seen.iter().copied().filter(|&t| t <= requested).reduce(f64::max);
    let after = seen.iter().copied().filter(|&t| t > requested).reduce(f64::min);
    match (before, after) {
        (None, None) => "none, the file ends before it".into(),
        (Some(b), None) => format!("{b:.6} s, the last frame"),
        (None, Some(a)) => format!("{a:.6} s"),
        (Some(b), Some(a)) => format!("{b:.6} s and {a:.6} s"),
    }
}

fn to_rgb(frame: &ffmpeg::frame::Video) -> Result<RgbFrame, VideoError> {
    let (width, height) = (frame.width(), frame.height());
    let mut scaler = ffmpeg::software::scaling::Context::get(
        frame.format(),
        width,
        height,
        ffmpeg::format::Pixel::RGB24,
        width,
        height,
        ffmpeg::software::scaling::Flags::BILINEAR,
    )?;
    let mut rgb = ffmpeg::frame::Video::empty();
    scaler.run(frame, &mut rgb)?;
    let stride = rgb.stride(0);
    let row = width as usize * 3;
    let data = rgb.data(0);
    let mut out = Vec::with_capacity(row * height as usize);
    for y in 0..height as usize {
        out.extend_from_slice(&data[y * stride..y * stride + row]);
    }
    Ok(RgbFrame { width, height, rgb: out })
}

/// LeRobot's names for the codecs FFmpeg's decoders report (`libdav1d` decodes `av1`).
fn canonical_codec(decoder: &str) -> String {
    match decoder {
        "libdav1d" | "libaom-av1" | "av1" => "av1".into(),
        other => other.into(),
    }
}

fn pixel_name(format: ffmpeg::format::Pixel) -> String {
    format.descriptor().map(|d| d.name().to_string()).unwrap_or_else(|| format!("{format:?}").to_lowercase())
}

/// Open decoders per file, so a loader's requests do not reopen and reparse a file (a
/// LeRobot v3.0 mp4 can index many episodes) for every sample. Any thread may take one.
#[derive(Debug, Default)]
pub struct VideoPool {
    idle: Mutex<HashMap<PathBuf, Vec<VideoReader>>>,
}

impl VideoPool {
    /// Frames of `path` at `timestamps` (seconds from the file's start, any order, repeats
    /// allowed), in the order asked.
    pub fn frames(
        &self,
        path: &Path,
        timestamps: &[f64],
        tolerance_s: f64,
    ) -> Result<Vec<RgbFrame>, VideoError> {
        if timestamps.is_empty() {
            return Ok(Vec::new());
        }
        let mut reader = match self.take(path) {
            Some(reader) => reader,
            None => VideoReader::open(path)?,
        };
        let mut order: Vec<usize> = (0..timestamps.len()).collect();
        order.sort_by(|&a, &b| timestamps[a].total_cmp(&timestamps[b]));
        let mut out: Vec<Option<RgbFrame>> = vec![None; timestamps.len()];
        // Runs of nearby timestamps share one seek.
        let mut start = 0;
        while start < order.len() {
            let mut end = start + 1;
            while end < order.len() && timestamps[order[end]] - timestamps[order[end - 1]] <= SEEK_GAP_S {
                end += 1;
            }
            let run: Vec<f64> = order[start..end].iter().map(|&i| timestamps[i]).collect();
            let frames = reader.frames_sorted(&run, tolerance_s)?;
            for (&i, frame) in order[start..end].iter().zip(frames) {
                out[i] = Some(frame);
            }
            start = end;
        }
        self.give_back(path, reader);
        Ok(out.into_iter().map(|f| f.expect("every request answered")).collect())
    }

    /// The codec, pixel format and size of the first video stream of `path`.
    pub fn stream_info(&self, path: &Path) -> Result<StreamInfo, VideoError> {
        let reader = match self.take(path) {
            Some(reader) => reader,
            None => VideoReader::open(path)?,
        };
        let info = reader.info();
        self.give_back(path, reader);
        Ok(info)
    }

    fn take(&self, path: &Path) -> Option<VideoReader> {
        self.idle.lock().ok()?.get_mut(path)?.pop()
    }

    fn give_back(&self, path: &Path, reader: VideoReader) {
        if let Ok(mut idle) = self.idle.lock() {
            let readers = idle.entry(path.to_path_buf()).or_default();
            if readers.len() < IDLE_PER_FILE {
                readers.push(reader);
            }
        }
    }
}
