//! `sparkvla train`: the phases of a run configuration, with a progress bar, a clean
//! stop on SIGINT / SIGTERM (a checkpoint first), and `--resume`.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use sparkvla_data::lock::OutputLock;
use sparkvla_train::metrics::{self, StepRecord};
use sparkvla_train::{Monitor, Phase, RunConfig};

/// `sparkvla train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Run configuration (`configs/mini.toml`, `configs/paper.toml`).
    #[arg(long, required_unless_present_any = ["resume", "plot"], conflicts_with_all = ["resume", "plot"])]
    config: Option<PathBuf>,
    /// Redraw the loss plots of the run in this directory from its metrics, without training.
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "resume")]
    plot: Option<PathBuf>,
    /// Continue the run in this directory from each phase's last checkpoint.
    #[arg(long, value_name = "RUN_DIR")]
    resume: Option<PathBuf>,
    /// Override a configuration key, e.g. `--set train.selector.steps=500`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// Devices, comma-separated (`flex`, `libtorch`, `cuda:0,cuda:1,…`); overrides `train.devices`.
    #[arg(long, value_delimiter = ',')]
    devices: Vec<String>,
}

struct Bar {
    bar: Mutex<Option<ProgressBar>>,
}

impl Monitor for Bar {
    fn phase_started(&self, phase: Phase, done: u64, total: u64) {
        let bar = ProgressBar::new(total);
        bar.set_style(
            ProgressStyle::with_template("{prefix:>8} [{bar:30}] {pos}/{len} steps {msg} eta {eta}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        bar.set_prefix(phase.to_string());
        bar.set_position(done);
        bar.reset_eta();
        *self.bar.lock().unwrap_or_else(|p| p.into_inner()) = Some(bar);
    }

    fn step(&self, record: &StepRecord) {
        if let Some(bar) = self.bar.lock().unwrap_or_else(|p| p.into_inner()).as_ref() {
            bar.set_position(record.step);
            bar.set_message(format!(
                "loss {:.4} lr {:.2e} {:.0} samples/s",
                record.loss, record.lr, record.samples_per_s
            ));
        }
    }

    fn message(&self, text: &str) {
        match self.bar.lock().unwrap_or_else(|p| p.into_inner()).as_ref() {
            Some(bar) if !bar.is_hidden() => bar.println(text),
            _ => eprintln!("{text}"),
        }
    }

    fn phase_finished(&self, _phase: Phase) {
        if let Some(bar) = self.bar.lock().unwrap_or_else(|p| p.into_inner()).take() {
            bar.finish_and_clear();
        }
    }
}

/// Runs `sparkvla train`.
pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    if let Some(run_dir) = &args.plot {
        anyhow::ensure!(run_dir.is_dir(), "{}: no such run directory", run_dir.display());
        // The plots are the trainer's files: redrawn only while no trainer holds the run.
        let _lock = OutputLock::beside(run_dir)?;
        let mut drawn = 0;
        for phase in [Phase::Pretrain, Phase::Planner, Phase::Selector] {
            let dir = run_dir.join(phase.name());
            if dir.join(metrics::METRICS).is_file() {
                println!("{}", metrics::plot_losses(&dir, phase)?.display());
                drawn += 1;
            }
        }
        anyhow::ensure!(drawn > 0, "{} holds no phase with a metrics.jsonl", run_dir.display());
        return Ok(());
    }
    let mut overrides = args.overrides;
    if !args.devices.is_empty() {
        let list: Vec<String> = args.devices.iter().map(|d| format!("\"{d}\"")).collect();
        overrides.push(format!("train.devices=[{}]", list.join(", ")));
    }
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || {
        if flag.swap(true, Ordering::SeqCst) {
            eprintln!("second interrupt: exiting without a checkpoint");
            std::process::exit(130);
        }
        eprintln!("interrupt: writing a checkpoint after this step (again to exit at once)");
    })
    .context("installing the SIGINT/SIGTERM handler")?;
    let monitor = Bar { bar: Mutex::new(None) };
    let summary = match (&args.config, &args.resume) {
        (_, Some(run_dir)) => sparkvla_train::resume(run_dir, &overrides, &monitor, &stop)?,
        (Some(config), None) => {
            let config = RunConfig::load(config, &overrides)?;
            sparkvla_train::train(&config, &monitor, &stop)?
        }
        (None, None) => unreachable!("clap requires --config, --resume or --plot"),
    };
    for phase in &summary.phases {
        let validation = phase
            .validation
            .as_ref()
            .map(|m| {
                let keys = [
                    "stop_accuracy",
                    "majority_rate",
                    "stop_margin_auc",
                    "pairwise_accuracy",
                    "command_exact_match",
                    "explained",
                    "loss",
                ];
                let parts: Vec<String> = keys
                    .iter()
                    .filter_map(|k| m.get(*k).and_then(|v| v.as_f64()).map(|v| format!("{k} {v:.4}")))
                    .collect();
                format!("; validation {}", parts.join(", "))
            })
            .unwrap_or_default();
        println!(
            "{}: step {}/{} in {:.1} s ({:.1} samples/s){validation}; checkpoint {}",
            phase.phase,
            phase.step,
            phase.steps,
            phase.wall_s,
            phase.samples_per_s,
            phase.checkpoint.display()
        );
    }
    if summary.interrupted() {
        println!("stopped on request; continue with `sparkvla train --resume {}`", summary.run_dir.display());
    } else {
        println!("run finished: {}", summary.run_dir.display());
    }
    Ok(())
}
