//! MP-VIN: value iteration by message passing (the paper's Sec. IV-A): the skeleton of
//! [`super::value_iteration`] with one [`MessagePassing`] layer for each of H, Rw, Qw and Π.
//!
//! Variants: `No-Sym` (absolute positions in the messages) and `R²` (relative positions
//! only; the update never sees positions, so the planner is exactly translation invariant).

use burn::config::Config;
use burn::module::Module;
use burn::tensor::{Device, Tensor};

use super::PolicyHead;
use super::value_iteration::{PlannerOutput, value_iteration};
use crate::batch::{Aggregation, GraphBatch};
use crate::nn::{FieldBatchNorm, MessagePassing, MessagePassingConfig, PositionMode};

/// MP-VIN hyperparameters; the defaults are the paper's (`docs/planners.md`).
#[derive(Config, Debug)]
pub struct MpVinConfig {
    /// Latent width `l_h`.
    #[config(default = 150)]
    pub l_h: usize,
    /// Q channels `l_q`.
    #[config(default = 40)]
    pub l_q: usize,
    /// Hidden width of the MLPs of H, Rw and Π.
    #[config(default = 256)]
    pub mp_h: usize,
    /// Hidden width of the MLPs of Qw.
    #[config(default = 256)]
    pub mp_q: usize,
    /// Value-iteration steps K.
    #[config(default = 20)]
    pub k: usize,
    /// Relative (R²) or absolute (No-Sym) positions.
    pub positions: PositionMode,
    /// Continuous or discrete actions.
    pub head: PolicyHead,
    /// Message aggregation of every layer.
    #[config(default = "Aggregation::Sum")]
    pub aggregation: Aggregation,
    /// `Some(true)`: training recomputes ψ's per-edge activations in the backward instead of
    /// keeping them (`MessagePassingConfig::recompute_edges`): less memory, one more product
    /// per layer application; the same numbers. `None` (runs written before the choice
    /// existed) keeps them.
    pub recompute_edges: Option<bool>,
}

/// The planner.
#[derive(Module, Debug)]
pub struct MpVin {
    embed: MessagePassing,
    reward: MessagePassing,
    q: MessagePassing,
    policy: MessagePassing,
    k: usize,
}

impl MpVinConfig {
    /// Builds the planner.
    pub fn init(&self, device: &Device) -> MpVin {
        let mp = |d_in, d_out, hidden, steps| {
            MessagePassingConfig::new(d_in, d_out, hidden, self.positions)
                .with_aggregation(self.aggregation)
                .with_steps(steps)
                .with_recompute_edges(self.recompute_edges.unwrap_or(false))
                .init(device)
        };
        MpVin {
            embed: mp(2, self.l_h, self.mp_h, 1),
            reward: mp(self.l_h, 1, self.mp_h, 1),
            q: mp(2, self.l_q, self.mp_q, self.k),
            policy: mp(self.l_q, self.head.width(), self.mp_h, 1),
            k: self.k,
        }
    }
}

impl MpVin {
    /// Every batch norm of the planner.
    pub fn batch_norms_mut(&mut self) -> Vec<&mut FieldBatchNorm> {
        MessagePassing::batch_norms_of([
            &mut self.embed,
            &mut self.reward,
            &mut self.q,
            &mut self.policy,
        ])
    }

    /// Plans on a batch with the fast message passing.
    ///
    /// # Shapes
    /// - reward, values: `[num_nodes, 1]`
    /// - q: `[num_nodes, l_q]`
    /// - actions: `[num_nodes, 2]` (continuous) or `[num_nodes, 4]` (logits)
    pub fn forward(&self, batch: &GraphBatch) -> PlannerOutput {
        self.run(batch, MessagePassing::forward)
    }

    /// Plans with the per-edge reference message passing (the tests' oracle).
    ///
    /// # Shapes
    /// As [`MpVin::forward`].
    pub fn forward_reference(&self, batch: &GraphBatch) -> PlannerOutput {
        self.run(batch, MessagePassing::forward_reference)
    }

    fn run(
        &self,
        batch: &GraphBatch,
        mp: fn(&MessagePassing, &GraphBatch, Tensor<2>, usize) -> Tensor<2>,
    ) -> PlannerOutput {
        value_iteration(self.k, batch.features.clone(), |stage, step, x| {
            let layer = stage.pick(&self.embed, &self.reward, &self.q, &self.policy);
            mp(layer, batch, x, step)
        })
    }
}

impl MpVin {
    /// Sets the value-iteration steps K of the trained planner.
    pub(crate) fn set_k(&mut self, k: usize) {
        self.k = k;
    }
}
