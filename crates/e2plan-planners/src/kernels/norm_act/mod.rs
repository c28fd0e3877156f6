//! Fused batch normalisation and activation for the per-edge work of message passing.
//!
//! After the exact split of [`crate::nn::MessagePassing`], the per-edge part of a message MLP
//! is `act(norm(u[dst] + v[src]))` — for the plain MLP followed by its hidden layer and a
//! second `act(norm(h W + b))` — summed into the destination nodes. Composed from burn's
//! tensor operations every step of that is a pass over an `[edges, channels]` tensor (two
//! gathers, an add, mean, subtract, square, mean, scale, shift, activation, scatter) and the
//! backward passes are about twice as many. [`norm_act`] computes the same function in three
//! passes forward and two backward: rows of `u` and `v` are gathered on the fly, and when the
//! result is summed into the nodes anyway the per-edge tensor is never materialised. Its
//! backward is the batch-normalisation gradient written out by hand:
//!
//! ```text
//! x̂ = (x − μ) / σ,   z = γ x̂ + β,   y = act(z),   dz = dy · act'(z)
//! dβ = Σ dz,   dγ = Σ dz x̂,   dx = γ/σ · (dz − (dβ + x̂ dγ) / n)      (batch statistics)
//! dx = γ/σ · dz                                                       (running statistics)
//! ```
//!
//! with the sums and `n` over the rows and over the channels of one field (statistics are
//! per field, as [`crate::nn::FieldBatchNorm`]; a plain batch norm has fields of
//! one channel). The kernel runs on burn-flex, with or without autodiff; on any other
//! backend the same function is composed from burn operations. The per-edge reference
//! implementation never uses it, so the tests that compare the fast message passing with the
//! reference also check this kernel and its gradients.
//!
//! Memory: a training step keeps what each backward reads until the backward runs. Where the
//! kernel's output only feeds a product, [`norm_act_matmul`] keeps the kernel's inputs (which
//! it keeps anyway) instead of that output and recomputes it in the backward — the same
//! chunks in the same order, so the same bits — and its forward multiplies the output in
//! cache-sized tiles as it is formed; [`edge_mlp_summed`] does the same for plain
//! MP-VIN's whole per-edge work, the product included, so that nothing per edge is kept.

mod autodiff;
mod kernel;

pub(crate) use kernel::{TILED_ROWS, tiles_pay};
mod pointwise;
mod rows;

use std::sync::Arc;

use burn::backend::{Autodiff, Flex};
use burn::tensor::Tensor;
use burn::tensor::activation::{elu, relu};

use super::dispatch::{contiguous, values};
use crate::batch::GraphBatch;

/// The pointwise nonlinearity after the normalisation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// `max(z, 0)`.
    Relu,
    /// `z` for `z > 0`, else `exp(z) − 1` (α = 1).
    Elu,
}

impl Activation {
    fn composed(self, z: Tensor<2>) -> Tensor<2> {
        match self {
            Self::Relu => relu(z),
            Self::Elu => elu(z, 1.0),
        }
    }
}

/// What is normalised, row by row.
pub enum NormInput<'a> {
    /// `x + bias`, one row per row of `x`.
    Dense {
        /// `[rows, channels]`.
        x: Tensor<2>,
        /// `[channels]`, added before the normalisation.
        bias: Option<Tensor<1>>,
    },
    /// `u[dst] + v[src]`, one row per edge of `batch`.
    Edges {
        /// `[num_nodes, channels]`, gathered at the destinations.
        u: Tensor<2>,
        /// `[num_nodes, channels]`, gathered at the sources.
        v: Tensor<2>,
        /// The edges.
        batch: &'a GraphBatch,
    },
}

impl NormInput<'_> {
    /// The device of the rows.
    pub(crate) fn device(&self) -> burn::tensor::Device {
        match self {
            NormInput::Dense { x, .. } => x.device(),
            NormInput::Edges { u, .. } => u.device(),
        }
    }
}

