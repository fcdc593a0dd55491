//! `sparkvla dataset synth|synth-mcap|info|frame|stats`.

use crate::progress;
use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use sparkvla_data::camera::{CameraStorage, encode_png};
use sparkvla_data::synth::{SynthConfig, SynthKind, write_dataset};
use sparkvla_data::{Dataset, EpisodeIndex};
use std::path::PathBuf;

#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Write a synthetic LeRobot v3.0 dataset with annotated subtasks (for trying the pipeline).
    Synth(SynthArgs),
    /// Write a synthetic MCAP recording (ROS 2 CDR: JointState, Float64MultiArray, two JPEG
    /// cameras, subtask events) matching configs/mcap-map.synthetic.toml.
    SynthMcap(SynthMcapArgs),
    /// Summarise a dataset: version, episodes, features, how each camera is stored, segments.
    Info(InfoArgs),
    /// Write one camera frame, decoded from its image or video storage, as PNG.
    Frame(FrameArgs),
    /// Compute meta/stats.json (state and action, with quantiles) from the data, e.g. for v2.1
    /// datasets, whose per-episode stats carry no quantiles.
    Stats(StatsArgs),
}

#[derive(Debug, Args)]
pub struct StatsArgs {
    /// Dataset folder.
    #[arg(long)]
    dataset: PathBuf,
    /// Replace an existing meta/stats.json.
    #[arg(long)]
    force: bool,
}

#[derive(Debug, Args)]
pub struct SynthMcapArgs {
    /// Output .mcap file (must not exist).
    #[arg(long)]
    out: PathBuf,
    /// Length of the recording in seconds.
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    /// Side of the recorded camera images, in pixels.
    #[arg(long, default_value_t = 96)]
    image_size: u32,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Kind {
    Demo,
    Rollout,
    Mixed,
}

#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Output folder (must not exist or be empty).
    #[arg(long)]
    out: PathBuf,
    /// Number of records.
    #[arg(long, default_value_t = 16)]
    episodes: usize,
    /// Record kinds.
    #[arg(long, value_enum, default_value_t = Kind::Mixed)]
    kind: Kind,
    /// Side of the square camera images, in pixels.
    #[arg(long, default_value_t = 64)]
    image_size: u32,
    /// Seed.
    #[arg(long, default_value_t = 7)]
    seed: u64,
}

#[derive(Debug, Args)]
pub struct FrameArgs {
    /// Dataset folder.
    #[arg(long)]
    dataset: PathBuf,
    /// Episode index.
    #[arg(long)]
    episode: i64,
    /// Frame index within the episode.
    #[arg(long)]
    frame: usize,
    /// Camera feature key, e.g. observation.images.front (default: the only camera).
    #[arg(long)]
    camera: Option<String>,
    /// Output PNG file.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Debug, Args)]
pub struct InfoArgs {
    /// Dataset folder.
    #[arg(long)]
    dataset: PathBuf,
}

pub fn run(command: DatasetCommand) -> anyhow::Result<()> {
    match command {
        DatasetCommand::Synth(args) => synth(args),
        DatasetCommand::SynthMcap(args) => synth_mcap(args),
        DatasetCommand::Info(args) => info(args),
        DatasetCommand::Frame(args) => frame(args),
        DatasetCommand::Stats(args) => stats(args),
    }
}

fn stats(args: StatsArgs) -> anyhow::Result<()> {
    let dataset = Dataset::open(&args.dataset)?;
    let path = dataset.root().join("meta/stats.json");
    if path.exists() && !args.force {
        anyhow::bail!("{}: already exists (use --force to replace it)", path.display());
    }
    let stats = dataset.compute_stats()?;
    stats.write(&path)?;
    let frames: i64 = dataset.episodes().iter().map(|e| e.length).sum();
    println!("wrote {} (observation.state, action over {frames} frames)", path.display());
    Ok(())
}

fn synth_mcap(args: SynthMcapArgs) -> anyhow::Result<()> {
    use sparkvla_data::import::synthetic::{RecordingSpec, recording};
    if args.out.exists() {
        anyhow::bail!("{}: already exists; refusing to overwrite", args.out.display());
    }
    let spec =
        RecordingSpec { seconds: args.seconds, image_size: args.image_size, ..RecordingSpec::default() };
    let bytes = recording(&spec).map_err(anyhow::Error::msg)?;
    std::fs::write(&args.out, &bytes).with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "wrote {:.0} s of synthetic recording ({:.1} MB) to {}",
        spec.seconds,
        bytes.len() as f64 / 1e6,
        args.out.display()
    );
    Ok(())
}

