//! DDIM sampler matching diffusers' `DDIMScheduler` as UWM configures it.
//!
//! UWM builds `DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2",
//! clip_sample=True)` and keeps every other diffusers default: `set_alpha_to_one=True`,
//! `steps_offset=0`, `prediction_type="epsilon"`, `clip_sample_range=1.0`,
//! `timestep_spacing="leading"`, `eta=0` in `step`. With 10 inference steps the "leading"
//! spacing gives `step_ratio = 100 // 10 = 10` and timesteps `[90, 80, ..., 0]`.
//!
//! One step (eta = 0, epsilon prediction), with `t_prev = t - step_ratio`:
//! ```text
//! a_t    = alphas_cumprod[t]
//! a_prev = alphas_cumprod[t_prev] if t_prev >= 0 else 1  (set_alpha_to_one)
//! x0     = clip((x_t - sqrt(1 - a_t) * eps) / sqrt(a_t), -1, 1)
//! x_prev = sqrt(a_prev) * x0 + sqrt(1 - a_prev) * eps
//! ```
//! (diffusers keeps the model's `eps` in the direction term; it only re-derives it from the
//! clipped `x0` when `use_clipped_model_output=True`, which UWM does not set.)
//!
//! Every step is made of tensor ops that record a backward pass (`affine`, `clamp` =
//! maximum/minimum, `broadcast_mul`), so gradients flow through all steps of a rollout.

use candle_core::{Device, Result, Tensor};
use serde::{Deserialize, Serialize};

use crate::schedule::squaredcos_cap_v2_alphas_cumprod;

/// What the denoiser predicts (diffusers' `prediction_type`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PredictionType {
    /// The added noise `eps` (UWM, diffusers' default).
    #[default]
    Epsilon,
    /// The clean sample `x0`.
    Sample,
    /// `v = sqrt(a_t) eps - sqrt(1 - a_t) x0` (Salimans & Ho 2022).
    VPrediction,
}

/// Scheduler settings (UWM: 100 / 10 / clip 1.0 / set_alpha_to_one / offset 0 / epsilon).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DdimConfig {
    pub num_train_steps: usize,
    pub num_inference_steps: usize,
    /// `Some(r)`: clip the predicted `x0` to `[-r, r]` (`clip_sample=True`, `clip_sample_range=r`).
    pub clip_sample: Option<f64>,
    pub set_alpha_to_one: bool,
    pub steps_offset: usize,
    /// Missing in configs written before the field existed: epsilon, as UWM.
    #[serde(default)]
    pub prediction_type: PredictionType,
}

impl DdimConfig {
    /// UWM's scheduler.
    pub fn uwm() -> Self {
        Self {
            num_train_steps: 100,
            num_inference_steps: 10,
            clip_sample: Some(1.0),
            set_alpha_to_one: true,
            steps_offset: 0,
            prediction_type: PredictionType::Epsilon,
        }
    }
}

impl Default for DdimConfig {
    fn default() -> Self {
        Self::uwm()
    }
}

/// DDIM scheduler over the `squaredcos_cap_v2` schedule.
#[derive(Clone, Debug)]
pub struct Ddim {
    cfg: DdimConfig,
    alphas_cumprod: Vec<f64>,
    timesteps: Vec<usize>,
}

impl Ddim {
    pub fn new(cfg: DdimConfig) -> anyhow::Result<Self> {
        if cfg.num_inference_steps == 0 || cfg.num_inference_steps > cfg.num_train_steps {
            anyhow::bail!(
                "DDIM: num_inference_steps {} must be in 1..={}",
                cfg.num_inference_steps,
                cfg.num_train_steps
            );
        }
        let alphas_cumprod = squaredcos_cap_v2_alphas_cumprod(cfg.num_train_steps);
        // timestep_spacing = "leading"
        let ratio = cfg.num_train_steps / cfg.num_inference_steps;
        let timesteps: Vec<usize> = (0..cfg.num_inference_steps)
            .rev()
            .map(|i| i * ratio + cfg.steps_offset)
            .collect();
        if let Some(&t) = timesteps.first() {
            if t >= cfg.num_train_steps {
                anyhow::bail!(
                    "DDIM: steps_offset {} pushes timestep {t} out of range",
                    cfg.steps_offset
                );
            }
        }
        Ok(Self {
            cfg,
            alphas_cumprod,
            timesteps,
        })
    }

