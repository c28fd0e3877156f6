//! Differentiable value-iteration planners on graphs, on burn 0.22: MP-VIN (fast exact
//! message passing, with a per-edge reference kept for the tests), GCN-VIN, GAT-VIN and VIN,
//! all on one value-iteration loop; imitation training with the paper's recipe; run
//! directories with checkpoints, metrics and resumption.

/// The pinned deep-learning framework (burn 0.22.1), re-exported for the CLI.
pub use burn;

pub mod backend;
pub mod batch;
pub mod equivariance;
pub mod equivariant;
pub mod fused;
pub mod gnn;
pub mod message_passing;
pub mod mp_vin;
pub mod planner;
pub mod preset;
pub mod product;
pub mod propagate;
pub mod run;
pub mod sym_mp_vin;
pub mod sym_vin;
pub mod train;
pub mod value_iteration;
pub mod vin;

pub use backend::Backend;
pub use batch::{Aggregation, GraphBatch};
pub use gnn::{GnnKind, GnnVin, GnnVinConfig};
pub use message_passing::{EdgeMlp, MessagePassing, MessagePassingConfig, PositionMode};
pub use mp_vin::{MpVin, MpVinConfig, PolicyHead};
pub use planner::{Planner, PlannerConfig};
pub use sym_mp_vin::{PolicyKind, SymMpVin, SymMpVinConfig};
pub use sym_vin::{SymVin, SymVinConfig};
pub use value_iteration::{PlannerOutput, Stage, value_iteration, value_iteration_pooled};
pub use vin::{Vin, VinConfig};

/// Errors of training, checkpoints and runs: one line naming the file and what went wrong.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A run directory, checkpoint or metrics file problem.
    #[error("{0}")]
    Run(String),
    /// Data the planner cannot read.
    #[error("{0}")]
    Input(String),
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

/// Results of this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
