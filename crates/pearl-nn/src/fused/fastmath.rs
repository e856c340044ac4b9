//! `erf`, `exp` and `tanh` in f32 as branch-free polynomials, so the GELU, SiLU and softmax
//! loops vectorise.
//!
//! libm's `erff` (what candle's CPU `erf` calls) and glibc's `expf` are scalar calls with range
//! branches: together ~15 % of an SFT step's profile. Both functions here are plain arithmetic
//! on each element (selects, no calls), tested against f64 below.
//!
//! - `erf`: the rational approximation on [-4, 4] that Eigen's `generic_fast_erf_float` and
//!   XLA's CPU `erf` use: `erf(x) = x P(x^2) / Q(x^2)` with `x` clamped to [-4, 4] (beyond it
//!   erf is +-1 in f32).
//! - `exp`: Cephes' `expf`: `exp(x) = 2^n exp(r)`, `n = floor(x log2 e + 1/2)`, `r = x - n ln 2`
//!   (ln 2 split in two for exactness), `exp(r)` by a degree-7 polynomial, `2^n` by writing the
//!   exponent bits.
//! - `tanh`: the rational approximation Eigen's `generic_fast_tanh_float` uses (odd degree-13
//!   numerator over an even degree-6 denominator, `x` clamped to +-7.9053, `x` itself below
//!   4e-4). glibc's `tanhf` (what `f32::tanh` calls) goes through `expm1f`: 8 % of a batch-8
//!   query's profile in the tanh GELU.

const ALPHA: [f32; 7] = [
    -2.726_142_3e-10,
    2.770_681_4e-8,
    -2.101_024e-6,
    -5.692_506_4e-5,
    -7.349_906_3e-4,
    -2.954_6e-3,
    -1.609_603_3e-2,
];
const BETA: [f32; 5] = [
    -1.456_607_2e-5,
    -2.133_740_6e-4,
    -1.682_827e-3,
    -7.373_329e-3,
    -1.426_474e-2,
];

/// Fast f32 `erf` (absolute error below 1e-6 on the whole line; see the test).
#[inline(always)]
pub(crate) fn erf_f32(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let p = ALPHA[1..].iter().fold(ALPHA[0], |p, &a| p * x2 + a);
    let q = BETA[1..].iter().fold(BETA[0], |q, &b| q * x2 + b);
    x * p / q
}

/// Cephes' `expf` polynomial coefficients (highest degree first).
const EXP_P: [f32; 6] = [
    1.987_569_1e-4,
    1.398_2e-3,
    8.333_452e-3,
    4.166_579_6e-2,
    1.666_666_5e-1,
    0.5, // Cephes: 5.0000001201e-1, which is 0.5 in f32
];
const LN2_HI: f32 = 355.0 / 512.0; // 0.693359375, exact in f32
const LN2_LO: f32 = -2.121_944_4e-4;
/// Below this `exp` underflows to the subnormals: 0 is returned (an absolute error < 1.2e-38).
const EXP_LO: f32 = -87.33;
/// Above this `exp` overflows f32: +inf.
const EXP_HI: f32 = 88.72;

/// Fast f32 `exp` (relative error below 3e-7 on [-87, 88]; see the test).
#[inline(always)]
pub(crate) fn exp_f32(x: f32) -> f32 {
    let xc = x.clamp(EXP_LO, 88.3);
    let v = xc * std::f32::consts::LOG2_E + 0.5;
    // floor by truncation and a correction (SSE2 has a truncating conversion, not a floor).
    let t = v as i32;
    let n = t - (v < t as f32) as i32;
    let nf = n as f32;
    let r = xc - nf * LN2_HI - nf * LN2_LO;
    let p = EXP_P[1..].iter().fold(EXP_P[0], |p, &c| p * r + c);
    let e = p * r * r + r + 1.0;
    let y = e * f32::from_bits(((n + 127) as u32) << 23);
    if x < EXP_LO {
        0.0
    } else if x > EXP_HI {
        f32::INFINITY
    } else {
        y
    }
}

