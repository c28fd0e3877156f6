//! The matrix product of plain MP-VIN's per-edge hidden layer, on burn-flex without the
//! output copy.
//!
//! burn-flex 0.22 allocates every matmul output as zeroed bytes (`FlexTensor::empty`), and
//! because those bytes are declared with alignment 1 they are then copied into an aligned
//! allocation: two extra serial passes over the output, and twice the fresh pages, for every
//! product and for the input gradient of its backward. On the `[edges × 256]` hidden layer
//! of the paper preset that is a measurable share of a training step. [`matmul`] computes
//! `x · w` with the same gemm kernels (same crate, same parallelism rule) straight into the
//! buffer that becomes the tensor's storage, and registers its own backward:
//!
//! ```text
//! y = x w,   dx = dy wᵀ,   dw = xᵀ dy
//! ```
//!
//! with the transposes read by strides, never materialised. The numbers are gemm's, so the
//! result equals burn's matmul up to the order of its accumulation; on backends other than
//! burn-flex the function is burn's matmul. The per-edge reference implementation of message
//! passing never uses it, so the tests comparing the fast form with the reference check this
//! product and its gradients too.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use burn::backend::Flex;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::tensor::Tensor;

use super::dispatch::{AdTensor, contiguous, dispatch2, flex_tensor, record, values};

std::thread_local! {
    /// The products of [`product`] run on this thread while [`record_products`] listens.
    static RECORDED: std::cell::RefCell<Option<Vec<Product>>> =
        const { std::cell::RefCell::new(None) };
}

/// One matrix product as the kernel ran it: `[m, k] · [k, n]`, each operand read as stored
/// or transposed (the backward's products read one operand transposed).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Product {
    /// `[m, k, n]`.
    pub dims: [usize; 3],
    /// Whether the left operand is read transposed from its stored transpose.
    pub lhs_transposed: bool,
    /// Whether the right operand is read transposed from its stored transpose.
    pub rhs_transposed: bool,
    /// Whether it ran on one thread while the pool's other threads ran others of its kind
    /// (evaluation's tiles), rather than as one product split over every thread (from 192³
    /// multiply-adds on): a floor runs such products spread over the pool the same way.
    pub spread: bool,
}

impl Product {
    /// Its multiply-adds, `m · k · n`.
    pub fn multiply_adds(&self) -> u64 {
        self.dims.iter().map(|&d| d as u64).product()
    }

    /// Operands of its shape, `(lhs, rhs)`, filled with fixed values (they do not change
    /// the time of a product).
    pub fn operands(&self) -> (Vec<f32>, Vec<f32>) {
        let [m, k, n] = self.dims;
        (vec![0.5; m * k], vec![0.25; k * n])
    }

    /// Runs the product once, as the planner ran it, on operands from
    /// [`Product::operands`]; returns the output's first value, so the work cannot be
    /// optimised away.
    ///
    /// # Panics
    /// If the operands do not have the product's sizes.
    pub fn run(&self, lhs: &[f32], rhs: &[f32]) -> f32 {
        self.run_into(lhs, rhs, &mut Vec::new())
    }

    /// [`Product::run`] into `out` (resized to the output), so that a caller running many
    /// products reuses one buffer, as the kernels do.
    ///
    /// # Panics
    /// If the operands do not have the product's sizes.
    pub fn run_into(&self, lhs: &[f32], rhs: &[f32], out: &mut Vec<f32>) -> f32 {
        let read = |t: bool| if t { Read::Transposed } else { Read::Plain };
        let [m, _, n] = self.dims;
        out.clear();
        out.reserve(m * n);
        let (lhs_read, rhs_read) = (read(self.lhs_transposed), read(self.rhs_transposed));
        let dst = &mut out.spare_capacity_mut()[..m * n];
        if self.spread {
            product_into(self.dims, lhs, lhs_read, rhs, rhs_read, dst, false);
        } else {
            product_on_the_pool(self.dims, lhs, lhs_read, rhs, rhs_read, dst);
        }
        // SAFETY: `product_into` wrote all m·n elements.
        unsafe { out.set_len(m * n) };
        out.first().copied().unwrap_or(0.0)
    }
}

