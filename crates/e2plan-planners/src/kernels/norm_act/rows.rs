//! The kernel's loops over one row of channels, each compiled for the widest vector
//! instructions the CPU has (AVX-512, AVX2) and chosen at run time (`multiversion`): the
//! workspace builds for baseline x86-64, whose SSE is a quarter of AVX-512's width, and these
//! loops are most of the per-edge work of a training step.
//!
//! Every loop is element-wise across the channels (the f64 sums too: one accumulator per
//! channel), and Rust never fuses a product and a sum into one instruction, so each version
//! gives the same bits as the others.

use multiversion::multiversion;

use super::pointwise::Pointwise;

/// `out = a + b`.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl",
    "x86_64+avx2+avx+fma"
))]
pub(super) fn add(out: &mut [f32], a: &[f32], b: &[f32]) {
    out.iter_mut()
        .zip(a.iter().zip(b))
        .for_each(|(o, (a, b))| *o = a + b);
}

/// `out += x`.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl",
    "x86_64+avx2+avx+fma"
))]
pub(super) fn add_to(out: &mut [f32], x: &[f32]) {
    out.iter_mut().zip(x).for_each(|(o, x)| *o += x);
}

/// `acc += x`, in f64.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl",
    "x86_64+avx2+avx+fma"
))]
pub(super) fn sum_to(acc: &mut [f64], x: &[f32]) {
    acc.iter_mut().zip(x).for_each(|(a, &x)| *a += x as f64);
}

/// `acc += (x − mean)²`, the square in f32, the sum in f64.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl",
    "x86_64+avx2+avx+fma"
))]
pub(super) fn sum_squares_to(acc: &mut [f64], x: &[f32], mean: &[f32]) {
    acc.iter_mut()
        .zip(x.iter().zip(mean))
        .for_each(|(a, (&x, &m))| *a += ((x - m) * (x - m)) as f64);
}

/// `x = act(x · scale + shift)`.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl",
    "x86_64+avx2+avx+fma"
))]
pub(super) fn activate<A: Pointwise>(x: &mut [f32], scale: &[f32], shift: &[f32]) {
    x.iter_mut()
        .zip(scale.iter().zip(shift))
        .for_each(|(x, (&s, &t))| *x = A::apply(*x * s + t));
}

/// `out += act(x · scale + shift)`.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl",
    "x86_64+avx2+avx+fma"
))]
pub(super) fn add_activated<A: Pointwise>(
    out: &mut [f32],
    x: &[f32],
    scale: &[f32],
    shift: &[f32],
) {
    out.iter_mut()
        .zip(x.iter().zip(scale.iter().zip(shift)))
        .for_each(|(o, (&x, (&s, &t)))| *o += A::apply(x * s + t));
}

/// How a fused loop puts its value into the output.
pub(super) trait Store {
    fn store(out: &mut f32, x: f32);
}

/// `out = x`.
pub(super) struct Set;

/// `out += x`.
pub(super) struct Sum;

impl Store for Set {
    #[inline(always)]
    fn store(out: &mut f32, x: f32) {
        *out = x;
    }
}

impl Store for Sum {
    #[inline(always)]
    fn store(out: &mut f32, x: f32) {
        *out += x;
    }
}

/// `out = act((a + b) · scale + shift)` with [`Set`] — [`add`] then [`activate`] in one pass —
/// or `out += …` with [`Sum`] — [`add`] into a row then [`add_activated`] — the row never
/// stored: the same operations in the same order, so the same bits.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl",
    "x86_64+avx2+avx+fma"
))]
pub(super) fn add_activate<A: Pointwise, S: Store>(
    out: &mut [f32],
    a: &[f32],
    b: &[f32],
    scale: &[f32],
    shift: &[f32],
) {
    let c = out.len();
    let (a, b, scale, shift) = (&a[..c], &b[..c], &scale[..c], &shift[..c]);
    for i in 0..c {
        S::store(&mut out[i], A::apply((a[i] + b[i]) * scale[i] + shift[i]));
    }
}

/// The normalisation's per-channel constants of the backward.
#[derive(Clone, Copy)]
pub(super) struct Constants<'a> {
    pub(super) mean: &'a [f32],
    pub(super) inv_std: &'a [f32],
    pub(super) scale: &'a [f32],
    pub(super) shift: &'a [f32],
}

