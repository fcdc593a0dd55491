//! `sparkvla export`: a selector checkpoint as a portable policy bundle.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use sparkvla_data::lock::OutputLock;
use sparkvla_model::bundle::POLICY_JSON;
use sparkvla_model::device::DeviceKind;
use sparkvla_train::export::export_policy;

/// `sparkvla export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// A selector checkpoint, its phase directory or its run directory (newest checkpoint).
    #[arg(long)]
    checkpoint: PathBuf,
    /// The bundle's folder (replaced if it holds one).
    #[arg(long)]
    out: PathBuf,
    /// Fold the selector's LoRA into its context layers and write the planner in full, for
    /// runtimes without adapter code.
    #[arg(long)]
    merged: bool,
}

/// Runs `sparkvla export`.
pub fn run(args: ExportArgs) -> anyhow::Result<()> {
    let device = DeviceKind::Flex.device()?;
    let _lock = OutputLock::beside(&args.out)?;
    let source = export_policy(&args.checkpoint, &args.out, args.merged, &device)
        .with_context(|| format!("exporting {} to {}", args.checkpoint.display(), args.out.display()))?;
    println!(
        "export: {} → {} ({})",
        source.display(),
        args.out.display(),
        args.out.join(POLICY_JSON).display()
    );
    Ok(())
}
