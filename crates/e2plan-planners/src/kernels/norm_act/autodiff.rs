//! [`super::norm_act`], [`super::norm_act_matmul`] and [`super::edge_mlp_summed`] on
//! `Autodiff<Flex>`, with their hand-written backwards: the last two keep less for the
//! backward than their parts would and recompute the rest there, to the bit.

use std::sync::Arc;

use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex};
use burn::tensor::Tensor;

use super::kernel::{self, Norm, Spec};
use super::{Activation, EdgeRows, NormInput, NormParams, ProjectedRows};
use crate::batch::GraphBatch;
use crate::kernels::dispatch::{AdTensor, contiguous, flex_tensor, record, values};
use crate::kernels::matmul::{Read, product};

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
        let g = kernel::backward(
            &s.spec,
            values(&s.a),
            s.b.as_ref().map(values),
            &s.norm,
            values(&grad),
        );
        s.register(g, ops.parents.map(|p| p.map(|n| n.id)), grads);
    }
}

impl State {
    /// Registers the kernel's gradients for its four parents (`a`, `b`, γ, β).
    fn register(&self, g: kernel::Grads, parents: [Option<NodeId>; 4], grads: &mut Gradients) {
        let [pa, pb, pg, pbeta] = parents;
        let fields = self.spec.gamma.len();
        if let Some(id) = pa {
            grads.register::<Flex>(id, flex_tensor(g.a, self.a_shape));
        }
        if let (Some(id), Some(gb)) = (pb, g.b) {
            grads.register::<Flex>(id, flex_tensor(gb, self.b_shape));
        }
        let one = |v: Vec<f32>| flex_tensor(v, [1, fields]);
        if let Some(id) = pg {
            grads.register::<Flex>(id, one(g.gamma));
        }
        if let Some(id) = pbeta {
            grads.register::<Flex>(id, one(g.beta));
        }
    }
}

/// `act(norm(input)) · w` whose backward recomputes `act(norm(input))` from the kernel's
/// inputs and its normalisation instead of keeping it: per edge, the only tensor a training
/// step keeps is then the product's output.
#[derive(Debug)]
struct NormActMatmulBackward;

#[derive(Clone, Debug)]
struct ProductState {
    norm_act: State,
    /// `[channels, n]`.
    w: FlexTensor,
}

impl Backward<Flex, 5> for NormActMatmulBackward {
    type State = ProductState;

    fn backward(
        self,
        ops: Ops<Self::State, 5>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let grad = contiguous(grads.consume::<Flex>(&ops.node));
        let ProductState { norm_act: s, w } = &ops.state;
        let (a, b) = (values(&s.a), s.b.as_ref().map(values));
        let (rows, c) = (s.spec.rows, s.spec.channels);
        let n = values(w).len() / c;
        let [pa, pb, pg, pbeta, pw] = ops.parents.map(|p| p.map(|n| n.id));
        // dw [c, n] = hᵀ · dy, h (the product's input) formed again bit for bit.
        let dw = |h: &[f32]| {
            let dw = product(
                [c, rows, n],
                h,
                Read::Transposed,
                values(&grad),
                Read::Plain,
            );
            flex_tensor(dw, [c, n])
        };
        if [pa, pb, pg, pbeta].iter().any(Option::is_some) {
            // dh [rows, c] = dy · wᵀ, then the kernel's own backward, which forms h in its
            // first pass over the rows when dw is wanted.
            let dh = product(
                [rows, n, c],
                values(&grad),
                Read::Plain,
                values(w),
                Read::Transposed,
            );
            let g = match pw {
                Some(id) => {
                    let mut register = |h: &[f32]| grads.register::<Flex>(id, dw(h));
                    kernel::backward_with_output(&s.spec, a, b, &s.norm, &dh, &mut register)
                }
                None => kernel::backward(&s.spec, a, b, &s.norm, &dh),
            };
            s.register(g, [pa, pb, pg, pbeta], grads);
        } else if let Some(id) = pw {
            grads.register::<Flex>(id, dw(&kernel::recompute(&s.spec, a, b, &s.norm)));
        }
    }
}

/// The kernel's tracked inputs, its output, and the state its backward needs.
struct Forward<T = FlexTensor> {
    parents: [AdTensor; 4],
    out: T,
    stats: Option<(Tensor<1>, Tensor<1>)>,
    state: State,
}