/// burn-flex's rule for a product on its own: split over every thread (rayon) from 192³
/// multiply-adds on.
fn splits([m, k, n]: [usize; 3]) -> bool {
    m.saturating_mul(n).saturating_mul(k) >= 192 * 192 * 192
}

/// Runs `f` and returns, with its result, every product this module's kernel computed on
/// this thread meanwhile — forward and backward (burn's autodiff runs the backward on the
/// calling thread): the irreducible products of a planner's step, which `e2plan bench`
/// times alone as the step's floor.
pub fn record_products<R>(f: impl FnOnce() -> R) -> (R, Vec<Product>) {
    let outer = RECORDED.with(|r| r.borrow_mut().replace(Vec::new()));
    let result = f();
    let products = RECORDED.with(|r| std::mem::replace(&mut *r.borrow_mut(), outer));
    (result, products.unwrap_or_default())
}

/// Adds `product` to this thread's list while [`record_products`] listens: for kernels that
/// run their products with [`product_into`] on other threads.
pub(crate) fn record_product(product: Product) {
    RECORDED.with(|r| {
        if let Some(list) = r.borrow_mut().as_mut() {
            list.push(product);
        }
    });
}

/// `x · w` for `x: [m, k]`, `w: [k, n]`.
pub fn matmul(x: Tensor<2>, w: Tensor<2>) -> Tensor<2> {
    let [m, k] = x.dims();
    let [k_w, n] = w.dims();
    assert_eq!(k, k_w, "matmul: [{m}, {k}] · [{k_w}, {n}]");
    dispatch2(
        x,
        w,
        |a, b| tracked(a, b, [m, k, n]),
        |a, b| flex_tensor(product([m, k, n], a, Read::Plain, b, Read::Plain), [m, n]),
        |x, w| x.matmul(w),
    )
}

/// How a row-major operand is read.
#[derive(Clone, Copy)]
pub(crate) enum Read {
    /// As stored.
    Plain,
    /// As its transpose.
    Transposed,
}

/// `[m, n] = lhs [m, k] · rhs [k, n]`, each operand row-major as stored (`[m, k]`, `[k, n]`)
/// or read transposed from its stored transpose (`[k, m]`, `[n, k]`).
pub(crate) fn product(
    [m, k, n]: [usize; 3],
    lhs: &[f32],
    lhs_read: Read,
    rhs: &[f32],
    rhs_read: Read,
) -> Vec<f32> {
    record_product(Product {
        dims: [m, k, n],
        lhs_transposed: matches!(lhs_read, Read::Transposed),
        rhs_transposed: matches!(rhs_read, Read::Transposed),
        spread: false,
    });
    let mut out = Vec::<f32>::with_capacity(m * n);
    let dst = &mut out.spare_capacity_mut()[..m * n];
    product_on_the_pool([m, k, n], lhs, lhs_read, rhs, rhs_read, dst);
    // SAFETY: `product_on_the_pool` wrote all m·n elements.
    unsafe { out.set_len(m * n) };
    out
}

/// Rows of the output per block when a thin product is split by rows ([`splits_rows`]).
const SPLIT_ROWS: usize = 1024;

/// Whether a product below [`splits`]'s size is split over the threads all the same, in at
/// most 8 blocks of at least [`SPLIT_ROWS`] rows of its output, each on one thread: a thin
/// product of many rows (a narrow layer over every node of a batch: few multiply-adds per
/// output, so memory-bound, and on one thread it keeps the others idle), its left operand
/// read as stored (so a block's rows are contiguous), with at least one term per sum. Each
/// output is computed in a block as in the whole product: gemm sums at most 512 terms in
/// one block, in order, and takes its other methods only for one row, one column (more than
/// one is required here) or at most 64 rows.
fn splits_rows([m, k, n]: [usize; 3], lhs_read: Read) -> bool {
    matches!(lhs_read, Read::Plain) && (1..=512).contains(&k) && n > 1 && m >= 2 * SPLIT_ROWS
}

