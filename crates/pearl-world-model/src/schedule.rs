//! Diffusion noise schedules.
//!
//! `squaredcos_cap_v2` is diffusers' `betas_for_alpha_bar` with the cosine `alpha_bar`
//! (Nichol & Dhariwal): `alpha_bar(t) = cos((t + 0.008) / 1.008 * pi / 2)^2`,
//! `beta_i = min(1 - alpha_bar((i + 1) / N) / alpha_bar(i / N), 0.999)`.
//! UWM uses it with N = 100 train steps; PearlVLA's plan-noise and write-back schedule
//! (paper App. A) uses the same function with N = 1000.

/// Maximum beta of diffusers' `betas_for_alpha_bar`.
pub const MAX_BETA: f64 = 0.999;

fn alpha_bar(t: f64) -> f64 {
    let a = (t + 0.008) / 1.008 * std::f64::consts::PI / 2.0;
    a.cos().powi(2)
}

/// `betas` of the `squaredcos_cap_v2` schedule with `n` train steps (f64; diffusers stores f32).
pub fn squaredcos_cap_v2_betas(n: usize) -> Vec<f64> {
    (0..n)
        .map(|i| {
            let t1 = i as f64 / n as f64;
            let t2 = (i + 1) as f64 / n as f64;
            (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(MAX_BETA)
        })
        .collect()
}

/// `alphas_cumprod[t] = prod_{i <= t} (1 - beta_i)` of the `squaredcos_cap_v2` schedule.
///
/// Paper App. A: `sqrt(1 - alphas_cumprod[50])` on the 1000-step schedule is the plan-noise
/// scale, `sqrt(1 - alphas_cumprod[t_k])` for `t_k = [100, 80, 60, 40]` the write-back `w_k`.
pub fn squaredcos_cap_v2_alphas_cumprod(n: usize) -> Vec<f64> {
    let mut acc = 1.0;
    squaredcos_cap_v2_betas(n)
        .into_iter()
        .map(|b| {
            acc *= 1.0 - b;
            acc
        })
        .collect()
}

/// `sqrt(1 - alphas_cumprod[t])` (the noise standard deviation at step `t`), `None` if `t >= n`.
pub fn noise_std(alphas_cumprod: &[f64], t: usize) -> Option<f64> {
    alphas_cumprod.get(t).map(|a| (1.0 - a).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_refinement_schedule_numbers() {
        // Paper App. A: noise std ~0.089 at t = 50, ~[0.169, 0.138, 0.106, 0.072] at t = 100..40.
        let ac = squaredcos_cap_v2_alphas_cumprod(1000);
        let s = |t| noise_std(&ac, t).unwrap();
        assert!((s(50) - 0.0910).abs() < 5e-5, "{}", s(50));
        for (t, want) in [(100, 0.1686), (80, 0.1377), (60, 0.1066), (40, 0.0753)] {
            assert!((s(t) - want).abs() < 5e-5, "t={t}: {} vs {want}", s(t));
        }
        assert!(noise_std(&ac, 1000).is_none());
    }

    #[test]
    fn uwm_schedule_is_monotone_and_capped() {
        let b = squaredcos_cap_v2_betas(100);
        assert_eq!(b.len(), 100);
        assert!(b.windows(2).all(|w| w[0] <= w[1]));
        assert_eq!(b[99], MAX_BETA, "the last beta hits the 0.999 cap");
        let ac = squaredcos_cap_v2_alphas_cumprod(100);
        assert!(ac.windows(2).all(|w| w[0] > w[1]));
        assert!(ac[0] < 1.0 && ac[0] > 0.999);
        assert!(ac[99] < 1e-6);
    }
}