    pub fn uwm() -> Self {
        // The UWM settings are valid by construction.
        Self::new(DdimConfig::uwm()).unwrap_or_else(|_| unreachable!())
    }

    pub fn config(&self) -> &DdimConfig {
        &self.cfg
    }

    pub fn alphas_cumprod(&self) -> &[f64] {
        &self.alphas_cumprod
    }

    /// Inference timesteps, first to last (UWM: 90, 80, ..., 0).
    pub fn timesteps(&self) -> &[usize] {
        &self.timesteps
    }

    pub fn step_ratio(&self) -> usize {
        self.cfg.num_train_steps / self.cfg.num_inference_steps
    }

    fn alpha_prev(&self, t: usize) -> f64 {
        let r = self.step_ratio();
        if t >= r {
            self.alphas_cumprod[t - r]
        } else if self.cfg.set_alpha_to_one {
            1.0
        } else {
            self.alphas_cumprod[0]
        }
    }

    /// The scalar coefficients of one step at `t`: `(a_t, a_prev)`.
    pub fn step_alphas(&self, t: usize) -> Result<(f64, f64)> {
        let a_t = *self
            .alphas_cumprod
            .get(t)
            .ok_or_else(|| candle_core::Error::Msg(format!("DDIM timestep {t} out of range")))?;
        Ok((a_t, self.alpha_prev(t)))
    }

    /// One DDIM step (eta = 0) from `sample` at timestep `t` given the model output (noise,
    /// clean sample or v, per `prediction_type`; diffusers `DDIMScheduler.step`: `eps` is
    /// derived before `x0` is clipped).
    pub fn step(&self, model_output: &Tensor, t: usize, sample: &Tensor) -> Result<Tensor> {
        let (a_t, a_prev) = self.step_alphas(t)?;
        let (sa, sb) = (a_t.sqrt(), (1.0 - a_t).sqrt());
        let (x0, eps) = match self.cfg.prediction_type {
            PredictionType::Epsilon => (
                ((sample - (model_output * sb)?)? * (1.0 / sa))?,
                model_output.clone(),
            ),
            PredictionType::Sample => (
                model_output.clone(),
                ((sample - (model_output * sa)?)? * (1.0 / sb))?,
            ),
            PredictionType::VPrediction => (
                ((sample * sa)? - (model_output * sb)?)?,
                ((model_output * sa)? + (sample * sb)?)?,
            ),
        };
        let x0 = match self.cfg.clip_sample {
            Some(r) => x0.clamp(-r, r)?,
            None => x0,
        };
        (x0 * a_prev.sqrt())? + (eps * (1.0 - a_prev).sqrt())?
    }

    /// The training target of a denoiser that saw `add_noise(x0, noise, t)`, per
    /// `prediction_type`: `noise`, `x0`, or `sqrt(a_t) noise - sqrt(1 - a_t) x0`.
    pub fn training_target(&self, x0: &Tensor, noise: &Tensor, t: &[usize]) -> Result<Tensor> {
        match self.cfg.prediction_type {
            PredictionType::Epsilon => Ok(noise.clone()),
            PredictionType::Sample => Ok(x0.clone()),
            PredictionType::VPrediction => {
                let (sa, sb) = self.noise_coefficients(t, x0.rank(), x0.dtype(), x0.device())?;
                noise.broadcast_mul(&sa)? - x0.broadcast_mul(&sb)?
            }
        }
    }

    /// diffusers `add_noise`: `sqrt(a_t) x0 + sqrt(1 - a_t) noise`, one timestep per batch row.
    pub fn add_noise(&self, x0: &Tensor, noise: &Tensor, t: &[usize]) -> Result<Tensor> {
        let b = x0.dim(0)?;
        if t.len() != b {
            candle_core::bail!("add_noise: {} timesteps for a batch of {b}", t.len());
        }
        let (sa, sb) = self.noise_coefficients(t, x0.rank(), x0.dtype(), x0.device())?;
        x0.broadcast_mul(&sa)? + noise.broadcast_mul(&sb)?
    }