/// [`product_into`] on the pool as the planners run it: split over every thread by gemm
/// from 192³ multiply-adds on ([`splits`]), by blocks of rows where [`splits_rows`], else on
/// the calling thread.
fn product_on_the_pool(
    [m, k, n]: [usize; 3],
    lhs: &[f32],
    lhs_read: Read,
    rhs: &[f32],
    rhs_read: Read,
    dst: &mut [MaybeUninit<f32>],
) {
    let parallel = splits([m, k, n]);
    if parallel || !splits_rows([m, k, n], lhs_read) {
        return product_into([m, k, n], lhs, lhs_read, rhs, rhs_read, dst, parallel);
    }
    assert_eq!(lhs.len(), m * k, "left operand");
    assert_eq!(dst.len(), m * n, "destination");
    let blocks = (m / SPLIT_ROWS).min(8);
    let rows = m.div_ceil(blocks);
    dst.par_chunks_mut(rows * n)
        .zip(lhs.par_chunks(rows * k))
        .for_each(|(dst, lhs)| {
            let dims = [lhs.len() / k, k, n];
            product_into(dims, lhs, Read::Plain, rhs, rhs_read, dst, false);
        });
}

/// Initialised values as storage to overwrite (what [`product_into`] writes to).
pub(crate) fn as_uninit(values: &mut [f32]) -> &mut [MaybeUninit<f32>] {
    // SAFETY: f32 and MaybeUninit<f32> have the same layout and every f32 is a valid
    // MaybeUninit<f32>; only initialised f32s are written through the result.
    unsafe { &mut *(values as *mut [f32] as *mut [MaybeUninit<f32>]) }
}

