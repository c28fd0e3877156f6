//! [`EquivariantLinear`]: a linear layer between two field types whose dense weight is
//! assembled from basis coefficients.

use std::sync::Arc;

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::{Device, Distribution, Int, Tensor, TensorData};
use e2plan_symmetry::{FieldRun, FieldType, Representation, SymmetryError, hom_basis};

use super::bias::EquivariantBias;
use super::{cat_or_single, no_map};
use crate::nn::message_passing::{Affine, AffineLayer};

/// How one (output run, input run) block of the weight is assembled.
#[derive(Clone, Debug)]
enum BlockKind {
    /// Regular → regular: `W[g, h] = w[index(g⁻¹h)]`, indices `[|G|²]`.
    Convolution { indices: Vec<i64> },
    /// `Σ_k c_k B_k` with the orthonormal basis `[b, d_out·d_in]` (row-major `B_k[a, c]`).
    Basis { basis: Vec<f32>, len: usize },
}

#[derive(Clone, Debug)]
struct Block {
    out_run: usize,
    in_run: usize,
    kind: BlockKind,
}

/// The fixed structure of an [`EquivariantLinear`]: which blocks exist and their bases.
#[derive(Clone, Debug)]
struct LinearLayout {
    in_type: FieldType,
    out_type: FieldType,
    in_runs: Vec<FieldRun>,
    out_runs: Vec<FieldRun>,
    blocks: Vec<Block>,
}

/// A `G`-equivariant linear layer between two field types.
#[derive(Module, Debug)]
pub struct EquivariantLinear {
    /// One coefficient tensor `[n_out, n_in, basis]` per non-empty block (for a group
    /// convolution, `basis = |G|` raw kernel entries).
    pub weights: Vec<Param<Tensor<3>>>,
    /// One scalar per invariant direction of each output field.
    pub bias: Option<EquivariantBias>,
    #[module(skip)]
    layout: Arc<LinearLayout>,
}

impl EquivariantLinear {
    /// A layer from `in_type` to `out_type` with a fan-in normalised initialisation
    /// (`docs/planners.md`, *Initialisation*): every coefficient is uniform with variance `1 / E`, where `E` sums
    /// `n_in · dim Hom(ρ_in, ρ_out) / d_out` over the blocks feeding an output field, so each
    /// output channel has unit variance for unit-variance independent inputs. Biases start at
    /// the projection of `0.01 · 1` onto the invariant directions (0.01 on every channel of a
    /// trivial or regular field, as the plain layers).
    ///
    /// # Errors
    /// [`SymmetryError::GroupMismatch`] for types of different groups;
    /// [`SymmetryError::InvalidRepresentation`] when no non-zero equivariant map exists.
    pub fn new(
        in_type: &FieldType,
        out_type: &FieldType,
        device: &Device,
    ) -> Result<Self, SymmetryError> {
        if in_type.group() != out_type.group() {
            return Err(SymmetryError::GroupMismatch {
                expected: in_type.group(),
                found: out_type.group(),
            });
        }
        let group = in_type.group();
        let regular = Representation::regular(group);
        let convolution_indices: Vec<i64> = e2plan_symmetry::regular_convolution_indices(group)
            .into_iter()
            .map(|k| k as i64)
            .collect();
        let (in_runs, out_runs) = (in_type.runs(), out_type.runs());
        let mut blocks = Vec::new();
        let mut weights = Vec::new();
        for (o, out) in out_runs.iter().enumerate() {
            let d_out = out.rep.dim();
            let mut fan_in = 0.0;
            let mut pending = Vec::new();
            for (i, inp) in in_runs.iter().enumerate() {
                let basis = hom_basis(&inp.rep, &out.rep)?;
                if basis.is_empty() {
                    continue;
                }
                fan_in += (inp.count * basis.len()) as f64 / d_out as f64;
                let kind = if inp.rep == regular && out.rep == regular {
                    BlockKind::Convolution {
                        indices: convolution_indices.clone(),
                    }
                } else {
                    let basis_flat = basis
                        .iter()
                        .flat_map(|b| {
                            // nalgebra is column-major: write B[a, c] row by row.
                            (0..b.nrows())
                                .flat_map(move |a| (0..b.ncols()).map(move |c| b[(a, c)] as f32))
                        })
                        .collect();
                    BlockKind::Basis {
                        basis: basis_flat,
                        len: basis.len(),
                    }
                };
                let len = match &kind {
                    BlockKind::Convolution { .. } => group.order(),
                    BlockKind::Basis { len, .. } => *len,
                };
                pending.push((i, kind, [out.count, inp.count, len]));
            }
            let variance = 1.0 / fan_in.max(f64::MIN_POSITIVE);
            for (i, kind, shape) in pending {
                // A group convolution stores raw entries `W = Σ_k w_k P_k` with permutation
                // matrices of norm √|G|: the orthonormal coefficient is `w_k √|G|`.
                let var = match kind {
                    BlockKind::Convolution { .. } => variance / group.order() as f64,
                    BlockKind::Basis { .. } => variance,
                };
                let a = (3.0 * var).sqrt();
                weights.push(Param::from_tensor(Tensor::random(
                    shape,
                    Distribution::Uniform(-a, a),
                    device,
                )));
                blocks.push(Block {
                    out_run: o,
                    in_run: i,
                    kind,
                });
            }
        }
        if weights.is_empty() {
            return Err(no_map(in_type, out_type));
        }
        Ok(Self {
            weights,
            bias: EquivariantBias::new(&out_runs, device)?,
            layout: Arc::new(LinearLayout {
                in_type: in_type.clone(),
                out_type: out_type.clone(),
                in_runs,
                out_runs,
                blocks,
            }),
        })
    }