fn ad(t: Tensor<2>) -> AdTensor {
    t.try_into_primitive::<Autodiff<Flex>>()
        .expect("an autodiff flex tensor")
}

pub(super) fn norm_act(
    input: NormInput<'_>,
    params: &NormParams,
    act: Activation,
    sum_into: Option<&GraphBatch>,
) -> (Tensor<2>, Option<(Tensor<1>, Tensor<1>)>) {
    let f = forward(input, params, act, sum_into);
    let [a, b, gamma, beta] = &f.parents;
    let out = record(NormActBackward, [a, b, gamma, beta], f.state, f.out);
    (Tensor::from_primitive::<Autodiff<Flex>>(out), f.stats)
}

/// `act(norm(input)) · w` (no sum into nodes), keeping for the backward only what
/// [`norm_act`] keeps and `w`.
pub(super) fn norm_act_matmul(
    input: NormInput<'_>,
    params: &NormParams,
    act: Activation,
    w: Tensor<2>,
) -> (Tensor<2>, Option<(Tensor<1>, Tensor<1>)>) {
    let w = ad(w);
    let w_host = contiguous(w.primitive().clone());
    // The kernel's rows go straight into the product, tile by tile: none is kept.
    let f = forward_by(input, params, act, None, |spec, a, b| {
        kernel::forward_product(spec, a, b, values(&w_host))
    });
    let (rows, c) = (f.state.spec.rows, f.state.spec.channels);
    let n = values(&w_host).len() / c;
    let y = f.out;
    let state = ProductState {
        norm_act: f.state,
        w: w_host,
    };
    let [a, b, gamma, beta] = &f.parents;
    let out = record(
        NormActMatmulBackward,
        [a, b, gamma, beta, &w],
        state,
        flex_tensor(y, [rows, n]),
    );
    (Tensor::from_primitive::<Autodiff<Flex>>(out), f.stats)
}

/// The per-edge part of plain MP-VIN's ψ summed into the nodes,
/// `Σ_{j→i} act(norm₂(act(norm₁(u_i + v_j)) · w + bias))`, keeping nothing per edge for the
/// backward: it recomputes the first kernel's rows and the product from `u`, `v`, `w` and the
/// two normalisations (the same values to the bit), then runs the two kernels' and the
/// product's backward as [`norm_act_matmul`] and [`norm_act`] would.
pub(super) fn edge_mlp_summed(
    edges: EdgeRows<'_>,
    first: &NormParams,
    w: Tensor<2>,
    bias: Option<Tensor<1>>,
    second: &NormParams,
    act: Activation,
) -> (Tensor<2>, [Option<(Tensor<1>, Tensor<1>)>; 2]) {
    let EdgeRows { u, v, batch } = edges;
    let f1 = forward(NormInput::Edges { u, v, batch }, first, act, None);
    let w = ad(w);
    let w_host = contiguous(w.primitive().clone());
    let (rows, c) = (f1.state.spec.rows, f1.state.spec.channels);
    let n = values(&w_host).len() / c;
    let x = product(
        [rows, c, n],
        values(&f1.out),
        Read::Plain,
        values(&w_host),
        Read::Plain,
    );
    drop(f1.out);
    let x = Tensor::from_primitive::<Autodiff<Flex>>(AdTensor::new(flex_tensor(x, [rows, n])));
    let f2 = forward(NormInput::Dense { x, bias }, second, act, Some(batch));
    let state = RecomputedState {
        first: f1.state,
        w: w_host,
        second: f2.state.without_rows(),
    };
    let [u, v, g1, b1] = &f1.parents;
    let [_, bias, g2, b2] = &f2.parents;
    let out = record(
        EdgeMlpBackward,
        [u, v, g1, b1, &w, bias, g2, b2],
        state,
        f2.out,
    );
    (
        Tensor::from_primitive::<Autodiff<Flex>>(out),
        [f1.stats, f2.stats],
    )
}

