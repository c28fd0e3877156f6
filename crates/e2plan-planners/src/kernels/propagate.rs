//! Weighted neighbour sums `y_i = Σ_{j → i} w_ji x_j`, the propagation of GCN-VIN (`w` the
//! symmetric normalisation) and GAT-VIN (`w` the attention), as one kernel on burn-flex.
//!
//! Composed from burn operations this is a gather of `x` to the edges, a product with the
//! weights and a scatter-add into the destinations, and the backward a gather, two products,
//! a channel sum and a scatter-add — each a pass with its own index handling and allocation
//! over tensors of only one to a few channels (the baselines propagate the narrower side of
//! each layer), so the steps of the two small planners were mostly that bookkeeping.
//! [`weighted_sum`] walks each destination's run of incoming edges once forward, and once
//! backward for both gradients:
//!
//! ```text
//! y_i = Σ_e w_e x_src(e)          (e over the edges into i)
//! dw_e = dy_dst(e) · x_src(e),    dx_j = Σ_{e: src(e) = j} w_e dy_dst(e)
//! ```
//!
//! [`attention`] is GAT's other per-edge part, the attention weights
//! `α_ji = softmax_{j → i} LeakyReLU(a_src,j + a_dst,i)` over each node's incoming edges, in
//! one pass forward and one backward (`dz_e = α_e (dα_e − Σ_{e' → i} α_e' dα_e')`, then the
//! LeakyReLU slope, summed into both endpoints).
//!
//! Work is split into the fixed node-aligned chunks of [`super::parallel`], and the partial
//! `dx` of each chunk is added in chunk order, so results do not depend on the thread count.
//! On other backends, and for inputs on different backends, the same function is composed
//! from burn operations ([`composed`], also the oracle of the tests).

use std::sync::Arc;

use burn::backend::Flex;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::tensor::Tensor;

use super::dispatch::{AdTensor, contiguous, dispatch2, flex_tensor, record, values};
use super::parallel::{NodeRows, add_into, edge_chunks, par_rows, sum_node_rows};
use crate::batch::{EdgeIndex, GraphBatch};

/// `Σ_{j → i} w_ji x_j` per node: `x` `[num_nodes, C]`, `w` `[num_edges, 1]` in the batch's
/// edge order; returns `[num_nodes, C]`.
pub fn weighted_sum(batch: &GraphBatch, x: Tensor<2>, w: Tensor<2>) -> Tensor<2> {
    let [n, c] = x.dims();
    assert_eq!(n, batch.num_nodes(), "one row of x per node");
    assert_eq!(w.dims(), [batch.num_edges(), 1], "one weight per edge");
    let edges = &batch.edges;
    dispatch2(
        x,
        w,
        |a, b| tracked(Arc::clone(edges), c, a, b),
        |a, b| flex_tensor(forward(edges, c, a, b), [n, c]),
        |x, w| composed(batch, x, w),
    )
}

/// [`weighted_sum`] from burn operations.
pub fn composed(batch: &GraphBatch, x: Tensor<2>, w: Tensor<2>) -> Tensor<2> {
    batch.scatter_sum(x.select(0, batch.src.clone()) * w)
}

fn forward(edges: &EdgeIndex, c: usize, x: &[f32], w: &[f32]) -> Vec<f32> {
    let chunks = edge_chunks(edges);
    let (y, _) = par_rows(c, chunks.iter().map(|ch| ch.nodes.len()), |p, rows| {
        for (i, y) in chunks[p].nodes.clone().zip(rows) {
            let run = edges.offsets[i]..edges.offsets[i + 1];
            for (&j, &we) in edges.src[run.clone()].iter().zip(&w[run]) {
                let j = j as usize;
                y.iter_mut()
                    .zip(&x[j * c..(j + 1) * c])
                    .for_each(|(y, x)| *y += we * x);
            }
        }
    });
    y
}

