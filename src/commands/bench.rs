//! `sparkvla bench labels|loader|import`: throughput on this machine, with the ratio against a
//! numpy / pyarrow reference doing the same work, run as a child process on the same data.

use crate::progress;
use anyhow::{Context, bail};
use clap::{Args, Subcommand, ValueEnum};
use serde::Deserialize;
use sparkvla_data::camera::CameraStorage;
use sparkvla_data::labels::{DatasetSummary, LabelBuilder, LabelConfig, LabelSet, LabelTable};
use sparkvla_data::lerobot::CodebaseVersion;
use sparkvla_data::loader::{DecisionLoader, LoaderConfig};
use sparkvla_data::sampler::{MixedSampler, SamplerConfig};
use sparkvla_data::synth::paper_scale_records;
use sparkvla_data::{Dataset, DatasetIndex, RecordMeta};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Time `labels build` and materialising every priority on synthetic paper-sized metadata.
    Labels(LabelsBench),
    /// Time the decision-sample loader (chunk, state, two camera images) on a dataset.
    Loader(LoaderBench),
    /// Time `import mcap` on a synthetic recording (20 Hz state/action, two 30 Hz JPEG cameras).
    Import(ImportBench),
    /// Time a training step (forward + backward + AdamW) of the scoring head, against PyTorch.
    Scorer(super::bench_model::ScorerBench),
    /// Time a training step of the whole selector and the latency of one decision.
    Selector(super::bench_model::SelectorBench),
    /// Control steps per second of the MuJoCo suite with both cameras rendered, and
    /// selector decisions per second.
    Rollout(super::bench_rollout::RolloutBench),
    /// Decide round trips through `sparkvla serve` on loopback, beside the in-process decision.
    Serve(super::bench_serve::ServeBench),
}