    /// The input field type.
    pub fn in_type(&self) -> &FieldType {
        &self.layout.in_type
    }

    /// The output field type.
    pub fn out_type(&self) -> &FieldType {
        &self.layout.out_type
    }

    fn device(&self) -> Device {
        self.weights[0].val().device()
    }

    /// The dense weight `[d_in, d_out]` (burn's layout: `y = x W + b`).
    pub fn weight(&self) -> Tensor<2> {
        let layout = &self.layout;
        let device = self.device();
        let mut columns = Vec::with_capacity(layout.out_runs.len());
        for (o, out) in layout.out_runs.iter().enumerate() {
            let mut rows = Vec::with_capacity(layout.in_runs.len());
            for (i, inp) in layout.in_runs.iter().enumerate() {
                let found = layout
                    .blocks
                    .iter()
                    .position(|b| b.out_run == o && b.in_run == i);
                rows.push(match found {
                    Some(k) => self.block(k, out, inp, &device),
                    None => Tensor::zeros([inp.channels(), out.channels()], &device),
                });
            }
            columns.push(cat_or_single(rows, 0));
        }
        cat_or_single(columns, 1)
    }

    /// Block `k` as `[n_in·d_in, n_out·d_out]`.
    fn block(&self, k: usize, out: &FieldRun, inp: &FieldRun, device: &Device) -> Tensor<2> {
        let c = self.weights[k].val(); // [n_o, n_i, len]
        let (n_o, n_i) = (out.count, inp.count);
        let (d_o, d_i) = (out.rep.dim(), inp.rep.dim());
        let entries = match &self.layout.blocks[k].kind {
            BlockKind::Convolution { indices } => {
                let idx: Tensor<1, Int> =
                    Tensor::from_data(TensorData::new(indices.clone(), [indices.len()]), device);
                c.reshape([n_o * n_i, d_o]).select(1, idx)
            }
            BlockKind::Basis { basis, len } => {
                let b: Tensor<2> =
                    Tensor::from_data(TensorData::new(basis.clone(), [*len, d_o * d_i]), device);
                c.reshape([n_o * n_i, *len]).matmul(b)
            }
        };
        weight_layout(entries, [n_o, n_i, d_o, d_i])
    }

