//! Training and offline evaluation of SparkVLA's planner and selector.
//!
//! - [`config`]: the run configuration (`[model]`, `[data]`, `[train]`), `--set` overrides.
//! - [`trainer`]: the phases in order, the optimisation loop, resume, data parallelism.
//! - [`phases`]: what the planner and selector phases compute; anchor sources.
//! - [`loss`]: the stop-aware ranking loss (the paper's Algorithm 3).
//! - [`micro_batch`]: a micro-batch's gradients in parts computed at once on the CPU's cores.
//! - [`optim`]: AdamW, parameter groups, schedules, global gradient clipping.
//! - [`checkpoint`]: atomic checkpoints and the `last` pointer.
//! - [`metrics`], [`plot`]: `metrics.jsonl`, loss curves and histograms as SVG.
//! - [`offline`], [`evaluate`]: offline selector metrics on held-out labels.
//! - [`generation`]: the planner's greedy commands against the annotated ones.
//! - [`batch`], [`corpus`]: samples to tensors; labels with their datasets.

pub mod batch;
pub mod checkpoint;
pub mod config;
pub mod corpus;
pub mod diagnostics;
pub mod error;
pub mod evaluate;
pub mod export;
pub mod generation;
pub mod loss;
pub mod metrics;
pub mod micro_batch;
pub mod offline;
pub mod optim;
pub mod phases;
pub mod pretrain;
pub mod questions;
pub mod trainer;

pub use config::{Phase, RunConfig};
pub use error::{Result, TrainError};
pub use trainer::{Monitor, RunSummary, resume, train};