/// Eigen's `generic_fast_tanh_float` numerator (odd powers 1..13) and denominator (even
/// powers 0..6) coefficients, lowest degree first.
const TANH_ALPHA: [f32; 7] = [
    4.893_524_6e-3,
    6.372_619_3e-4,
    1.485_722_4e-5,
    5.122_297e-8,
    -8.604_672e-11,
    2.000_188e-13,
    -2.760_768_5e-16,
];
const TANH_BETA: [f32; 4] = [4.893_525e-3, 2.268_434_7e-3, 1.185_347_1e-4, 1.198_258_4e-6];
/// Beyond this `tanh` is +-1 to within the approximation's error.
const TANH_CLAMP: f32 = 7.905_311;
/// Below this `tanh(x) = x` in f32.
const TANH_TINY: f32 = 4e-4;

/// Fast f32 `tanh` (relative error below 5e-7; see the test).
#[inline(always)]
pub(crate) fn tanh_f32(x: f32) -> f32 {
    let xc = x.clamp(-TANH_CLAMP, TANH_CLAMP);
    let x2 = xc * xc;
    let p = TANH_ALPHA[..6]
        .iter()
        .rev()
        .fold(TANH_ALPHA[6], |p, &a| p * x2 + a);
    let q = TANH_BETA[..3]
        .iter()
        .rev()
        .fold(TANH_BETA[3], |q, &b| q * x2 + b);
    if x.abs() < TANH_TINY {
        x
    } else {
        xc * p / q
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn tanh_matches_f64() {
        let mut worst = 0f64;
        for i in -120_000..=120_000 {
            let x = (i as f64 * 1e-4) as f32;
            let want = (x as f64).tanh();
            let got = super::tanh_f32(x) as f64;
            worst = worst.max((got - want).abs() / want.abs().max(1e-30));
        }
        assert!(worst < 5e-7, "max relative error {worst}");
        assert_eq!(super::tanh_f32(0.0), 0.0);
        assert_eq!(super::tanh_f32(1e-5), 1e-5);
        assert_eq!(super::tanh_f32(-3.0), -super::tanh_f32(3.0));
        assert!((super::tanh_f32(1e4) - 1.0).abs() < 5e-7);
        assert!((super::tanh_f32(f32::NEG_INFINITY) + 1.0).abs() < 5e-7);
        assert!(super::tanh_f32(f32::NAN).is_nan());
    }

    #[test]
    fn exp_matches_f64() {
        let mut worst = 0f64;
        for i in -87_000..=88_000 {
            let x = i as f64 * 1e-3;
            let want = x.exp();
            let got = super::exp_f32(x as f32) as f64;
            // Relative to the exact exp of the f32 input (the input's own rounding excluded).
            let want_f32_input = (x as f32 as f64).exp();
            worst = worst.max((got - want_f32_input).abs() / want_f32_input);
            assert!(want > 0.0);
        }
        assert!(worst < 3e-7, "max relative error {worst}");
        assert_eq!(super::exp_f32(0.0), 1.0);
        assert_eq!(super::exp_f32(f32::NEG_INFINITY), 0.0);
        assert_eq!(super::exp_f32(-100.0), 0.0);
        assert_eq!(super::exp_f32(100.0), f32::INFINITY);
        assert!(super::exp_f32(f32::NAN).is_nan());
    }

    #[test]
    fn matches_f64_erf() {
        let mut worst = 0f64;
        for i in -60_000..=60_000 {
            let x = i as f64 * 1e-4;
            let want = candle_core::cpu::erf::erf_f64(x);
            let got = super::erf_f32(x as f32) as f64;
            worst = worst.max((got - want).abs());
        }
        assert!(worst < 1e-6, "max abs error {worst}");
        assert_eq!(super::erf_f32(0.0), 0.0);
        // Saturates (within 2 ulp of 1 in f32) and stays odd.
        assert!((super::erf_f32(10.0) - 1.0).abs() < 2e-7);
        assert_eq!(super::erf_f32(-10.0), -super::erf_f32(10.0));
        assert!(super::erf_f32(f32::NAN).is_nan());
    }
}