/// The parameters of the normalisation: one scale and shift per field.
pub struct NormParams {
    /// `[fields]`.
    pub gamma: Tensor<1>,
    /// `[fields]`.
    pub beta: Tensor<1>,
    /// Channels per field (1 for a plain batch norm).
    pub field_dim: usize,
    /// Added to the variance.
    pub epsilon: f64,
    /// `Some((mean, var))` per field to normalise with running statistics (evaluation);
    /// `None` for the batch statistics (training).
    pub running: Option<(Tensor<1>, Tensor<1>)>,
}

/// `act(norm(input))`, per row, or summed into the destination nodes of `sum_into`'s edges
/// (the rows must then be those edges). Returns the output and, with batch statistics, the
/// batch mean and (biased) variance per field for the running statistics.
pub fn norm_act(
    input: NormInput<'_>,
    params: &NormParams,
    act: Activation,
    sum_into: Option<&GraphBatch>,
) -> (Tensor<2>, Option<(Tensor<1>, Tensor<1>)>) {
    let tensors = kernel_tensors(&input, params);
    let device = input.device();
    // The kernel needs every tensor on one backend: all autodiff (training) or all plain
    // flex. Anything else (another backend, or a model in evaluation mode fed tracked
    // inputs) takes the composed operations.
    let all = |on: fn(Tensor<2>) -> bool| tensors.iter().all(|t| on(t.clone()));
    if all(on_autodiff_flex) {
        return autodiff::norm_act(input, params, act, sum_into);
    }
    if all(|t| t.try_into_primitive::<Flex>().is_ok()) {
        let (a, b, spec) = kernel::flex_inputs(input, params, act, sum_into, |t| {
            contiguous(t.try_into_primitive::<Flex>().expect("a flex tensor"))
        });
        let (out, norm) = kernel::forward(&spec, values(&a), b.as_ref().map(values));
        let stats = norm.batch_stats(&device);
        return (Tensor::from_primitive::<Flex>(out), stats);
    }
    composed(input, params, act, sum_into)
}

/// `act(norm(input)) · w` (`w: [channels, n]`; rows not summed): [`norm_act`] followed by
/// [`crate::kernels::matmul::matmul`], the same values to the bit, except that when training
/// on burn-flex `act(norm(input))` is never stored whole: the forward multiplies its rows
/// tile by tile as they are formed, and the backward forms them again from what
/// [`norm_act`] keeps anyway, in the first pass of the kernel's own backward — per edge of
/// message passing, one `[edges, channels]` tensor less held from the forward pass to the
/// backward.
pub fn norm_act_matmul(
    input: NormInput<'_>,
    params: &NormParams,
    act: Activation,
    w: Tensor<2>,
) -> (Tensor<2>, Option<(Tensor<1>, Tensor<1>)>) {
    let tracked = on_autodiff_flex(w.clone())
        && kernel_tensors(&input, params)
            .into_iter()
            .all(on_autodiff_flex);
    if tracked {
        return autodiff::norm_act_matmul(input, params, act, w);
    }
    let (h, stats) = norm_act(input, params, act, None);
    (crate::kernels::matmul::matmul(h, w), stats)
}

/// The rows `u[dst] + v[src]` of every edge of `batch`.
pub struct EdgeRows<'a> {
    /// `[num_nodes, channels]`, gathered at the destinations.
    pub u: Tensor<2>,
    /// `[num_nodes, channels]`, gathered at the sources.
    pub v: Tensor<2>,
    /// The edges.
    pub batch: &'a GraphBatch,
}

