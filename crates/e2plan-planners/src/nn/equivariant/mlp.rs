//! Sym-MP-VIN's MLP (`EqLinear → FieldBatchNorm → ELU → EqLinear`), its dense export, and
//! the equivariant message-passing layer built from it.

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::activation::elu;
use burn::tensor::{Device, Tensor};
use e2plan_symmetry::{FieldType, Group, Representation, SymmetryError};

use super::linear::EquivariantLinear;
use crate::batch::{Aggregation, GraphBatch};
use crate::kernels::norm_act::{Activation, NormInput, ProjectedRows, projected_summed};
use crate::nn::batch_norm::FieldBatchNorm;
use crate::nn::message_passing::{
    Affine, AffineLayer, EdgeMlp, MessagePassing, PositionMode, add_bias,
};

/// `L → FieldBatchNorm → ELU → L` on rows: Sym-MP-VIN's MLP ([`SymMlp`], equivariant
/// linear layers) and its dense export ([`DenseMlp`], plain linear layers in evaluation mode).
#[derive(Module, Debug)]
pub struct EluMlp<L: AffineLayer> {
    /// First layer, to the hidden fields.
    pub l1: L,
    /// Normalisation of the hidden fields (per field; in a [`DenseMlp`] per channel, γ, β and
    /// the running statistics repeated over each field's channels).
    pub norm: FieldBatchNorm,
    /// Last layer.
    pub l2: L,
}

/// `EqLinear → FieldBatchNorm → ELU → EqLinear`, the authors' equivariant MLP.
pub type SymMlp = EluMlp<EquivariantLinear>;

/// A [`SymMlp`] exported to plain dense weights: `Linear → batch norm → ELU → Linear` in
/// evaluation mode (running statistics), the same function as the equivariant MLP there.
pub type DenseMlp = EluMlp<Linear>;

impl SymMlp {
    /// An MLP `input → hidden → output`, applied `steps` times per forward pass; `hidden`
    /// must be copies of a permutation field.
    ///
    /// # Errors
    /// As [`EquivariantLinear::new`] and [`FieldBatchNorm::new`].
    pub fn new(
        input: &FieldType,
        hidden: &FieldType,
        output: &FieldType,
        steps: usize,
        device: &Device,
    ) -> Result<Self, SymmetryError> {
        Ok(Self {
            l1: EquivariantLinear::new(input, hidden, device)?,
            norm: FieldBatchNorm::new(hidden, steps, device)?,
            l2: EquivariantLinear::new(hidden, output, device)?,
        })
    }

    /// The same MLP with plain dense weights, for inference.
    pub fn export(&self) -> DenseMlp {
        EluMlp {
            l1: self.l1.export(),
            norm: self.norm.export(),
            l2: self.l2.export(),
        }
    }
}

impl<L: AffineLayer> EdgeMlp for EluMlp<L> {
    fn first(&self) -> Affine {
        self.l1.affine()
    }

    fn middle(&self, pre: Tensor<2>, step: usize) -> Tensor<2> {
        elu(self.norm.forward(pre, step), 1.0)
    }

    fn last(&self) -> Affine {
        self.l2.affine()
    }

    fn middle_last(&self, pre: Tensor<2>, step: usize, (w, b): &Affine) -> Tensor<2> {
        let input = NormInput::Dense { x: pre, bias: None };
        let y = self
            .norm
            .norm_act_matmul(step, input, Activation::Elu, w.clone());
        add_bias(y, b)
    }

    fn middle_summed_projected(&self, rows: ProjectedRows<'_>, step: usize) -> Tensor<2> {
        let params = self.norm.kernel_params(step, &rows.xu.device());
        let (y, stats) = projected_summed(rows, &params, Activation::Elu);
        self.norm.record_batch_stats(step, stats);
        y
    }

    fn middle_edges(&self, b: &GraphBatch, u: Tensor<2>, v: Tensor<2>, step: usize) -> Tensor<2> {
        self.elu_edges(b, u, v, step, false)
    }

    fn middle_summed(&self, b: &GraphBatch, u: Tensor<2>, v: Tensor<2>, step: usize) -> Tensor<2> {
        self.elu_edges(b, u, v, step, true)
    }

    fn batch_norms_mut(&mut self) -> Vec<&mut FieldBatchNorm> {
        vec![&mut self.norm]
    }
}

impl<L: AffineLayer> EluMlp<L> {
    /// `ELU(norm(u_i + v_j))` per edge of the batch, or summed per node, by the fused kernel.
    fn elu_edges(
        &self,
        batch: &GraphBatch,
        u: Tensor<2>,
        v: Tensor<2>,
        step: usize,
        summed: bool,
    ) -> Tensor<2> {
        let input = NormInput::Edges { u, v, batch };
        let sum_into = summed.then_some(batch);
        self.norm.norm_act(step, input, Activation::Elu, sum_into)
    }
}

/// The number of regular fields replacing a plain width: `int(width / √|G|) + 1`.
pub fn regular_fields(width: usize, group: Group) -> usize {
    (width as f64 / (group.order() as f64).sqrt()) as usize + 1
}

/// An equivariant message-passing layer `in_type → out_type` with `hidden` regular fields in
/// ψ and φ and as messages.
///
/// # Errors
/// As [`SymMlp::new`].
pub fn sym_message_passing(
    in_type: &FieldType,
    out_type: &FieldType,
    hidden: usize,
    positions: PositionMode,
    aggregation: Aggregation,
    steps: usize,
    device: &Device,
) -> Result<MessagePassing<SymMlp>, SymmetryError> {
    let group = in_type.group();
    let pos = FieldType::repeated(&Representation::standard(group), positions.fields());
    let hidden = FieldType::repeated(&Representation::regular(group), hidden);
    let psi_in = pos.concat(in_type)?.concat(in_type)?;
    let psi = SymMlp::new(&psi_in, &hidden, &hidden, steps, device)?;
    let phi = SymMlp::new(&in_type.concat(&hidden)?, &hidden, out_type, steps, device)?;
    Ok(MessagePassing::from_mlps(
        psi,
        phi,
        in_type.dim(),
        positions,
        aggregation,
    ))
}
