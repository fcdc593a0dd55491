//! `sparkvla serve`: a policy bundle behind openpi's websocket protocol.

use std::net::TcpListener;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use clap::Args;
use sparkvla_eval::config::{SuiteConfig, Unconfirmed};
use sparkvla_model::device::DeviceKind;
use sparkvla_model::runtime::PolicyRuntime;
use sparkvla_serve::{DecisionSettings, RuntimePool, ServeOptions};

/// `sparkvla serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// The policy bundle (`sparkvla export`).
    #[arg(long)]
    policy: PathBuf,
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// Port to listen on (0: a free one, printed).
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// The loop's settings: the STOP rule, threshold and confirmation window, `max_prefix`.
    #[arg(long, default_value = "configs/eval.toml")]
    config: PathBuf,
    /// Copies of the models, so this many requests infer at once (default: all cores).
    #[arg(long)]
    workers: Option<usize>,
    /// The largest frame a client may send, in bytes.
    #[arg(long, default_value_t = 16 << 20)]
    max_message_bytes: usize,
    /// Device of the models.
    #[arg(long, default_value = "flex")]
    device: DeviceKind,
}

/// Runs `sparkvla serve` until the process is stopped.
pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    let suite = SuiteConfig::load(&args.config)?;
    let device = args.device.device()?;
    let workers = args.workers.unwrap_or_else(super::cores).max(1);
    let runtimes = (0..workers)
        .map(|_| PolicyRuntime::load(&args.policy, &device))
        .collect::<Result<Vec<_>, _>>()
        .with_context(|| format!("loading {}", args.policy.display()))?;
    let listener = TcpListener::bind((args.host.as_str(), args.port))
        .with_context(|| format!("listening on {}:{}", args.host, args.port))?;
    let address = listener.local_addr()?;
    let options =
        ServeOptions { decisions: decision_settings(&suite), max_message_bytes: args.max_message_bytes };
    println!("serve: {} on ws://{address} ({workers} workers)", args.policy.display());
    let log: Arc<dyn Fn(&str) + Send + Sync> = Arc::new(|line: &str| eprintln!("serve: {line}"));
    sparkvla_serve::serve(listener, Arc::new(RuntimePool::new(runtimes)), options, log)?;
    Ok(())
}

/// The loop's decision settings of `configs/eval.toml`, for a server.
pub fn decision_settings(suite: &SuiteConfig) -> DecisionSettings {
    DecisionSettings {
        rule: suite.stop.rule,
        threshold: suite.stop.threshold,
        max_prefix: suite.max_prefix,
        confirmations: suite.stop.confirmations,
        unconfirmed_actions: suite.stop.unconfirmed_actions,
        hold_while_unconfirmed: suite.stop.while_unconfirmed == Unconfirmed::Hold,
    }
}
