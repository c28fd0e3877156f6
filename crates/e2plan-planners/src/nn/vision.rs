//! The image encoder of the visual tasks (`docs/visual.md`; the paper's §V-C mappers): one
//! small convolutional network shared by every node and every camera, 32×32 RGB → 256
//! features.
//!
//! `conv(3→32, k10, s4, p4) → BN → ReLU → conv(32→64, k5, s2, p2) → BN → ReLU →
//! conv(64→256, k4, s1, p0) → BN → ReLU`: 32 → 8 → 4 → 1 pixels. Views are stored HWC (as
//! the renderer writes them); [`pixels`] permutes them to burn's CHW — the authors' release
//! reinterprets the HWC bytes as CHW instead, which scrambles every image.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::{Device, Tensor, TensorData};

use crate::kernels;
use crate::kernels::conv::{Geometry, Layout};
use crate::kernels::norm_act::Activation;
use crate::nn::batch_norm::batch_norm_act;
use crate::nn::init::{KAIMING_NORMAL, bias};

/// Features per view.
pub const VIEW_FEATURES: usize = 256;
/// The side of the images the encoder takes.
pub const IMAGE_SIDE: usize = 32;

/// The shared image encoder: `[views, 3, 32, 32]` in `[0, 1]` → `[views, 256]`.
#[derive(Module, Debug)]
pub struct ImageEncoder {
    conv1: Conv2d,
    bn1: BatchNorm,
    conv2: Conv2d,
    bn2: BatchNorm,
    conv3: Conv2d,
    bn3: BatchNorm,
}

/// A strided convolution: Kaiming-normal kernel (gain √2), bias 0.01.
fn conv(
    c_in: usize,
    c_out: usize,
    kernel: usize,
    stride: usize,
    pad: usize,
    device: &Device,
) -> Conv2d {
    let mut conv = Conv2dConfig::new([c_in, c_out], [kernel, kernel])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
        .with_initializer(KAIMING_NORMAL)
        .init(device);
    conv.bias = conv.bias.map(|_| bias(c_out, device));
    conv
}

/// burn's batch norm with PyTorch's ε (1e-5) and momentum (0.1), as the encoder and the
/// mappers use it.
pub(crate) fn batch_norm(c: usize, device: &Device) -> BatchNorm {
    BatchNormConfig::new(c)
        .with_epsilon(1e-5)
        .with_momentum(0.1)
        .init(device)
}

impl ImageEncoder {
    /// A freshly initialised encoder.
    pub fn new(device: &Device) -> Self {
        Self {
            conv1: conv(3, 32, 10, 4, 4, device),
            bn1: batch_norm(32, device),
            conv2: conv(32, 64, 5, 2, 2, device),
            bn2: batch_norm(64, device),
            conv3: conv(64, VIEW_FEATURES, 4, 1, 0, device),
            bn3: batch_norm(VIEW_FEATURES, device),
        }
    }

    /// `[views, 3, 32, 32]` → `[views, 256]`.
    ///
    /// Each convolution runs as unfolded products over blocks of views (`kernels::conv`;
    /// burn-flex's `conv2d` multiplies image by image, `docs/visual.md`, Speed), with the
    /// `Conv2d` modules' own weights; between layers the activations stay channels last,
    /// `[views · pixels, channels]`, which is what batch norm and the next unfold read.
    /// Tested against burn's convolutions, outputs and gradients.
    pub fn forward(&self, images: Tensor<4>) -> Tensor<2> {
        let [views, channels, mut height, mut width] = images.dims();
        let mut layout = Layout::ChannelsFirst;
        let mut x = images.reshape([views * channels, height * width]);
        for (conv, bn) in [
            (&self.conv1, &self.bn1),
            (&self.conv2, &self.bn2),
            (&self.conv3, &self.bn3),
        ] {
            let g = geometry(conv, views, height, width, layout);
            x = convolve_norm_relu(conv, bn, x, g);
            (height, width) = g.out_side();
            layout = Layout::ChannelsLast;
        }
        // The last layer covers its whole input: one pixel per view.
        x
    }
}

/// The geometry of `conv` (its input channels, square kernel, stride and symmetric zero
/// padding, read from the module) on `views` images of `height × width` stored as `layout`.
///
/// # Panics
/// For a module this crate does not build: a non-square kernel or stride, or uneven padding.
pub(crate) fn geometry(
    conv: &Conv2d,
    views: usize,
    height: usize,
    width: usize,
    layout: Layout,
) -> Geometry {
    let [_, channels, kernel, kernel_w] = conv.weight.dims();
    let [stride, stride_w] = conv.stride;
    assert!(
        kernel == kernel_w && stride == stride_w,
        "a square kernel and stride"
    );
    let pad = match conv.padding {
        PaddingConfig2d::Valid => 0,
        PaddingConfig2d::Same if kernel % 2 == 1 => kernel / 2,
        PaddingConfig2d::Explicit(t, l, b, r) if t == l && l == b && b == r => t,
        ref other => panic!("conv: expected symmetric padding, found {other:?}"),
    };
    Geometry {
        views,
        channels,
        height,
        width,
        kernel,
        stride,
        pad,
        layout,
    }
}

