//! The activations of the kernel as types, so that each loop is compiled for one function.

/// An [`Activation`] as a type, so that each kernel loop is compiled for one function and
/// vectorises (a run-time choice inside the loop made ReLU pay for ELU's `exp`).
pub(super) trait Pointwise: Sync {
    fn apply(z: f32) -> f32;
    fn derivative(z: f32) -> f32;
}

pub(super) struct ReluFn;
pub(super) struct EluFn;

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
/// 2 ulp of the exact value; flushes to 0 below −87). `2ⁿ` is built from the bits of
/// `t = x log₂e + 1.5 · 2²³`, whose last mantissa bits hold `n`: a float → int `as` would
/// saturate, which compiles to scalar compares and moves in the middle of the vector loop.
#[inline(always)]
fn exp_non_positive(x: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5 · 2²³: adding and subtracting it rounds to an integer
    let x = x.clamp(-87.0, 0.0);
    let t = x * std::f32::consts::LOG2_E + ROUND;
    let n = t - ROUND;
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let e = p * r * r + r + 1.0;
    // For n in −126..=0, t lies in [2²³, 2²⁴), where floats are the integers one apart, so
    // t's bits are 1.5 · 2²³'s plus n; those end in nine zero bits, so the nine bits that
    // survive the shift are n + 127: the exponent field of 2ⁿ.
    e * f32::from_bits((t.to_bits() + 127) << 23)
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