/// `Σ_{j→i} act(norm₂(act(norm₁(u_i + v_j)) · w + bias))` per node (`w: [channels, n]`):
/// [`norm_act_matmul`] on the edges followed by [`norm_act`] summed into the nodes, the same
/// values to the bit, except that when training on burn-flex nothing per edge is kept for the
/// backward: it recomputes the first kernel's rows and the product (one more product and one
/// more pass of the kernel) — plain MP-VIN's per-edge work with its memory cut to node-level
/// tensors. Returns the two normalisations' batch statistics.
pub fn edge_mlp_summed(
    edges: EdgeRows<'_>,
    first: &NormParams,
    w: Tensor<2>,
    bias: Option<Tensor<1>>,
    second: &NormParams,
    act: Activation,
) -> (Tensor<2>, [Option<(Tensor<1>, Tensor<1>)>; 2]) {
    let EdgeRows { u, v, batch } = edges;
    let input = || NormInput::Edges {
        u: u.clone(),
        v: v.clone(),
        batch,
    };
    let dense = |x| NormInput::Dense {
        x,
        bias: bias.clone(),
    };
    // The second kernel's own tensors: its bias, γ and β (`w` stands in for its rows).
    let second_own = kernel_tensors(&dense(w.clone()), second)
        .into_iter()
        .skip(1);
    let tracked = std::iter::once(w.clone())
        .chain(kernel_tensors(&input(), first))
        .chain(second_own)
        .all(on_autodiff_flex);
    if tracked {
        return autodiff::edge_mlp_summed(EdgeRows { u, v, batch }, first, w, bias, second, act);
    }
    if let Some(y) = edge_mlp_tiled((&u, &v, batch), first, &w, bias.as_ref(), second, act) {
        return (y, [None, None]);
    }
    let (x, s1) = norm_act_matmul(input(), first, act, w);
    let (y, s2) = norm_act(dense(x), second, act, Some(batch));
    (y, [s1, s2])
}

/// [`edge_mlp_summed`] in evaluation on burn-flex (both normalisations on their running
/// statistics, every tensor a plain flex one, a hidden layer narrow enough to tile): the
/// edges in cache-sized tiles, nothing per edge stored (`kernel::edge_mlp_summed_running`).
/// `None` where that does not apply.
fn edge_mlp_tiled(
    (u, v, batch): (&Tensor<2>, &Tensor<2>, &GraphBatch),
    first: &NormParams,
    w: &Tensor<2>,
    bias: Option<&Tensor<1>>,
    second: &NormParams,
    act: Activation,
) -> Option<Tensor<2>> {
    first.running.as_ref()?;
    second.running.as_ref()?;
    let flex = |t: &Tensor<2>| t.clone().try_into_primitive::<Flex>().ok().map(contiguous);
    let (u, v, w) = (flex(u)?, flex(v)?, flex(w)?);
    let bias = match bias {
        Some(b) => Some(flex(&b.clone().unsqueeze_dim(0))?),
        None => None,
    };
    let [c, n] = [w.layout().shape()[0], w.layout().shape()[1]];
    // (Mismatched widths take the untiled path, whose product names them.)
    if u.layout().shape()[1] != c || !kernel::tiles_pay(c, n) {
        return None;
    }
    let e = Arc::clone(&batch.edges);
    let rows = e.num_edges();
    let gathered = (Some(Arc::clone(&e)), None);
    let first = kernel::Spec::new(first, act, [rows, c], gathered, false);
    let second = kernel::Spec::new(second, act, [rows, n], (None, Some(e)), bias.is_some());
    let out = kernel::edge_mlp_summed_running(
        &first,
        &second,
        (values(&u), values(&v)),
        values(&w),
        bias.as_ref().map(values),
    );
    Some(Tensor::from_primitive::<Flex>(out))
}

/// Edge rows whose node tensors are narrow projections: `u = xu · w + bias`, `v = xv · w`.
pub struct ProjectedRows<'a> {
    /// `[num_nodes, d]`.
    pub xu: Tensor<2>,
    /// `[num_nodes, d]`.
    pub xv: Tensor<2>,
    /// `[d, channels]`.
    pub w: Tensor<2>,
    /// `[channels]`, added to `u`.
    pub bias: Option<Tensor<1>>,
    /// The edges.
    pub batch: &'a GraphBatch,
}

