//! Fused batch normalisation and activation for the per-edge work of message passing.
//!
//! After the exact split of [`crate::message_passing`], the per-edge part of a message MLP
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
//! per field, as [`crate::equivariant::FieldBatchNorm`]; a plain batch norm has fields of
//! one channel). The kernel runs on burn-flex, with or without autodiff; on any other
//! backend the same function is composed from burn operations. The per-edge reference
//! implementation never uses it, so the tests that compare the fast message passing with the
//! reference also check this kernel and its gradients.

use std::mem::MaybeUninit;
use std::ops::Range;
use std::sync::Arc;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, BackendTypes, Flex};
use burn::module::RunningState;
use burn::tensor::activation::{elu, relu};
use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use crate::batch::GraphBatch;

pub(crate) type AdTensor = <Autodiff<Flex> as BackendTypes>::FloatTensorPrimitive;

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

/// An [`Activation`] as a type, so that each kernel loop is compiled for one function and
/// vectorises (a run-time choice inside the loop made ReLU pay for ELU's `exp`).
trait Pointwise: Sync {
    fn apply(z: f32) -> f32;
    fn derivative(z: f32) -> f32;
}

struct ReluFn;
struct EluFn;

impl Pointwise for ReluFn {
    #[inline(always)]
    fn apply(z: f32) -> f32 {
        z.max(0.0)
    }

    #[inline(always)]
    fn derivative(z: f32) -> f32 {
        if z > 0.0 { 1.0 } else { 0.0 }
    }
}

impl Pointwise for EluFn {
    #[inline(always)]
    fn apply(z: f32) -> f32 {
        if z > 0.0 {
            z
        } else {
            exp_non_positive(z) - 1.0
        }
    }

    #[inline(always)]
    fn derivative(z: f32) -> f32 {
        if z > 0.0 { 1.0 } else { exp_non_positive(z) }
    }
}

/// `exp(min(x, 0))`, branch-free so that loops over it vectorise: `2ⁿ · p(r)` with
/// `x = n ln 2 + r`, `|r| ≤ ln 2 / 2`, and Cephes' degree-6 polynomial for `expf` (within
/// 2 ulp of the exact value; flushes to 0 below −87).
#[inline(always)]
fn exp_non_positive(x: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5 · 2²³: adding and subtracting it rounds to an integer
    let x = x.clamp(-87.0, 0.0);
    let n = (x * std::f32::consts::LOG2_E + ROUND) - ROUND;
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let e = p * r * r + r + 1.0;
    e * f32::from_bits(((n as i32 + 127) << 23) as u32)
}

/// The edges of a batch as host arrays, sorted by destination, with each node's incoming
/// edges as one run `offsets[i]..offsets[i + 1]`.
#[derive(Debug)]
pub struct EdgeIndex {
    pub(crate) src: Vec<u32>,
    pub(crate) dst: Vec<u32>,
    pub(crate) offsets: Vec<usize>,
}

impl EdgeIndex {
    /// # Panics
    /// If `dst` is not sorted or an index is out of range (a [`GraphBatch`] builds its edges
    /// node by node, so this is an internal invariant).
    pub fn new(num_nodes: usize, src: &[i64], dst: &[i64]) -> Self {
        assert!(
            dst.windows(2).all(|w| w[0] <= w[1]),
            "edges sorted by destination"
        );
        let in_range = |&i: &i64| (0..num_nodes as i64).contains(&i);
        assert!(src.iter().all(in_range) && dst.iter().all(in_range));
        let mut offsets = vec![0usize; num_nodes + 1];
        for &d in dst {
            offsets[d as usize + 1] += 1;
        }
        for i in 0..num_nodes {
            offsets[i + 1] += offsets[i];
        }
        Self {
            src: src.iter().map(|&j| j as u32).collect(),
            dst: dst.iter().map(|&i| i as u32).collect(),
            offsets,
        }
    }

    pub(crate) fn num_nodes(&self) -> usize {
        self.offsets.len() - 1
    }

