//! Feature and column names of the LeRobot layout, in one place.

/// Proprioceptive state `s_t`.
pub const OBS_STATE: &str = "observation.state";
/// Simulator state beside the cameras (object poses, drawer openings, what is held), as
/// LIBERO datasets record it; optional.
pub const OBS_ENV_STATE: &str = "observation.environment_state";
/// Action `a_t`.
pub const ACTION: &str = "action";
/// Prefix shared by every camera feature (`observation.images.<camera>`).
pub const OBS_IMAGES_PREFIX: &str = "observation.images.";
/// Seconds since the episode start, float32.
pub const TIMESTAMP: &str = "timestamp";
/// Frame position inside the episode, int64.
pub const FRAME_INDEX: &str = "frame_index";
/// Episode of the frame, int64.
pub const EPISODE_INDEX: &str = "episode_index";
/// Global frame position in the dataset, int64.
pub const INDEX: &str = "index";
/// Task of the frame, int64 into `meta/tasks.parquet`.
pub const TASK_INDEX: &str = "task_index";

/// `meta/info.json`.
pub const INFO_PATH: &str = "meta/info.json";
/// `meta/stats.json`.
pub const STATS_PATH: &str = "meta/stats.json";
/// `meta/tasks.parquet` (v3.0).
pub const TASKS_PARQUET_PATH: &str = "meta/tasks.parquet";
/// `meta/tasks.jsonl` (v2.1).
pub const TASKS_JSONL_PATH: &str = "meta/tasks.jsonl";
/// `meta/episodes.jsonl` (v2.1).
pub const EPISODES_JSONL_PATH: &str = "meta/episodes.jsonl";
/// LeRobot v2.1's per-episode statistics, one JSON object per line.
pub const EPISODES_STATS_JSONL_PATH: &str = "meta/episodes_stats.jsonl";
/// Folder of the v3.0 episodes metadata files.
pub const EPISODES_DIR: &str = "meta/episodes";
/// The project's subtask-annotation sidecar.
pub const SEGMENTS_PATH: &str = "meta/segments.parquet";
/// The executor's proposed chunks, a sidecar `collect` writes (not part of LeRobot's layout).
pub const PROPOSALS_PATH: &str = "meta/proposals.parquet";
