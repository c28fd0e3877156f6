//! How a kernel meets burn: the backend dispatch (autodiff burn-flex, plain burn-flex, or the
//! same function composed from burn operations elsewhere), the recording of a kernel's output
//! and its hand-written backward on burn's autodiff graph, and host views of burn-flex
//! buffers.

use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::ops::{Backward, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, BackendTypes, Flex};
use burn::tensor::{Tensor, TensorData};

/// A float tensor of burn-flex under autodiff, as a kernel receives it.
pub(crate) type AdTensor = <Autodiff<Flex> as BackendTypes>::FloatTensorPrimitive;

/// Records a kernel's output `y` on burn's autodiff graph, with `op` as its backward and
/// `state` kept for it when any of `inputs` is tracked: the one way the kernels of this crate
/// ([`super::norm_act`], [`super::matmul`], [`super::propagate`]) register themselves.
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
