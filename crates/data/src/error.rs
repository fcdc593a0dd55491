//! The data crate's error type. Every variant names where the problem is: the file, and when
//! known the episode and the field, so a user can open the file and look.

use crate::ids::EpisodeIndex;
use std::fmt;
use std::path::{Path, PathBuf};

/// Where in a dataset an error was found.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Origin {
    /// The file that holds the problem.
    pub path: PathBuf,
    /// The episode, when the problem belongs to one.
    pub episode: Option<EpisodeIndex>,
    /// The feature, column or key.
    pub field: Option<String>,
}

impl Origin {
    /// An origin naming only a file.
    pub fn file(path: impl Into<PathBuf>) -> Self {
        Self { path: path.into(), episode: None, field: None }
    }

    /// The same origin, narrowed to an episode.
    pub fn episode(mut self, episode: EpisodeIndex) -> Self {
        self.episode = Some(episode);
        self
    }

    /// The same origin, narrowed to a field.
    pub fn field(mut self, field: impl Into<String>) -> Self {
        self.field = Some(field.into());
        self
    }
}

impl fmt::Display for Origin {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.path.display())?;
        if let Some(episode) = self.episode {
            write!(f, ", {episode}")?;
        }
        if let Some(field) = &self.field {
            write!(f, ", field `{field}`")?;
        }
        Ok(())
    }
}

/// Errors of reading, writing and labelling datasets.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file the layout requires does not exist.
    #[error("{}: file not found", path.display())]
    MissingFile {
        /// The missing file.
        path: PathBuf,
    },
    /// An operating-system error on a file.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// An output another process is writing (its lock is held).
    #[error("{}: another process{} is writing here; wait for it to finish or choose another output", path.display(), holder.map_or(String::new(), |pid| format!(" (pid {pid})")))]
    Locked {
        /// The output.
        path: PathBuf,
        /// The holder's pid, when its lock file names it.
        holder: Option<u32>,
    },
    /// A JSON file that does not parse or does not match its schema.
    #[error("{}: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The cause, with line and column.
        #[source]
        source: serde_json::Error,
    },
    /// A TOML configuration that does not parse or names an unknown key.
    #[error("{}: line {line}: {message}", path.display())]
    Toml {
        /// The file.
        path: PathBuf,
        /// Line of the problem, from 1.
        line: usize,
        /// The parser's message, naming the offending key.
        message: String,
    },
    /// A dataset written by a LeRobot version this crate does not read.
    #[error("{}: unsupported codebase_version {found:?} (this reader knows v2.1 and v3.0)", path.display())]
    UnsupportedVersion {
        /// The `info.json` file.
        path: PathBuf,
        /// The version string found.
        found: String,
    },
    /// A parquet file that cannot be read (truncated, corrupt, wrong footer).
    #[error("{at}: {source}")]
    Parquet {
        /// Where.
        at: Origin,
        /// The cause.
        #[source]
        source: parquet::errors::ParquetError,
    },
    /// An Arrow-level error while assembling or converting columns.
    #[error("{at}: {source}")]
    Arrow {
        /// Where.
        at: Origin,
        /// The cause.
        #[source]
        source: arrow_schema::ArrowError,
    },
    /// An image that cannot be decoded or encoded.
    #[error("{at}: image: {source}")]
    Image {
        /// Where.
        at: Origin,
        /// The cause.
        #[source]
        source: Box<crate::codec::CodecError>,
    },
    /// Content that reads but breaks a rule of the format or of the labels.
    #[error("{at}: {reason}")]
    Invalid {
        /// Where.
        at: Origin,
        /// What rule is broken, with the offending values.
        reason: String,
    },
    /// A configuration value outside its allowed range.
    #[error("config: {key}: {reason}")]
    Config {
        /// The dotted key of the value.
        key: String,
        /// Why it is rejected.
        reason: String,
    },
}

impl DataError {
    /// An [`DataError::Invalid`] at `at`.
    pub fn invalid(at: Origin, reason: impl Into<String>) -> Self {
        Self::Invalid { at, reason: reason.into() }
    }

    /// Wraps an I/O error, turning "not found" into [`DataError::MissingFile`].
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        if source.kind() == std::io::ErrorKind::NotFound {
            Self::MissingFile { path: path.to_path_buf() }
        } else {
            Self::Io { path: path.to_path_buf(), source }
        }
    }

    /// A TOML error of `text`, read from `path`, located by line.
    pub fn toml(path: &Path, text: &str, source: &toml::de::Error) -> Self {
        let line =
            source.span().map_or(1, |span| text[..span.start.min(text.len())].matches('\n').count() + 1);
        Self::Toml { path: path.to_path_buf(), line, message: source.message().trim().to_string() }
    }

    /// The episode this error belongs to, when it names one.
    pub fn episode(&self) -> Option<EpisodeIndex> {
        match self {
            Self::Parquet { at, .. }
            | Self::Arrow { at, .. }
            | Self::Image { at, .. }
            | Self::Invalid { at, .. } => at.episode,
            _ => None,
        }
    }
}

/// Result alias of the data crate.
pub type Result<T, E = DataError> = std::result::Result<T, E>;

/// Collects a parallel computation's results in order and returns the earliest error.
///
/// Collecting straight into `Result` would stop at whichever failure a worker thread reached
/// first, so the same bad input could be reported at a different frame or episode each run.
pub(crate) fn collect_in_order<T: Send>(
    results: impl rayon::iter::IndexedParallelIterator<Item = Result<T>>,
) -> Result<Vec<T>> {
    results.collect::<Vec<_>>().into_iter().collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;

    #[test]
    fn parallel_failures_report_the_earliest_item() {
        for _ in 0..20 {
            let failing = (0..4096usize).into_par_iter().map(|i| {
                // Later items fail fast; the earliest one does a little work first, so a
                // short-circuiting collect would usually see another item's error first.
                if i == 0 {
                    std::thread::sleep(std::time::Duration::from_millis(2));
                }
                Err::<(), _>(DataError::invalid(Origin::file("x"), format!("item {i}")))
            });
            let error = collect_in_order(failing).unwrap_err().to_string();
            assert!(error.ends_with("item 0"), "{error}");
        }
    }
}
