//! [`super::norm_act`] on `Autodiff<Flex>`, with its hand-written backward.

use std::sync::Arc;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex};
use burn::tensor::Tensor;

use super::kernel::{self, Norm, Spec};
use super::{Activation, NormInput, NormParams};
use crate::batch::GraphBatch;
use crate::kernels::dispatch::{AdTensor, contiguous, flex_tensor, record, values};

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
    let (a, b, spec) = kernel::flex_inputs(input, params, act, sum_into, ad);
    let channels = spec.channels;
    // A dense input without a bias gets an untracked zero bias as its second parent.
    let b = b.unwrap_or_else(|| AdTensor::new(flex_tensor(vec![0.0; channels], [1, channels])));
    let gamma = ad(params.gamma.clone().unsqueeze_dim(0));
    let beta = ad(params.beta.clone().unsqueeze_dim(0));
    let a_host = contiguous(a.primitive().clone());
    let b_host = (spec.bias || spec.gather.is_some()).then(|| contiguous(b.primitive().clone()));
    let (a_shape, b_shape) = (dims(a.primitive()), dims(b.primitive()));
    let (out, norm) = kernel::forward(&spec, values(&a_host), b_host.as_ref().map(values));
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
