//! Graph convolutions, as PyTorch Geometric defines them, on the kernels of
//! `kernels::propagate`:
//!
//! - GCN (Kipf & Welling, `GCNConv`): `x'_i = Σ_j x_j W / sqrt(d_i d_j) + b` over the incoming
//!   edges, self-loops included, `d` the in-degree.
//! - GAT (`GATConv`, one head): `h = x W`, `e_ij = LeakyReLU_0.2(a_s·h_j + a_d·h_i)`,
//!   `α_ij = softmax_j e_ij` over the incoming edges, `x'_i = Σ_j α_ij h_j + b`.

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor};

use crate::batch::GraphBatch;
use crate::kernels::propagate::{attention, weighted_sum};
use crate::nn::init::{bias, xavier};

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

impl GcnConv {
    /// A layer with Xavier-uniform weight and bias 0.01.
    pub fn new(d_in: usize, d_out: usize, device: &Device) -> Self {
        Self {
            weight: xavier([d_in, d_out], (d_in, d_out), device),
            bias: bias(d_out, device),
        }
    }

    /// One layer over the batch's edges.
    ///
    /// # Shapes
    /// - x: `[num_nodes, d_in]`
    /// - returns: `[num_nodes, d_out]`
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

    /// One layer over the batch's edges.
    ///
    /// # Shapes
    /// - x: `[num_nodes, d_in]`
    /// - returns: `[num_nodes, d_out]`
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
    /// The layer's forward pass.
    ///
    /// # Shapes
    /// - x: `[num_nodes, d_in]`
    /// - returns: `[num_nodes, d_out]`
    pub fn forward(&self, batch: &GraphBatch, x: Tensor<2>) -> Tensor<2> {
        match self {
            Self::Gcn(c) => c.forward(batch, x),
            Self::Gat(c) => c.forward(batch, x),
        }
    }
}