    /// `(sqrt(a_t), sqrt(1 - a_t))` per row as tensors of shape (B, 1, ..., 1) of rank `rank`.
    fn noise_coefficients(
        &self,
        t: &[usize],
        rank: usize,
        dtype: candle_core::DType,
        dev: &Device,
    ) -> Result<(Tensor, Tensor)> {
        let mut sa = Vec::with_capacity(t.len());
        let mut sb = Vec::with_capacity(t.len());
        for &ti in t {
            let a = *self.alphas_cumprod.get(ti).ok_or_else(|| {
                candle_core::Error::Msg(format!(
                    "timestep {ti} out of range for {} train steps",
                    self.cfg.num_train_steps
                ))
            })?;
            sa.push(a.sqrt() as f32);
            sb.push((1.0 - a).sqrt() as f32);
        }
        let mut shape = vec![1usize; rank.max(1)];
        shape[0] = t.len();
        let sa = Tensor::from_vec(sa, shape.clone(), dev)?.to_dtype(dtype)?;
        let sb = Tensor::from_vec(sb, shape, dev)?.to_dtype(dtype)?;
        Ok((sa, sb))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    /// A perfect denoiser gives the same step whatever it predicts: the exact noise, the exact
    /// clean sample or the exact v of a sample built with `add_noise`.
    #[test]
    fn prediction_types_agree_on_an_exact_model_output() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let x0 = Tensor::new(&[[0.3f64, -0.7, 0.1], [0.9, 0.0, -0.2]], &dev)?;
        let noise = Tensor::new(&[[1.1f64, -0.4, 0.6], [-1.3, 0.2, 0.5]], &dev)?;
        let t = [70usize, 70];
        let mut steps = Vec::new();
        for p in [
            PredictionType::Epsilon,
            PredictionType::Sample,
            PredictionType::VPrediction,
        ] {
            let d = Ddim::new(DdimConfig {
                prediction_type: p,
                ..DdimConfig::uwm()
            })?;
            let xt = d.add_noise(&x0, &noise, &t)?;
            let target = d.training_target(&x0, &noise, &t)?;
            steps.push(d.step(&target, 70, &xt)?.flatten_all()?.to_vec1::<f64>()?);
        }
        for s in &steps[1..] {
            for (a, b) in s.iter().zip(&steps[0]) {
                assert!((a - b).abs() < 1e-7, "{s:?} vs {:?}", steps[0]);
            }
        }
        // The step lands at add_noise(x0, noise, 60) (eta = 0 keeps the same noise).
        let d = Ddim::uwm();
        let at60 = d
            .add_noise(&x0, &noise, &[60, 60])?
            .flatten_all()?
            .to_vec1::<f64>()?;
        for (a, b) in steps[0].iter().zip(&at60) {
            assert!((a - b).abs() < 1e-6);
        }
        Ok(())
    }

    #[test]
    fn uwm_timesteps_are_leading_spacing() {
        let d = Ddim::uwm();
        assert_eq!(d.timesteps(), &[90, 80, 70, 60, 50, 40, 30, 20, 10, 0]);
        assert_eq!(d.step_ratio(), 10);
        let off = Ddim::new(DdimConfig {
            steps_offset: 1,
            ..DdimConfig::uwm()
        })
        .unwrap();
        assert_eq!(off.timesteps()[0], 91);
        assert!(Ddim::new(DdimConfig {
            num_inference_steps: 0,
            ..DdimConfig::uwm()
        })
        .is_err());
    }