/// `(dx, dw)`.
fn backward(edges: &EdgeIndex, c: usize, x: &[f32], w: &[f32], dy: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let n = edges.num_nodes();
    let chunks = edge_chunks(edges);
    // One row of `dw` per edge; each chunk also sums its own part of `dx`.
    let (dw, dx) = par_rows(1, chunks.iter().map(|ch| ch.rows.len()), |p, dw_rows| {
        let mut dx = NodeRows::for_sources(edges, &chunks[p], c);
        for i in chunks[p].nodes.clone() {
            let g = &dy[i * c..(i + 1) * c];
            let run = edges.offsets[i]..edges.offsets[i + 1];
            for (&j, &we) in edges.src[run.clone()].iter().zip(&w[run]) {
                let j = j as usize;
                let dw_e = dw_rows.next().expect("one row per edge of the chunk");
                dw_e[0] = g
                    .iter()
                    .zip(&x[j * c..(j + 1) * c])
                    .map(|(g, x)| g * x)
                    .sum();
                dx.row(j).iter_mut().zip(g).for_each(|(d, g)| *d += we * g);
            }
        }
        dx
    });
    (sum_node_rows(n, c, &dx), dw)
}

/// GAT's attention weights `[num_edges, 1]`: `softmax` over each node's incoming edges of
/// `LeakyReLU_slope(a_src[src] + a_dst[dst])`, from `a_src`, `a_dst` `[num_nodes, 1]`.
pub fn attention(batch: &GraphBatch, a_src: Tensor<2>, a_dst: Tensor<2>, slope: f32) -> Tensor<2> {
    let n = batch.num_nodes();
    assert_eq!(a_src.dims(), [n, 1], "one source logit per node");
    assert_eq!(a_dst.dims(), [n, 1], "one destination logit per node");
    let edges = &batch.edges;
    dispatch2(
        a_src,
        a_dst,
        |a, b| attention_tracked(Arc::clone(edges), slope, a, b),
        |a, b| {
            flex_tensor(
                attention_forward(edges, slope, a, b),
                [edges.num_edges(), 1],
            )
        },
        |a, b| attention_composed(batch, a, b, slope),
    )
}

/// [`attention`] from burn operations (the softmax shifted by each node's largest logit).
pub fn attention_composed(
    batch: &GraphBatch,
    a_src: Tensor<2>,
    a_dst: Tensor<2>,
    slope: f32,
) -> Tensor<2> {
    let e = burn::tensor::activation::leaky_relu(
        a_src.select(0, batch.src.clone()) + a_dst.select(0, batch.dst.clone()),
        f64::from(slope),
    );
    let shift = batch.segment_max(e.clone()).detach();
    let ex = (e - shift.select(0, batch.dst.clone())).exp();
    ex.clone() / batch.scatter_sum(ex).select(0, batch.dst.clone())
}

fn leaky(z: f32, slope: f32) -> f32 {
    if z > 0.0 { z } else { slope * z }
}

fn attention_forward(edges: &EdgeIndex, slope: f32, a_src: &[f32], a_dst: &[f32]) -> Vec<f32> {
    let chunks = edge_chunks(edges);
    let (alpha, _) = par_rows(1, chunks.iter().map(|ch| ch.rows.len()), |p, rows| {
        let mut run = Vec::new();
        for i in chunks[p].nodes.clone() {
            let range = edges.offsets[i]..edges.offsets[i + 1];
            run.clear();
            run.extend(range.map(|e| leaky(a_src[edges.src[e] as usize] + a_dst[i], slope)));
            let top = run.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            run.iter_mut().for_each(|z| *z = (*z - top).exp());
            let total: f32 = run.iter().sum();
            for &ex in &run {
                rows.next().expect("one row per edge of the chunk")[0] = ex / total;
            }
        }
    });
    alpha
}

