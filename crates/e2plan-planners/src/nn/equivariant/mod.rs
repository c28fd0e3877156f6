//! Equivariant layers on burn, built from the symmetry crate's cached bases of
//! `Hom_G(ρ_in, ρ_out)` (the paper's Sec. IV-B and its appendix on steerable convolutions;
//! `docs/equivariance.md`).
//!
//! * [`EquivariantLinear`]: a linear map between two [`FieldType`]s that commutes with the
//!   group, `W ρ_in(g) = ρ_out(g) W`. The learned scalars are basis coefficients; the dense
//!   weight is assembled from them once per forward call, differentiably. Regular → regular
//!   blocks are group convolutions `W[g, h] = w(g⁻¹h)`, assembled by one gather from the
//!   parameter vector; other blocks by one small product of coefficients and basis.
//! * [`EquivariantConv2d`]: a steerable convolution on the pixel grid (SymVIN's layers).
//! * [`EquivariantBias`]: biases on the invariant directions only.
//! * [`max_over_copies`]: group pooling over field copies, keeping the group channels.
//! * [`Lift`]: camera-array features to regular fields, equivariant under `C_K ≤ G` only.
//! * [`SymMlp`] and [`sym_message_passing`]: Sym-MP-VIN's MLP and message-passing layer;
//!   `export` turns the layers into plain burn [`burn::nn::Linear`]s and per-channel batch
//!   norms ([`DenseMlp`]) for inference.
//!
//! Pointwise nonlinearities (ELU, ReLU) commute with permutation representations only, so
//! [`crate::nn::FieldBatchNorm`] — which every hidden layer goes through before its
//! nonlinearity — refuses any other field type.
//!
//! [`FieldType`]: e2plan_symmetry::FieldType

mod bias;
mod conv2d;
mod lift;
mod linear;
mod mlp;
mod pooling;

pub use bias::EquivariantBias;
pub use conv2d::EquivariantConv2d;
pub use lift::Lift;
pub use linear::EquivariantLinear;
pub use mlp::{DenseMlp, EluMlp, SymMlp, regular_fields, sym_message_passing};
pub use pooling::max_over_copies;

use burn::tensor::Tensor;
use e2plan_symmetry::{FieldType, SymmetryError};

/// Where an equivariant layer cannot be built.
fn no_map(in_type: &FieldType, out_type: &FieldType) -> SymmetryError {
    SymmetryError::InvalidRepresentation(format!(
        "no non-zero equivariant linear map from {in_type} to {out_type}"
    ))
}

/// The one part, or the parts concatenated along `dim`.
fn cat_or_single<const D: usize>(mut parts: Vec<Tensor<D>>, dim: usize) -> Tensor<D> {
    if parts.len() == 1 {
        parts.pop().expect("one part")
    } else {
        Tensor::cat(parts, dim)
    }
}
