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
    Ffmpeg(String),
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
        Self::Ffmpeg(e.to_string())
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
            .ok_or_else(|| VideoError::Ffmpeg("no video stream".into()))?;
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
        self.input.seek(target, ..target.saturating_add(1))?;
        self.decoder.flush();
        let mut decoded: Vec<(f64, ffmpeg::frame::Video)> = Vec::new();
        // Every timestamp decoded, kept frames or not, for the error message.
        let mut seen: Vec<f64> = Vec::new();
        let mut frame = ffmpeg::frame::Video::empty();
        let mut done = false;
        let mut eof = false;
        let mut packet = ffmpeg::Packet::empty();
        while !done && !eof {
            // Not `Input::packets`: it retries a failed read forever, and a damaged file fails
            // the same read again and again.
            match packet.read(&mut self.input) {
                Ok(()) if packet.stream() == self.stream => self.decoder.send_packet(&packet)?,
                Ok(()) => continue,
                Err(ffmpeg::Error::Eof) => {
                    self.decoder.send_eof()?;
                    eof = true;
                }
                Err(e) => return Err(VideoError::Ffmpeg(format!("reading a packet: {e}"))),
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
    let mut scaler = converter(frame.format(), ffmpeg::format::Pixel::RGB24, width, height)?;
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

/// A pixel-format conversion at one size, with PyAV's default (bilinear) interpolation.
fn converter(
    from: ffmpeg::format::Pixel,
    to: ffmpeg::format::Pixel,
    width: u32,
    height: u32,
) -> Result<ffmpeg::software::scaling::Context, VideoError> {
    let bilinear = ffmpeg::software::scaling::Flags::BILINEAR;
    Ok(ffmpeg::software::scaling::Context::get(from, width, height, to, width, height, bilinear)?)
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
        if let Some(&requested) = timestamps.iter().find(|t| !t.is_finite()) {
            return Err(VideoError::Missing { requested, tolerance_s, nearest: "none: not a time".into() });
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

/// The codecs sparkvla writes camera streams with, as LeRobot does.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VideoCodec {
    /// AV1 through SVT-AV1, LeRobot's default since 0.3 (`libsvtav1`, preset 12).
    Av1,
    /// H.264 through x264.
    H264,
}

impl VideoCodec {
    /// The FFmpeg encoder.
    fn encoder(self) -> &'static str {
        match self {
            Self::Av1 => "libsvtav1",
            Self::H264 => "libx264",
        }
    }

    /// The name `info.json` gives it (`video.codec`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Av1 => "av1",
            Self::H264 => "h264",
        }
    }

    /// Parses `av1` or `h264`.
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "av1" => Some(Self::Av1),
            "h264" => Some(Self::H264),
            _ => None,
        }
    }
}

/// LeRobot's encoding settings (`encode_video_frames`): a keyframe every 2 frames, so any
/// frame decodes after at most one other, and CRF 30.
const GOP: u32 = 2;
const CRF: &str = "30";
/// The pixel format LeRobot writes.
pub const PIXEL_FORMAT: &str = "yuv420p";

/// Writes RGB frames to an mp4 as LeRobot's writer does: `yuv420p`, one frame per `1 / fps`
/// from timestamp 0.
pub struct VideoEncoder {
    output: ffmpeg::format::context::Output,
    encoder: ffmpeg::encoder::Video,
    scaler: ffmpeg::software::scaling::Context,
    stream: usize,
    time_base: ffmpeg::Rational,
    width: u32,
    height: u32,
    frames: i64,
    bytes: u64,
}

impl std::fmt::Debug for VideoEncoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoEncoder").field("frames", &self.frames).field("bytes", &self.bytes).finish()
    }
}

