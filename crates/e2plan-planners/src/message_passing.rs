//! One message-passing layer (SPEC §5.2):
//!
//! ```text
//! m_ij = ψ(p_j − p_i, f_i, f_j)        (absolute variant: ψ(p_i, p_j, f_i, f_j))
//! f'_i = φ(f_i, Σ_j m_ij)
//! ψ, φ = Linear → BatchNorm → ReLU → Linear → BatchNorm → ReLU → Linear
//! ```
//!
//! The fast form computes exactly the same function with less per-edge work: ψ's first linear
//! layer splits into per-node projections of `f_i` and `f_j` (gathered per edge) plus a small
//! per-edge position term, and ψ's last linear layer commutes with the sum, so it is applied
//! once per node after aggregating (`Σ_j (h_ij W + b) = (Σ_j h_ij) W + deg_i b`).
//! [`MessagePassing::forward_reference`] is the plain per-edge version, kept as the oracle.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{BatchNorm, BatchNormConfig, Initializer, Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, IndexingUpdateOp, Tensor};
use serde::{Deserialize, Serialize};

use crate::batch::GraphBatch;

/// Which positions the messages see.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PositionMode {
    /// Only `p_j − p_i`: translation invariant (the R² variants).
    Relative,
    /// `p_i` and `p_j` (the NoT / No-Sym variants).
    Absolute,
}

/// Configuration of a [`MessagePassing`] layer.
#[derive(Config, Debug)]
pub struct MessagePassingConfig {
    /// Input channels per node.
    pub d_input: usize,
    /// Output channels per node.
    pub d_output: usize,
    /// Hidden width of ψ and φ.
    pub hidden: usize,
    /// Relative or absolute positions.
    pub positions: PositionMode,
}

/// Linear → BatchNorm → ReLU → Linear → BatchNorm → ReLU → Linear.
#[derive(Module, Debug)]
pub struct Mlp {
    l1: Linear,
    n1: BatchNorm,
    l2: Linear,
    n2: BatchNorm,
    l3: Linear,
}

fn linear(d_in: usize, d_out: usize, device: &Device) -> Linear {
    LinearConfig::new(d_in, d_out)
        .with_initializer(Initializer::XavierUniform { gain: 1.0 })
        .init(device)
}

impl Mlp {
    fn new(d_in: usize, hidden: usize, d_out: usize, device: &Device) -> Self {
        Self {
            l1: linear(d_in, hidden, device),
            n1: BatchNormConfig::new(hidden).init(device),
            l2: linear(hidden, hidden, device),
            n2: BatchNormConfig::new(hidden).init(device),
            l3: linear(hidden, d_out, device),
        }
    }

    /// `[rows, d_in] → [rows, d_out]`.
    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let h = relu(self.n1.forward(self.l1.forward(x)));
        self.l3.forward(self.middle(h))
    }

    /// Everything after the first linear layer's pre-activation, before the last linear layer.
    fn middle(&self, h: Tensor<2>) -> Tensor<2> {
        relu(self.n2.forward(self.l2.forward(h)))
    }
}

/// A message-passing layer with MLPs ψ (messages) and φ (update).
#[derive(Module, Debug)]
pub struct MessagePassing {
    psi: Mlp,
    phi: Mlp,
    d_input: usize,
    absolute: bool,
}

impl MessagePassingConfig {
    /// Builds the layer (Xavier-uniform weights, as SPEC §6).
    pub fn init(&self, device: &Device) -> MessagePassing {
        let pos = match self.positions {
            PositionMode::Relative => 2,
            PositionMode::Absolute => 4,
        };
        MessagePassing {
            psi: Mlp::new(pos + 2 * self.d_input, self.hidden, self.d_input, device),
            phi: Mlp::new(2 * self.d_input, self.hidden, self.d_output, device),
            d_input: self.d_input,
            absolute: self.positions == PositionMode::Absolute,
        }
    }
}

impl MessagePassing {
    /// The fast exact form.
    ///
    /// # Shapes
    /// - features: `[num_nodes, d_input]`
    /// - returns: `[num_nodes, d_output]`
    pub fn forward(&self, batch: &GraphBatch, features: Tensor<2>) -> Tensor<2> {
        let w = self.psi.l1.weight.val(); // [pos + 2 d, hidden], rows: positions, f_i, f_j
        let [rows, hidden] = w.dims();
        let d = self.d_input;
        let pos = rows - 2 * d;
        let w_pos = w.clone().slice([0..pos, 0..hidden]);
        let w_i = w.clone().slice([pos..pos + d, 0..hidden]);
        let w_j = w.slice([pos + d..rows, 0..hidden]);
        // Per-node projections, gathered per edge.
        let a = features.clone().matmul(w_i).select(0, batch.dst.clone());
        let b = features.clone().matmul(w_j).select(0, batch.src.clone());
        let p = self.edge_positions(batch).matmul(w_pos);
        let mut pre = a + b + p;
        if let Some(bias) = &self.psi.l1.bias {
            pre = pre + bias.val().unsqueeze_dim(0);
        }
        let h = relu(self.psi.n1.forward(pre));
        let h = self.psi.middle(h); // [E, hidden]
        let n = batch.num_nodes();
        let summed = Tensor::<2>::zeros([n, hidden], &h.device()).select_assign(
            0,
            batch.dst.clone(),
            h,
            IndexingUpdateOp::Add,
        );
        let l3 = &self.psi.l3;
        let mut messages = summed.matmul(l3.weight.val());
        if let Some(bias) = &l3.bias {
            messages = messages + batch.degree.clone().matmul(bias.val().unsqueeze_dim(0));
        }
        self.phi.forward(Tensor::cat(vec![features, messages], 1))
    }

    /// The plain per-edge form: the oracle for [`MessagePassing::forward`].
    pub fn forward_reference(&self, batch: &GraphBatch, features: Tensor<2>) -> Tensor<2> {
        let f_i = features.clone().select(0, batch.dst.clone());
        let f_j = features.clone().select(0, batch.src.clone());
        let input = Tensor::cat(vec![self.edge_positions(batch), f_i, f_j], 1);
        let m = self.psi.forward(input); // [E, d_input]
        let n = batch.num_nodes();
        let summed = Tensor::<2>::zeros([n, self.d_input], &m.device()).select_assign(
            0,
            batch.dst.clone(),
            m,
            IndexingUpdateOp::Add,
        );
        self.phi.forward(Tensor::cat(vec![features, summed], 1))
    }

    /// `[p_j − p_i]` or `[p_i, p_j]` per edge (`i` = destination, `j` = source).
    fn edge_positions(&self, batch: &GraphBatch) -> Tensor<2> {
        let p_i = batch.positions.clone().select(0, batch.dst.clone());
        let p_j = batch.positions.clone().select(0, batch.src.clone());
        if self.absolute {
            Tensor::cat(vec![p_i, p_j], 1)
        } else {
            p_j - p_i
        }
    }
}