    /// The bias `[d_out]`: one learned scalar per invariant direction of each output field.
    pub fn bias(&self) -> Option<Tensor<1>> {
        self.bias.as_ref().map(|b| b.value(&self.device()))
    }

    /// `x W + b` with the weight assembled from the coefficients.
    ///
    /// # Shapes
    /// - x: `[rows, in_type.dim()]`
    /// - returns: `[rows, out_type.dim()]`
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let y = x.matmul(self.weight());
        match self.bias() {
            Some(b) => y + b.unsqueeze_dim(0),
            None => y,
        }
    }

    /// The same map as a plain [`Linear`] (detached weights), for inference.
    pub fn export(&self) -> Linear {
        Linear {
            weight: Param::from_tensor(self.weight().detach()),
            bias: self.bias().map(|b| Param::from_tensor(b.detach())),
        }
    }
}

impl AffineLayer for EquivariantLinear {
    fn affine(&self) -> Affine {
        (self.weight(), self.bias())
    }
}

/// A block's entries `[n_o·n_i, d_o·d_i]`, `W[(o, i), (a, c)]`, as the weight's
/// `[n_i·d_i, n_o·d_o]`, `W[(i, c), (o, a)]`: by two transposes, `(o | i, a, c) → (i, a, c | o)`
/// then for each `i` `(a | c, o) → (c, o | a)`, which burn-flex copies by cache tiles, where
/// the one four-axis permutation is copied element by element (a visible serial share of a
/// Sym-MP-VIN training step). Values are only moved, so the bits are those of the
/// permutation, and so are its gradient's.
fn weight_layout(entries: Tensor<2>, [n_o, n_i, d_o, d_i]: [usize; 4]) -> Tensor<2> {
    entries
        .reshape([n_o, n_i * d_o * d_i])
        .transpose()
        .reshape([n_i, d_o, d_i * n_o])
        .swap_dims(1, 2)
        .reshape([n_i * d_i, n_o * d_o])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The two transposes place every entry where the four-axis permutation does, and the
    /// gradient comes back to the same entries: shapes with one-wide axes included.
    #[test]
    fn weight_layout_is_the_permutation() {
        let device = Device::flex().autodiff();
        for dims @ [n_o, n_i, d_o, d_i] in
            [[3, 4, 2, 5], [1, 3, 4, 2], [2, 1, 1, 3], [5, 2, 16, 16]]
        {
            let len = n_o * n_i * d_o * d_i;
            let values: Vec<f32> = (0..len).map(|i| i as f32).collect();
            let entries = || {
                Tensor::<2>::from_data(
                    TensorData::new(values.clone(), [n_o * n_i, d_o * d_i]),
                    &device,
                )
                .require_grad()
            };
            let permuted = |e: Tensor<2>| {
                e.reshape([n_o, n_i, d_o, d_i])
                    .permute([1, 3, 0, 2])
                    .reshape([n_i * d_i, n_o * d_o])
            };
            let (a, b) = (entries(), entries());
            let (wa, wb) = (weight_layout(a.clone(), dims), permuted(b.clone()));
            assert_eq!(wa.to_data(), wb.to_data(), "{dims:?}");
            let weights: Vec<f32> = (0..len).map(|i| (i as f32 * 0.7).sin()).collect();
            let dy =
                Tensor::<2>::from_data(TensorData::new(weights, [n_i * d_i, n_o * d_o]), &device);
            let (ga, gb) = (
                (wa * dy.clone()).sum().backward(),
                (wb * dy).sum().backward(),
            );
            assert_eq!(
                a.grad(&ga).unwrap().to_data(),
                b.grad(&gb).unwrap().to_data(),
                "{dims:?}"
            );
        }
    }
}
