//! `erf` in f32 as one branch-free rational function, so the GELU loops vectorise.
//!
//! libm's `erff` (what candle's CPU `erf` calls) is a scalar call with range branches: erf was
//! ~8 % of an SFT step's profile. This is the rational approximation on [-4, 4] that Eigen's
//! `generic_fast_erf_float` and XLA's CPU `erf` use: `erf(x) = x P(x^2) / Q(x^2)` with `x`
//! clamped to [-4, 4] (beyond it erf is +-1 in f32). Tested against f64 `erf` below.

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

#[cfg(test)]
mod tests {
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
