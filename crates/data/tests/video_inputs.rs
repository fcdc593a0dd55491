//! The decoder's inputs as property tests: whatever bytes an mp4 holds and whatever
//! timestamps are asked of it, `VideoPool` answers with frames or a one-line error, never a
//! panic, and a frame only where the file has one within the tolerance.

use proptest::prelude::*;
use sparkvla_data::video::{VideoError, VideoPool};
use std::path::{Path, PathBuf};

const TOLERANCE_S: f64 = 1e-4;
/// The fixtures' clock (`scripts/make_lerobot_fixtures.py`).
const FPS: f64 = 10.0;

fn fixture_video(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/lerobot")
        .join(name)
        .join("videos/observation.images.front/chunk-000/file-000.mp4")
}

/// The frames the intact file holds.
fn frame_count(path: &Path) -> u64 {
    VideoPool::default().stream_info(path).unwrap().frames.try_into().unwrap()
}

fn one_line(error: &VideoError) -> bool {
    let text = error.to_string();
    !text.is_empty() && !text.contains('\n')
}

/// A damaged copy of `bytes`: cut at `cut` (a fraction of the length), with `flips`
/// (fraction of the position, xor mask) applied to what is left.
fn damage(bytes: &[u8], cut: f64, flips: &[(f64, u8)]) -> Vec<u8> {
    let len = ((bytes.len() as f64) * cut) as usize;
    let mut out = bytes[..len.min(bytes.len())].to_vec();
    if !out.is_empty() {
        let last = out.len() - 1;
        for &(at, mask) in flips {
            let i = ((out.len() as f64) * at) as usize;
            out[i.min(last)] ^= mask;
        }
    }
    out
}

fn codec() -> impl Strategy<Value = &'static str> {
    prop_oneof![Just("av1"), Just("h264"), Just("hevc"), Just("h264-yuv444p")]
}

/// One byte of the H.264 fixture's sample table, damaged so that every packet read fails
/// (out of memory: the demuxer asks for an absurd sample size) without ever reaching the
/// end: FFmpeg's packet iterator in `ffmpeg-next` retries such a read forever.
#[test]
fn a_read_that_fails_every_time_is_an_error_not_a_hang() {
    let mut bytes = std::fs::read(fixture_video("h264")).unwrap();
    bytes[870] ^= 47;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("damaged.mp4");
    std::fs::write(&path, bytes).unwrap();
    let every_frame: Vec<f64> = (0..30).map(|t| f64::from(t) / FPS).collect();
    match VideoPool::default().frames(&path, &every_frame, TOLERANCE_S) {
        Ok(_) => panic!("every frame of a file whose packets cannot be read"),
        Err(error) => assert!(one_line(&error) && error.to_string().contains("reading a packet"), "{error}"),
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    #[test]
    fn damaged_files_give_frames_or_one_line_errors(
        codec in codec(),
        cut in prop_oneof![Just(1.0), 0.0f64..1.0],
        flips in proptest::collection::vec((0.0f64..1.0, 1u8..=255), 0..24),
        frames in proptest::collection::vec(0u32..40, 1..6),
    ) {
        let intact = std::fs::read(fixture_video(codec)).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("damaged.mp4");
        std::fs::write(&path, damage(&intact, cut, &flips)).unwrap();
        let pool = VideoPool::default();
        let timestamps: Vec<f64> = frames.iter().map(|&t| f64::from(t) / FPS).collect();
        match pool.frames(&path, &timestamps, TOLERANCE_S) {
            Ok(decoded) => {
                prop_assert_eq!(decoded.len(), timestamps.len());
                for frame in &decoded {
                    prop_assert_eq!(frame.rgb.len(), (frame.width * frame.height * 3) as usize);
                }
            }
            Err(error) => prop_assert!(one_line(&error), "{error:?}"),
        }
        if let Err(error) = pool.stream_info(&path) {
            prop_assert!(one_line(&error), "{error:?}");
        }
    }

    #[test]
    fn any_timestamp_is_a_frame_within_tolerance_or_an_error(
        codec in codec(),
        requests in proptest::collection::vec(
            prop_oneof![
                (0u32..60).prop_map(|t| f64::from(t) / FPS),
                (0u32..60, -1e-3f64..1e-3).prop_map(|(t, jitter)| f64::from(t) / FPS + jitter),
                any::<f64>(),
                Just(f64::NAN),
                Just(f64::INFINITY),
                Just(f64::NEG_INFINITY),
                Just(-0.05),
                Just(1e300),
            ],
            1..6,
        ),
    ) {
        let path = fixture_video(codec);
        let frames = frame_count(&path) as f64;
        let pool = VideoPool::default();
        let on_a_frame = |ts: f64| {
            let nearest = (ts * FPS).round();
            ts.is_finite() && (0.0..frames).contains(&nearest) && (ts - nearest / FPS).abs() <= TOLERANCE_S
        };
        match pool.frames(&path, &requests, TOLERANCE_S) {
            Ok(decoded) => {
                prop_assert_eq!(decoded.len(), requests.len());
                for &ts in &requests {
                    prop_assert!(on_a_frame(ts), "a frame for {ts}, which no frame is within tolerance of");
                }
            }
            Err(error) => {
                prop_assert!(one_line(&error), "{error:?}");
                prop_assert!(requests.iter().any(|&ts| !on_a_frame(ts)), "{error} for {requests:?}");
            }
        }
    }
}