#[derive(Debug, Args)]
pub struct ImportBench {
    /// Use a synthetic recording (the only source so far).
    #[arg(long, required = true)]
    synthetic: bool,
    /// Length of the recording in seconds.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// Side of the camera images, recorded and stored.
    #[arg(long, default_value_t = 224)]
    image_size: u32,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Synthetic {
    /// 6,660 demo + 5,630 rollout records, ≈ 2.05 M decision samples (the paper: 2.03 M).
    Paper,
}

#[derive(Debug, Args)]
pub struct ReferenceArgs {
    /// Skip the Python reference run.
    #[arg(long)]
    pub no_reference: bool,
    /// Python interpreter for the reference (default: .venv/bin/python if present, else python3;
    /// the scorer and selector benches prefer .venv-torch/bin/python).
    #[arg(long)]
    pub python: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct LabelsBench {
    /// Size of the synthetic metadata.
    #[arg(long, value_enum)]
    synthetic: Synthetic,
    /// Label configuration (TOML); default the paper's.
    #[arg(long)]
    config: Option<PathBuf>,
    #[command(flatten)]
    reference: ReferenceArgs,
}

#[derive(Debug, Args)]
pub struct LoaderBench {
    /// An annotated dataset (e.g. from `sparkvla dataset synth`).
    #[arg(long)]
    dataset: PathBuf,
    /// Decision samples to load.
    #[arg(long, default_value_t = 2000)]
    samples: usize,
    /// Samples per parallel batch.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    #[command(flatten)]
    reference: ReferenceArgs,
}

pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    match command {
        BenchCommand::Labels(args) => labels(args),
        BenchCommand::Loader(args) => loader(args),
        BenchCommand::Import(args) => import(args),
        BenchCommand::Scorer(args) => super::bench_model::scorer(args),
        BenchCommand::Rollout(args) => super::bench_rollout::rollout(args),
        BenchCommand::Serve(args) => super::bench_serve::run(args),
        BenchCommand::Selector(args) => super::bench_model::selector(args),
    }
}

/// A file of the source tree, from the working directory or else from where this binary was
/// built, so benches run from any folder of a checkout.
pub(super) fn repo_file(relative: &str) -> PathBuf {
    let here = PathBuf::from(relative);
    if here.exists() { here } else { Path::new(env!("CARGO_MANIFEST_DIR")).join(relative) }
}

fn python(args: &ReferenceArgs) -> PathBuf {
    args.python.clone().unwrap_or_else(|| {
        let venv = repo_file(".venv/bin/python");
        if venv.exists() { venv } else { PathBuf::from("python3") }
    })
}

/// Runs a reference script and parses the JSON object it prints last. A missing interpreter
/// or package is reported, not fatal: the Rust figures stand on their own.
pub(super) fn run_reference<T: for<'de> Deserialize<'de>>(
    args: &ReferenceArgs,
    script: &str,
    script_args: &[String],
    setup: &str,
) -> Option<T> {
    if args.no_reference {
        return None;
    }
    let python = python(args);
    let output = match Command::new(&python).arg(repo_file(script)).args(script_args).output() {
        Ok(output) => output,
        Err(err) => {
            println!("reference: not run ({}: {err}); install it with {setup}", python.display());
            return None;
        }
    };
    if !output.status.success() {
        let stderr = String::from_utf8_lossy(&output.stderr);
        let last = stderr.lines().last().unwrap_or("no output");
        println!("reference: {script} failed ({last}); {setup} installs its packages");
        return None;
    }
    let stdout = String::from_utf8_lossy(&output.stdout);
    match stdout.lines().last().map(serde_json::from_str::<T>) {
        Some(Ok(value)) => Some(value),
        _ => {
            println!("reference: could not read the output of {script}");
            None
        }
    }
}

#[derive(Debug, Deserialize)]
struct LabelsReference {
    samples: u64,
    rho_sum: u64,
    y_stop: u64,
    pairs: u64,
    enumerate_s: f64,
    materialise_s: f64,
    numpy: String,
}

fn labels(args: LabelsBench) -> anyhow::Result<()> {
    let Synthetic::Paper = args.synthetic;
    let config = match &args.config {
        Some(path) => LabelConfig::from_file(path)?,
        None => LabelConfig::default(),
    };
    let records: Vec<RecordMeta> = paper_scale_records(config.seed).into_iter().map(|(_, r)| r).collect();
    let demo = records.iter().filter(|r| r.segments[0].kind == sparkvla_data::RecordKind::Demo).count();
    println!(
        "synthetic paper metadata: {demo} demo + {} rollout records, {} segments, {} threads",
        records.len() - demo,
        records.iter().map(|r| r.segments.len()).sum::<usize>(),
        rayon::current_num_threads()
    );
    let out = tempfile::tempdir()?;

    let start = Instant::now();
    let table = LabelTable::enumerate([(DatasetIndex(0), records.as_slice())], &config);
    let enumerate_s = start.elapsed().as_secs_f64();
    let summary = DatasetSummary {
        path: "synthetic:paper".into(),
        codebase_version: CodebaseVersion::V3_0,
        records: records.len() as u64,
        frames: records.iter().map(|r| r.length as u64).sum(),
        segments: records.iter().map(|r| r.segments.len() as u64).sum(),
        records_without_segments: 0,
    };
    let set = LabelSet::from_table(table, &config, vec![summary], Vec::new());
    set.write(out.path())?;
    let build_s = start.elapsed().as_secs_f64();

    let start = Instant::now();
    let labels = set.table.materialise(&config, 0);
    let pairs = labels.pair_count() as u64;
    let materialise_s = start.elapsed().as_secs_f64();
    let rho_sum: u64 = labels.rho.iter().map(|&r| u64::from(r)).sum();
    let y_stop = labels.targets.iter().filter(|t| t.y_stop).count() as u64;
    let samples = set.table.len() as u64;
    let size = std::fs::metadata(out.path().join("labels.parquet"))?.len();

    println!(
        "decision samples: {samples} ({:.1} % stop-positive, {pairs} ranking pairs)",
        100.0 * y_stop as f64 / samples as f64
    );
    println!(
        "labels build:     {build_s:.3} s ({:.2} M samples/s; enumerate {enumerate_s:.3} s, labels.parquet {:.1} MB) — target ≤ 10 s",
        samples as f64 / build_s / 1e6,
        size as f64 / 1e6
    );
    println!(
        "materialise all:  {materialise_s:.3} s ({:.2} M samples/s, H = {})",
        samples as f64 / materialise_s / 1e6,
        config.horizon
    );

    let csv = out.path().join("segments.csv");
    let mut text = String::from("record,kind,length,onset,tau\n");
    for (i, r) in records.iter().enumerate() {
        for s in &r.segments {
            writeln!(
                text,
                "{i},{},{},{},{}",
                u8::from(s.kind == sparkvla_data::RecordKind::Rollout),
                r.length,
                s.onset.get(),
                s.tau.map_or(-1, |t| t.get())
            )?;
        }
    }
    std::fs::write(&csv, text)?;
    let c = &config;
    let script_args = vec![
        "--segments".into(),
        csv.display().to_string(),
        format!("--horizon={}", c.horizon),
        format!("--jitter={}", c.boundary_jitter),
        format!("--post-boundary={}", c.post_boundary_frames),
        format!("--failure-frames={}", c.failure_frames),
        format!("--seed={}", c.seed),
    ];
    if let Some(reference) = run_reference::<LabelsReference>(
        &args.reference,
        "scripts/bench_labels_reference.py",
        &script_args,
        "scripts/setup-python.sh",
    ) {
        let same = (reference.samples, reference.rho_sum, reference.y_stop, reference.pairs)
            == (samples, rho_sum, y_stop, pairs);
        println!(
            "reference (numpy {}): enumerate {:.3} s, materialise {:.3} s; outputs {}",
            reference.numpy,
            reference.enumerate_s,
            reference.materialise_s,
            if same { "identical (samples, Σρ, stop positives, pairs)" } else { "DIFFER" }
        );
        println!(
            "ratio numpy / sparkvla (enumerate + materialise): {:.1}x",
            (reference.enumerate_s + reference.materialise_s) / (enumerate_s + materialise_s)
        );
        if !same {
            bail!(
                "reference disagrees: sparkvla (samples {samples}, Σρ {rho_sum}, y_stop {y_stop}, pairs {pairs}) vs numpy ({}, {}, {}, {})",
                reference.samples,
                reference.rho_sum,
                reference.y_stop,
                reference.pairs
            );
        }
    }
    Ok(())
}

#[derive(Debug, Deserialize)]
struct LoaderReference {
    samples: u64,
    seconds: f64,
    checksum: f64,
    pyarrow: String,
}

fn loader(args: LoaderBench) -> anyhow::Result<()> {
    let config = LabelConfig::default();
    let dataset = Dataset::open(&args.dataset)?;
    let datasets = vec![dataset];
    let report = LabelBuilder::new(&config).build(&datasets)?;
    let labels = LabelSet::from_build(report, &config, &datasets, &[args.dataset.display().to_string()]);
    let mut sampler = MixedSampler::new(&labels.table, SamplerConfig::default())?;
    let draws = sampler.next_batch(args.samples);
    let loader = DecisionLoader::new(&datasets, &labels, LoaderConfig::default())?;
    let bar = progress::bar(draws.len() as u64, "loading", "samples");
    let start = Instant::now();
    let mut checksum = 0f64;
    for batch in draws.chunks(args.batch.max(1)) {
        for sample in loader.load(batch)? {
            checksum += sample.chunk.iter().map(|&v| f64::from(v)).sum::<f64>();
            checksum += sample.images.iter().map(|i| f64::from(i.rgb[0])).sum::<f64>();
        }
        bar.inc(batch.len() as u64);
    }
    let seconds = start.elapsed().as_secs_f64();
    bar.finish_and_clear();
    let cameras = datasets[0].cameras().len();
    println!(
        "loader: {} samples in {seconds:.3} s = {:.0} samples/s (chunk [{}, {}] + state + {cameras} cameras at t and onset, {} threads)",
        draws.len(),
        draws.len() as f64 / seconds,
        config.horizon,
        datasets[0].action_dim(),
        rayon::current_num_threads()
    );

    let dir = tempfile::tempdir()?;
    let csv = dir.path().join("samples.csv");
    let mut text = String::from("episode,t,onset\n");
    for &(id, _) in &draws {
        let row = labels.table.find(id).context("drawn sample is in the table")?;
        let s = labels.table.row(row);
        writeln!(text, "{},{},{}", s.episode_index.get(), s.t, s.onset_frame)?;
    }
    std::fs::write(&csv, text)?;
    let script_args = vec![
        "--dataset".into(),
        absolute(&args.dataset).display().to_string(),
        "--samples".into(),
        csv.display().to_string(),
        format!("--horizon={}", config.horizon),
    ];
    // The pyarrow + Pillow reference decodes PNG cameras only; on video, LeRobot's own
    // loader below is the reference.
    let video = datasets[0]
        .cameras()
        .iter()
        .any(|camera| matches!(datasets[0].camera_storage(camera), Some(CameraStorage::Video { .. })));
    if video {
        println!("pyarrow reference: not run (cameras stored as video; LeRobot's loader is the reference)");
    } else if let Some(reference) = run_reference::<LoaderReference>(
        &args.reference,
        "scripts/bench_loader_reference.py",
        &script_args,
        "scripts/setup-python.sh",
    ) {
        let rate = reference.samples as f64 / reference.seconds;
        println!(
            "reference (pyarrow {} + numpy + Pillow, one process): {rate:.0} samples/s",
            reference.pyarrow
        );
        println!("ratio sparkvla / reference: {:.1}x", (draws.len() as f64 / seconds) / rate);
        let tolerance = 1e-3 * checksum.abs().max(1.0);
        if (reference.checksum - checksum).abs() > tolerance {
            println!(
                "warning: checksums differ (sparkvla {checksum:.4}, reference {:.4})",
                reference.checksum
            );
        }
    }
    // LeRobot's own loader, where scripts/setup-lerobot.sh has made its venv.
    let lerobot_python = repo_file(".venv-lerobot/bin/python");
    if args.reference.no_reference || !lerobot_python.is_file() {
        println!("LeRobot reference: not run (bash scripts/setup-lerobot.sh makes .venv-lerobot)");
        return Ok(());
    }
    let lerobot_args = ReferenceArgs { no_reference: false, python: Some(lerobot_python) };
    let threads = rayon::current_num_threads();
    let mut script_args = script_args;
    script_args.extend([format!("--workers={threads}"), format!("--batch={}", args.batch.max(1))]);
    if let Some(reference) = run_reference::<LerobotLoaderReference>(
        &lerobot_args,
        "scripts/bench_loader_lerobot.py",
        &script_args,
        "scripts/setup-lerobot.sh",
    ) {
        let rate = reference.samples as f64 / reference.seconds;
        println!(
            "LeRobot {} (LeRobotDataset, {} video backend, DataLoader with {threads} workers): {rate:.0} samples/s",
            reference.lerobot, reference.backend
        );
        println!("ratio sparkvla / LeRobot: {:.1}x", (draws.len() as f64 / seconds) / rate);
        let tolerance = 1e-3 * checksum.abs().max(1.0);
        if (reference.checksum - checksum).abs() > tolerance {
            println!("warning: checksums differ (sparkvla {checksum:.4}, LeRobot {:.4})", reference.checksum);
        }
    }
    Ok(())
}

#[derive(Debug, Deserialize)]
struct LerobotLoaderReference {
    samples: u64,
    seconds: f64,
    checksum: f64,
    lerobot: String,
    backend: String,
}

fn absolute(path: &Path) -> PathBuf {
    std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf())
}

