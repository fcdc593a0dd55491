//! `sparkvla import mcap|segments`.

use crate::progress;
use clap::{Args, Subcommand, ValueEnum};
use sparkvla_data::import::annotations::{self, SidecarMode};
use sparkvla_data::import::{McapImporter, McapMap, mcap_files};
use sparkvla_data::lock::OutputLock;
use sparkvla_data::video::VideoCodec;
use sparkvla_data::{Dataset, EpisodeIndex, RecordKind};
use std::path::PathBuf;

#[derive(Debug, Subcommand)]
pub enum ImportCommand {
    /// Convert MCAP recordings (ROS 2 CDR or JSON) into a LeRobot v3.0 dataset with segments.
    Mcap(McapArgs),
    /// Write or merge the segments sidecar from another annotation convention.
    Segments(SegmentsArgs),
}

#[derive(Debug, Args)]
pub struct McapArgs {
    /// An MCAP file, or a folder of them (imported in natural name order); repeat for several.
    #[arg(long = "input", required = true)]
    inputs: Vec<PathBuf>,
    /// Topic map (see configs/mcap-map.example.toml).
    #[arg(long)]
    map: PathBuf,
    /// Output dataset folder (must not exist or be empty).
    #[arg(long)]
    out: PathBuf,
    /// Dataset clock in frames per second, instead of the map's.
    #[arg(long)]
    fps: Option<u32>,
    /// Store the cameras as video with this codec (`av1`, LeRobot's default, or `h264`)
    /// instead of PNG images.
    #[arg(long, value_name = "CODEC", value_parser = crate::commands::video_codec)]
    video: Option<VideoCodec>,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Source {
    /// RoboCerebra task_description.txt files (--input FILE or folder).
    Robocerebra,
    /// LeRobot's language_persistent column (style = "subtask").
    LerobotLanguage,
    /// LeRobot's legacy subtask_index column with meta/subtasks.parquet.
    LerobotSubtasks,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Kind {
    Demo,
    Rollout,
}

#[derive(Debug, Args)]
pub struct SegmentsArgs {
    /// Annotation convention.
    #[arg(long = "from", value_enum)]
    from: Source,
    /// The dataset whose meta/segments.parquet is written.
    #[arg(long)]
    dataset: PathBuf,
    /// RoboCerebra: a task_description.txt, or a folder whose files map to episodes in path order.
    #[arg(long)]
    input: Option<PathBuf>,
    /// RoboCerebra with one file: the episode it describes (default: the only episode).
    #[arg(long)]
    episode: Option<i64>,
    /// Record kind of the imported segments.
    #[arg(long, value_enum, default_value_t = Kind::Demo)]
    kind: Kind,
    /// Keep existing segments of episodes this import does not cover.
    #[arg(long, conflicts_with = "replace")]
    merge: bool,
    /// Replace an existing sidecar.
    #[arg(long)]
    replace: bool,
}

pub fn run(command: ImportCommand) -> anyhow::Result<()> {
    match command {
        ImportCommand::Mcap(args) => mcap(args),
        ImportCommand::Segments(args) => segments(args),
    }
}

fn mcap(args: McapArgs) -> anyhow::Result<()> {
    let map = McapMap::from_file(&args.map)?;
    let mut files = Vec::new();
    for input in &args.inputs {
        files.extend(mcap_files(input)?);
    }
    let total: u64 = files.iter().filter_map(|f| std::fs::metadata(f).ok()).map(|m| m.len()).sum();
    let bar = progress::bar(total, "importing", "bytes");
    let tick = |bytes: u64| bar.inc(bytes);
    let mut importer = McapImporter::new(&map).on_file(&tick);
    if let Some(fps) = args.fps {
        importer = importer.fps(fps);
    }
    if let Some(codec) = args.video {
        importer = importer.video(codec);
    }
    let report = importer.import(&files, &args.out);
    bar.finish_and_clear();
    let report = report?;
    for note in report.truncated.iter().chain(&report.rejected).chain(&report.tolerance_notes) {
        eprintln!("warning: {note}");
    }
    println!(
        "imported {} files ({:.1} MB, {} messages) to {}: {} episodes, {} frames, {} segments ({} unfinished); {} stream frames beyond tolerance, {} episodes rejected, {} files truncated",
        report.files,
        report.bytes as f64 / 1e6,
        report.messages,
        args.out.display(),
        report.episodes,
        report.frames,
        report.segments,
        report.unfinished_segments,
        report.frames_beyond_tolerance,
        report.rejected.len(),
        report.truncated.len()
    );
    Ok(())
}

fn segments(args: SegmentsArgs) -> anyhow::Result<()> {
    // The dataset's writer lock: no sidecar is written into a dataset being written.
    let _lock = OutputLock::beside(&args.dataset)?;
    let dataset = Dataset::open(&args.dataset)?;
    let kind = match args.kind {
        Kind::Demo => RecordKind::Demo,
        Kind::Rollout => RecordKind::Rollout,
    };
    let segments = match args.from {
        Source::Robocerebra => {
            let input = args
                .input
                .as_deref()
                .ok_or_else(|| anyhow::anyhow!("--from robocerebra needs --input FILE_OR_FOLDER"))?;
            annotations::from_robocerebra(&dataset, input, args.episode.map(EpisodeIndex), kind)?
        }
        Source::LerobotLanguage => annotations::from_language_persistent(&dataset, kind)?,
        Source::LerobotSubtasks => annotations::from_subtask_index(&dataset, kind)?,
    };
    let mode = match (args.merge, args.replace) {
        (true, _) => SidecarMode::Merge,
        (_, true) => SidecarMode::Replace,
        _ => SidecarMode::Create,
    };
    let summary = annotations::write_sidecar(&dataset, segments, mode)?;
    println!(
        "wrote {} segments of {} episodes to {} ({} kept from the previous sidecar)",
        summary.segments,
        summary.episodes,
        dataset.root().join("meta/segments.parquet").display(),
        summary.kept
    );
    Ok(())
}
