//! [`EquivariantBias`]: one learned scalar per invariant direction of each output field.

use std::sync::Arc;

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor, TensorData};
use e2plan_symmetry::{FieldRun, Representation, SymmetryError, hom_basis};

use super::cat_or_single;
use crate::nn::init::BIAS_INIT;

/// The bias of an equivariant layer: one scalar per invariant direction of each output field.
#[derive(Module, Debug)]
pub struct EquivariantBias {
    /// One tensor `[n_out, t]` per output run with `t > 0` invariant directions.
    pub coefficients: Vec<Param<Tensor<2>>>,
    #[module(skip)]
    layout: Arc<Vec<(FieldRun, InvariantDirections)>>,
}

/// A field run's invariant vectors `[t, d]` (row-major) and `t`, when `t > 0`.
type InvariantDirections = Option<(Vec<f32>, usize)>;

impl EquivariantBias {
    /// Starts at the projection of `0.01 · 1` onto the invariant directions (0.01 on every
    /// channel of a trivial or regular field). `None` when no output field has one.
    pub(crate) fn new(
        out_runs: &[FieldRun],
        device: &Device,
    ) -> Result<Option<Self>, SymmetryError> {
        let mut coefficients = Vec::new();
        let mut layout = Vec::new();
        for out in out_runs {
            let group = out.rep.group();
            let invariant = hom_basis(&Representation::trivial(group), &out.rep)?;
            if invariant.is_empty() {
                layout.push((out.clone(), None));
                continue;
            }
            let vectors: Vec<f32> = invariant
                .iter()
                .flat_map(|v| v.iter().map(|&x| x as f32).collect::<Vec<_>>())
                .collect();
            let init: Vec<f32> = invariant
                .iter()
                .map(|v| BIAS_INIT * v.iter().sum::<f64>() as f32)
                .collect();
            let t = invariant.len();
            let data: Vec<f32> = (0..out.count).flat_map(|_| init.clone()).collect();
            coefficients.push(Param::from_tensor(Tensor::from_data(
                TensorData::new(data, [out.count, t]),
                device,
            )));
            layout.push((out.clone(), Some((vectors, t))));
        }
        Ok((!coefficients.is_empty()).then(|| Self {
            coefficients,
            layout: Arc::new(layout),
        }))
    }

    /// The bias `[d_out]`.
    pub fn value(&self, device: &Device) -> Tensor<1> {
        let mut next = self.coefficients.iter();
        let parts = self
            .layout
            .iter()
            .map(|(out, b)| match b {
                Some((vectors, t)) => {
                    let coef = next.next().expect("one parameter per biased run").val();
                    let v: Tensor<2> = Tensor::from_data(
                        TensorData::new(vectors.clone(), [*t, out.rep.dim()]),
                        device,
                    );
                    coef.matmul(v).reshape([out.channels()])
                }
                None => Tensor::zeros([out.channels()], device),
            })
            .collect();
        cat_or_single(parts, 0)
    }
}