/// From the input `x` (in `dz` on entry) and the upstream gradient `g`: `x̂ = (x − mean) / σ`
/// into `xhat` and `dz = g · act'(x · scale + shift)` into `dz`.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl",
    "x86_64+avx2+avx+fma"
))]
pub(super) fn local_gradient<A: Pointwise>(
    dz: &mut [f32],
    xhat: &mut [f32],
    g: &[f32],
    k: Constants<'_>,
) {
    let c = dz.len();
    let (xhat, g) = (&mut xhat[..c], &g[..c]);
    let (mean, inv_std, scale, shift) =
        (&k.mean[..c], &k.inv_std[..c], &k.scale[..c], &k.shift[..c]);
    for i in 0..c {
        let x = dz[i];
        xhat[i] = (x - mean[i]) * inv_std[i];
        dz[i] = g[i] * A::derivative(x * scale[i] + shift[i]);
    }
}

/// [`local_gradient`], and the output `h = act(x · scale + shift)` into `h` (the same
/// operations as the forward's, so its bits).
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl",
    "x86_64+avx2+avx+fma"
))]
pub(super) fn local_gradient_output<A: Pointwise>(
    dz: &mut [f32],
    xhat: &mut [f32],
    h: &mut [f32],
    g: &[f32],
    k: Constants<'_>,
) {
    let c = dz.len();
    let (xhat, h, g) = (&mut xhat[..c], &mut h[..c], &g[..c]);
    let (mean, inv_std, scale, shift) =
        (&k.mean[..c], &k.inv_std[..c], &k.scale[..c], &k.shift[..c]);
    for i in 0..c {
        let x = dz[i];
        let z = x * scale[i] + shift[i];
        xhat[i] = (x - mean[i]) * inv_std[i];
        h[i] = A::apply(z);
        dz[i] = g[i] * A::derivative(z);
    }
}

/// `s1 += dz`, `s2 += dz · x̂`, the products in f32, the sums in f64.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl",
    "x86_64+avx2+avx+fma"
))]
pub(super) fn sum_moments_to(s1: &mut [f64], s2: &mut [f64], dz: &[f32], xhat: &[f32]) {
    let c = dz.len();
    let (s1, s2, xhat) = (&mut s1[..c], &mut s2[..c], &xhat[..c]);
    for i in 0..c {
        s1[i] += dz[i] as f64;
        s2[i] += (dz[i] * xhat[i]) as f64;
    }
}

/// `dz = scale · (dz − mean_dz − x̂ · mean_dzx)`: the input's gradient.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512cd+avx512dq+avx512vl",
    "x86_64+avx2+avx+fma"
))]
pub(super) fn input_gradient(
    dz: &mut [f32],
    xhat: &[f32],
    scale: &[f32],
    mean_dz: &[f32],
    mean_dzx: &[f32],
) {
    let c = dz.len();
    let (xhat, scale, mean_dz, mean_dzx) = (&xhat[..c], &scale[..c], &mean_dz[..c], &mean_dzx[..c]);
    for i in 0..c {
        dz[i] = scale[i] * (dz[i] - mean_dz[i] - xhat[i] * mean_dzx[i]);
    }
}

#[cfg(test)]
mod tests {
    use super::super::pointwise::EluFn;
    use super::*;

