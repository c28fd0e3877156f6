//! The error type of the harness: every message names the experiment file or the run file,
//! what was expected and what was found.

use std::path::PathBuf;

/// What went wrong, and where.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An experiment file (or the paper's numbers) that does not parse or does not make sense.
    #[error("{source_name}: {message}")]
    Experiment {
        /// The file, or the built-in experiment's name.
        source_name: String,
        /// What was expected and found, and in which field.
        message: String,
    },
    /// A dataset or run file that cannot be read or does not hold what the harness expects.
    #[error("{}: {message}", path.display())]
    File {
        /// The file or directory.
        path: PathBuf,
        /// What was expected and found.
        message: String,
    },
}

impl Error {
    /// An [`Error::Experiment`].
    pub fn experiment(source_name: impl Into<String>, message: impl Into<String>) -> Self {
        Self::Experiment {
            source_name: source_name.into(),
            message: message.into(),
        }
    }

    /// An [`Error::File`].
    pub fn file(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::File {
            path: path.into(),
            message: message.into(),
        }
    }
}

/// The harness's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;
