//! `sparkvla labels build|show`.

use crate::progress;
use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use sparkvla_data::labels::store::LABELS_JSON;
use sparkvla_data::labels::{LabelBuilder, LabelConfig, LabelSet, Skipped};
use sparkvla_data::lock::OutputLock;
use sparkvla_data::{Dataset, SampleId};
use std::path::PathBuf;

#[derive(Debug, Subcommand)]
pub enum LabelsCommand {
    /// Build decision samples and priority labels from annotated datasets.
    Build(BuildArgs),
    /// Print the materialised labels of one decision sample.
    Show(ShowArgs),
}

#[derive(Debug, Args)]
pub struct BuildArgs {
    /// A LeRobot dataset (v3.0 or v2.1) with a meta/segments.parquet sidecar; repeat for several.
    #[arg(long = "dataset", required = true)]
    datasets: Vec<PathBuf>,
    /// Output folder for labels.parquet and labels.json.
    #[arg(long)]
    out: PathBuf,
    /// Label configuration (TOML); defaults are the paper's (see configs/labels.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Skip invalid records instead of failing; they are counted and listed in labels.json.
    #[arg(long)]
    skip_invalid: bool,
    /// Replace labels already present in --out.
    #[arg(long)]
    force: bool,
}

#[derive(Debug, Args)]
pub struct ShowArgs {
    /// Folder written by `labels build`.
    #[arg(long)]
    labels: PathBuf,
    /// Sample id.
    #[arg(long)]
    sample: u64,
    /// Boundary jitter Δ to use instead of the seeded draw.
    #[arg(long, allow_hyphen_values = true)]
    delta: Option<i64>,
    /// Epoch of the seeded draw of Δ.
    #[arg(long, default_value_t = 0)]
    epoch: u64,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

pub fn run(command: LabelsCommand) -> anyhow::Result<()> {
    match command {
        LabelsCommand::Build(args) => build(args),
        LabelsCommand::Show(args) => show(args),
    }
}

fn build(args: BuildArgs) -> anyhow::Result<()> {
    let config = match &args.config {
        Some(path) => LabelConfig::from_file(path)?,
        None => LabelConfig::default(),
    };
    // Held through the build: a second build of the same labels is refused at once.
    let _lock = OutputLock::beside(&args.out)?;
    if args.out.join(LABELS_JSON).exists() && !args.force {
        bail!("{}: labels already exist (use --force to replace them)", args.out.display());
    }
    let datasets = args.datasets.iter().map(Dataset::open).collect::<Result<Vec<_>, _>>()?;
    for dataset in &datasets {
        warn_of_absent_videos(dataset);
    }
    let records: u64 = datasets.iter().map(|d| d.episodes().len() as u64).sum();
    let bar = progress::bar(records, "checking", "records");
    let tick = || bar.inc(1);
    let report =
        LabelBuilder::new(&config).skip_invalid(args.skip_invalid).on_record(&tick).build(&datasets)?;
    bar.finish_and_clear();
    let paths: Vec<String> = args.datasets.iter().map(|p| p.display().to_string()).collect();
    let labels = LabelSet::from_build(report, &config, &datasets, &paths);
    labels.write(&args.out).with_context(|| format!("writing labels to {}", args.out.display()))?;
    let m = &labels.manifest;
    let skipped_records = m.skipped.iter().filter(|s| s.what == Skipped::Record).count();
    let skipped_rows = m.skipped.len() - skipped_records;
    if m.samples == 0 {
        bail!(
            "no decision samples were built from {records} records ({skipped_records} records and {skipped_rows} sidecar rows skipped; the reasons are listed in {})",
            args.out.join(LABELS_JSON).display()
        );
    }
    let counts: Vec<String> = m.counts.iter().map(|(k, v)| format!("{k} {v}")).collect();
    println!(
        "wrote {} decision samples from {} records of {} datasets to {} ({}; stop-positive {:.1} %; {skipped_records} records and {skipped_rows} sidecar rows skipped)",
        m.samples,
        m.records,
        datasets.len(),
        args.out.display(),
        counts.join(", "),
        100.0 * m.stop_positive_fraction,
    );
    Ok(())
}

fn show(args: ShowArgs) -> anyhow::Result<()> {
    let labels = LabelSet::read(&args.labels)?;
    let row = labels.table.find(SampleId(args.sample)).with_context(|| {
        format!(
            "{}: no sample {} (the label set has {})",
            args.labels.display(),
            args.sample,
            labels.table.len()
        )
    })?;
    let sample = labels.table.row(row);
    let config = &labels.manifest.config;
    if args.delta.is_some_and(|d| d.abs() > 1_000_000_000) {
        bail!("--delta {}: must be within ±1000000000 frames", args.delta.unwrap_or_default());
    }
    let p = sample.priorities(config, args.epoch, args.delta);
    let pairs = p.pairs().count();
    if args.json {
        let value = serde_json::json!({
            "sample_id": sample.sample_id,
            "dataset_index": sample.dataset_index,
            "dataset": labels.manifest.datasets.get(sample.dataset_index.get() as usize).map(|d| d.path.as_str()),
            "episode_index": sample.episode_index,
            "segment_index": sample.segment_index,
            "t": sample.t,
            "episode_length": sample.episode_length,
            "onset_frame": sample.onset_frame,
            "tau_frame": sample.tau_frame,
            "success": sample.success,
            "kind": sample.kind,
            "epoch": args.epoch,
            "horizon": config.horizon,
            "delta": p.targets.delta,
            "tau_prime": p.targets.tau_prime,
            "n_star": p.targets.n_star,
            "rho": p.rho,
            "valid": p.valid,
            "y_stop": p.targets.y_stop,
            "w_rank": p.targets.w_rank,
            "w_stop": p.targets.w_stop,
            "pairs": pairs,
        });
        println!("{value}");
        return Ok(());
    }
    let dataset =
        labels.manifest.datasets.get(sample.dataset_index.get() as usize).map_or("?", |d| d.path.as_str());
    let opt = |v: Option<i64>| v.map_or_else(|| "-".to_string(), |v| v.to_string());
    println!(
        "{} of {dataset}: {}, {}, t {} of T {}",
        sample.sample_id, sample.episode_index, sample.segment_index, sample.t, sample.episode_length
    );
    println!(
        "  {} {}, onset {}, tau {}; epoch {}: delta {}, tau' {}, n* {}",
        sample.kind,
        if sample.success { "success" } else { "failure" },
        sample.onset_frame,
        opt(sample.tau_frame),
        args.epoch,
        opt(p.targets.delta),
        opt(p.targets.tau_prime),
        opt(p.targets.n_star)
    );
    println!(
        "  y_stop {}, w_rank {}, w_stop {}, {pairs} ranking pairs",
        u8::from(p.targets.y_stop),
        p.targets.w_rank,
        p.targets.w_stop
    );
    print_row(
        "  candidate",
        &(0..=config.horizon)
            .map(|i| if i == 0 { "S".to_string() } else { i.to_string() })
            .collect::<Vec<_>>(),
    );
    print_row("  rho", &p.rho.iter().map(ToString::to_string).collect::<Vec<_>>());
    print_row("  valid", &p.valid.iter().map(|v| if *v { "1" } else { "0" }.to_string()).collect::<Vec<_>>());
    Ok(())
}

fn print_row(label: &str, cells: &[String]) {
    let line: Vec<String> = cells.iter().map(|c| format!("{c:>4}")).collect();
    println!("{label:<11}{}", line.join(""));
}

/// Labels read no pixels, so absent video files do not stop them; the trainer will need them.
fn warn_of_absent_videos(dataset: &Dataset) {
    let mut absent: Vec<PathBuf> = dataset
        .episodes()
        .iter()
        .flat_map(|e| dataset.cameras().iter().filter_map(|c| dataset.video_file(e.index, c).ok()))
        .filter(|path| !path.is_file())
        .map(std::path::Path::to_path_buf)
        .collect();
    absent.sort();
    absent.dedup();
    if let Some(first) = absent.first() {
        eprintln!(
            "warning: {}: {} video files absent (first: {}); the labels need no pixels, but training will read them",
            dataset.root().display(),
            absent.len(),
            first.display()
        );
    }
}
