//! One module per top-level command.

pub mod bench;
pub mod bench_model;
pub mod bench_rollout;
pub mod bench_serve;
pub mod collect;
pub mod dataset;
pub mod eval;
pub mod eval_sim;
pub mod export;
pub mod import;
pub mod labels;
pub mod serve;
pub mod train;

/// Cores of this machine (parallel episodes by default).
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, usize::from)
}

/// Parses `--video`'s codec.
pub fn video_codec(text: &str) -> Result<sparkvla_data::video::VideoCodec, String> {
    sparkvla_data::video::VideoCodec::parse(text)
        .ok_or_else(|| format!("unknown codec {text:?} (expected av1 or h264)"))
}
