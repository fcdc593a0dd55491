//! Errors of the model crate. Each names the file and, where one applies, the
//! tensor key or configuration field.

use std::path::PathBuf;

/// What can go wrong building, loading or saving a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A preset or configuration file is not valid TOML for its type.
    #[error("{path}: {message}")]
    Config {
        /// The file.
        path: PathBuf,
        /// What is wrong, naming the field.
        message: String,
    },
    /// A configuration value is out of range.
    #[error("{path}: `{field}` {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// Dotted field name.
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// A checkpoint tensor has a different shape than the module expects.
    #[error(
        "{path}: tensor `{key}` has shape {found:?}, the model expects {expected:?} (linear weights as [in, out])"
    )]
    Shape {
        /// The checkpoint.
        path: PathBuf,
        /// Key in the checkpoint's naming.
        key: String,
        /// Shape the module needs.
        expected: Vec<usize>,
        /// Shape in the file.
        found: Vec<usize>,
    },
    /// Tensors the module needs are absent from the checkpoint.
    #[error("{path}: {} tensor(s) missing, e.g. `{}`", missing.len(), missing.first().map(String::as_str).unwrap_or(""))]
    Missing {
        /// The checkpoint.
        path: PathBuf,
        /// Module paths without a tensor.
        missing: Vec<String>,
    },
    /// The checkpoint could not be parsed or applied.
    #[error("{path}: {message}")]
    Checkpoint {
        /// The checkpoint.
        path: PathBuf,
        /// The cause.
        message: String,
    },
    /// A data file (the normaliser's statistics) could not be read.
    #[error(transparent)]
    Data(#[from] sparkvla_data::DataError),
    /// An input does not fit the model (camera count, image size, widths).
    #[error("`{field}` {message}")]
    Input {
        /// The model's setting the input disagrees with, e.g. `model.cameras`.
        field: String,
        /// What the input has instead.
        message: String,
    },
    /// A policy bundle is incomplete or of another format.
    #[error("{path}: {message}")]
    Bundle {
        /// The file of the bundle at fault.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A tokenizer could not be loaded, built or applied.
    #[error("tokenizer {path}: {message}")]
    Tokenizer {
        /// The tokenizer file (or `<built>` for one made in memory).
        path: PathBuf,
        /// The cause.
        message: String,
    },
}

impl ModelError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io { path: path.into(), source }
    }
}