/// `Σ_{j→i} act(norm(u_i + v_j))` with `u = xu · w + bias` and `v = xv · w` computed here
/// and not kept: the backward recomputes them (two products of the narrow `xu`, `xv`) and
/// runs the kernel's backward and the products' on them.
pub(super) fn projected_summed(
    rows: ProjectedRows<'_>,
    params: &NormParams,
    act: Activation,
) -> (Tensor<2>, Option<(Tensor<1>, Tensor<1>)>) {
    let ProjectedRows {
        xu,
        xv,
        w,
        bias,
        batch,
    } = rows;
    let (xu, xv, w) = (ad(xu), ad(xv), ad(w));
    let channels = w.primitive().layout().shape()[1];
    let bias = bias.map_or_else(
        || AdTensor::new(flex_tensor(vec![0.0; channels], [1, channels])),
        |b| ad(b.unsqueeze_dim(0)),
    );
    let host = |t: &AdTensor| contiguous(t.primitive().clone());
    let projection = Projection {
        xu: host(&xu),
        xv: host(&xv),
        w: host(&w),
        bias: host(&bias),
    };
    let (u, v) = projection.rows();
    let untracked = |x: Vec<f32>| {
        let n = x.len() / channels;
        Tensor::from_primitive::<Autodiff<Flex>>(AdTensor::new(flex_tensor(x, [n, channels])))
    };
    let input = NormInput::Edges {
        u: untracked(u),
        v: untracked(v),
        batch,
    };
    let f = forward(input, params, act, Some(batch));
    let state = ProjectedState {
        kernel: f.state.without_rows(),
        projection,
    };
    let [_, _, gamma, beta] = &f.parents;
    let out = record(
        ProjectedBackward,
        [&xu, &xv, &w, &bias, gamma, beta],
        state,
        f.out,
    );
    (Tensor::from_primitive::<Autodiff<Flex>>(out), f.stats)
}

/// The narrow inputs of [`projected_summed`]'s rows, kept for its backward.
#[derive(Clone, Debug)]
struct Projection {
    /// `[nodes, d]`.
    xu: FlexTensor,
    /// `[nodes, d]`.
    xv: FlexTensor,
    /// `[d, channels]`.
    w: FlexTensor,
    /// `[1, channels]`.
    bias: FlexTensor,
}

impl Projection {
    fn dims(&self) -> [usize; 3] {
        let s = self.w.layout().shape();
        let (d, c) = (s[0], s[1]);
        [values(&self.xu).len() / d, d, c]
    }

    /// `(xu · w + bias, xv · w)`, the same bits on every call.
    fn rows(&self) -> (Vec<f32>, Vec<f32>) {
        let dims = self.dims();
        let w = values(&self.w);
        let mut u = product(dims, values(&self.xu), Read::Plain, w, Read::Plain);
        let v = product(dims, values(&self.xv), Read::Plain, w, Read::Plain);
        let bias = values(&self.bias);
        for row in u.chunks_exact_mut(dims[2]) {
            row.iter_mut().zip(bias).for_each(|(x, b)| *x += b);
        }
        (u, v)
    }
}

#[derive(Debug)]
struct ProjectedBackward;

#[derive(Clone, Debug)]
struct ProjectedState {
    /// The kernel, without its rows.
    kernel: State,
    projection: Projection,
}

impl Backward<Flex, 6> for ProjectedBackward {
    type State = ProjectedState;

    fn backward(
        self,
        ops: Ops<Self::State, 6>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let grad = contiguous(grads.consume::<Flex>(&ops.node));
        let ProjectedState {
            kernel: s,
            projection: p,
        } = &ops.state;
        let [pxu, pxv, pw, pbias, pg, pb] = ops.parents.map(|p| p.map(|n| n.id));
        let (u, v) = p.rows();
        let g = kernel::backward(&s.spec, &u, Some(&v), &s.norm, values(&grad));
        drop((u, v));
        let [n, d, c] = p.dims();
        let du: &[f32] = &g.a;
        let dv = g.b.as_deref().expect("the kernel's gradient of v");
        let w = values(&p.w);
        for (id, dy) in [(pxu, du), (pxv, dv)] {
            if let Some(id) = id {
                let dx = product([n, c, d], dy, Read::Plain, w, Read::Transposed);
                grads.register::<Flex>(id, flex_tensor(dx, [n, d]));
            }
        }
        if let Some(id) = pw {
            let mut dw = product([d, n, c], values(&p.xu), Read::Transposed, du, Read::Plain);
            let dw_v = product([d, n, c], values(&p.xv), Read::Transposed, dv, Read::Plain);
            dw.iter_mut().zip(dw_v).for_each(|(a, b)| *a += b);
            grads.register::<Flex>(id, flex_tensor(dw, [d, c]));
        }
        if let Some(id) = pbias {
            let mut sums = vec![0f64; c];
            for row in du.chunks_exact(c) {
                sums.iter_mut().zip(row).for_each(|(s, &x)| *s += x as f64);
            }
            let db = sums.into_iter().map(|x| x as f32).collect();
            grads.register::<Flex>(id, flex_tensor(db, [1, c]));
        }
        // u and v are this operation's own rows: only γ and β are the kernel's parents.
        s.register(g, [None, None, pg, pb], grads);
    }
}

