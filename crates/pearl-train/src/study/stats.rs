//! Success-rate statistics of the study: Wilson intervals and paired differences over the same
//! episodes.

use serde::{Deserialize, Serialize};

/// 95 % Wilson score interval of `s` successes in `n` trials ((0, 1) when n = 0).
pub fn wilson95(s: u64, n: u64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959_963_984_540_054_f64;
    let (n, p) = (n as f64, s as f64 / n as f64);
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// `a - b` over paired episodes (the same task and episode index under the same sim seed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairedDiff {
    pub pairs: usize,
    /// Mean of `a_i - b_i` (the difference of the success rates).
    pub diff: f64,
    /// Standard error of that mean, `sd(d) / sqrt(n)`.
    pub se: f64,
    /// Episodes `a` solved and `b` did not, and the reverse.
    pub a_only: usize,
    pub b_only: usize,
    /// Exact two-sided sign test on the discordant pairs (McNemar's exact test).
    pub sign_p: f64,
}

/// Mean of `d` and its standard error `sd(d) / sqrt(n)` (sample sd; 0 for one value).
pub fn mean_se(d: &[f64]) -> (f64, f64) {
    let n = d.len().max(1) as f64;
    let mean = d.iter().sum::<f64>() / n;
    let var = if d.len() > 1 {
        d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (mean, (var / n).sqrt())
}

pub fn paired(a: &[bool], b: &[bool]) -> Option<PairedDiff> {
    if a.len() != b.len() || a.is_empty() {
        return None;
    }
    let d: Vec<f64> = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| x as u8 as f64 - y as u8 as f64)
        .collect();
    let (diff, se) = mean_se(&d);
    let a_only = a.iter().zip(b).filter(|(&x, &y)| x && !y).count();
    let b_only = a.iter().zip(b).filter(|(&x, &y)| !x && y).count();
    Some(PairedDiff {
        pairs: a.len(),
        diff,
        se,
        a_only,
        b_only,
        sign_p: sign_test(a_only, b_only),
    })
}

/// Two-sided exact binomial test of `x` against `y` successes at p = 1/2.
pub fn sign_test(x: usize, y: usize) -> f64 {
    let n = x + y;
    if n == 0 {
        return 1.0;
    }
    let k = x.min(y);
    // P(X <= k) for X ~ Bin(n, 1/2), summed in log space so large n stays finite.
    let ln_choose = |n: usize, i: usize| -> f64 {
        (1..=i)
            .map(|j| ((n - i + j) as f64).ln() - (j as f64).ln())
            .sum()
    };
    let tail: f64 = (0..=k)
        .map(|i| (ln_choose(n, i) - n as f64 * std::f64::consts::LN_2).exp())
        .sum();
    (2.0 * tail).min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_the_drivers_figures() {
        // The Meta-World driver's 0 / 10 interval (python/pearl_sim, statsmodels' formula).
        let (lo, hi) = wilson95(0, 10);
        assert!(lo.abs() < 1e-12 && (hi - 0.277_532_799_862_889_2).abs() < 1e-12);
        let (lo, hi) = wilson95(19, 50);
        assert!(
            lo < 0.38 && hi > 0.38 && (0.25..0.27).contains(&lo),
            "{lo} {hi}"
        );
        assert_eq!(wilson95(0, 0), (0.0, 1.0));
    }

    #[test]
    fn paired_difference_and_sign_test() {
        let a = [true, true, false, true, false];
        let b = [false, true, false, false, true];
        let p = paired(&a, &b).unwrap();
        assert_eq!((p.pairs, p.a_only, p.b_only), (5, 2, 1));
        assert!((p.diff - 0.2).abs() < 1e-12);
        // d = [1, 0, 0, 1, -1]: sample sd sqrt(0.7), se sqrt(0.7 / 5).
        assert!((p.se - (0.7f64 / 5.0).sqrt()).abs() < 1e-12);
        assert!((sign_test(2, 1) - 1.0).abs() < 1e-12);
        assert!((sign_test(6, 0) - 2.0 / 64.0).abs() < 1e-12);
        assert!((sign_test(3, 0) - 0.25).abs() < 1e-12);
        assert!(paired(&a, &b[..4]).is_none());
    }
}
