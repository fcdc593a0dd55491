//! `sparkvla`: label, train and evaluate the stop-aware action-prefix selector of SparkVLA.

mod commands;
mod progress;

use clap::{Parser, Subcommand};
use sparkvla_eval::sim::SOFTWARE_RASTERIZER_THREADS;
use std::process::ExitCode;

/// Train and evaluate the stop-aware action-prefix selector of SparkVLA.
#[derive(Debug, Parser)]
#[command(name = "sparkvla", version, about, long_about = None)]
struct Cli {
    /// Worker threads for parallel work (default: all cores).
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Build and inspect ordinal priority labels.
    #[command(subcommand)]
    Labels(commands::labels::LabelsCommand),
    /// Bring MCAP recordings and outside subtask annotations into the canonical dataset.
    #[command(subcommand)]
    Import(commands::import::ImportCommand),
    /// Create and inspect datasets.
    #[command(subcommand)]
    Dataset(commands::dataset::DatasetCommand),
    /// Record demonstrations or rollouts in the MuJoCo suite.
    Collect(commands::collect::CollectArgs),
    /// Train the planner and the selector (the phases of a run configuration).
    Train(commands::train::TrainArgs),
    /// Evaluate selector checkpoints.
    #[command(subcommand)]
    Eval(commands::eval::EvalCommand),
    /// Write a selector checkpoint as a portable policy bundle.
    Export(commands::export::ExportArgs),
    /// Serve a policy bundle over openpi's websocket protocol.
    Serve(commands::serve::ServeArgs),
    /// Measure throughput on this machine.
    #[command(subcommand)]
    Bench(commands::bench::BenchCommand),
}

fn run(cli: Cli) -> anyhow::Result<()> {
    if let Some(threads) = cli.threads {
        rayon::ThreadPoolBuilder::new().num_threads(threads).build_global()?;
    }
    match cli.command {
        Command::Labels(command) => commands::labels::run(command),
        Command::Dataset(command) => commands::dataset::run(command),
        Command::Import(command) => commands::import::run(command),
        Command::Collect(args) => commands::collect::run(args),
        Command::Train(args) => commands::train::run(args),
        Command::Eval(command) => commands::eval::run(command),
        Command::Export(args) => commands::export::run(args),
        Command::Serve(args) => commands::serve::run(args),
        Command::Bench(command) => commands::bench::run(command),
    }
}

/// Sets [`SOFTWARE_RASTERIZER_THREADS`] to 0 unless the environment sets it (its docs say
/// why). The workspace's one `unsafe`: the environment may only change while no other thread
/// can read it, so this runs first in `main`.
#[allow(unsafe_code)]
fn render_in_calling_thread() {
    if std::env::var_os(SOFTWARE_RASTERIZER_THREADS).is_none() {
        // SAFETY: `main` calls this before anything starts a thread.
        unsafe { std::env::set_var(SOFTWARE_RASTERIZER_THREADS, "0") };
    }
}

fn main() -> ExitCode {
    render_in_calling_thread();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("SPARKVLA_LOG").unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            let causes: Vec<String> = err.chain().map(ToString::to_string).collect();
            // Library errors already carry their cause in their message; print each text once.
            let mut line = String::new();
            for cause in causes {
                if !line.contains(&cause) {
                    if !line.is_empty() {
                        line.push_str(": ");
                    }
                    line.push_str(&cause);
                }
            }
            eprintln!("error: {}", line.replace('\n', " "));
            ExitCode::FAILURE
        }
    }
}