fn synth(args: SynthArgs) -> anyhow::Result<()> {
    let config = SynthConfig {
        episodes: args.episodes,
        kind: match args.kind {
            Kind::Demo => SynthKind::Demo,
            Kind::Rollout => SynthKind::Rollout,
            Kind::Mixed => SynthKind::Mixed,
        },
        image_size: args.image_size,
        seed: args.seed,
        ..SynthConfig::default()
    };
    let bar = progress::bar(config.episodes as u64, "writing", "episodes");
    let root = write_dataset(&args.out, &config, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let dataset = Dataset::open(&root)?;
    let frames: i64 = dataset.episodes().iter().map(|e| e.length).sum();
    let segments: usize = dataset.episodes().iter().map(|e| dataset.segments(e.index).len()).sum();
    println!(
        "wrote {} episodes, {frames} frames, {segments} segments to {}",
        dataset.episodes().len(),
        root.display()
    );
    Ok(())
}

fn frame(args: FrameArgs) -> anyhow::Result<()> {
    let dataset = Dataset::open(&args.dataset)?;
    let camera = match args.camera {
        Some(camera) if dataset.cameras().contains(&camera) => camera,
        Some(camera) => {
            anyhow::bail!(
                "{}: no camera {camera:?} (cameras: {})",
                args.dataset.display(),
                dataset.cameras().join(", ")
            )
        }
        None => match dataset.cameras() {
            [only] => only.clone(),
            [] => anyhow::bail!("{}: the dataset has no cameras", args.dataset.display()),
            many => anyhow::bail!(
                "{}: name one of the cameras with --camera: {}",
                args.dataset.display(),
                many.join(", ")
            ),
        },
    };
    if args.out.exists() {
        anyhow::bail!("{}: already exists", args.out.display());
    }
    let position = dataset.cameras().iter().position(|c| *c == camera).expect("checked above");
    let image = dataset
        .read_camera_images(EpisodeIndex(args.episode), &[args.frame])?
        .swap_remove(position)
        .remove(0);
    let png = encode_png(image.width, image.height, &image.rgb)?;
    std::fs::write(&args.out, png).with_context(|| format!("{}: cannot write", args.out.display()))?;
    println!(
        "wrote {} ({camera}, episode {}, frame {}, {}×{})",
        args.out.display(),
        args.episode,
        args.frame,
        image.width,
        image.height
    );
    Ok(())
}

fn info(args: InfoArgs) -> anyhow::Result<()> {
    let dataset = Dataset::open(&args.dataset)?;
    let info = dataset.info();
    let frames: i64 = dataset.episodes().iter().map(|e| e.length).sum();
    println!(
        "{}: LeRobot {}, {} fps, robot {}",
        args.dataset.display(),
        info.codebase_version,
        info.fps,
        info.robot_type.as_deref().unwrap_or("?")
    );
    println!("  {} episodes, {frames} frames, {} tasks", dataset.episodes().len(), dataset.tasks().len());
    for (name, feature) in &info.features {
        println!("  {name:<32} {} {:?}", feature.dtype, feature.shape);
    }
    for camera in dataset.cameras() {
        match dataset.camera_storage(camera) {
            Some(CameraStorage::Video { .. }) => {
                let first = dataset.episodes().first().context("no episodes")?.index;
                let stream = dataset.video_stream(first, camera)?;
                println!(
                    "  camera {camera}: video, {} {}, {}×{} ({})",
                    stream.codec,
                    stream.pixel_format,
                    stream.width,
                    stream.height,
                    dataset.video_file(first, camera)?.display()
                );
            }
            _ => {
                let shape = &info.features[camera].shape;
                println!("  camera {camera}: PNG images in the data parquet, {:?}", shape);
            }
        }
    }
    if dataset.has_segments() {
        let segments: Vec<_> = dataset.episodes().iter().flat_map(|e| dataset.segments(e.index)).collect();
        let succeeded = segments.iter().filter(|s| s.success).count();
        println!("  {} segments ({succeeded} completed, {} not)", segments.len(), segments.len() - succeeded);
        let (invalid, orphans) = (dataset.records_with_invalid_segments(), dataset.orphan_segments().len());
        if invalid + orphans > 0 {
            println!(
                "  {invalid} records with segments that break a rule, {orphans} sidecar rows naming no episode (`labels build` reports them)"
            );
        }
    } else {
        println!("  no segments sidecar (meta/segments.parquet)");
    }
    Ok(())
}