#[derive(Debug)]
struct EdgeMlpBackward;

#[derive(Clone, Debug)]
struct RecomputedState {
    /// The first kernel (`u`, `v` and its normalisation).
    first: State,
    /// `[channels, n]`.
    w: FlexTensor,
    /// The second kernel, without its rows (the product's output, recomputed).
    second: State,
}

impl Backward<Flex, 8> for EdgeMlpBackward {
    type State = RecomputedState;

    fn backward(
        self,
        ops: Ops<Self::State, 8>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let grad = contiguous(grads.consume::<Flex>(&ops.node));
        let RecomputedState { first, w, second } = &ops.state;
        let [pu, pv, pg1, pb1, pw, pbias, pg2, pb2] = ops.parents.map(|p| p.map(|n| n.id));
        let (u, v) = (values(&first.a), first.b.as_ref().map(values));
        let (rows, c) = (first.spec.rows, first.spec.channels);
        let n = values(w).len() / c;
        let h = kernel::recompute(&first.spec, u, v, &first.norm);
        let x = product([rows, c, n], &h, Read::Plain, values(w), Read::Plain);
        let bias = second.b.as_ref().map(values);
        let g2 = kernel::backward(&second.spec, &x, bias, &second.norm, values(&grad));
        drop(x);
        let dx = &g2.a;
        if let Some(id) = pw {
            let dw = product([c, rows, n], &h, Read::Transposed, dx, Read::Plain);
            grads.register::<Flex>(id, flex_tensor(dw, [c, n]));
        }
        drop(h);
        let dh = product([rows, n, c], dx, Read::Plain, values(w), Read::Transposed);
        let g1 = kernel::backward(&first.spec, u, v, &first.norm, &dh);
        first.register(g1, [pu, pv, pg1, pb1], grads);
        second.register(g2, [None, pbias, pg2, pb2], grads);
    }
}

impl State {
    /// The same state without its main rows, for a backward that recomputes them.
    fn without_rows(self) -> Self {
        Self {
            a: flex_tensor(Vec::new(), [0, self.spec.channels]),
            ..self
        }
    }
}

fn forward(
    input: NormInput<'_>,
    params: &NormParams,
    act: Activation,
    sum_into: Option<&GraphBatch>,
) -> Forward {
    forward_by(input, params, act, sum_into, kernel::forward)
}

/// [`forward`] with `run` as the kernel call (the kernel alone, or the kernel and a product).
fn forward_by<T>(
    input: NormInput<'_>,
    params: &NormParams,
    act: Activation,
    sum_into: Option<&GraphBatch>,
    run: impl FnOnce(&kernel::Spec, &[f32], Option<&[f32]>) -> (T, kernel::Norm),
) -> Forward<T> {
    let device = params.gamma.device();
    let (a, b, spec) = kernel::flex_inputs(input, params, act, sum_into, ad);
    let channels = spec.channels;
    // A dense input without a bias gets an untracked zero bias as its second parent.
    let b = b.unwrap_or_else(|| AdTensor::new(flex_tensor(vec![0.0; channels], [1, channels])));
    let gamma = ad(params.gamma.clone().unsqueeze_dim(0));
    let beta = ad(params.beta.clone().unsqueeze_dim(0));
    let a_host = contiguous(a.primitive().clone());
    let b_host = (spec.bias || spec.gather.is_some()).then(|| contiguous(b.primitive().clone()));
    let (a_shape, b_shape) = (dims(a.primitive()), dims(b.primitive()));
    let (out, norm) = run(&spec, values(&a_host), b_host.as_ref().map(values));
    let stats = norm.batch_stats(&device);
    let state = State {
        spec: Arc::new(spec),
        a: a_host,
        b: b_host,
        norm: Arc::new(norm),
        a_shape,
        b_shape,
    };
    Forward {
        parents: [a, b, gamma, beta],
        out,
        stats,
        state,
    }
}

fn dims(t: &FlexTensor) -> [usize; 2] {
    let s = t.layout().shape();
    [s[0], s[1]]
}
