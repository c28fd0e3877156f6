//! The image encoder's strided convolutions on burn-flex, as unfolded products.
//!
//! burn-flex 0.22 convolves image by image: one small product per view (`[64, 300] · [300,
//! 32]` for the encoder's first layer), which runs at about a third of the machine's matrix
//! rate (`docs/visual.md`, Speed), and burn's generic unfold copies element by element.
//! [`conv`] unfolds a fixed block of views at a time (im2col) into a buffer the size of a
//! core's cache and multiplies the block by the kernel with gemm straight into the output:
//!
//! ```text
//! y[v, p, :] = Σ_j cols[v, p, j] · w[j, :]      cols[v, p, j] = x[v] at pixel p's j-th tap
//! dw = Σ_blocks colsᵀ dy,   dcols = dy wᵀ,   dx = fold(dcols)
//! ```
//!
//! The backward unfolds the block again rather than keeping the unfolded inputs (nine to
//! thirty times the input's size), and skips `dcols` when the input needs no gradient (the
//! images). Blocks are a function of the sizes only and the kernel's partial sums are added
//! in block order, so the bits do not depend on the thread count. Zero padding is the
//! buffer's zeros: an unfold writes only the taps inside the image ([`Run`]s). On backends
//! other than burn-flex, [`conv`] is burn's `conv2d` between the same layouts
//! ([`composed`], also the test oracle).

use std::mem::MaybeUninit;
use std::ops::Range;

use burn::backend::Flex;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::tensor::Tensor;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use rayon::prelude::*;

use super::dispatch::{contiguous, dispatch2, flex_tensor, record, values};
use super::matmul::{Read, as_uninit, product_into};
use super::parallel::add_into;

/// How a batch of images is stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Layout {
    /// `[views, channels, height, width]`, as `[views · channels, height · width]`; the
    /// kernel's rows are ordered (channel, tap row, tap column), burn's `[out, in, k, k]`.
    ChannelsFirst,
    /// `[views, height, width, channels]`, as `[views · height · width, channels]` (the
    /// output of a previous [`conv`]); the kernel's rows are ordered (tap row, tap column,
    /// channel).
    ChannelsLast,
}

/// A square convolution over a batch of equally sized images.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Geometry {
    pub(crate) views: usize,
    pub(crate) channels: usize,
    pub(crate) height: usize,
    pub(crate) width: usize,
    pub(crate) kernel: usize,
    pub(crate) stride: usize,
    /// Zeros on every side.
    pub(crate) pad: usize,
    pub(crate) layout: Layout,
}

/// Output rows a block of views aims at, so that gemm sees a tall product…
const BLOCK_ROWS: usize = 2048;
/// …and values its unfolded buffer (rows × taps) holds at most (8 MB; at least one view):
/// a convolution of many channels (the grid mapper's 1 024) takes fewer rows.
const BLOCK_VALUES: usize = 2048 * 1024;

impl Geometry {
    /// The output's (height, width).
    pub(crate) fn out_side(&self) -> (usize, usize) {
        let side = |n: usize| (n + 2 * self.pad - self.kernel) / self.stride + 1;
        (side(self.height), side(self.width))
    }

    /// Output pixels per view.
    fn pixels_out(&self) -> usize {
        let (h, w) = self.out_side();
        h * w
    }

    /// Taps per output pixel: the rows of the kernel matrix.
    pub(crate) fn taps(&self) -> usize {
        self.channels * self.kernel * self.kernel
    }

    /// Input values per view.
    fn view_len(&self) -> usize {
        self.channels * self.height * self.width
    }

    /// The input as a matrix, `[rows, columns]`.
    pub(crate) fn input_shape(&self) -> [usize; 2] {
        match self.layout {
            Layout::ChannelsFirst => [self.views * self.channels, self.height * self.width],
            Layout::ChannelsLast => [self.views * self.height * self.width, self.channels],
        }
    }

