//! Inner MDP and policy (paper App. B.1): `pi(a_k | x_k) = N(mu(x_k), sigma_k^2 I)` with
//! `sigma_k = sigma_norm c_k / (w_k + eps_w)` and `c_k = EMA[RMS(u^SFT_k)] + eps_c`,
//! `u^SFT_k = w_k mu_SFT(x_k)`.

use candle_core::{DType, Tensor};
use serde::{Deserialize, Serialize};

use crate::config::RlConfig;

/// Paper App. B.1: round-normalised exploration scale
/// `sigma_k = sigma_norm * c_k / (w_k + eps_w)`, so the realised write-back noise
/// `RMS(w_k sigma_k eps) / c_k` is about `sigma_norm` in every round.
pub fn sigma_k(sigma_norm: f64, c_k: f64, w_k: f64, eps_w: f64) -> f64 {
    sigma_norm * c_k / (w_k + eps_w)
}

/// `sigma_k` for every round from the stored `c_k` and the frozen write-back schedule `w_k`.
pub fn sigmas(cfg: &RlConfig, c: &[f32], w: &[f32]) -> anyhow::Result<Vec<f64>> {
    if c.len() != w.len() {
        anyhow::bail!(
            "sigmas: {} write-back scales c_k but {} weights w_k",
            c.len(),
            w.len()
        );
    }
    c.iter()
        .zip(w)
        .enumerate()
        .map(|(k, (&c, &w))| {
            let s = sigma_k(cfg.sigma_norm, c as f64, w as f64, cfg.eps_w);
            if !(s.is_finite() && s > 0.0) {
                anyhow::bail!(
                    "sigma_{k} = {s} is not a positive number (c_{k} = {c}, w_{k} = {w})"
                );
            }
            Ok(s)
        })
        .collect()
}

/// Root-mean-square of all entries of `x` (no gradient: a statistic).
pub fn rms(x: &Tensor) -> anyhow::Result<f64> {
    if x.elem_count() == 0 {
        anyhow::bail!("RMS of an empty tensor");
    }
    Ok(x.to_dtype(DType::F64)?
        .sqr()?
        .mean_all()?
        .to_scalar::<f64>()?
        .sqrt())
}

/// Estimator of the per-round SFT write-back scale `c_k = EMA[RMS(w_k mu_SFT(x_k))] + eps_c`,
/// run once on frozen SFT rollouts before RL and stored with the run (serde).
///
/// Each `update(k, delta_k, w_k)` takes one batch of SFT residuals `delta_k = mu_SFT(x_k)` of
/// round `k` (any shape, e.g. `(B, 8, D)`) and feeds `RMS(w_k delta_k)` into a bias-corrected
/// EMA (Adam-style: `m <- d m + (1 - d) x`, estimate `m / (1 - d^n)`). With decay `d = 0.99`
/// the estimate is the plain mean over the first few dozen batches and a ~100-batch moving
/// window after that.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WriteBackScale {
    pub decay: f64,
    pub eps_c: f64,
    /// Raw (uncorrected) EMA per round.
    pub ema: Vec<f64>,
    /// Batches seen per round.
    pub count: Vec<u64>,
}

impl WriteBackScale {
    pub fn new(rounds: usize, decay: f64, eps_c: f64) -> anyhow::Result<Self> {
        if rounds == 0 {
            anyhow::bail!("WriteBackScale needs at least one round");
        }
        if !(0.0..1.0).contains(&decay) {
            anyhow::bail!("WriteBackScale decay must be in [0, 1), got {decay}");
        }
        Ok(Self {
            decay,
            eps_c,
            ema: vec![0.0; rounds],
            count: vec![0; rounds],
        })
    }

    /// With the decay and `eps_c` of `cfg`.
    pub fn from_config(rounds: usize, cfg: &RlConfig) -> anyhow::Result<Self> {
        Self::new(rounds, cfg.c_ema_decay, cfg.eps_c)
    }