    pub(crate) fn num_edges(&self) -> usize {
        self.dst.len()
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
    fn device(&self) -> burn::tensor::Device {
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
    let mut tensors = match &input {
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
    let device = input.device();
    // The kernel needs every tensor on one backend: all autodiff (training) or all plain
    // flex. Anything else (another backend, or a model in evaluation mode fed tracked
    // inputs) takes the composed operations.
    let all = |on: fn(Tensor<2>) -> bool| tensors.iter().all(|t| on(t.clone()));
    if all(|t| t.try_into_primitive::<Autodiff<Flex>>().is_ok()) {
        return autodiff::norm_act(input, params, act, sum_into);
    }
    if all(|t| t.try_into_primitive::<Flex>().is_ok()) {
        let (a, b, spec) = flex_inputs(input, params, act, sum_into, |t| {
            contiguous(t.try_into_primitive::<Flex>().expect("a flex tensor"))
        });
        let (out, norm) = forward(&spec, values(&a), b.as_ref().map(values));
        let stats = norm.batch_stats(&device);
        return (Tensor::from_primitive::<Flex>(out), stats);
    }
    composed(input, params, act, sum_into)
}

/// A batch-normalisation module as the fused kernel sees it: parameters, mode and the running
/// statistics of one application (a [`crate::equivariant::FieldBatchNorm`]; a plain batch
/// norm has fields of one channel).
pub struct Normalisation<'a> {
    /// Scale per field.
    pub gamma: Tensor<1>,
    /// Shift per field.
    pub beta: Tensor<1>,
    /// Channels per field.
    pub field_dim: usize,
    /// Added to the variance.
    pub epsilon: f64,
    /// Weight of the newest batch in the running statistics.
    pub momentum: f64,
    /// The module's training flag.
    pub training: bool,
    /// Running mean per application and field `[steps, n]`.
    pub running_mean: &'a RunningState<Tensor<2>>,
    /// Running variance per application and field `[steps, n]`.
    pub running_var: &'a RunningState<Tensor<2>>,
    /// The row of this application's running statistics.
    pub row: usize,
}

impl Normalisation<'_> {
    /// `act(norm(input))`, optionally summed per node. Batch statistics (and an update of
    /// the running ones) when training on an autodiff device, else the running statistics —
    /// the modes of [`crate::equivariant::FieldBatchNorm::forward`].
    pub fn apply(
        &self,
        input: NormInput<'_>,
        act: Activation,
        sum_into: Option<&GraphBatch>,
    ) -> Tensor<2> {
        let device = input.device();
        let training = device.is_autodiff() && self.training;
        let params = NormParams {
            gamma: self.gamma.clone(),
            beta: self.beta.clone(),
            field_dim: self.field_dim,
            epsilon: self.epsilon,
            running: (!training).then(|| {
                let row = |t: &RunningState<Tensor<2>>| {
                    statistics_row(t.value().to_device(&device), self.row)
                };
                (row(self.running_mean), row(self.running_var))
            }),
        };
        let (y, stats) = norm_act(input, &params, act, sum_into);
        if let Some((mean, var)) = stats {
            update_running(self.running_mean, self.row, mean, self.momentum);
            update_running(self.running_var, self.row, var, self.momentum);
        }
        y
    }
}

/// Row `row` of running statistics `[steps, n]`, as `[n]`.
pub fn statistics_row(all: Tensor<2>, row: usize) -> Tensor<1> {
    let n = all.dims()[1];
    all.slice([row..row + 1, 0..n]).reshape([n])
}

/// Replaces row `row` of running statistics `[steps, n]` by
/// `(1 − momentum) · old + momentum · batch`.
pub fn update_running(
    state: &RunningState<Tensor<2>>,
    row: usize,
    batch: Tensor<1>,
    momentum: f64,
) {
    let all = state.value_sync().to_device(&batch.device());
    let n = all.dims()[1];
    let rows = row..row + 1;
    let old = all.clone().slice([rows.clone(), 0..n]);
    let new = old * (1.0 - momentum) + batch.detach().reshape([1, n]) * momentum;
    state.update(all.slice_assign([rows, 0..n], new.detach()).detach());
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

/// What a kernel call computes, independent of the tensors.
#[derive(Clone, Debug)]
struct Spec {
    /// Rows of the normalisation.
    rows: usize,
    channels: usize,
    field_dim: usize,
    epsilon: f64,
    act: Activation,
    /// `Some` when the rows are edges gathered from node tensors.
    gather: Option<Arc<EdgeIndex>>,
    /// `Some` when the output is summed into the destination nodes.
    sum: Option<Arc<EdgeIndex>>,
    /// Whether the dense input has a bias.
    bias: bool,
    gamma: Vec<f32>,
    beta: Vec<f32>,
    running: Option<(Vec<f32>, Vec<f32>)>,
}

impl Spec {
    fn edges(&self) -> Option<&EdgeIndex> {
        self.gather.as_deref().or(self.sum.as_deref())
    }

    fn out_rows(&self) -> usize {
        self.sum.as_ref().map_or(self.rows, |e| e.num_nodes())
    }
}

/// The kernel's inputs from a [`NormInput`] on a flex device (plain or autodiff): the main
/// tensor (`x`, or `u`), the second (the bias, or `v`) and the spec.
fn flex_inputs<T>(
    input: NormInput<'_>,
    params: &NormParams,
    act: Activation,
    sum_into: Option<&GraphBatch>,
    primitive: impl Fn(Tensor<2>) -> T,
) -> (T, Option<T>, Spec) {
    let host_vec = |t: &Tensor<1>| {
        let data = t.clone().into_data().convert::<f32>();
        data.try_to_vec::<f32>().expect("f32 parameters")
    };
    let (a, b, rows, channels, gather, bias) = match input {
        NormInput::Dense { x, bias } => {
            let [rows, channels] = x.dims();
            let b = bias.map(|b| primitive(b.unsqueeze_dim(0)));
            let has = b.is_some();
            (primitive(x), b, rows, channels, None, has)
        }
        NormInput::Edges { u, v, batch } => {
            let channels = u.dims()[1];
            let edges = Arc::clone(&batch.edges);
            let rows = edges.num_edges();
            (
                primitive(u),
                Some(primitive(v)),
                rows,
                channels,
                Some(edges),
                false,
            )
        }
    };
    let spec = Spec {
        rows,
        channels,
        field_dim: params.field_dim,
        epsilon: params.epsilon,
        act,
        gather,
        sum: sum_into.map(|b| Arc::clone(&b.edges)),
        bias,
        gamma: host_vec(&params.gamma),
        beta: host_vec(&params.beta),
        running: params
            .running
            .as_ref()
            .map(|(m, v)| (host_vec(m), host_vec(v))),
    };
    assert_eq!(spec.channels % spec.field_dim, 0, "whole fields");
    if let Some(e) = &spec.sum {
        assert_eq!(
            e.num_edges(),
            spec.rows,
            "summed rows are the batch's edges"
        );
    }
    (a, b, spec)
}

/// The same tensor with contiguous storage (no copy when it already is).
pub(crate) fn contiguous(t: FlexTensor) -> FlexTensor {
    if t.as_slice::<f32>().is_some() {
        t
    } else {
        t.to_contiguous()
    }
}

/// The values of a contiguous f32 tensor.
pub(crate) fn values(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>().expect("a contiguous f32 tensor")
}

pub(crate) fn flex_tensor(values: Vec<f32>, shape: [usize; 2]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

/// The normalisation actually applied, per channel: `z = x · scale + shift`.
#[derive(Debug)]
struct Norm {
    mean: Vec<f32>,
    inv_std: Vec<f32>,
    scale: Vec<f32>,
    shift: Vec<f32>,
    /// Per field, when computed from the batch.
    batch: Option<(Vec<f32>, Vec<f32>)>,
}

impl Norm {
    fn batch_stats(&self, device: &burn::tensor::Device) -> Option<(Tensor<1>, Tensor<1>)> {
        self.batch.as_ref().map(|(m, v)| {
            let t = |x: &Vec<f32>| Tensor::from_data(TensorData::new(x.clone(), [x.len()]), device);
            (t(m), t(v))
        })
    }
}

/// One row of the normalisation's input.
#[derive(Clone, Copy)]
enum Rows<'a> {
    Dense {
        x: &'a [f32],
        bias: Option<&'a [f32]>,
    },
    Edges {
        u: &'a [f32],
        v: &'a [f32],
        edges: &'a EdgeIndex,
    },
}

impl Rows<'_> {
    #[inline]
    fn fill(&self, r: usize, out: &mut [f32]) {
        let c = out.len();
        match *self {
            Rows::Dense { x, bias } => {
                let row = &x[r * c..(r + 1) * c];
                match bias {
                    Some(b) => out
                        .iter_mut()
                        .zip(row.iter().zip(b))
                        .for_each(|(o, (x, b))| *o = x + b),
                    None => out.copy_from_slice(row),
                }
            }
            Rows::Edges { u, v, edges } => {
                let (i, j) = (edges.dst[r] as usize, edges.src[r] as usize);
                let (a, b) = (&u[i * c..(i + 1) * c], &v[j * c..(j + 1) * c]);
                out.iter_mut()
                    .zip(a.iter().zip(b))
                    .for_each(|(o, (a, b))| *o = a + b);
            }
        }
    }
}

fn rows_of<'a>(spec: &'a Spec, a: &'a [f32], b: Option<&'a [f32]>) -> Rows<'a> {
    match &spec.gather {
        Some(edges) => Rows::Edges {
            u: a,
            v: b.expect("v"),
            edges,
        },
        None => Rows::Dense { x: a, bias: b },
    }
}