    /// Views per block.
    fn block_views(&self) -> usize {
        let pixels = self.pixels_out().max(1);
        (BLOCK_ROWS / pixels)
            .min(BLOCK_VALUES / (pixels * self.taps()).max(1))
            .max(1)
    }

    /// The views of each block.
    fn blocks(&self) -> Vec<Range<usize>> {
        let per = self.block_views();
        (0..self.views.div_ceil(per))
            .map(|b| b * per..((b + 1) * per).min(self.views))
            .collect()
    }

    /// The copies that unfold one view: every stretch of taps inside the image.
    fn runs(&self) -> Vec<Run> {
        let (ho, wo) = self.out_side();
        let (k, c, h, w) = (self.kernel, self.channels, self.height, self.width);
        let taps = self.taps();
        let mut runs = Vec::new();
        for oy in 0..ho {
            for ox in 0..wo {
                let row = (oy * wo + ox) * taps;
                // Columns x0 + lo .. x0 + hi of the input are inside the image.
                let x0 = (ox * self.stride) as isize - self.pad as isize;
                let lo = (-x0).clamp(0, k as isize) as usize;
                let hi = (w as isize - x0).clamp(lo as isize, k as isize) as usize;
                if lo == hi {
                    continue;
                }
                let x_lo = (x0 + lo as isize) as usize;
                for ky in 0..k {
                    let y = (oy * self.stride + ky) as isize - self.pad as isize;
                    if y < 0 || y >= h as isize {
                        continue;
                    }
                    let y = y as usize;
                    match self.layout {
                        Layout::ChannelsFirst => runs.extend((0..c).map(|ci| Run {
                            col: row + (ci * k + ky) * k + lo,
                            src: (ci * h + y) * w + x_lo,
                            len: hi - lo,
                        })),
                        Layout::ChannelsLast => runs.push(Run {
                            col: row + (ky * k + lo) * c,
                            src: (y * w + x_lo) * c,
                            len: (hi - lo) * c,
                        }),
                    }
                }
            }
        }
        runs
    }
}

/// One stretch of an unfolded view: `len` values from `src` of the view's input to `col` of
/// its `[pixels out, taps]` block.
#[derive(Clone, Copy, Debug)]
struct Run {
    col: usize,
    src: usize,
    len: usize,
}

/// The images of `views` (input `x`, all views) unfolded into `cols`, which holds zeros
/// wherever no run writes (the padding).
fn unfold(g: &Geometry, runs: &[Run], x: &[f32], views: Range<usize>, cols: &mut [f32]) {
    let (len, block) = (g.view_len(), g.pixels_out() * g.taps());
    for (v, dst) in views.zip(cols.chunks_exact_mut(block)) {
        let src = &x[v * len..(v + 1) * len];
        for r in runs {
            dst[r.col..r.col + r.len].copy_from_slice(&src[r.src..r.src + r.len]);
        }
    }
}

/// The transpose of [`unfold`]: every tap's gradient added into the input pixel it read,
/// `dx` (the block's views) zeroed here first.
fn fold(g: &Geometry, runs: &[Run], dcols: &[f32], dx: &mut [MaybeUninit<f32>]) {
    let (len, block) = (g.view_len(), g.pixels_out() * g.taps());
    for (src, dst) in dcols.chunks_exact(block).zip(dx.chunks_exact_mut(len)) {
        dst.fill(MaybeUninit::new(0.0));
        // SAFETY: every element was initialised just above.
        let dst = unsafe { &mut *(dst as *mut [MaybeUninit<f32>] as *mut [f32]) };
        for r in runs {
            let to = &mut dst[r.src..r.src + r.len];
            to.iter_mut()
                .zip(&src[r.col..r.col + r.len])
                .for_each(|(a, b)| *a += b);
        }
    }
}