    /// Each dispatched loop equals the same loop written out on scalars, to the bit (the
    /// version the CPU picks must not change a training run's numbers).
    #[test]
    fn the_vector_loops_equal_their_scalar_definitions_to_the_bit() {
        let c = 37; // not a multiple of any vector width: the tails run too
        let wave = |s: f32| {
            (0..c)
                .map(|i| ((i as f32) * s).sin() * 3.0)
                .collect::<Vec<f32>>()
        };
        let (x, y, g) = (wave(0.7), wave(1.3), wave(0.4));
        let (mean, inv_std) = (
            wave(0.2),
            wave(0.9).iter().map(|v| v.abs() + 0.5).collect::<Vec<_>>(),
        );
        let (scale, shift) = (wave(1.1), wave(0.3));
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let bits64 = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();

        let mut out = vec![0f32; c];
        add(&mut out, &x, &y);
        let want: Vec<f32> = (0..c).map(|i| x[i] + y[i]).collect();
        assert_eq!(bits(&out), bits(&want));

        add_to(&mut out, &g);
        let want: Vec<f32> = (0..c).map(|i| want[i] + g[i]).collect();
        assert_eq!(bits(&out), bits(&want));

        let mut acc = vec![0.5f64; c];
        sum_to(&mut acc, &x);
        sum_squares_to(&mut acc, &y, &mean);
        let want: Vec<f64> = (0..c)
            .map(|i| 0.5 + x[i] as f64 + ((y[i] - mean[i]) * (y[i] - mean[i])) as f64)
            .collect();
        assert_eq!(bits64(&acc), bits64(&want));

        let mut a = x.clone();
        activate::<EluFn>(&mut a, &scale, &shift);
        let want: Vec<f32> = (0..c)
            .map(|i| EluFn::apply(x[i] * scale[i] + shift[i]))
            .collect();
        assert_eq!(bits(&a), bits(&want));
        let mut o = y.clone();
        add_activated::<EluFn>(&mut o, &x, &scale, &shift);
        let want: Vec<f32> = (0..c).map(|i| y[i] + want[i]).collect();
        assert_eq!(bits(&o), bits(&want));

        // The fused loops against the two passes they replace.
        let (mut two, mut one) = (vec![0f32; c], vec![0f32; c]);
        add(&mut two, &x, &y);
        activate::<EluFn>(&mut two, &scale, &shift);
        add_activate::<EluFn, Set>(&mut one, &x, &y, &scale, &shift);
        assert_eq!(bits(&one), bits(&two));
        let (mut two, mut one, mut row) = (g.clone(), g.clone(), vec![0f32; c]);
        add(&mut row, &x, &y);
        add_activated::<EluFn>(&mut two, &row, &scale, &shift);
        add_activate::<EluFn, Sum>(&mut one, &x, &y, &scale, &shift);
        assert_eq!(bits(&one), bits(&two));

        let k = Constants {
            mean: &mean,
            inv_std: &inv_std,
            scale: &scale,
            shift: &shift,
        };
        let (mut dz, mut xhat) = (x.clone(), vec![0f32; c]);
        local_gradient::<EluFn>(&mut dz, &mut xhat, &g, k);
        let want_xhat: Vec<f32> = (0..c).map(|i| (x[i] - mean[i]) * inv_std[i]).collect();
        let want_dz: Vec<f32> = (0..c)
            .map(|i| g[i] * EluFn::derivative(x[i] * scale[i] + shift[i]))
            .collect();
        assert_eq!(bits(&xhat), bits(&want_xhat));
        assert_eq!(bits(&dz), bits(&want_dz));
        let (mut dz_too, mut xhat_too, mut h) = (x.clone(), vec![0f32; c], vec![0f32; c]);
        local_gradient_output::<EluFn>(&mut dz_too, &mut xhat_too, &mut h, &g, k);
        assert_eq!(bits(&xhat_too), bits(&want_xhat));
        assert_eq!(bits(&dz_too), bits(&want_dz));
        let mut activated = x.clone();
        activate::<EluFn>(&mut activated, &scale, &shift);
        assert_eq!(
            bits(&h),
            bits(&activated),
            "the output as the forward forms it"
        );

        let (mut s1, mut s2) = (vec![0.25f64; c], vec![-0.25f64; c]);
        sum_moments_to(&mut s1, &mut s2, &dz, &xhat);
        let want1: Vec<f64> = (0..c).map(|i| 0.25 + dz[i] as f64).collect();
        let want2: Vec<f64> = (0..c).map(|i| -0.25 + (dz[i] * xhat[i]) as f64).collect();
        assert_eq!(bits64(&s1), bits64(&want1));
        assert_eq!(bits64(&s2), bits64(&want2));

        let mut d = dz.clone();
        input_gradient(&mut d, &xhat, &scale, &g, &y);
        let want: Vec<f32> = (0..c)
            .map(|i| scale[i] * (dz[i] - g[i] - xhat[i] * y[i]))
            .collect();
        assert_eq!(bits(&d), bits(&want));
    }
}