/// A piece of the rows for one task; with edges, whole nodes' runs (`nodes`).
pub(crate) struct Chunk {
    pub(crate) rows: Range<usize>,
    pub(crate) nodes: Range<usize>,
}

/// At most this many chunks, of at least [`MIN_CHUNK_ROWS`] rows: a function of the sizes
/// only (not of the thread count), so that every sum is taken in the same order on every
/// machine and run — training is bit-for-bit reproducible.
const MAX_CHUNKS: usize = 8;
const MIN_CHUNK_ROWS: usize = 1024;

fn chunks(spec: &Spec) -> Vec<Chunk> {
    let rows = spec.rows;
    let pieces = (rows / MIN_CHUNK_ROWS).clamp(1, MAX_CHUNKS);
    match spec.edges() {
        None => (0..pieces)
            .map(|p| Chunk {
                rows: p * rows / pieces..(p + 1) * rows / pieces,
                nodes: 0..0,
            })
            .filter(|c| !c.rows.is_empty())
            .collect(),
        Some(e) => edge_chunks(e),
    }
}

/// The edges in at most [`MAX_CHUNKS`] pieces of whole nodes' runs, of about equal numbers
/// of edges (the rule of [`chunks`]).
pub(crate) fn edge_chunks(e: &EdgeIndex) -> Vec<Chunk> {
    let (n, rows) = (e.num_nodes(), e.num_edges());
    let pieces = (rows / MIN_CHUNK_ROWS).clamp(1, MAX_CHUNKS);
    let mut out = Vec::new();
    let mut start = 0;
    for p in 1..=pieces {
        let end = if p == pieces {
            n
        } else {
            e.offsets.partition_point(|&o| o < p * rows / pieces).min(n)
        };
        if end > start {
            out.push(Chunk {
                rows: e.offsets[start]..e.offsets[end],
                nodes: start..end,
            });
            start = end;
        }
    }
    out
}