/// A `Vec` of `total` values, block `b`'s `per_block` of them written by `fill(b, piece)`
/// (every element of the piece), the blocks in parallel; with what each `fill` returns.
fn par_blocks<T: Send>(
    total: usize,
    per_block: usize,
    fill: impl Fn(usize, &mut [MaybeUninit<f32>]) -> T + Sync,
) -> (Vec<f32>, Vec<T>) {
    let mut out = Vec::<f32>::with_capacity(total);
    let results = out.spare_capacity_mut()[..total]
        .par_chunks_mut(per_block.max(1))
        .enumerate()
        .map(|(b, piece)| fill(b, piece))
        .collect();
    // SAFETY: the pieces cover all `total` elements and `fill` writes every one of its piece.
    unsafe { out.set_len(total) };
    (out, results)
}

/// `[views · pixels out, c_out]`: the convolution of `x` by the kernel matrix `w`
/// (`[taps, c_out]`).
fn forward(g: &Geometry, x: &[f32], w: &[f32], c_out: usize) -> Vec<f32> {
    let (runs, pixels, taps) = (g.runs(), g.pixels_out(), g.taps());
    let blocks = g.blocks();
    let total = g.views * pixels * c_out;
    par_blocks(total, g.block_views() * pixels * c_out, |b, dst| {
        let views = blocks[b].clone();
        let rows = views.len() * pixels;
        let mut cols = vec![0.0; rows * taps];
        unfold(g, &runs, x, views, &mut cols);
        product_into(
            [rows, taps, c_out],
            &cols,
            Read::Plain,
            w,
            Read::Plain,
            dst,
            false,
        );
    })
    .0
}

/// The gradients of [`forward`] for the output gradient `dy`: `dx` when `want_dx`, and `dw`.
fn backward(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    dy: &[f32],
    c_out: usize,
    want_dx: bool,
) -> (Option<Vec<f32>>, Vec<f32>) {
    let (runs, pixels, taps) = (g.runs(), g.pixels_out(), g.taps());
    let blocks = g.blocks();
    let block = |b: usize, dx: Option<&mut [MaybeUninit<f32>]>| -> Vec<f32> {
        let views = blocks[b].clone();
        let rows = views.len() * pixels;
        let dy = &dy[views.start * pixels * c_out..views.end * pixels * c_out];
        let mut cols = vec![0.0; rows * taps];
        unfold(g, &runs, x, views, &mut cols);
        let mut dw = Vec::with_capacity(taps * c_out);
        // dw [taps, c_out] = colsᵀ · dy.
        product_into(
            [taps, rows, c_out],
            &cols,
            Read::Transposed,
            dy,
            Read::Plain,
            dw.spare_capacity_mut(),
            false,
        );
        // SAFETY: `product_into` wrote all taps · c_out elements.
        unsafe { dw.set_len(taps * c_out) };
        if let Some(dx) = dx {
            // dcols [rows, taps] = dy · wᵀ (w stored [taps, c_out]), reusing the buffer.
            product_into(
                [rows, c_out, taps],
                dy,
                Read::Plain,
                w,
                Read::Transposed,
                as_uninit(&mut cols),
                false,
            );
            fold(g, &runs, &cols, dx);
        }
        dw
    };
    let (dx, partials) = if want_dx {
        let per_block = g.block_views() * g.view_len();
        let (dx, partials) = par_blocks(g.views * g.view_len(), per_block, |b, dx| {
            block(b, Some(dx))
        });
        (Some(dx), partials)
    } else {
        let partials = (0..blocks.len())
            .into_par_iter()
            .map(|b| block(b, None))
            .collect();
        (None, partials)
    };
    let dw = partials
        .into_iter()
        .reduce(add_into)
        .unwrap_or_else(|| vec![0.0; taps * c_out]);
    (dx, dw)
}

#[derive(Debug)]
struct ConvBackward;

#[derive(Clone, Debug)]
struct State {
    x: FlexTensor,
    w: FlexTensor,
    geometry: Geometry,
    c_out: usize,
}

