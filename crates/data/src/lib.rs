//! Records, segments and datasets of SparkVLA, and the ordinal supervision built from them.
//!
//! - [`lerobot`]: LeRobot v3.0 / v2.1 reader, v3.0 writer, `info.json` types.
//! - [`segments`]: the `meta/segments.parquet` sidecar of subtask annotations.
//! - [`labels`]: decision samples and priorities (the paper's Algorithm 1), the label store.
//! - [`sampler`], [`loader`]: the mixed demo/rollout sampler and the decision-sample loader.
//! - [`stats`]: `stats.json` and quantile normalisation.
//! - [`camera`]: decoded camera images and how a camera is stored (image or video).
//! - [`synth`]: synthetic datasets and paper-scale metadata for tests and benchmarks.
//! - [`import`]: MCAP / ROS 2 recordings and external subtask annotations.
//! - [`files`]: publishing a folder whole (staged, then renamed into place).
//! - [`lock`]: one writer per output directory (an advisory lock naming its holder).
//! - [`video`]: camera frames stored as video (AV1 / H.264 / HEVC mp4), decoded by FFmpeg.

pub mod camera;
pub mod codec;
pub mod error;
pub mod files;
pub mod ids;
pub mod import;
pub mod keys;
pub mod labels;
pub mod lerobot;
pub mod loader;
pub mod lock;
mod parquet_io;
pub mod plot;
pub mod proposals;
pub mod record;
pub mod sampler;
pub mod segments;
pub mod stats;
pub mod synth;
pub mod video;

pub use error::{DataError, Origin, Result};
pub use ids::{DatasetIndex, EpisodeIndex, FrameIndex, SampleId, SegmentIndex, TaskIndex};
pub use lerobot::Dataset;
pub use parquet_io::{WriteOptions, read_parquet, write_parquet};
pub use record::{RecordKind, RecordMeta, Segment};