impl VideoEncoder {
    /// Creates `path` (its folder must exist) for `width × height` frames at `fps`.
    pub fn create(
        path: &Path,
        codec: VideoCodec,
        width: u32,
        height: u32,
        fps: u32,
    ) -> Result<Self, VideoError> {
        init();
        let mut output = ffmpeg::format::output(&path)?;
        let global_header = output.format().flags().contains(ffmpeg::format::Flags::GLOBAL_HEADER);
        let found = ffmpeg::encoder::find_by_name(codec.encoder())
            .ok_or_else(|| VideoError::Ffmpeg(format!("this FFmpeg has no {} encoder", codec.encoder())))?;
        let time_base = ffmpeg::Rational(1, fps as i32);
        let mut stream = output.add_stream(found)?;
        let stream_index = stream.index();
        let mut encoder = ffmpeg::codec::context::Context::new_with_codec(found).encoder().video()?;
        encoder.set_width(width);
        encoder.set_height(height);
        encoder.set_format(ffmpeg::format::Pixel::YUV420P);
        encoder.set_time_base(time_base);
        encoder.set_frame_rate(Some(ffmpeg::Rational(fps as i32, 1)));
        encoder.set_gop(GOP);
        // No frame reordering, as LeRobot's own files have (I and P frames only): a seek to
        // the keyframe before a timestamp then always lands at or before it.
        encoder.set_max_b_frames(0);
        // A closed GOP with key-frame refresh: SVT-AV1 (1.4, through FFmpeg 5.1) otherwise
        // starts each GOP with an intra-only frame rather than a keyframe, and the file has
        // a single seek point.
        let mut flags = ffmpeg::codec::Flags::CLOSED_GOP;
        if global_header {
            flags |= ffmpeg::codec::Flags::GLOBAL_HEADER;
        }
        encoder.set_flags(flags);
        let mut options = ffmpeg::Dictionary::new();
        options.set("crf", CRF);
        if codec == VideoCodec::Av1 {
            options.set("preset", "12");
            options.set("svtav1-params", "irefresh-type=2");
        }
        let encoder = encoder.open_with(options)?;
        stream.set_parameters(&encoder);
        stream.set_time_base(time_base);
        output.write_header()?;
        let scaler = converter(ffmpeg::format::Pixel::RGB24, ffmpeg::format::Pixel::YUV420P, width, height)?;
        Ok(Self {
            output,
            encoder,
            scaler,
            stream: stream_index,
            time_base,
            width,
            height,
            frames: 0,
            bytes: 0,
        })
    }

    /// Appends one frame, RGB8 `[height, width, 3]`.
    pub fn push(&mut self, rgb: &[u8]) -> Result<(), VideoError> {
        let row = self.width as usize * 3;
        if rgb.len() != row * self.height as usize {
            return Err(VideoError::Ffmpeg(format!(
                "a frame of {} bytes, {}×{} RGB needs {}",
                rgb.len(),
                self.width,
                self.height,
                row * self.height as usize
            )));
        }
        let mut source = ffmpeg::frame::Video::new(ffmpeg::format::Pixel::RGB24, self.width, self.height);
        let stride = source.stride(0);
        for (y, line) in rgb.chunks_exact(row).enumerate() {
            source.data_mut(0)[y * stride..y * stride + row].copy_from_slice(line);
        }
        let mut frame = ffmpeg::frame::Video::empty();
        self.scaler.run(&source, &mut frame)?;
        frame.set_pts(Some(self.frames));
        self.encoder.send_frame(&frame)?;
        self.frames += 1;
        self.drain()
    }

    /// Frames written so far.
    pub fn frames(&self) -> i64 {
        self.frames
    }

    /// Encoded bytes written so far (the container's own few bytes aside).
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Flushes the encoder and closes the file.
    pub fn finish(mut self) -> Result<(), VideoError> {
        self.encoder.send_eof()?;
        self.drain()?;
        self.output.write_trailer()?;
        Ok(())
    }

    fn drain(&mut self) -> Result<(), VideoError> {
        let stream_base = self.output.stream(self.stream).map(|s| s.time_base()).unwrap_or(self.time_base);
        let mut packet = ffmpeg::Packet::empty();
        while self.encoder.receive_packet(&mut packet).is_ok() {
            packet.set_stream(self.stream);
            // One frame long: without a duration the mp4 muxer gives the last sample none, and
            // demuxers drop it.
            packet.set_duration(1);
            packet.rescale_ts(self.time_base, stream_base);
            self.bytes += packet.size() as u64;
            packet.write_interleaved(&mut self.output)?;
        }
        Ok(())
    }
}