/// A `Conv2d` module's kernel (its `[out, in, k, k]` weights as the `[taps, out]` matrix of
/// `g`'s tap order) on images stored as `g` ([`geometry`] of the module) says, by
/// `kernels::conv`, without the bias: `[views · pixels out, out]`, channels last.
fn unbiased(conv: &Conv2d, x: Tensor<2>, g: Geometry) -> Tensor<2> {
    let [c_out, c_in, k, _] = conv.weight.dims();
    let w = conv.weight.val();
    let kernel = match g.layout {
        Layout::ChannelsFirst => w.reshape([c_out, c_in * k * k]).transpose(),
        Layout::ChannelsLast => w.permute([2, 3, 1, 0]).reshape([k * k * c_in, c_out]),
    };
    kernels::conv::conv(x, kernel, g)
}

/// [`unbiased`] plus the module's bias.
pub(crate) fn convolve(conv: &Conv2d, x: Tensor<2>, g: Geometry) -> Tensor<2> {
    let y = unbiased(conv, x, g);
    match &conv.bias {
        Some(b) => y + b.val().unsqueeze_dim(0),
        None => y,
    }
}

/// [`convolve`] followed by a batch norm and a ReLU, the bias and both as one fused kernel
/// (`batch_norm_act`).
pub(crate) fn convolve_norm_relu(
    conv: &Conv2d,
    bn: &BatchNorm,
    x: Tensor<2>,
    g: Geometry,
) -> Tensor<2> {
    let bias = conv.bias.as_ref().map(|b| b.val());
    batch_norm_act(bn, unbiased(conv, x, g), bias, Activation::Relu)
}

