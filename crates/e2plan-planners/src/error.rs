//! The errors of planners, training, runs and the checker: each names what it is about (the
//! setting, the graph, the file) and says what was expected and what was found, in one line.

use std::path::{Path, PathBuf};

use e2plan_symmetry::{Group, SymmetryError};

use crate::Model;

/// Everything that can go wrong in this crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A setting of a planner, a preset or a check that does not fit the rest.
    #[error("{setting}: expected {expected}, found {found}")]
    Setting {
        /// The setting, as the command line and `config.json` name it.
        setting: &'static str,
        /// What is allowed here.
        expected: String,
        /// What was given.
        found: String,
    },
    /// An equivariant planner whose group admits no valid field types.
    #[error("{model} {group}: {source}")]
    Symmetry {
        /// The planner.
        model: Model,
        /// Its group.
        group: Group,
        /// What the symmetry crate refused.
        source: SymmetryError,
    },
    /// Graphs a planner cannot read.
    #[error("{} expects {expected}; graph {graph} {found}", model.title())]
    Data {
        /// The planner.
        model: Model,
        /// What it reads.
        expected: String,
        /// The index of the first graph that does not fit.
        graph: usize,
        /// What that graph is instead.
        found: String,
    },
    /// A file of a run directory could not be read or written.
    #[error("{}: cannot {action}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What was attempted (`read`, `create the run directory`, …).
        action: &'static str,
        /// The operating system's reason.
        source: std::io::Error,
    },
    /// A run file (`config.json`, `state.json`) that is not what e2plan writes.
    #[error("{}: not a valid e2plan run file: {source}", path.display())]
    RunFile {
        /// The file.
        path: PathBuf,
        /// The parser's reason, naming the field.
        source: serde_json::Error,
    },
    /// A directory that already holds a run, given as a new one.
    #[error(
        "{}: expected a new run directory, found an existing run (use --resume {} to continue it)",
        dir.display(), dir.display()
    )]
    RunExists {
        /// The directory.
        dir: PathBuf,
    },
    /// A directory holding a run's files but no `config.json`, given as a new run.
    #[error(
        "{}: expected a new run directory, found run files ({found}) but no config.json: a damaged run; remove the directory or choose another --out",
        dir.display()
    )]
    RunDamaged {
        /// The directory.
        dir: PathBuf,
        /// The first run file found.
        found: String,
    },
    /// A run that another process is writing.
    #[error(
        "{}: another e2plan is training this run (it holds {}/.lock); wait for it to finish or choose another directory",
        dir.display(), dir.display()
    )]
    Locked {
        /// The run directory.
        dir: PathBuf,
    },
    /// A run resumed on other data than it was trained on.
    #[error(
        "{}: expected the dataset this run was trained on (fingerprint {}…), found another ({}…); resume with its own data, or start a new run",
        dir.display(), crate::train::checkpoint::prefix(expected), crate::train::checkpoint::prefix(found)
    )]
    DataMismatch {
        /// The run directory.
        dir: PathBuf,
        /// The run's recorded fingerprint.
        expected: String,
        /// The given data's.
        found: String,
    },
    /// A checkpoint or optimizer state that cannot be saved or loaded.
    #[error("{}: {problem}", path.display())]
    Checkpoint {
        /// The file.
        path: PathBuf,
        /// What went wrong (from burn's store, or which tensors do not fit).
        problem: String,
    },
    /// Reading or writing a dataset, or scoring with the metric, failed.
    #[error(transparent)]
    Worlds(#[from] e2plan_worlds::Error),
    /// A device this build does not include.
    #[error(
        "--device {device}: this e2plan was built without GPU support; rebuild it with \
         `cargo build --release -p e2plan --features {device}`"
    )]
    Unavailable {
        /// The device's name (`wgpu`).
        device: &'static str,
    },
    /// Training produced a non-finite loss.
    #[error(
        "training diverged at epoch {epoch}, batch {batch}: the loss is {loss}; the last good checkpoint is kept"
    )]
    Diverged {
        /// 1-based epoch.
        epoch: u64,
        /// 0-based batch.
        batch: usize,
        /// The loss value.
        loss: f32,
    },
}

impl Error {
    /// A [`Error::Setting`].
    pub(crate) fn setting(
        setting: &'static str,
        expected: impl Into<String>,
        found: impl std::fmt::Display,
    ) -> Self {
        Self::Setting {
            setting,
            expected: expected.into(),
            found: found.to_string(),
        }
    }

    /// An [`Error::Io`].
    pub(crate) fn io(path: &Path, action: &'static str, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_owned(),
            action,
            source,
        }
    }

    /// An [`Error::Checkpoint`].
    pub(crate) fn checkpoint(path: &Path, problem: impl std::fmt::Display) -> Self {
        Self::Checkpoint {
            path: path.to_owned(),
            problem: problem.to_string(),
        }
    }
}

/// Results of this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
