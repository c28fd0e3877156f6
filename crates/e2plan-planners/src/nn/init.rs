//! Initialisation shared by the layers (`docs/planners.md`, *Initialisation*): Xavier-uniform
//! linear weights, Kaiming-normal convolutions, every bias 0.01.

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Initializer, Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::{Device, Tensor};

/// The initial value of every bias.
pub(crate) const BIAS_INIT: f32 = 0.01;

/// A linear layer `[d_in] → [d_out]`: Xavier-uniform weight, bias 0.01.
pub(crate) fn linear(d_in: usize, d_out: usize, device: &Device) -> Linear {
    let mut layer = LinearConfig::new(d_in, d_out)
        .with_initializer(Initializer::XavierUniform { gain: 1.0 })
        .init(device);
    // A new parameter, not `Param::map` of the drawn one: a tensor built by `zeros_like`
    // does not require a gradient, and a mapped parameter keeps it so — the bias would never
    // train (as it did not in e2plan before 2026-12-17).
    layer.bias = layer.bias.map(|_| bias(d_out, device));
    layer
}

/// A Xavier-uniform weight of `shape` with the given fans (in, out).
pub(crate) fn xavier(shape: [usize; 2], fan: (usize, usize), device: &Device) -> Param<Tensor<2>> {
    Initializer::XavierUniform { gain: 1.0 }.init_with(shape, Some(fan.0), Some(fan.1), device)
}

/// A bias of `d` entries, all 0.01.
pub(crate) fn bias(d: usize, device: &Device) -> Param<Tensor<1>> {
    Param::from_tensor(Tensor::full([d], BIAS_INIT, device))
}

/// The convolutions' kernel: Kaiming-normal, gain √2.
pub(crate) const KAIMING_NORMAL: Initializer = Initializer::KaimingNormal {
    gain: std::f64::consts::SQRT_2,
    fan_out_only: false,
};

/// PyTorch's default convolution kernel: uniform in `±1/√fan_in` (Kaiming uniform, gain
/// 1/√3), a standard deviation √6 times smaller than [`KAIMING_NORMAL`]. For a kernel applied
/// K times in value iteration, where a Kaiming-normal one doubles the values at every step.
pub(crate) const PYTORCH_DEFAULT: Initializer = Initializer::KaimingUniform {
    gain: 0.577_350_269_189_625_8, // 1/√3
    fan_out_only: false,
};

/// A `kernel × kernel` convolution `c_in → c_out` with zero "same" padding, its kernel drawn
/// by `kernel_init` (fan-in `c_in · kernel²`), and a bias of 0.01 when it has one.
pub(crate) fn conv2d(
    c_in: usize,
    c_out: usize,
    kernel: usize,
    bias: bool,
    kernel_init: Initializer,
    device: &Device,
) -> Conv2d {
    let pad = kernel / 2;
    let mut conv = Conv2dConfig::new([c_in, c_out], [kernel, kernel])
        .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
        .with_bias(bias)
        .with_initializer(kernel_init)
        .init(device);
    conv.bias = conv.bias.map(|_| self::bias(c_out, device));
    conv
}