impl Backward<Flex, 2> for ConvBackward {
    type State = State;

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = contiguous(grads.consume::<Flex>(&ops.node));
        let State {
            x,
            w,
            geometry,
            c_out,
        } = &ops.state;
        let [px, pw] = ops.parents;
        let (dx, dw) = backward(
            geometry,
            values(x),
            values(w),
            values(&grad),
            *c_out,
            px.is_some(),
        );
        if let (Some(node), Some(dx)) = (px, dx) {
            grads.register::<Flex>(node.id, flex_tensor(dx, geometry.input_shape()));
        }
        if let Some(node) = pw {
            grads.register::<Flex>(node.id, flex_tensor(dw, [geometry.taps(), *c_out]));
        }
    }
}

/// The convolution of the images `x` (stored as [`Geometry::input_shape`]) by the kernel
/// matrix `w` (`[taps, c_out]`, rows in the layout's order), without bias:
/// `[views · out height · out width, c_out]`, channels last.
///
/// # Panics
/// If `x` or `w` does not have the geometry's shape.
pub(crate) fn conv(x: Tensor<2>, w: Tensor<2>, g: Geometry) -> Tensor<2> {
    assert_eq!(x.dims(), g.input_shape(), "conv: input");
    let [taps, c_out] = w.dims();
    assert_eq!(taps, g.taps(), "conv: kernel rows");
    let rows = g.views * g.pixels_out();
    dispatch2(
        x,
        w,
        |x, w| {
            let x_host = contiguous(x.primitive().clone());
            let w_host = contiguous(w.primitive().clone());
            let y = forward(&g, values(&x_host), values(&w_host), c_out);
            let state = State {
                x: x_host,
                w: w_host,
                geometry: g,
                c_out,
            };
            record(ConvBackward, [&x, &w], state, flex_tensor(y, [rows, c_out]))
        },
        |x, w| flex_tensor(forward(&g, x, w, c_out), [rows, c_out]),
        |x, w| composed(x, w, g),
    )
}

