//! `sparkvla collect`: record demonstrations or rollouts of the MuJoCo suite.

use sparkvla_data::video::VideoCodec;
use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::{Args, ValueEnum};
use sparkvla_data::RecordKind;
use sparkvla_data::labels::LabelConfig;
use sparkvla_eval::collect::{CollectOptions, collect};
use sparkvla_eval::config::SuiteConfig;
use sparkvla_eval::task::Split;

use crate::progress;

/// `sparkvla collect`.
#[derive(Debug, Args)]
pub struct CollectArgs {
    /// The suite (only `robocerebra-mini`).
    #[arg(long, default_value = "robocerebra-mini")]
    suite: String,
    /// Case split: `train`, `val` or `test` (held out for `eval sim`).
    #[arg(long, default_value = "train")]
    split: String,
    /// Episodes to write.
    #[arg(long)]
    episodes: usize,
    /// `demo`: the scripted expert; `rollout`: the noisy executor with late and early stops.
    #[arg(long, value_enum, default_value_t = Kind::Demo)]
    kind: Kind,
    /// Output dataset directory (must not exist or be empty).
    #[arg(long)]
    out: PathBuf,
    /// Camera image side (the preset's `model.vision.image_size`).
    #[arg(long, default_value_t = 64)]
    image_size: u32,
    /// Suite settings.
    #[arg(long, default_value = "configs/eval.toml")]
    config: PathBuf,
    /// Parallel episodes (default: all cores).
    #[arg(long)]
    workers: Option<usize>,
    /// The label configuration the episodes will be built with (`labels build --config`):
    /// the executor's proposals are recorded for its horizon at its decision frames
    /// (default: the paper's values, as in configs/labels.toml).
    #[arg(long, value_name = "LABELS_TOML")]
    labels_config: Option<PathBuf>,
    /// Store the cameras as video with this codec (`av1`, LeRobot's default, or `h264`),
    /// in LeRobot's v3.0 video layout, instead of PNG images.
    #[arg(long, value_name = "CODEC", value_parser = crate::commands::video_codec)]
    video: Option<VideoCodec>,
    /// Chance, per episode and perturbation, of recording it under the evaluation's
    /// perturbations: the first subtask done before the recording starts (Dyn. Obs.) and an
    /// object moved 10 steps into each subtask (Dyn. Rand.), drawn independently.
    #[arg(long, value_name = "SHARE", default_value_t = 0.0)]
    perturbed: f64,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Kind {
    Demo,
    Rollout,
}

/// Runs `sparkvla collect`.
pub fn run(args: CollectArgs) -> anyhow::Result<()> {
    check_suite(&args.suite)?;
    let Some(split) = Split::parse(&args.split) else {
        bail!("unknown split {:?} (expected train, val or test)", args.split);
    };
    let suite = SuiteConfig::load(&args.config)?;
    let options = CollectOptions {
        split,
        kind: match args.kind {
            Kind::Demo => RecordKind::Demo,
            Kind::Rollout => RecordKind::Rollout,
        },
        episodes: args.episodes,
        image_size: args.image_size,
        video: args.video,
        workers: args.workers.unwrap_or_else(crate::commands::cores),
        suite,
        labels: match &args.labels_config {
            Some(path) => LabelConfig::from_file(path)?,
            None => LabelConfig::default(),
        },
        perturbed: args.perturbed,
    };
    let bar = progress::bar(args.episodes as u64, "collecting", "episodes");
    let summary = collect(&args.out, &options, &|| bar.inc(1))
        .with_context(|| format!("collecting into {}", args.out.display()))?;
    bar.finish_and_clear();
    println!(
        "collected {} {} episodes ({} frames, {}/{} subtasks completed; {} cases tried) into {}",
        summary.episodes,
        options.kind,
        summary.frames,
        summary.segments_done,
        summary.segments,
        summary.attempted,
        summary.root.display()
    );
    Ok(())
}

/// Refuses suites other than robocerebra-mini.
pub fn check_suite(suite: &str) -> anyhow::Result<()> {
    if suite != "robocerebra-mini" {
        bail!("unknown suite {suite:?} (expected robocerebra-mini)");
    }
    Ok(())
}