    /// Feed one batch of SFT residuals of round `k` (write-back `u = w_k delta_k`).
    pub fn update(&mut self, k: usize, delta_k: &Tensor, w_k: f64) -> anyhow::Result<()> {
        let rounds = self.ema.len();
        if k >= rounds {
            anyhow::bail!("WriteBackScale::update: round {k} out of range (K = {rounds})");
        }
        let x = w_k.abs() * rms(delta_k)?;
        if !x.is_finite() {
            anyhow::bail!("WriteBackScale::update: non-finite RMS in round {k}");
        }
        self.ema[k] = self.decay * self.ema[k] + (1.0 - self.decay) * x;
        self.count[k] += 1;
        Ok(())
    }

    /// Current estimate of `c_k` (error if round `k` has seen no batch).
    pub fn c(&self, k: usize) -> anyhow::Result<f64> {
        let n = *self
            .count
            .get(k)
            .ok_or_else(|| anyhow::anyhow!("WriteBackScale: round {k} out of range"))?;
        if n == 0 {
            anyhow::bail!("WriteBackScale: round {k} has no SFT batches yet");
        }
        let corr = 1.0 - self.decay.powi(n.min(i32::MAX as u64) as i32);
        Ok(self.ema[k] / corr + self.eps_c)
    }

    /// `c_k` for every round (error naming the first round without data).
    pub fn finish(&self) -> anyhow::Result<Vec<f32>> {
        (0..self.ema.len())
            .map(|k| self.c(k).map(|c| c as f32))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn sigma_matches_hand_value_and_normalises_write_back_noise() -> anyhow::Result<()> {
        // 0.06 * 0.5 / (0.1 + 0) = 0.3
        assert!((sigma_k(0.06, 0.5, 0.1, 0.0) - 0.3).abs() < 1e-12);
        // Realised write-back noise w_k sigma_k eps has RMS ~ sigma_norm * c_k in every round.
        let w = [0.169f32, 0.138, 0.106, 0.072];
        let c = [0.02f32, 0.015, 0.01, 0.005];
        let s = sigmas(&RlConfig::paper(), &c, &w)?;
        for k in 0..4 {
            let noise = w[k] as f64 * s[k] / c[k] as f64;
            assert!((noise - 0.06).abs() < 1e-5, "round {k}: {noise}");
        }
        assert!(sigmas(&RlConfig::paper(), &c[..3], &w).is_err());
        Ok(())
    }

    #[test]
    fn write_back_scale_is_mean_rms_and_serialises() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let mut s = WriteBackScale::new(2, 0.99, 1e-6)?;
        assert!(s.finish().is_err(), "no data yet");
        // Round 0: residual all 2.0 (RMS 2) then all 4.0 (RMS 4); w = 0.5 -> u RMS 1 then 2.
        s.update(0, &Tensor::full(2f32, (2, 8, 4), &dev)?, 0.5)?;
        s.update(0, &Tensor::full(4f32, (2, 8, 4), &dev)?, 0.5)?;
        // Round 1: entries +-3 -> RMS 3, w = 0.1 -> 0.3.
        let v: Vec<f32> = (0..64)
            .map(|i| if i % 2 == 0 { 3.0 } else { -3.0 })
            .collect();
        s.update(1, &Tensor::from_vec(v, (2, 8, 4), &dev)?, 0.1)?;
        let c = s.finish()?;
        // Bias-corrected EMA of [1, 2] with d = 0.99: (0.99*0.01*1 + 0.01*2) / (1 - 0.99^2).
        let want0 = (0.99 * 0.01 + 0.01 * 2.0) / (1.0 - 0.99f64 * 0.99) + 1e-6;
        assert!((c[0] as f64 - want0).abs() < 1e-6, "{c:?} vs {want0}");
        assert!((c[0] - 1.5025).abs() < 1e-3, "close to the plain mean 1.5");
        assert!((c[1] - 0.3).abs() < 1e-5);
        assert!(s
            .update(2, &Tensor::ones(3, DType::F32, &dev)?, 1.0)
            .is_err());
        let json = serde_json::to_string(&s)?;
        assert_eq!(serde_json::from_str::<WriteBackScale>(&json)?, s);
        Ok(())
    }
}
