//! GCN-VIN and GAT-VIN (the paper's baselines; `docs/planners.md`): the value-iteration
//! skeleton with one graph convolution ([`crate::nn::GcnConv`], [`crate::nn::GatConv`]) for
//! each of H, Rw, Qw and Π, every layer fed `[p, x]` with absolute positions. GAT-VIN's Π is
//! a GCN layer, as in the authors' release.
//!
//! With the paper's widths (l_h 150, l_q 40, continuous actions) these have 1 189 (GCN-VIN)
//! and 1 571 (GAT-VIN) parameters, the same as the authors' models.

use burn::config::Config;
use burn::module::Module;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::PolicyHead;
use super::value_iteration::{PlannerOutput, value_iteration};
use crate::batch::GraphBatch;
use crate::nn::{GatConv, GcnConv, GraphConv};

/// Which convolution the layers use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GnnKind {
    /// Graph convolution with symmetric normalisation.
    Gcn,
    /// Graph attention, one head.
    Gat,
}

/// Hyperparameters of GCN-VIN / GAT-VIN; the defaults are the paper's.
#[derive(Config, Debug)]
pub struct GnnVinConfig {
    /// GCN or GAT.
    pub kind: GnnKind,
    /// Latent width `l_h`.
    #[config(default = 150)]
    pub l_h: usize,
    /// Q channels `l_q`.
    #[config(default = 40)]
    pub l_q: usize,
    /// Value-iteration steps K.
    #[config(default = 20)]
    pub k: usize,
    /// Continuous or discrete actions.
    pub head: PolicyHead,
}

/// GCN-VIN or GAT-VIN.
#[derive(Module, Debug)]
pub struct GnnVin {
    embed: GraphConv,
    reward: GraphConv,
    q: GraphConv,
    policy: GraphConv,
    k: usize,
}

impl GnnVinConfig {
    /// Builds the planner (Xavier-uniform weights, bias 0.01).
    pub fn init(&self, device: &Device) -> GnnVin {
        let conv = |d_in: usize, d_out: usize| match self.kind {
            GnnKind::Gcn => GraphConv::Gcn(GcnConv::new(d_in + 2, d_out, device)),
            GnnKind::Gat => GraphConv::Gat(GatConv::new(d_in + 2, d_out, device)),
        };
        GnnVin {
            embed: conv(2, self.l_h),
            reward: conv(self.l_h, 1),
            q: conv(2, self.l_q),
            policy: GraphConv::Gcn(GcnConv::new(self.l_q + 2, self.head.width(), device)),
            k: self.k,
        }
    }
}

impl GnnVin {
    /// Plans on a batch.
    ///
    /// # Shapes
    /// - reward, values: `[num_nodes, 1]`
    /// - q: `[num_nodes, l_q]`
    /// - actions: `[num_nodes, 2]` (continuous) or `[num_nodes, 4]` (logits)
    pub fn forward(&self, batch: &GraphBatch) -> PlannerOutput {
        value_iteration(self.k, batch.features.clone(), |stage, _, x| {
            let layer = stage.pick(&self.embed, &self.reward, &self.q, &self.policy);
            layer.forward(batch, Tensor::cat(vec![batch.positions.clone(), x], 1))
        })
    }
}

impl GnnVin {
    /// Sets the value-iteration steps K of the trained planner.
    pub(crate) fn set_k(&mut self, k: usize) {
        self.k = k;
    }
}
