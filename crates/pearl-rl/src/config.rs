//! CRG-PRL settings (paper App. B, Table 7), stored with the run as JSON.

use serde::{Deserialize, Serialize};

/// Every CRG-PRL setting of paper Table 7, plus the small constants the paper leaves unnamed
/// (our choices, documented in `docs/crgprl.md`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RlConfig {
    /// Same-state branches per round, `M = 8`.
    pub m: usize,
    /// Ordered imagined frames scored per branch, `H_judge = 3`.
    pub h_judge: usize,
    /// Exploration scale as a fraction of the SFT write-back, `sigma_norm = 0.06`.
    pub sigma_norm: f64,
    /// PPO clip threshold `eps_clip = 0.2`.
    pub eps_clip: f64,
    /// Weight of the KL-to-SFT guardrail, `lambda_KL = 0.1`.
    pub lambda_kl: f64,
    /// Weight of the normalised edit penalty, `lambda_edit = 0.01`.
    pub lambda_edit: f64,
    /// Weight of the base-path behaviour-cloning anchor, `lambda_act = 0.1`.
    pub lambda_act: f64,
    /// Success weight in the process reward, `lambda_succ = 0.2`.
    pub lambda_succ: f64,
    /// RefineNet learning rate, `1e-5`.
    pub lr_refine: f64,
    /// FutureEncoder learning rate, `5e-6`.
    pub lr_future: f64,
    /// Optimizer steps, 2000.
    pub steps: usize,
    /// Global rollout batch size (B task samples per step), 8.
    pub batch: usize,
    /// PPO epochs per rollout buffer (Table 7: one).
    pub ppo_epochs: usize,
    /// Discount (Table 7: `gamma = 0`; kept for the record, the objective assumes 0).
    pub gamma: f64,
    /// `eps_w` in `sigma_k = sigma_norm c_k / (w_k + eps_w)` (paper: unnamed; ours 1e-6).
    pub eps_w: f64,
    /// `eps_c` in `c_k = EMA[RMS(u^SFT_k)] + eps_c` (paper: unnamed; ours 1e-6).
    pub eps_c: f64,
    /// `varepsilon` in the advantage denominator `std + varepsilon` (paper: unnamed; ours 1e-6).
    pub eps_adv: f64,
    /// Groups whose reward std is below this carry "no usable preference" and are skipped
    /// (paper: "near-zero spread"; ours 1e-4, about a tenth of a Robometer progress bin's 1e-3).
    pub min_group_std: f64,
    /// EMA decay of the `c_k` estimate (paper: unnamed; ours 0.99, bias-corrected).
    pub c_ema_decay: f64,
}

impl Default for RlConfig {
    fn default() -> Self {
        Self::paper()
    }
}

impl RlConfig {
    /// The paper's Table 7 settings.
    pub fn paper() -> Self {
        Self {
            m: 8,
            h_judge: 3,
            sigma_norm: 0.06,
            eps_clip: 0.2,
            lambda_kl: 0.1,
            lambda_edit: 0.01,
            lambda_act: 0.1,
            lambda_succ: 0.2,
            lr_refine: 1e-5,
            lr_future: 5e-6,
            steps: 2000,
            batch: 8,
            ppo_epochs: 1,
            gamma: 0.0,
            eps_w: 1e-6,
            eps_c: 1e-6,
            eps_adv: 1e-6,
            min_group_std: 1e-4,
            c_ema_decay: 0.99,
        }
    }

    /// Reject settings the formulas cannot use (named field in the error).
    pub fn validate(&self) -> anyhow::Result<()> {
        let pos = [
            ("sigma_norm", self.sigma_norm),
            ("eps_clip", self.eps_clip),
            ("eps_w", self.eps_w),
            ("eps_c", self.eps_c),
            ("eps_adv", self.eps_adv),
        ];
        for (name, v) in pos {
            if !(v.is_finite() && v > 0.0) {
                anyhow::bail!("RlConfig.{name} must be finite and > 0, got {v}");
            }
        }
        let nonneg = [
            ("lambda_kl", self.lambda_kl),
            ("lambda_edit", self.lambda_edit),
            ("lambda_act", self.lambda_act),
            ("lambda_succ", self.lambda_succ),
            ("lr_refine", self.lr_refine),
            ("lr_future", self.lr_future),
            ("min_group_std", self.min_group_std),
        ];
        for (name, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                anyhow::bail!("RlConfig.{name} must be finite and >= 0, got {v}");
            }
        }
        if self.m < 2 {
            anyhow::bail!(
                "RlConfig.m must be >= 2 (a group needs a spread), got {}",
                self.m
            );
        }
        if self.h_judge == 0 || self.batch == 0 || self.ppo_epochs == 0 {
            anyhow::bail!("RlConfig.h_judge, batch and ppo_epochs must be >= 1");
        }
        if !(0.0..1.0).contains(&self.c_ema_decay) {
            anyhow::bail!(
                "RlConfig.c_ema_decay must be in [0, 1), got {}",
                self.c_ema_decay
            );
        }
        if self.gamma != 0.0 {
            anyhow::bail!(
                "RlConfig.gamma: CRG-PRL is defined for gamma = 0 only, got {}",
                self.gamma
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_values_and_json_roundtrip() -> anyhow::Result<()> {
        let c = RlConfig::paper();
        assert_eq!((c.m, c.h_judge, c.steps, c.batch), (8, 3, 2000, 8));
        assert_eq!((c.sigma_norm, c.eps_clip, c.lambda_succ), (0.06, 0.2, 0.2));
        assert_eq!((c.lambda_kl, c.lambda_edit, c.lambda_act), (0.1, 0.01, 0.1));
        assert_eq!((c.lr_refine, c.lr_future), (1e-5, 5e-6));
        c.validate()?;
        let s = serde_json::to_string(&c)?;
        assert_eq!(serde_json::from_str::<RlConfig>(&s)?, c);
        // Missing fields take the paper's value.
        let partial: RlConfig = serde_json::from_str(r#"{"m": 4}"#)?;
        assert_eq!(partial.m, 4);
        assert_eq!(partial.sigma_norm, 0.06);
        Ok(())
    }

    #[test]
    fn invalid_settings_are_named() {
        let c = RlConfig {
            m: 1,
            ..RlConfig::paper()
        };
        assert!(c.validate().unwrap_err().to_string().contains("m must"));
        let c = RlConfig {
            sigma_norm: -1.0,
            ..RlConfig::paper()
        };
        assert!(c.validate().unwrap_err().to_string().contains("sigma_norm"));
    }
}
