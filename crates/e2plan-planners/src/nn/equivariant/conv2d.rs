//! [`EquivariantConv2d`]: steerable convolutions on the pixel grid (SymVIN's layers).

use std::sync::Arc;

use burn::module::{Module, Param};
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use e2plan_symmetry::{FieldRun, FieldType, SymmetryError};

use super::bias::EquivariantBias;
use super::{cat_or_single, no_map};

/// A `size × size` steerable convolution on the pixel grid between two field types (SymVIN,
/// `docs/planners.md`), exact for the 90° groups: every (output run, input run) block is a learned
/// combination of the [`e2plan_symmetry::conv_basis`] kernels, assembled into one dense kernel
/// per forward call; zero padding (equivariant for rotations of a square map about its
/// centre). Fan-in normalised initialisation as [`super::EquivariantLinear`]; a bias on the invariant
/// directions when asked for.
#[derive(Module, Debug)]
pub struct EquivariantConv2d {
    /// One coefficient tensor `[n_out, n_in, basis]` per non-empty block.
    pub weights: Vec<Param<Tensor<3>>>,
    /// One scalar per invariant direction of each output field, if asked for.
    pub bias: Option<EquivariantBias>,
    #[module(skip)]
    layout: Arc<ConvLayout>,
}

#[derive(Clone, Debug)]
struct ConvLayout {
    in_runs: Vec<FieldRun>,
    out_runs: Vec<FieldRun>,
    /// `(out_run, in_run, basis [b, d_out·d_in·size²], b)` per parameter tensor.
    blocks: Vec<(usize, usize, Vec<f32>, usize)>,
    size: usize,
}

impl EquivariantConv2d {
    /// A convolution from `in_type` to `out_type` with a `size × size` kernel.
    ///
    /// # Errors
    /// As [`e2plan_symmetry::conv_basis`]; [`SymmetryError::InvalidRepresentation`] when no
    /// non-zero equivariant kernel exists.
    pub fn new(
        in_type: &FieldType,
        out_type: &FieldType,
        size: usize,
        bias: bool,
        device: &Device,
    ) -> Result<Self, SymmetryError> {
        let (in_runs, out_runs) = (in_type.runs(), out_type.runs());
        let mut weights = Vec::new();
        let mut blocks = Vec::new();
        for (o, out) in out_runs.iter().enumerate() {
            let mut pending = Vec::new();
            let mut fan_in = 0.0;
            for (i, inp) in in_runs.iter().enumerate() {
                let basis = e2plan_symmetry::conv_basis(&inp.rep, &out.rep, size)?;
                if basis.is_empty() {
                    continue;
                }
                fan_in += (inp.count * basis.len()) as f64 / out.rep.dim() as f64;
                let len = basis.len();
                let flat: Vec<f32> = basis.iter().flatten().map(|&x| x as f32).collect();
                pending.push((i, flat, len, inp.count));
            }
            let a = (3.0 / fan_in.max(f64::MIN_POSITIVE)).sqrt();
            for (i, flat, len, n_in) in pending {
                weights.push(Param::from_tensor(Tensor::random(
                    [out.count, n_in, len],
                    Distribution::Uniform(-a, a),
                    device,
                )));
                blocks.push((o, i, flat, len));
            }
        }
        if weights.is_empty() {
            return Err(no_map(in_type, out_type));
        }
        Ok(Self {
            weights,
            bias: if bias {
                EquivariantBias::new(&out_runs, device)?
            } else {
                None
            },
            layout: Arc::new(ConvLayout {
                in_runs,
                out_runs,
                blocks,
                size,
            }),
        })
    }

    /// The dense kernel `[c_out, c_in, size, size]`.
    pub fn kernel(&self) -> Tensor<4> {
        let l = &self.layout;
        let device = self.weights[0].val().device();
        let k = l.size;
        let mut rows = Vec::with_capacity(l.out_runs.len());
        for (o, out) in l.out_runs.iter().enumerate() {
            let mut cols = Vec::with_capacity(l.in_runs.len());
            for (i, inp) in l.in_runs.iter().enumerate() {
                let (n_o, n_i, d_o, d_i) = (out.count, inp.count, out.rep.dim(), inp.rep.dim());
                let found = l.blocks.iter().position(|b| b.0 == o && b.1 == i);
                cols.push(match found {
                    Some(b) => {
                        let (_, _, basis, len) = &l.blocks[b];
                        let basis: Tensor<2> = Tensor::from_data(
                            TensorData::new(basis.clone(), [*len, d_o * d_i * k * k]),
                            &device,
                        );
                        self.weights[b]
                            .val()
                            .reshape([n_o * n_i, *len])
                            .matmul(basis)
                            .reshape([n_o, n_i, d_o, d_i * k * k])
                            .swap_dims(1, 2)
                            .reshape([n_o * d_o, n_i * d_i, k, k])
                    }
                    None => Tensor::zeros([n_o * d_o, n_i * d_i, k, k], &device),
                });
            }
            rows.push(cat_or_single(cols, 1));
        }
        cat_or_single(rows, 0)
    }

    /// The convolution with the kernel assembled from the coefficients (zero padding,
    /// stride 1).
    ///
    /// # Shapes
    /// - x: `[batch, in_type.dim(), m, m]`
    /// - returns: `[batch, out_type.dim(), m, m]`
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.forward_with(x, self.kernel())
    }

    /// [`EquivariantConv2d::forward`] with a kernel assembled beforehand by
    /// [`EquivariantConv2d::kernel`]: a layer applied K times assembles it once, and its
    /// coefficients' gradient flows through the assembly once.
    ///
    /// # Shapes
    /// As [`EquivariantConv2d::forward`]; kernel: `[c_out, c_in, size, size]`.
    pub fn forward_with(&self, x: Tensor<4>, kernel: Tensor<4>) -> Tensor<4> {
        let device = x.device();
        let pad = self.layout.size / 2;
        burn::tensor::module::conv2d(
            x,
            kernel,
            self.bias.as_ref().map(|b| b.value(&device)),
            burn::tensor::ops::ConvOptions::new([1, 1], [pad, pad], [1, 1], 1),
        )
    }
}