/// Per-channel sums over all rows, in f64: `add(row, scratch, acc)` adds one row's terms.
/// (Partial sums in f32 over blocks of rows were no faster; with them a fast-against-reference
/// gradient test failed once, possibly from its random draws rather than the precision. A
/// channel with nearly constant input has `1/σ` near `1/√ε`, which magnifies any error of the
/// mean, so f64 it is.)
fn channel_sums<S>(
    chunks: &[Chunk],
    width: usize,
    scratch: impl Fn() -> S + Sync,
    add: impl Fn(usize, &mut S, &mut [f64]) + Sync,
) -> Vec<f64> {
    chunks
        .par_iter()
        .map(|ch| {
            let mut total = vec![0f64; width];
            let mut s = scratch();
            for r in ch.rows.clone() {
                add(r, &mut s, &mut total);
            }
            total
        })
        .collect::<Vec<_>>()
        .into_iter()
        .reduce(add_into)
        .unwrap_or_else(|| vec![0f64; width])
}

/// `a += b`, element-wise (partial results are combined in chunk order, never in the order
/// rayon's threads finish).
pub(crate) fn add_into<T: Copy + std::ops::AddAssign>(mut a: Vec<T>, b: Vec<T>) -> Vec<T> {
    a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
    a
}

/// Per-channel sums → per-field means over `count` values each.
fn field_means(sums: &[f64], field_dim: usize, count: f64) -> Vec<f64> {
    sums.chunks(field_dim)
        .map(|f| f.iter().sum::<f64>() / count)
        .collect()
}

/// The rows of one piece of a buffer under construction, each zeroed as it is handed out.
pub(crate) struct ZeroedRows<'a> {
    rest: &'a mut [MaybeUninit<f32>],
    width: usize,
}

impl<'a> Iterator for ZeroedRows<'a> {
    type Item = &'a mut [f32];