/// `(d a_src, d a_dst)` from the weights `alpha` and their gradient.
fn attention_backward(
    edges: &EdgeIndex,
    slope: f32,
    a_src: &[f32],
    a_dst: &[f32],
    alpha: &[f32],
    d_alpha: &[f32],
) -> (Vec<f32>, Vec<f32>) {
    let n = edges.num_nodes();
    let chunks = edge_chunks(edges);
    let (d_dst, d_src) = par_rows(1, chunks.iter().map(|ch| ch.nodes.len()), |p, rows| {
        let mut d_src = vec![0f32; n];
        for (i, d_dst) in chunks[p].nodes.clone().zip(rows) {
            let range = edges.offsets[i]..edges.offsets[i + 1];
            let s: f32 = range.clone().map(|e| alpha[e] * d_alpha[e]).sum();
            for e in range {
                let j = edges.src[e] as usize;
                let dz = alpha[e] * (d_alpha[e] - s);
                let dpre = if a_src[j] + a_dst[i] > 0.0 {
                    dz
                } else {
                    slope * dz
                };
                d_dst[0] += dpre;
                d_src[j] += dpre;
            }
        }
        d_src
    });
    let d_src = d_src
        .into_iter()
        .reduce(add_into)
        .unwrap_or_else(|| vec![0f32; n]);
    (d_src, d_dst)
}

#[derive(Debug)]
struct AttentionBackward;

#[derive(Clone, Debug)]
struct AttentionState {
    edges: Arc<EdgeIndex>,
    slope: f32,
    a_src: FlexTensor,
    a_dst: FlexTensor,
    alpha: Vec<f32>,
}

impl Backward<Flex, 2> for AttentionBackward {
    type State = AttentionState;

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = contiguous(grads.consume::<Flex>(&ops.node));
        let s = &ops.state;
        let (ds, dd) = attention_backward(
            &s.edges,
            s.slope,
            values(&s.a_src),
            values(&s.a_dst),
            &s.alpha,
            values(&grad),
        );
        let n = s.edges.num_nodes();
        let [ps, pd] = ops.parents;
        if let Some(node) = ps {
            grads.register::<Flex>(node.id, flex_tensor(ds, [n, 1]));
        }
        if let Some(node) = pd {
            grads.register::<Flex>(node.id, flex_tensor(dd, [n, 1]));
        }
    }
}

fn attention_tracked(
    edges: Arc<EdgeIndex>,
    slope: f32,
    a_src: AdTensor,
    a_dst: AdTensor,
) -> AdTensor {
    let s_host = contiguous(a_src.primitive().clone());
    let d_host = contiguous(a_dst.primitive().clone());
    let alpha = attention_forward(&edges, slope, values(&s_host), values(&d_host));
    let y = flex_tensor(alpha.clone(), [edges.num_edges(), 1]);
    let state = AttentionState {
        edges,
        slope,
        a_src: s_host,
        a_dst: d_host,
        alpha,
    };
    record(AttentionBackward, [&a_src, &a_dst], state, y)
}

#[derive(Debug)]
struct WeightedSumBackward;

#[derive(Clone, Debug)]
struct State {
    edges: Arc<EdgeIndex>,
    channels: usize,
    x: FlexTensor,
    w: FlexTensor,
}

impl Backward<Flex, 2> for WeightedSumBackward {
    type State = State;

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = contiguous(grads.consume::<Flex>(&ops.node));
        let s = &ops.state;
        let (n, e, c) = (s.edges.num_nodes(), s.edges.num_edges(), s.channels);
        let (dx, dw) = backward(&s.edges, c, values(&s.x), values(&s.w), values(&grad));
        let [px, pw] = ops.parents;
        if let Some(node) = px {
            grads.register::<Flex>(node.id, flex_tensor(dx, [n, c]));
        }
        if let Some(node) = pw {
            grads.register::<Flex>(node.id, flex_tensor(dw, [e, 1]));
        }
    }
}

fn tracked(edges: Arc<EdgeIndex>, c: usize, x: AdTensor, w: AdTensor) -> AdTensor {
    let x_host = contiguous(x.primitive().clone());
    let w_host = contiguous(w.primitive().clone());
    let n = edges.num_nodes();
    let y = flex_tensor(forward(&edges, c, values(&x_host), values(&w_host)), [n, c]);
    let state = State {
        edges,
        channels: c,
        x: x_host,
        w: w_host,
    };
    record(WeightedSumBackward, [&x, &w], state, y)
}
