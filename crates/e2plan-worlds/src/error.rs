//! The error type of the worlds crate: every message says what was expected, what was
//! found, and where (file, array or field).

use std::path::{Path, PathBuf};

/// A graph that violates an invariant, named by the offending field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GraphError {
    /// No nodes at all.
    #[error("field `positions`: expected at least one node, found an empty graph")]
    Empty,
    /// A position coordinate is NaN, infinite, or beyond [`crate::graph::MAX_COORDINATE`].
    #[error("field `positions[{node}]`: expected finite coordinates within ±1e6, found [{x}, {y}]")]
    NonFinitePosition {
        /// Node index.
        node: usize,
        /// First coordinate.
        x: f64,
        /// Second coordinate.
        y: f64,
    },
    /// An edge names a node that does not exist.
    #[error("field `edges[{edge}]`: expected node indices in 0..{nodes}, found [{src}, {dst}]")]
    EdgeOutOfRange {
        /// Edge index in the input.
        edge: usize,
        /// Source as given.
        src: i64,
        /// Destination as given.
        dst: i64,
        /// Number of nodes.
        nodes: usize,
    },
    /// The same directed edge appears twice.
    #[error("field `edges`: expected each directed edge once, found [{src}, {dst}] twice")]
    DuplicateEdge {
        /// Source.
        src: u32,
        /// Destination.
        dst: u32,
    },
    /// The goal index does not exist.
    #[error("field `goal`: expected a node index in 0..{nodes}, found {goal}")]
    GoalOutOfRange {
        /// Goal as given.
        goal: i64,
        /// Number of nodes.
        nodes: usize,
    },
    /// The goal is an obstacle.
    #[error("field `goal`: expected a free node, found node {goal} which is an obstacle")]
    GoalOnObstacle {
        /// Goal index.
        goal: usize,
    },
    /// An obstacle index does not exist.
    #[error("field `obstacles[{index}]`: expected a node index in 0..{nodes}, found {node}")]
    ObstacleOutOfRange {
        /// Position in the obstacle list.
        index: usize,
        /// Node as given.
        node: i64,
        /// Number of nodes.
        nodes: usize,
    },
    /// An obstacle index is listed twice.
    #[error("field `obstacles`: expected each node at most once, found {node} twice")]
    DuplicateObstacle {
        /// Node index.
        node: usize,
    },
    /// A per-node array has the wrong length.
    #[error("field `{field}`: expected one entry per node ({nodes}), found {found}")]
    LengthMismatch {
        /// Field name.
        field: &'static str,
        /// Number of nodes.
        nodes: usize,
        /// Entries found.
        found: usize,
    },
    /// More nodes than 32-bit indices can address.
    #[error("field `positions`: expected at most {max} nodes, found {found}", max = u32::MAX)]
    TooManyNodes {
        /// Nodes found.
        found: usize,
    },
}

/// Everything that can go wrong in the worlds crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A generator or metric parameter is out of range.
    #[error("invalid {name}: expected {expected}, found {found}")]
    Parameter {
        /// The parameter (as the command line names it).
        name: &'static str,
        /// What is allowed.
        expected: String,
        /// What was given.
        found: String,
    },
    /// A graph violates an invariant.
    #[error(transparent)]
    Graph(#[from] GraphError),
    /// A file could not be read, written or understood.
    #[error("{}: {message}", path.display())]
    File {
        /// The file.
        path: PathBuf,
        /// What went wrong, naming the array or field.
        message: String,
    },
    /// Generation could not meet its constraints (e.g. too few unique mazes exist).
    #[error("{0}")]
    Generation(String),
    /// Inputs to the metric do not fit together.
    #[error("{0}")]
    Mismatch(String),
}

impl Error {
    /// A file error with a message.
    pub fn file(path: &Path, message: impl Into<String>) -> Self {
        Self::File {
            path: path.to_owned(),
            message: message.into(),
        }
    }

    /// A parameter error.
    pub fn parameter(
        name: &'static str,
        expected: impl Into<String>,
        found: impl ToString,
    ) -> Self {
        Self::Parameter {
            name,
            expected: expected.into(),
            found: found.to_string(),
        }
    }
}

/// Shorthand for results of this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