fn import(args: ImportBench) -> anyhow::Result<()> {
    use sparkvla_data::import::McapImporter;
    use sparkvla_data::import::synthetic::{RecordingSpec, map_for, recording};
    let spec = RecordingSpec {
        seconds: args.seconds,
        image_size: args.image_size,
        subtask_seconds: 5.0,
        ..RecordingSpec::default()
    };
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("recording.mcap");
    let start = Instant::now();
    let bytes = recording(&spec).map_err(anyhow::Error::msg)?;
    std::fs::write(&path, &bytes)?;
    println!(
        "synthetic recording: {:.0} s, 20 Hz JointState + Float64MultiArray, {} × 30 Hz {}² JPEG, {:.1} MB zstd (written in {:.2} s)",
        spec.seconds,
        spec.cameras,
        spec.image_size,
        bytes.len() as f64 / 1e6,
        start.elapsed().as_secs_f64()
    );

    // Reference in the same process: only reading every message of the file.
    let start = Instant::now();
    let mut messages = 0u64;
    for message in mcap::MessageStream::new(&bytes)? {
        messages += u64::from(!message?.data.is_empty());
    }
    let read_s = start.elapsed().as_secs_f64();

    let map = map_for(&spec, spec.image_size);
    let start = Instant::now();
    let report = McapImporter::new(&map).import(&[path], &dir.path().join("dataset"))?;
    let import_s = start.elapsed().as_secs_f64();
    let mb = report.bytes as f64 / 1e6;
    println!(
        "import mcap: {import_s:.2} s = {:.1} MB/s, {:.0} frames/s ({} frames, {} segments, {} threads)",
        mb / import_s,
        report.frames as f64 / import_s,
        report.frames,
        report.segments,
        rayon::current_num_threads()
    );
    println!(
        "reference (reading the {messages} messages only): {read_s:.3} s = {:.0} MB/s; import costs {:.1}x the bare read (JPEG decode, resize, PNG encode, parquet)",
        mb / read_s,
        import_s / read_s
    );
    Ok(())
}