    fn next(&mut self) -> Option<&'a mut [f32]> {
        if self.rest.is_empty() || self.width == 0 {
            return None;
        }
        let (row, rest) = std::mem::take(&mut self.rest).split_at_mut(self.width);
        self.rest = rest;
        for x in row.iter_mut() {
            x.write(0.0);
        }
        // SAFETY: every element of `row` was initialised just above.
        Some(unsafe { &mut *(row as *mut [MaybeUninit<f32>] as *mut [f32]) })
    }
}

/// A `[rows, width]` buffer built in parallel, piece `p` of `lengths[p]` consecutive rows
/// by `fill(p, rows)` (rows come zeroed, in order), with what each `fill` returns, in piece
/// order. Unlike `vec![0.0; n]` and a split, nothing is zeroed serially before the parallel
/// work: each row is zeroed by the task that writes it, while it is in that core's cache (the
/// serial zero-fill of the kernels' 50 MB edge buffers was a visible share of a step).
pub(crate) fn par_rows<T: Send>(
    width: usize,
    lengths: impl Iterator<Item = usize>,
    fill: impl Fn(usize, &mut ZeroedRows<'_>) -> T + Sync,
) -> (Vec<f32>, Vec<T>) {
    let lengths: Vec<usize> = lengths.collect();
    let total = lengths.iter().sum::<usize>() * width;
    let mut out = Vec::<f32>::with_capacity(total);
    let results = {
        let mut rest = &mut out.spare_capacity_mut()[..total];
        let mut pieces = Vec::with_capacity(lengths.len());
        for len in lengths {
            let (head, tail) = rest.split_at_mut(len * width);
            pieces.push(head);
            rest = tail;
        }
        pieces
            .into_par_iter()
            .enumerate()
            .map(|(p, piece)| {
                let mut rows = ZeroedRows { rest: piece, width };
                let result = fill(p, &mut rows);
                rows.for_each(drop); // rows `fill` did not take are zeros too
                result
            })
            .collect::<Vec<T>>()
    };
    // SAFETY: the pieces cover all `total` elements, and every row of every piece was
    // zeroed when handed out or after `fill` returned.
    unsafe { out.set_len(total) };
    (out, results)
}

fn normalisation(spec: &Spec, rows: Rows<'_>, chunks: &[Chunk]) -> Norm {
    let (c, d) = (spec.channels, spec.field_dim);
    let per_channel =
        |per_field: &[f64]| -> Vec<f32> { (0..c).map(|k| per_field[k / d] as f32).collect() };
    let (mean_f, var_f, batch) = match &spec.running {
        Some((m, v)) => (
            m.iter().map(|&x| x as f64).collect::<Vec<_>>(),
            v.iter().map(|&x| x as f64).collect::<Vec<_>>(),
            false,
        ),
        None => {
            let count = (spec.rows * d) as f64;
            let buffer = || vec![0f32; c];
            let sums = channel_sums(chunks, c, buffer, |r, buf, acc| {
                rows.fill(r, buf);
                acc.iter_mut()
                    .zip(buf.iter())
                    .for_each(|(a, &x)| *a += x as f64);
            });
            let mean_f = field_means(&sums, d, count);
            let mean_c = per_channel(&mean_f);
            let sq = channel_sums(chunks, c, buffer, |r, buf, acc| {
                rows.fill(r, buf);
                acc.iter_mut()
                    .zip(buf.iter().zip(&mean_c))
                    .for_each(|(a, (&x, &m))| *a += ((x - m) * (x - m)) as f64);
            });
            (mean_f, field_means(&sq, d, count), true)
        }
    };
    let inv_f: Vec<f64> = var_f
        .iter()
        .map(|v| 1.0 / (v + spec.epsilon).sqrt())
        .collect();
    let scale_f: Vec<f64> = inv_f
        .iter()
        .zip(&spec.gamma)
        .map(|(i, &g)| i * g as f64)
        .collect();
    let shift_f: Vec<f64> = (0..mean_f.len())
        .map(|k| spec.beta[k] as f64 - mean_f[k] * scale_f[k])
        .collect();
    let to_f32 = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<_>>();
    Norm {
        mean: per_channel(&mean_f),
        inv_std: per_channel(&inv_f),
        scale: per_channel(&scale_f),
        shift: per_channel(&shift_f),
        batch: batch.then(|| (to_f32(&mean_f), to_f32(&var_f))),
    }
}

/// The forward kernel: the output (`[rows, C]`, or `[nodes, C]` when summed) and the
/// normalisation used.
fn forward(spec: &Spec, a: &[f32], b: Option<&[f32]>) -> (FlexTensor, Norm) {
    match spec.act {
        Activation::Relu => forward_with::<ReluFn>(spec, a, b),
        Activation::Elu => forward_with::<EluFn>(spec, a, b),
    }
}

fn forward_with<A: Pointwise>(spec: &Spec, a: &[f32], b: Option<&[f32]>) -> (FlexTensor, Norm) {
    let rows = rows_of(spec, a, b);
    let chunks = chunks(spec);
    let norm = normalisation(spec, rows, &chunks);
    let c = spec.channels;
    let apply = |buf: &mut [f32]| {
        buf.iter_mut()
            .zip(norm.scale.iter().zip(&norm.shift))
            .for_each(|(x, (&s, &t))| *x = A::apply(*x * s + t));
    };
    let (out, _) = match &spec.sum {
        None => par_rows(c, chunks.iter().map(|ch| ch.rows.len()), |p, out| {
            for (r, o) in chunks[p].rows.clone().zip(out) {
                rows.fill(r, o);
                apply(o);
            }
        }),
        Some(edges) => par_rows(c, chunks.iter().map(|ch| ch.nodes.len()), |p, out| {
            let mut buf = vec![0f32; c];
            for (i, o) in chunks[p].nodes.clone().zip(out) {
                for r in edges.offsets[i]..edges.offsets[i + 1] {
                    rows.fill(r, &mut buf);
                    apply(&mut buf);
                    o.iter_mut().zip(&buf).for_each(|(o, y)| *o += y);
                }
            }
        }),
    };
    (flex_tensor(out, [spec.out_rows(), c]), norm)
}

/// The gradients of the kernel's inputs: of `a` (x or u), of `b` (bias or v), γ and β.
struct Grads {
    a: Vec<f32>,
    b: Option<Vec<f32>>,
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

fn backward(spec: &Spec, a: &[f32], b: Option<&[f32]>, norm: &Norm, grad: &[f32]) -> Grads {
    match spec.act {
        Activation::Relu => backward_with::<ReluFn>(spec, a, b, norm, grad),
        Activation::Elu => backward_with::<EluFn>(spec, a, b, norm, grad),
    }
}

fn backward_with<A: Pointwise>(
    spec: &Spec,
    a: &[f32],
    b: Option<&[f32]>,
    norm: &Norm,
    grad: &[f32],
) -> Grads {
    let rows = rows_of(spec, a, b);
    let chunks = chunks(spec);
    let (c, d) = (spec.channels, spec.field_dim);
    // The upstream gradient of row r: its own row, or its destination node's when summed.
    let grad_row = |r: usize| -> &[f32] {
        let i = spec.sum.as_ref().map_or(r, |e| e.dst[r] as usize);
        &grad[i * c..(i + 1) * c]
    };
    // dz and x̂ of row r into the buffers (x in `dz` on entry is overwritten).
    let (mean, inv_std) = (&norm.mean[..c], &norm.inv_std[..c]);
    let (scale, shift) = (&norm.scale[..c], &norm.shift[..c]);
    let local = |r: usize, dz: &mut [f32], xhat: &mut [f32]| {
        rows.fill(r, dz);
        let (g, dz, xhat) = (&grad_row(r)[..c], &mut dz[..c], &mut xhat[..c]);
        for k in 0..c {
            let x = dz[k];
            xhat[k] = (x - mean[k]) * inv_std[k];
            dz[k] = g[k] * A::derivative(x * scale[k] + shift[k]);
        }
    };
    let buffers = || (vec![0f32; c], vec![0f32; c]);
    let sums = channel_sums(&chunks, 2 * c, buffers, |r, (dz, xhat), acc| {
        local(r, dz, xhat);
        let (s1, s2) = acc.split_at_mut(c);
        let (s1, s2, dz, xhat) = (&mut s1[..c], &mut s2[..c], &dz[..c], &xhat[..c]);
        for k in 0..c {
            s1[k] += dz[k] as f64;
            s2[k] += (dz[k] * xhat[k]) as f64;
        }
    });
    let d_beta = field_means(&sums[..c], d, 1.0);
    let d_gamma = field_means(&sums[c..], d, 1.0);
    let count = (spec.rows * d) as f32;
    let batch = spec.running.is_none();
    let (mean_dz, mean_dzx): (Vec<f32>, Vec<f32>) = (0..c)
        .map(|k| {
            if batch {
                (
                    (d_beta[k / d] as f32) / count,
                    (d_gamma[k / d] as f32) / count,
                )
            } else {
                (0.0, 0.0)
            }
        })
        .unzip();
    // dx of row r into `dz`.
    let dx = |r: usize, dz: &mut [f32], xhat: &mut [f32]| {
        local(r, dz, xhat);
        let (dz, xhat) = (&mut dz[..c], &xhat[..c]);
        let (mean_dz, mean_dzx) = (&mean_dz[..c], &mean_dzx[..c]);
        for k in 0..c {
            dz[k] = scale[k] * (dz[k] - mean_dz[k] - xhat[k] * mean_dzx[k]);
        }
    };
    let to_f32 = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<_>>();
    let (ga, gb) = match &spec.gather {
        None => {
            let (gx, bias_sums) = par_rows(c, chunks.iter().map(|ch| ch.rows.len()), |p, out| {
                let mut xhat = vec![0f32; c];
                let mut acc = vec![0f64; c];
                for (r, o) in chunks[p].rows.clone().zip(out) {
                    dx(r, o, &mut xhat);
                    acc.iter_mut()
                        .zip(o.iter())
                        .for_each(|(a, &g)| *a += g as f64);
                }
                acc
            });
            let bias_sums = bias_sums
                .into_iter()
                .reduce(add_into)
                .unwrap_or_else(|| vec![0f64; c]);
            (gx, spec.bias.then(|| to_f32(bias_sums)))
        }
        Some(edges) => {
            let n = edges.num_nodes();
            let (gu, gv) = par_rows(c, chunks.iter().map(|ch| ch.nodes.len()), |p, out| {
                // One buffer per chunk, summed in chunk order below.
                let mut gv = vec![0f32; n * c];
                let (mut buf, mut xhat) = (vec![0f32; c], vec![0f32; c]);
                for (i, o) in chunks[p].nodes.clone().zip(out) {
                    for r in edges.offsets[i]..edges.offsets[i + 1] {
                        dx(r, &mut buf, &mut xhat);
                        let j = edges.src[r] as usize;
                        o.iter_mut().zip(&buf).for_each(|(o, g)| *o += g);
                        gv[j * c..(j + 1) * c]
                            .iter_mut()
                            .zip(&buf)
                            .for_each(|(o, g)| *o += g);
                    }
                }
                gv
            });
            let gv = gv
                .into_iter()
                .reduce(add_into)
                .unwrap_or_else(|| vec![0f32; n * c]);
            (gu, Some(gv))
        }
    };
    Grads {
        a: ga,
        b: gb,
        gamma: to_f32(d_gamma),
        beta: to_f32(d_beta),
    }
}

/// The kernel on `Autodiff<Flex>`, with its hand-written backward.
/// Records a kernel's output `y` on burn's autodiff graph, with `op` as its backward and
/// `state` kept for it when any of `inputs` is tracked: the one way the kernels of this crate
/// ([`norm_act`], [`crate::product`], [`crate::propagate`]) register themselves.
pub(crate) fn record<O: Backward<Flex, N>, const N: usize>(
    op: O,
    inputs: [&AdTensor; N],
    state: O::State,
    y: FlexTensor,
) -> AdTensor {
    let prep = op
        .prepare::<NoCheckpointing>(inputs.map(|t| t.node()))
        .compute_bound()
        .stateful();
    match prep {
        OpsKind::Tracked(prep) => prep.finish(state, y),
        OpsKind::UnTracked(prep) => prep.finish(y),
    }
}

/// A two-input kernel on the backend both inputs live on: `tracked` when both are autodiff
/// burn-flex tensors, `plain` (given contiguous inputs) when both are plain burn-flex, and
/// otherwise `composed`, the same function from burn operations.
pub(crate) fn dispatch2(
    a: Tensor<2>,
    b: Tensor<2>,
    tracked: impl FnOnce(AdTensor, AdTensor) -> AdTensor,
    plain: impl FnOnce(&[f32], &[f32]) -> FlexTensor,
    composed: impl FnOnce(Tensor<2>, Tensor<2>) -> Tensor<2>,
) -> Tensor<2> {
    if let (Ok(x), Ok(y)) = (
        a.clone().try_into_primitive::<Autodiff<Flex>>(),
        b.clone().try_into_primitive::<Autodiff<Flex>>(),
    ) {
        return Tensor::from_primitive::<Autodiff<Flex>>(tracked(x, y));
    }
    if let (Ok(x), Ok(y)) = (
        a.clone().try_into_primitive::<Flex>(),
        b.clone().try_into_primitive::<Flex>(),
    ) {
        let (x, y) = (contiguous(x), contiguous(y));
        return Tensor::from_primitive::<Flex>(plain(values(&x), values(&y)));
    }
    composed(a, b)
}

mod autodiff {
    use super::*;

    #[derive(Debug)]
    struct NormActBackward;

    #[derive(Clone, Debug)]
    struct State {
        spec: Arc<Spec>,
        a: FlexTensor,
        b: Option<FlexTensor>,
        norm: Arc<Norm>,
        a_shape: [usize; 2],
        b_shape: [usize; 2],
    }

    impl Backward<Flex, 4> for NormActBackward {
        type State = State;

        fn backward(
            self,
            ops: Ops<Self::State, 4>,
            grads: &mut Gradients,
            _checkpointer: &mut Checkpointer,
        ) {
            let grad = contiguous(grads.consume::<Flex>(&ops.node));
            let s = &ops.state;
            let g = super::backward(
                &s.spec,
                values(&s.a),
                s.b.as_ref().map(values),
                &s.norm,
                values(&grad),
            );
            let [pa, pb, pg, pbeta] = ops.parents;
            let fields = s.spec.gamma.len();
            if let Some(node) = pa {
                grads.register::<Flex>(node.id, flex_tensor(g.a, s.a_shape));
            }
            if let (Some(node), Some(gb)) = (pb, g.b) {
                grads.register::<Flex>(node.id, flex_tensor(gb, s.b_shape));
            }
            let one = |v: Vec<f32>| flex_tensor(v, [1, fields]);
            if let Some(node) = pg {
                grads.register::<Flex>(node.id, one(g.gamma));
            }
            if let Some(node) = pbeta {
                grads.register::<Flex>(node.id, one(g.beta));
            }
        }
    }

    pub(super) fn norm_act(
        input: NormInput<'_>,
        params: &NormParams,
        act: Activation,
        sum_into: Option<&GraphBatch>,
    ) -> (Tensor<2>, Option<(Tensor<1>, Tensor<1>)>) {
        let device = params.gamma.device();
        let ad = |t: Tensor<2>| -> AdTensor {
            t.try_into_primitive::<Autodiff<Flex>>()
                .expect("an autodiff flex tensor")
        };
        let (a, b, spec) = flex_inputs(input, params, act, sum_into, ad);
        let channels = spec.channels;
        // A dense input without a bias gets an untracked zero bias as its second parent.
        let b = b.unwrap_or_else(|| AdTensor::new(flex_tensor(vec![0.0; channels], [1, channels])));
        let gamma = ad(params.gamma.clone().unsqueeze_dim(0));
        let beta = ad(params.beta.clone().unsqueeze_dim(0));
        let a_host = contiguous(a.primitive().clone());
        let b_host =
            (spec.bias || spec.gather.is_some()).then(|| contiguous(b.primitive().clone()));
        let (a_shape, b_shape) = (dims(a.primitive()), dims(b.primitive()));
        let (out, norm) = forward(&spec, values(&a_host), b_host.as_ref().map(values));
        let stats = norm.batch_stats(&device);
        let state = State {
            spec: Arc::new(spec),
            a: a_host,
            b: b_host,
            norm: Arc::new(norm),
            a_shape,
            b_shape,
        };
        let out = record(NormActBackward, [&a, &b, &gamma, &beta], state, out);
        (Tensor::from_primitive::<Autodiff<Flex>>(out), stats)
    }

    fn dims(t: &FlexTensor) -> [usize; 2] {
        let s = t.layout().shape();
        [s[0], s[1]]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_vectorisable_exponential_is_within_two_ulp_on_the_elu_branch() {
        let mut worst = 0f32;
        for i in 0..=200_000 {
            let x = -87.0 * i as f32 / 200_000.0;
            let (fast, exact) = (exp_non_positive(x), (x as f64).exp() as f32);
            worst = worst.max((fast - exact).abs() / exact);
        }
        assert!(worst <= 2.0 * f32::EPSILON, "relative error {worst}");
        assert_eq!(exp_non_positive(0.0), 1.0);
        assert_eq!(
            exp_non_positive(3.0),
            1.0,
            "clamped to the non-positive branch"
        );
        assert!(exp_non_positive(-1e4) < 1e-37);
    }
}