    /// Two steps computed by hand from the formula with explicit numbers.
    #[test]
    fn two_hand_computed_steps() -> anyhow::Result<()> {
        let d = Ddim::uwm();
        let ac = d.alphas_cumprod().to_vec();
        let dev = Device::Cpu;
        // Values chosen so that one entry's x0 is clipped and the others are not.
        let x = [0.3f64, -1.2, 2.5];
        let e = [0.1f64, -0.4, -2.0];
        let xt = Tensor::new(&[0.3f64, -1.2, 2.5], &dev)?;
        let eps = Tensor::new(&[0.1f64, -0.4, -2.0], &dev)?;

        // Step at t = 20 -> 10.
        let (a, ap) = (ac[20], ac[10]);
        let hand: Vec<f64> = (0..3)
            .map(|i| {
                let x0 = ((x[i] - (1.0 - a).sqrt() * e[i]) / a.sqrt()).clamp(-1.0, 1.0);
                ap.sqrt() * x0 + (1.0 - ap).sqrt() * e[i]
            })
            .collect();
        let got = d.step(&eps, 20, &xt)?.to_vec1::<f64>()?;
        for i in 0..3 {
            assert!((got[i] - hand[i]).abs() < 1e-12, "{got:?} vs {hand:?}");
        }
        // Explicit numbers for entry 0: a = ac[20], a_prev = ac[10].
        // x0 = (0.3 - sqrt(1-a) 0.1) / sqrt(a); x_prev = sqrt(ap) x0 + sqrt(1-ap) 0.1.
        let x0_0 = (0.3 - (1.0 - a).sqrt() * 0.1) / a.sqrt();
        assert!(x0_0.abs() < 1.0);
        assert!((got[0] - (ap.sqrt() * x0_0 + (1.0 - ap).sqrt() * 0.1)).abs() < 1e-12);
        // Entry 2 is clipped to x0 = 1.
        assert!((got[2] - (ap.sqrt() * 1.0 + (1.0 - ap).sqrt() * -2.0)).abs() < 1e-12);

        // Final step at t = 0: a_prev = 1 (set_alpha_to_one) -> the clipped x0 itself.
        let a0 = ac[0];
        let last = d.step(&eps, 0, &xt)?.to_vec1::<f64>()?;
        for i in 0..3 {
            let x0 = ((x[i] - (1.0 - a0).sqrt() * e[i]) / a0.sqrt()).clamp(-1.0, 1.0);
            assert!((last[i] - x0).abs() < 1e-12, "{last:?}");
        }
        assert_eq!(last[2], 1.0);
        assert_eq!(last[1], -1.0);
        Ok(())
    }

    #[test]
    fn add_noise_per_sample_and_gradient_through_step() -> anyhow::Result<()> {
        let d = Ddim::uwm();
        let dev = Device::Cpu;
        let x0 = Tensor::ones((2, 3), DType::F64, &dev)?;
        let n = Tensor::ones((2, 3), DType::F64, &dev)?;
        let y = d.add_noise(&x0, &n, &[0, 99])?.to_vec2::<f64>()?;
        let ac = d.alphas_cumprod();
        assert!((y[0][0] - (ac[0].sqrt() + (1.0 - ac[0]).sqrt())).abs() < 1e-6);
        assert!((y[1][2] - (ac[99].sqrt() + (1.0 - ac[99]).sqrt())).abs() < 1e-6);
        assert!(d.add_noise(&x0, &n, &[0]).is_err());
        assert!(d.add_noise(&x0, &n, &[0, 100]).is_err());

        // d x_prev / d eps for an unclipped entry = -sqrt(1-a) sqrt(ap)/sqrt(a) + sqrt(1-ap).
        let eps = Var::new(&[0.1f64], &dev)?;
        let xt = Tensor::new(&[0.2f64], &dev)?;
        let out = d.step(eps.as_tensor(), 50, &xt)?.sum_all()?;
        let g = out
            .backward()?
            .get(eps.as_tensor())
            .unwrap()
            .to_vec1::<f64>()?[0];
        let (a, ap) = d.step_alphas(50)?;
        let want = -(1.0 - a).sqrt() * ap.sqrt() / a.sqrt() + (1.0 - ap).sqrt();
        assert!((g - want).abs() < 1e-12, "{g} vs {want}");
        Ok(())
    }
}
