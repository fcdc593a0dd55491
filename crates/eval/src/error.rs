//! Errors of the suite, the closed loop and the reports, naming the file, case or field.

use std::path::PathBuf;

/// What can go wrong while collecting, evaluating or reporting.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// MuJoCo refused the scene or its library is missing or of another version.
    #[error("MuJoCo: {0} (run scripts/setup-mujoco.sh)")]
    Mujoco(String),
    /// Offscreen rendering failed.
    #[error("rendering: {0} (offscreen rendering needs EGL: scripts/setup-mujoco.sh installs it)")]
    Render(String),
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A malformed file (results, configuration).
    #[error("{}: {reason}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong, with the line or key.
        reason: String,
    },
    /// An invalid argument or configuration value.
    #[error("{0}")]
    Invalid(String),
    /// Reading or writing a dataset failed.
    #[error(transparent)]
    Data(#[from] sparkvla_data::DataError),
    /// The policy server failed or refused a request.
    #[error(transparent)]
    Remote(#[from] sparkvla_serve::ClientError),
    /// Loading a policy bundle or building its models failed.
    #[error(transparent)]
    Model(#[from] sparkvla_model::ModelError),
}

/// Results of this crate.
pub type Result<T, E = EvalError> = std::result::Result<T, E>;

impl EvalError {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io { path: path.into(), source }
    }
}