/// `Σ_{j→i} act(norm(u_i + v_j))` per node with `u = xu · w + bias` and `v = xv · w`:
/// [`norm_act`] summed into the nodes, except that when training on burn-flex `u` and `v`
/// (wide: the hidden width) are not kept for the backward but recomputed there from the
/// narrow `xu`, `xv` and `w` — two more products of the narrow width per application.
/// The same function to float32 round-off (`u` is one product here where the layer adds
/// several).
pub fn projected_summed(
    rows: ProjectedRows<'_>,
    params: &NormParams,
    act: Activation,
) -> (Tensor<2>, Option<(Tensor<1>, Tensor<1>)>) {
    let mut tensors = vec![rows.xu.clone(), rows.xv.clone(), rows.w.clone()];
    tensors.extend(rows.bias.iter().map(|b| b.clone().unsqueeze_dim(0)));
    tensors.push(params.gamma.clone().unsqueeze_dim(0));
    tensors.push(params.beta.clone().unsqueeze_dim(0));
    if tensors.into_iter().all(on_autodiff_flex) {
        return autodiff::projected_summed(rows, params, act);
    }
    let EdgeRows { u, v, batch } = rows.into_edge_rows();
    norm_act(NormInput::Edges { u, v, batch }, params, act, Some(batch))
}

impl<'a> ProjectedRows<'a> {
    /// `u = xu · w + bias` and `v = xv · w` as tensors (kept for the backward by their
    /// consumers, as any tensor is).
    pub fn into_edge_rows(self) -> EdgeRows<'a> {
        let matmul = crate::kernels::matmul::matmul;
        let u = matmul(self.xu, self.w.clone());
        let u = match self.bias {
            Some(b) => u + b.unsqueeze_dim(0),
            None => u,
        };
        EdgeRows {
            u,
            v: matmul(self.xv, self.w),
            batch: self.batch,
        }
    }
}

/// The kernel's tensor inputs, as rows: `x` and the bias, or `u` and `v`; γ and β.
fn kernel_tensors(input: &NormInput<'_>, params: &NormParams) -> Vec<Tensor<2>> {
    let mut tensors = match input {
        NormInput::Dense { x, bias } => {
            let bias = bias.iter().map(|b| b.clone().unsqueeze_dim(0));
            std::iter::once(x.clone())
                .chain(bias)
                .collect::<Vec<Tensor<2>>>()
        }
        NormInput::Edges { u, v, .. } => vec![u.clone(), v.clone()],
    };
    tensors.push(params.gamma.clone().unsqueeze_dim(0));
    tensors.push(params.beta.clone().unsqueeze_dim(0));
    tensors
}

fn on_autodiff_flex(t: Tensor<2>) -> bool {
    t.try_into_primitive::<Autodiff<Flex>>().is_ok()
}

/// [`norm_act`] composed from burn operations: what runs on backends other than burn-flex,
/// and the oracle the kernel is tested against.
pub fn composed(
    input: NormInput<'_>,
    params: &NormParams,
    act: Activation,
    sum_into: Option<&GraphBatch>,
) -> (Tensor<2>, Option<(Tensor<1>, Tensor<1>)>) {
    let x = match input {
        NormInput::Dense { x, bias: None } => x,
        NormInput::Dense { x, bias: Some(b) } => x + b.unsqueeze_dim(0),
        NormInput::Edges { u, v, batch } => {
            u.select(0, batch.dst.clone()) + v.select(0, batch.src.clone())
        }
    };
    let [rows, c] = x.dims();
    let d = params.field_dim;
    let n = c / d;
    let x = x.reshape([rows, n, d]);
    let per_field = |t: Tensor<1>| t.reshape([1, n, 1]);
    let (centred, var, stats) = match &params.running {
        Some((mean, var)) => (x - per_field(mean.clone()), per_field(var.clone()), None),
        None => {
            let mean = x.clone().mean_dim(2).mean_dim(0);
            let centred = x - mean.clone();
            let var = centred.clone().square().mean_dim(2).mean_dim(0);
            let stats = (mean.reshape([n]), var.clone().reshape([n]));
            (centred, var, Some(stats))
        }
    };
    let scale = (var + params.epsilon).sqrt().recip() * per_field(params.gamma.clone());
    let z = centred * scale + per_field(params.beta.clone());
    let y = act.composed(z.reshape([rows, c]));
    let y = match sum_into {
        Some(batch) => batch.scatter_sum(y),
        None => y,
    };
    (y, stats.map(|(m, v)| (m.detach(), v.detach())))
}