/// [`product`] into `dst` (`m · n` elements, each written, none read), on every thread when
/// `parallel`, else on the calling one; not recorded by [`record_products`].
pub(crate) fn product_into(
    [m, k, n]: [usize; 3],
    lhs: &[f32],
    lhs_read: Read,
    rhs: &[f32],
    rhs_read: Read,
    dst: &mut [MaybeUninit<f32>],
    parallel: bool,
) {
    assert_eq!(lhs.len(), m * k, "left operand");
    assert_eq!(rhs.len(), k * n, "right operand");
    assert_eq!(dst.len(), m * n, "destination");
    // (row stride, column stride) of the operand as the product reads it.
    let (lhs_rs, lhs_cs) = match lhs_read {
        Read::Plain => (k, 1),
        Read::Transposed => (1, m),
    };
    let (rhs_rs, rhs_cs) = match rhs_read {
        Read::Plain => (n, 1),
        Read::Transposed => (1, k),
    };
    let parallelism = if parallel {
        gemm::Parallelism::Rayon(0)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the operands hold m·k and k·n elements and the destination m·n (asserted), and
    // the strides address exactly those; with `read_dst = false` gemm writes every one of the
    // destination's elements (zeros when k = 0) without reading any.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr().cast::<f32>(),
            1,
            n as isize,
            false,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

#[derive(Debug)]
struct MatmulBackward;

#[derive(Clone, Debug)]
struct State {
    x: FlexTensor,
    w: FlexTensor,
    /// `[m, k, n]`.
    dims: [usize; 3],
}

impl Backward<Flex, 2> for MatmulBackward {
    type State = State;

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = contiguous(grads.consume::<Flex>(&ops.node));
        let State { x, w, dims } = &ops.state;
        let [m, k, n] = *dims;
        let [px, pw] = ops.parents;
        if let Some(node) = px {
            // dx [m, k] = dy [m, n] · wᵀ (w stored [k, n]).
            let dx = product(
                [m, n, k],
                values(&grad),
                Read::Plain,
                values(w),
                Read::Transposed,
            );
            grads.register::<Flex>(node.id, flex_tensor(dx, [m, k]));
        }
        if let Some(node) = pw {
            // dw [k, n] = xᵀ (x stored [m, k]) · dy [m, n].
            let dw = product(
                [k, m, n],
                values(x),
                Read::Transposed,
                values(&grad),
                Read::Plain,
            );
            grads.register::<Flex>(node.id, flex_tensor(dw, [k, n]));
        }
    }
}

fn tracked(x: AdTensor, w: AdTensor, dims: [usize; 3]) -> AdTensor {
    let [m, _, n] = dims;
    let x_host = contiguous(x.primitive().clone());
    let w_host = contiguous(w.primitive().clone());
    let y = flex_tensor(
        product(
            dims,
            values(&x_host),
            Read::Plain,
            values(&w_host),
            Read::Plain,
        ),
        [m, n],
    );
    let state = State {
        x: x_host,
        w: w_host,
        dims,
    };
    record(MatmulBackward, [&x, &w], state, y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution};

    fn vec(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    fn close(a: &[f32], b: &[f32], what: &str) {
        assert_eq!(a.len(), b.len(), "{what}");
        let scale = b.iter().fold(1f32, |s, v| s.max(v.abs()));
        let worst = a.iter().zip(b).fold(0f32, |w, (x, y)| w.max((x - y).abs()));
        assert!(
            worst <= 1e-5 * scale,
            "{what}: differs from burn's matmul by {worst}"
        );
    }

    /// A thin product split by rows over the pool gives the bits of the same product on one
    /// thread: the planners' thin shapes (a 2-wide input layer, a 2-wide output read as
    /// stored and transposed), row counts that leave uneven blocks, and the limits of the
    /// rule (at most 512 terms per sum, more than one column).
    #[test]
    fn thin_products_split_by_rows_give_the_bits_of_one_thread() {
        let cases = [
            ([4096, 2, 256], Read::Plain),
            ([4096, 256, 2], Read::Plain),
            ([4096, 256, 2], Read::Transposed),
            ([2049, 2, 256], Read::Plain),
            ([9001, 3, 40], Read::Plain),
            ([3071, 512, 3], Read::Transposed),
        ];
        for ([m, k, n], rhs_read) in cases {
            assert!(
                splits_rows([m, k, n], Read::Plain),
                "[{m}, {k}, {n}] splits"
            );
            assert!(
                !splits([m, k, n]),
                "[{m}, {k}, {n}] is below gemm's own split"
            );
            let lhs: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
            let rhs: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
            let mut one = Vec::with_capacity(m * n);
            let dst = &mut one.spare_capacity_mut()[..m * n];
            product_into([m, k, n], &lhs, Read::Plain, &rhs, rhs_read, dst, false);
            // SAFETY: `product_into` wrote all m·n elements.
            unsafe { one.set_len(m * n) };
            let split = product([m, k, n], &lhs, Read::Plain, &rhs, rhs_read);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&split), bits(&one), "[{m}, {k}, {n}]");
        }
        assert!(
            !splits_rows([4096, 513, 2], Read::Plain),
            "sums gemm blocks"
        );
        assert!(!splits_rows([4096, 2, 1], Read::Plain), "one column");
        assert!(!splits_rows([4096, 0, 8], Read::Plain), "no terms");
        assert!(!splits_rows([2047, 2, 256], Read::Plain), "one block");
        assert!(
            !splits_rows([4096, 2, 256], Read::Transposed),
            "rows not contiguous"
        );
    }

    /// Values and both gradients equal burn's matmul, on shapes below and above the
    /// parallel threshold, with and without autodiff, and on operands that are views (a
    /// transpose and a slice).
    #[test]
    fn equals_burns_matmul_in_value_and_gradients() {
        let ad = Device::flex().autodiff();
        let plain = Device::flex();
        let random = |shape: [usize; 2], device: &Device| {
            Tensor::<2>::random(shape, Distribution::Normal(0.0, 1.0), device)
        };
        for [m, k, n] in [[7, 5, 3], [1, 1, 1], [300, 200, 190]] {
            let x = random([m, k], &ad).require_grad();
            let w = random([k, n], &ad).require_grad();
            let g = random([m, n], &ad);
            let grads_of = |y: Tensor<2>| {
                let grads = (y.clone() * g.clone()).sum().backward();
                let gx = vec(x.grad(&grads).expect("dx"));
                let gw = vec(w.grad(&grads).expect("dw"));
                (vec(y), gx, gw)
            };
            let (y0, gx0, gw0) = grads_of(x.clone().matmul(w.clone()));
            let (y1, gx1, gw1) = grads_of(matmul(x.clone(), w.clone()));
            close(&y1, &y0, &format!("value {m}×{k}×{n}"));
            close(&gx1, &gx0, &format!("dx {m}×{k}×{n}"));
            close(&gw1, &gw0, &format!("dw {m}×{k}×{n}"));

            let (xp, wp) = (random([m, k], &plain), random([k, n], &plain));
            let (mine, burns) = (matmul(xp.clone(), wp.clone()), xp.matmul(wp));
            close(&vec(mine), &vec(burns), "without autodiff");
        }
        let x = random([6, 9], &ad);
        let w = random([8, 5], &ad);
        let (xt, ws) = (x.transpose(), w.slice([2..8, 0..5]));
        close(
            &vec(matmul(xt.clone(), ws.clone())),
            &vec(xt.matmul(ws)),
            "views",
        );
    }

    /// Every transposition of the operands, and an empty inner dimension (all zeros).
    #[test]
    fn product_reads_transposed_operands_by_strides() {
        let (m, k, n) = (3, 4, 2);
        let a: Vec<f32> = (0..m * k).map(|i| i as f32 - 5.0).collect(); // [m, k]
        let b: Vec<f32> = (0..k * n).map(|i| 0.5 * i as f32 + 1.0).collect(); // [k, n]
        let transpose = |x: &[f32], rows: usize, cols: usize| -> Vec<f32> {
            (0..cols * rows)
                .map(|i| x[(i % rows) * cols + i / rows])
                .collect()
        };
        let expected: Vec<f32> = (0..m * n)
            .map(|i| (0..k).map(|l| a[(i / n) * k + l] * b[l * n + i % n]).sum())
            .collect();
        let (at, bt) = (transpose(&a, m, k), transpose(&b, k, n));
        for (lhs, lr, rhs, rr) in [
            (&a, Read::Plain, &b, Read::Plain),
            (&at, Read::Transposed, &b, Read::Plain),
            (&a, Read::Plain, &bt, Read::Transposed),
            (&at, Read::Transposed, &bt, Read::Transposed),
        ] {
            assert_eq!(product([m, k, n], lhs, lr, rhs, rr), expected);
        }
        assert_eq!(
            product([2, 0, 3], &[], Read::Plain, &[], Read::Plain),
            vec![0.0; 6]
        );
    }

    /// A forward and backward on autodiff record the three products as they ran: the
    /// forward, `dx = dy · wᵀ` and `dw = xᵀ · dy`; without a gradient for `x`, two.
    #[test]
    fn records_the_products_of_forward_and_backward() {
        let ad = Device::flex().autodiff();
        let (m, k, n) = (7, 5, 3);
        let w = Tensor::<2>::ones([k, n], &ad).require_grad();
        let plain = |transposed: [bool; 2], dims| Product {
            dims,
            lhs_transposed: transposed[0],
            rhs_transposed: transposed[1],
            spread: false,
        };
        let forward = plain([false, false], [m, k, n]);
        let dx = plain([false, true], [m, n, k]);
        let dw = plain([true, false], [k, m, n]);
        for (x_grad, expected) in [(true, vec![forward, dx, dw]), (false, vec![forward, dw])] {
            let x = Tensor::<2>::ones([m, k], &ad);
            let x = if x_grad { x.require_grad() } else { x };
            let (_, products) = record_products(|| matmul(x, w.clone()).sum().backward());
            assert_eq!(products, expected, "x requires a gradient: {x_grad}");
        }
        // Nothing is recorded outside, and a nested recording leaves the outer one whole.
        let (_, outer) = record_products(|| {
            let _ = matmul(Tensor::ones([2, 2], &ad), Tensor::ones([2, 2], &ad));
            let (_, inner) = record_products(|| matmul(Tensor::ones([1, k], &ad), w.clone()));
            assert_eq!(inner.len(), 1);
        });
        assert_eq!(outer, vec![plain([false, false], [2, 2, 2])]);
        assert_eq!(forward.multiply_adds(), 105);
        let (lhs, rhs) = dw.operands();
        assert_eq!(dw.run(&lhs, &rhs), 0.5 * 0.25 * m as f32);
        // Into a reused buffer, split over the threads or not, the same values.
        let big = plain([false, false], [200, 200, 200]);
        let (lhs, rhs) = big.operands();
        let mut out = vec![7.0; 3];
        big.run_into(&lhs, &rhs, &mut out);
        let mut spread_out = Vec::new();
        Product {
            spread: true,
            ..big
        }
        .run_into(&lhs, &rhs, &mut spread_out);
        assert_eq!(out, vec![0.5 * 0.25 * 200.0; 200 * 200]);
        assert_eq!(spread_out, out);
    }
}
