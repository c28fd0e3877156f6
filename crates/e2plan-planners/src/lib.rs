//! Differentiable value-iteration planners on graphs, on burn 0.22.
//!
//! Work in progress (issue 3): the batch of graphs and the message-passing layer, in its fast
//! exact form and a per-edge reference implementation kept for the tests.

/// The pinned deep-learning framework (burn 0.22.1), re-exported for the CLI.
pub use burn;

pub mod batch;
pub mod message_passing;
pub mod mp_vin;
pub mod run;
pub mod train;

pub use batch::GraphBatch;
pub use message_passing::{MessagePassing, MessagePassingConfig, PositionMode};
pub use mp_vin::{MpVin, MpVinConfig, PlannerOutput, PolicyHead};

/// Errors of training, checkpoints and runs: one line naming the file and what went wrong.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A run directory, checkpoint or metrics file problem.
    #[error("{0}")]
    Run(String),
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
