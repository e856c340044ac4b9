//! Refinement schedule (App. A): the 1000-step squared-cosine schedule gives the initial plan
//! noise at t* = 50 and the write-back weights `w_k = sqrt(1 - abar_{t_k})`, t_k = [100,80,60,40].
//! It only sets the round embedding and the write-back magnitude; it does not drive the world
//! model's own DDIM scheduler (Sec. 3.3).

use candle_core::{Result, Tensor};
use pearl_world_model::schedule::squaredcos_cap_v2_alphas_cumprod;

use super::RefineConfig;

#[derive(Clone, Debug)]
pub struct RefineSchedule {
    abar: Vec<f64>,
    plan_noise_t: usize,
    timesteps: Vec<usize>,
}

impl RefineSchedule {
    pub fn new(cfg: &RefineConfig) -> anyhow::Result<Self> {
        let abar = squaredcos_cap_v2_alphas_cumprod(cfg.schedule_steps);
        for &t in cfg.timesteps.iter().chain([&cfg.plan_noise_t]) {
            if t >= abar.len() {
                anyhow::bail!(
                    "refinement timestep {t} is outside the {}-step schedule",
                    abar.len()
                );
            }
        }
        Ok(Self {
            abar,
            plan_noise_t: cfg.plan_noise_t,
            timesteps: cfg.timesteps.clone(),
        })
    }

    /// Largest K this schedule supports.
    pub fn max_rounds(&self) -> usize {
        self.timesteps.len()
    }

    /// `sqrt(1 - abar_{t*})` (~0.091 at t* = 50; the paper rounds to 0.089).
    pub fn plan_noise_std(&self) -> f64 {
        (1.0 - self.abar[self.plan_noise_t]).sqrt()
    }

    /// `sqrt(abar_{t*})`.
    pub fn plan_signal_scale(&self) -> f64 {
        self.abar[self.plan_noise_t].sqrt()
    }

    /// Write-back weight `w_k = sqrt(1 - abar_{t_k})` (App. A: ~[0.169, 0.138, 0.106, 0.072]).
    pub fn write_back(&self, k: usize) -> f64 {
        (1.0 - self.abar[self.timesteps[k]]).sqrt()
    }

    pub fn write_backs(&self) -> Vec<f64> {
        (0..self.timesteps.len())
            .map(|k| self.write_back(k))
            .collect()
    }

    pub fn timesteps(&self) -> &[usize] {
        &self.timesteps
    }

    /// Residual timestep `t_k`, the input of the sinusoidal round embedding `e_k`.
    pub fn timestep(&self, k: usize) -> usize {
        self.timesteps[k]
    }

    /// Initial plan (App. A, plan-noise equation):
    /// `z_0 = sqrt(abar_{t*}) z~_0 + sqrt(1 - abar_{t*}) eps`.
    pub fn init_plan(&self, z_tilde0: &Tensor, eps: &Tensor) -> Result<Tensor> {
        (z_tilde0 * self.plan_signal_scale())? + (eps * self.plan_noise_std())?
    }

    /// Scheduled residual write-back (Sec. 3.3): `z_{k+1} = z_k + w_k delta_k`.
    pub fn write_back_update(&self, z_k: &Tensor, delta_k: &Tensor, k: usize) -> Result<Tensor> {
        z_k + (delta_k * self.write_back(k))?
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_paper_schedule() -> anyhow::Result<()> {
        let s = RefineSchedule::new(&RefineConfig::paper())?;
        assert!(
            (s.plan_noise_std() - 0.089).abs() < 0.004,
            "{}",
            s.plan_noise_std()
        );
        for (w, p) in s.write_backs().iter().zip([0.169, 0.138, 0.106, 0.072]) {
            assert!((w - p).abs() < 0.004, "{w} vs {p}");
        }
        // Exact values of diffusers' squaredcos_cap_v2 (diffusers `betas_for_alpha_bar`, `squaredcos_cap_v2`).
        assert!((s.plan_noise_std() - 0.0910).abs() < 1e-3);
        assert!((s.write_back(3) - 0.0753).abs() < 1e-3);
        Ok(())
    }

    #[test]
    fn out_of_range_timestep_is_an_error() {
        let cfg = RefineConfig {
            timesteps: vec![1000],
            ..RefineConfig::paper()
        };
        assert!(RefineSchedule::new(&cfg).is_err());
    }
}
