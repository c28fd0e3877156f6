//! GCN-VIN and GAT-VIN (SPEC §5.4): the value-iteration skeleton with one graph convolution
//! for each of H, Rw, Qw and Π, every layer fed `[p, x]` with absolute positions.
//!
//! - GCN (Kipf & Welling, as PyTorch Geometric's `GCNConv`): `x'_i = Σ_j x_j W / sqrt(d_i d_j)
//!   + b` over the incoming edges, self-loops included, `d` the in-degree.
//! - GAT (as `GATConv`, one head): `h = x W`, `e_ij = LeakyReLU_0.2(a_s·h_j + a_d·h_i)`,
//!   `α_ij = softmax_j e_ij` over the incoming edges, `x'_i = Σ_j α_ij h_j + b`. GAT-VIN's Π
//!   is a GCN layer, as in the reference.
//!
//! With the paper's widths (l_h 150, l_q 40, continuous actions) these have 1 189 (GCN-VIN)
//! and 1 571 (GAT-VIN) parameters, the same as the authors' models.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::Initializer;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::batch::GraphBatch;
use crate::message_passing::BIAS_INIT;
use crate::mp_vin::PolicyHead;
use crate::propagate::{attention, weighted_sum};
use crate::value_iteration::{PlannerOutput, value_iteration};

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

/// One GCN layer.
#[derive(Module, Debug)]
pub struct GcnConv {
    /// `[d_in, d_out]`.
    pub weight: Param<Tensor<2>>,
    /// `[d_out]`.
    pub bias: Param<Tensor<1>>,
}

/// One single-head GAT layer.
#[derive(Module, Debug)]
pub struct GatConv {
    /// `[d_in, d_out]`.
    pub weight: Param<Tensor<2>>,
    /// `[d_out, 1]`: attention on the source's projection.
    pub att_src: Param<Tensor<2>>,
    /// `[d_out, 1]`: attention on the destination's projection.
    pub att_dst: Param<Tensor<2>>,
    /// `[d_out]`.
    pub bias: Param<Tensor<1>>,
}

/// A GCN or GAT layer.
#[derive(Module, Debug)]
pub enum GraphConv {
    /// GCN.
    Gcn(GcnConv),
    /// GAT.
    Gat(GatConv),
}

fn xavier(shape: [usize; 2], fan: (usize, usize), device: &Device) -> Param<Tensor<2>> {
    Initializer::XavierUniform { gain: 1.0 }.init_with(shape, Some(fan.0), Some(fan.1), device)
}

/// `propagate(x W)` — the same linear map as `propagate(x) W` for a per-channel linear
/// `propagate` — computed in whichever order moves the narrower tensor along the edges.
fn propagate_narrower(
    x: Tensor<2>,
    w: Tensor<2>,
    propagate: impl FnOnce(Tensor<2>) -> Tensor<2>,
) -> Tensor<2> {
    let [d_in, d_out] = w.dims();
    if d_out < d_in {
        propagate(x.matmul(w))
    } else {
        propagate(x).matmul(w)
    }
}

fn bias(d: usize, device: &Device) -> Param<Tensor<1>> {
    Param::from_tensor(Tensor::full([d], BIAS_INIT, device))
}

impl GcnConv {
    /// A layer with Xavier-uniform weight and bias 0.01.
    pub fn new(d_in: usize, d_out: usize, device: &Device) -> Self {
        Self {
            weight: xavier([d_in, d_out], (d_in, d_out), device),
            bias: bias(d_out, device),
        }
    }

    /// `[nodes, d_in] → [nodes, d_out]`.
    pub fn forward(&self, batch: &GraphBatch, x: Tensor<2>) -> Tensor<2> {
        let w = self.weight.val();
        let propagate = |x: Tensor<2>| weighted_sum(batch, x, batch.gcn_norm.clone());
        propagate_narrower(x, w, propagate) + self.bias.val().unsqueeze_dim(0)
    }
}

impl GatConv {
    /// A layer with Xavier-uniform weight and attention vectors, bias 0.01.
    pub fn new(d_in: usize, d_out: usize, device: &Device) -> Self {
        Self {
            weight: xavier([d_in, d_out], (d_in, d_out), device),
            att_src: xavier([d_out, 1], (d_out, 1), device),
            att_dst: xavier([d_out, 1], (d_out, 1), device),
            bias: bias(d_out, device),
        }
    }

    /// `[nodes, d_in] → [nodes, d_out]`.
    pub fn forward(&self, batch: &GraphBatch, x: Tensor<2>) -> Tensor<2> {
        let w = self.weight.val();
        // a·(x W) = x (W a): the attention logits need only node-level products.
        let a_src = x.clone().matmul(w.clone().matmul(self.att_src.val())); // [N, 1]
        let a_dst = x.clone().matmul(w.clone().matmul(self.att_dst.val()));
        // Softmax over each node's incoming edges of LeakyReLU_0.2(a_src,j + a_dst,i): [E, 1].
        let alpha = attention(batch, a_src, a_dst, 0.2);
        // Σ_j α_ij (x_j W) = (Σ_j α_ij x_j) W.
        let propagate = |t: Tensor<2>| weighted_sum(batch, t, alpha);
        propagate_narrower(x, w, propagate) + self.bias.val().unsqueeze_dim(0)
    }
}

impl GraphConv {
    fn forward(&self, batch: &GraphBatch, x: Tensor<2>) -> Tensor<2> {
        match self {
            Self::Gcn(c) => c.forward(batch, x),
            Self::Gat(c) => c.forward(batch, x),
        }
    }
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
    pub fn forward(&self, batch: &GraphBatch) -> PlannerOutput {
        value_iteration(self.k, batch.features.clone(), |stage, _, x| {
            let layer = stage.pick(&self.embed, &self.reward, &self.q, &self.policy);
            layer.forward(batch, Tensor::cat(vec![batch.positions.clone(), x], 1))
        })
    }
}
