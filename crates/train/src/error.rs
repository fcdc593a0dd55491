//! Errors of the train crate. Each names the file, the config field or the step.

use std::path::PathBuf;

use sparkvla_data::DataError;
use sparkvla_model::ModelError;

/// What can stop a training run or an offline evaluation.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The run configuration is not valid; caught before any compute.
    #[error("{}: {message}", path.display())]
    Config {
        /// The configuration file (or the run directory it came from).
        path: PathBuf,
        /// What is wrong, naming the field.
        message: String,
    },
    /// A checkpoint is missing, incomplete or does not fit this run.
    #[error("checkpoint {}: {message}", path.display())]
    Checkpoint {
        /// The checkpoint directory.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The loss or a gradient stopped being finite.
    #[error(
        "step {step}: the {what} is {value}; training stopped, the last good checkpoint is {last_checkpoint}"
    )]
    NonFinite {
        /// The optimizer step that produced it (1-based).
        step: u64,
        /// `loss` or `gradient norm`.
        what: &'static str,
        /// The offending value.
        value: f64,
        /// The newest checkpoint on disk, or a note that none was written.
        last_checkpoint: String,
    },
    /// A data-parallel replica failed or panicked.
    #[error("{}", match rank { Some(rank) => format!("data-parallel training stopped: device {rank} failed (its error is above)"), None => "a data-parallel worker panicked".to_owned() })]
    Worker {
        /// The device that failed, when known.
        rank: Option<usize>,
    },
    /// A line of `metrics.jsonl` is not a record.
    #[error("{}: line {line}: {message}", path.display())]
    Metrics {
        /// The log.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// The labels cannot feed a phase.
    #[error("{}: {message}", path.display())]
    Labels {
        /// The label directory.
        path: PathBuf,
        /// What is missing.
        message: String,
    },
    /// The data crate failed (datasets, labels, loader).
    #[error(transparent)]
    Data(#[from] DataError),
    /// The model crate failed (presets, weights, tokenizer).
    #[error(transparent)]
    Model(#[from] ModelError),
}

impl TrainError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io { path: path.into(), source }
    }

    pub(crate) fn config(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::Config { path: path.into(), message: message.into() }
    }

    pub(crate) fn checkpoint(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::Checkpoint { path: path.into(), message: message.into() }
    }
}

/// Result of the train crate.
pub type Result<T, E = TrainError> = std::result::Result<T, E>;