/// [`conv`] by burn's `conv2d`: the kernel matrix as burn's `[out, in, k, k]` kernel, the
/// images channels first, the output back to channels last.
pub(crate) fn composed(x: Tensor<2>, w: Tensor<2>, g: Geometry) -> Tensor<2> {
    let [_, c_out] = w.dims();
    let (k, c) = (g.kernel, g.channels);
    let (images, kernel) = match g.layout {
        Layout::ChannelsFirst => (
            x.reshape([g.views, c, g.height, g.width]),
            w.transpose().reshape([c_out, c, k, k]),
        ),
        Layout::ChannelsLast => (
            x.reshape([g.views, g.height, g.width, c])
                .permute([0, 3, 1, 2]),
            w.reshape([k, k, c, c_out]).permute([3, 2, 0, 1]),
        ),
    };
    let options = ConvOptions::new([g.stride; 2], [g.pad; 2], [1; 2], 1);
    let y = conv2d(images, kernel, None, options);
    let (ho, wo) = g.out_side();
    y.permute([0, 2, 3, 1]).reshape([g.views * ho * wo, c_out])
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution};

    fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    /// `max |a − b| / max(max |b|, 1)`.
    fn gap(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(1f32, |m, x| m.max(x.abs()));
        a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
    }

    /// The encoder's two unfolded layers, an edge case of each padding, and one with more
    /// views than a block.
    fn geometries() -> Vec<Geometry> {
        let g = |views, channels, side, kernel, stride, pad, layout| Geometry {
            views,
            channels,
            height: side,
            width: side,
            kernel,
            stride,
            pad,
            layout,
        };
        vec![
            g(3, 3, 32, 10, 4, 4, Layout::ChannelsFirst),
            g(3, 32, 8, 5, 2, 2, Layout::ChannelsLast),
            g(2, 2, 5, 3, 1, 1, Layout::ChannelsFirst),
            g(2, 4, 7, 4, 3, 0, Layout::ChannelsLast),
            Geometry {
                height: 6,
                width: 9,
                ..g(300, 2, 6, 3, 2, 2, Layout::ChannelsLast)
            },
        ]
    }

    #[test]
    fn the_unfolded_product_equals_burns_conv2d_in_value_and_gradients() {
        let device = Device::flex().autodiff();
        for g in geometries() {
            let c_out = 6;
            let x = Tensor::<2>::random(g.input_shape(), Distribution::Normal(0.0, 1.0), &device)
                .require_grad();
            let w = Tensor::<2>::random([g.taps(), c_out], Distribution::Normal(0.0, 0.3), &device)
                .require_grad();
            let (ho, wo) = g.out_side();
            let r = Tensor::<2>::random(
                [g.views * ho * wo, c_out],
                Distribution::Normal(0.0, 1.0),
                &device,
            );
            let run = |f: fn(Tensor<2>, Tensor<2>, Geometry) -> Tensor<2>| {
                let y = f(x.clone(), w.clone(), g);
                let grads = (y.clone() * r.clone()).sum().backward();
                (
                    host(y),
                    host(x.grad(&grads).unwrap()),
                    host(w.grad(&grads).unwrap()),
                )
            };
            let (y0, dx0, dw0) = run(composed);
            let (y1, dx1, dw1) = run(conv);
            assert!(gap(&y1, &y0) < 1e-5, "{g:?}: output {}", gap(&y1, &y0));
            assert!(gap(&dx1, &dx0) < 1e-5, "{g:?}: dx {}", gap(&dx1, &dx0));
            assert!(gap(&dw1, &dw0) < 1e-5, "{g:?}: dw {}", gap(&dw1, &dw0));
            // Without autodiff: the same forward.
            let plain = Device::flex();
            let xp = Tensor::<2>::from_data(x.clone().into_data(), &plain);
            let wp = Tensor::<2>::from_data(w.clone().into_data(), &plain);
            assert_eq!(host(conv(xp, wp, g)), y1, "{g:?}: plain forward");
        }
    }

    #[test]
    fn images_that_need_no_gradient_get_none_and_the_kernel_still_does() {
        let device = Device::flex().autodiff();
        let g = geometries()[0];
        let x = Tensor::<2>::random(g.input_shape(), Distribution::Normal(0.0, 1.0), &device);
        let w = Tensor::<2>::random([g.taps(), 4], Distribution::Normal(0.0, 0.3), &device)
            .require_grad();
        let grads = conv(x.clone(), w.clone(), g).sum().backward();
        assert!(x.grad(&grads).is_none());
        let dw = host(w.grad(&grads).unwrap());
        let want = host(w.clone().grad(&composed(x, w, g).sum().backward()).unwrap());
        assert!(gap(&dw, &want) < 1e-5, "dw {}", gap(&dw, &want));
    }

    #[test]
    fn the_bits_do_not_depend_on_the_thread_count() {
        let g = geometries()[4];
        assert!(g.blocks().len() > 2, "{} blocks", g.blocks().len());
        let x: Vec<f32> = (0..g.views * g.view_len())
            .map(|i| (i as f32 * 0.37).sin())
            .collect();
        let c_out = 5;
        let w: Vec<f32> = (0..g.taps() * c_out)
            .map(|i| (i as f32 * 0.11).cos())
            .collect();
        let dy: Vec<f32> = (0..g.views * g.pixels_out() * c_out)
            .map(|i| (i as f32 * 0.05).cos())
            .collect();
        let on = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    let y = forward(&g, &x, &w, c_out);
                    let (dx, dw) = backward(&g, &x, &w, &dy, c_out, true);
                    (y, dx.unwrap(), dw)
                })
        };
        assert_eq!(on(1), on(3));
    }
}