/// Views stored HWC u8 (`views × h × w × 3` bytes, as in a views file) as the tensor
/// `[views, 3, h, w]` in `[0, 1]`: channel `c` of pixel `(y, x)` of view `v` is byte
/// `((v·h + y)·w + x)·3 + c`.
///
/// # Panics
/// If `bytes` is not `views · h · w · 3` long.
pub fn pixels(bytes: &[u8], views: usize, h: usize, w: usize, device: &Device) -> Tensor<4> {
    assert_eq!(bytes.len(), views * h * w * 3, "views × h × w × 3 bytes");
    let mut values = vec![0f32; bytes.len()];
    let plane = h * w;
    for (view, out) in bytes
        .chunks_exact(3 * plane)
        .zip(values.chunks_exact_mut(3 * plane))
    {
        for (p, rgb) in view.chunks_exact(3).enumerate() {
            for (c, &b) in rgb.iter().enumerate() {
                out[c * plane + p] = f32::from(b) / 255.0;
            }
        }
    }
    Tensor::<4>::from_data(TensorData::new(values, [views, 3, h, w]), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::activation::relu;

    #[test]
    fn pixels_are_permuted_not_reinterpreted() {
        let device = Device::flex();
        // Two 2×3 views; byte = 100·v + 10·(3·y + x)/… made unique per (v, y, x, c).
        let (views, h, w) = (2, 2, 3);
        let bytes: Vec<u8> = (0..views * h * w * 3).map(|i| i as u8).collect();
        let t = pixels(&bytes, views, h, w, &device);
        assert_eq!(t.dims(), [2, 3, 2, 3]);
        let got: Vec<f32> = t.into_data().try_to_vec::<f32>().unwrap();
        for v in 0..views {
            for c in 0..3 {
                for y in 0..h {
                    for x in 0..w {
                        let want = bytes[((v * h + y) * w + x) * 3 + c] as f32 / 255.0;
                        let at = ((v * 3 + c) * h + y) * w + x;
                        assert_eq!(got[at], want, "view {v}, channel {c}, pixel ({y}, {x})");
                    }
                }
            }
        }
    }

    #[test]
    fn a_red_image_lights_only_the_red_channel() {
        let device = Device::flex();
        let mut bytes = vec![0u8; 32 * 32 * 3];
        for p in bytes.chunks_exact_mut(3) {
            p[0] = 255;
        }
        let t = pixels(&bytes, 1, 32, 32, &device);
        let sums: Vec<f32> = t
            .sum_dim(3)
            .sum_dim(2)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_eq!(sums, vec![1024.0, 0.0, 0.0]);
    }

    #[test]
    fn the_encoder_maps_32_pixel_views_to_256_features() {
        let device = Device::flex();
        let encoder = ImageEncoder::new(&device);
        let bytes: Vec<u8> = (0..5 * 32 * 32 * 3).map(|i| (i * 7 % 251) as u8).collect();
        let out = encoder.forward(pixels(&bytes, 5, 32, 32, &device));
        assert_eq!(out.dims(), [5, VIEW_FEATURES]);
        let values: Vec<f32> = out.into_data().try_to_vec::<f32>().unwrap();
        assert!(
            values.iter().all(|v| v.is_finite() && *v >= 0.0),
            "after a ReLU"
        );
    }

    /// The encoder as burn's convolutions compute it, channels first.
    fn by_conv2d(e: &ImageEncoder, images: Tensor<4>) -> Tensor<2> {
        let [views, _, _, _] = images.dims();
        let x = relu(e.bn1.forward(e.conv1.forward(images)));
        let x = relu(e.bn2.forward(e.conv2.forward(x)));
        let x = relu(e.bn3.forward(e.conv3.forward(x)));
        x.reshape([views, VIEW_FEATURES])
    }

    fn max_gap(a: Tensor<2>, b: Tensor<2>) -> f32 {
        (a - b).abs().max().into_scalar::<f32>()
    }

    /// max |a − b| / max(max |b|, 1) between a parameter's gradients in two backward passes.
    fn relative_gap<const D: usize>(
        p: Tensor<D>,
        a: &burn::tensor::Gradients,
        b: &burn::tensor::Gradients,
    ) -> f32 {
        let (a, b) = (p.grad(a).unwrap(), p.grad(b).unwrap());
        let scale = b.clone().abs().max().into_scalar::<f32>().max(1.0);
        (a - b).abs().max().into_scalar::<f32>() / scale
    }

    #[test]
    fn the_products_compute_the_convolutions() {
        let bytes: Vec<u8> = (0..6 * 32 * 32 * 3).map(|i| (i * 29 % 253) as u8).collect();
        // Evaluation (running statistics, here the initial ones) and training (batch
        // statistics) alike, outputs and every parameter's gradient.
        let device = Device::flex();
        let encoder = ImageEncoder::new(&device);
        let images = pixels(&bytes, 6, 32, 32, &device);
        let gap = max_gap(encoder.forward(images.clone()), by_conv2d(&encoder, images));
        assert!(gap < 1e-4, "evaluation: {gap}");

        let device = Device::flex().autodiff();
        let encoder = ImageEncoder::new(&device);
        let images = pixels(&bytes, 6, 32, 32, &device);
        let ours = encoder.forward(images.clone());
        let theirs = by_conv2d(&encoder, images);
        let gap = max_gap(ours.clone(), theirs.clone());
        assert!(gap < 1e-4, "training: {gap}");
        let weights: Vec<f32> = (0..6 * VIEW_FEATURES)
            .map(|i| (i % 7) as f32 - 3.0)
            .collect();
        let weights = Tensor::<2>::from_data(TensorData::new(weights, [6, VIEW_FEATURES]), &device);
        let g_ours = (ours * weights.clone()).sum().backward();
        let g_theirs = (theirs * weights).sum().backward();
        for (name, conv) in [
            ("conv1", &encoder.conv1),
            ("conv2", &encoder.conv2),
            ("conv3", &encoder.conv3),
        ] {
            let gap = relative_gap(conv.weight.val(), &g_ours, &g_theirs);
            assert!(gap < 1e-4, "{name} kernel gradient: {gap} relative");
            let bias = conv.bias.as_ref().unwrap().val();
            let gap = relative_gap(bias, &g_ours, &g_theirs);
            assert!(gap < 1e-4, "{name} bias gradient: {gap} relative");
        }
    }

    #[test]
    fn gradients_reach_the_first_convolution() {
        let device = Device::flex().autodiff();
        let encoder = ImageEncoder::new(&device);
        let bytes: Vec<u8> = (0..3 * 32 * 32 * 3).map(|i| (i * 13 % 241) as u8).collect();
        let loss = encoder
            .forward(pixels(&bytes, 3, 32, 32, &device))
            .powf_scalar(2.0)
            .sum();
        let grads = loss.backward();
        let g = encoder.conv1.weight.val().grad(&grads).expect("a gradient");
        let g: Vec<f32> = g.into_data().try_to_vec::<f32>().unwrap();
        assert!(g.iter().any(|v| *v != 0.0));
        let b = encoder
            .conv1
            .bias
            .as_ref()
            .unwrap()
            .val()
            .grad(&grads)
            .expect("the bias trains");
        assert_eq!(b.dims(), [32]);
    }
}
