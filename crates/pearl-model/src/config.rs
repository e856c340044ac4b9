//! `PearlConfig`: every hyper-parameter of paper Tables 6 and 9, with two named presets that
//! share all code: `openvla-7b` (the paper) and `small` (same modules, CPU-sized).

use pearl_backbone::config::PrismaticConfig;
use pearl_world_model::UwmConfig;
use serde::{Deserialize, Serialize};

use crate::action_head::ActionHeadConfig;
use crate::meta_query::MetaQueryConfig;
use crate::proprio::ProprioConfig;
use crate::refine::RefineConfig;

/// Supervised-stage optimisation and objective (Table 9, "Optimization" and "Objective").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainingConfig {
    pub lr: f64,
    pub warmup_steps: usize,
    pub weight_decay: f64,
    pub grad_clip: f64,
    pub batch_size: usize,
    pub steps: usize,
    /// lambda_mse (25), on normalised actions.
    pub lambda_mse: f64,
    /// T_warm of omega(n) = min(1, n / T_warm), applied to the MSE term only (1000).
    pub mse_warmup_steps: usize,
    pub lambda_dct: f64,
    pub dct_freq_split: f64,
    pub lambda_align: f64,
    /// Train every backbone weight in SFT instead of LoRA over a frozen base. The paper freezes
    /// a *pretrained* OpenVLA-7B (false); the small preset has no pretrained backbone, and
    /// freezing a random one is a different design, so it trains it (a documented deviation).
    #[serde(default)]
    pub train_backbone: bool,
    /// OFT's image augmentation on the training frames (random crop, colour jitter; the world
    /// model's teacher stretch); `false`: the evaluation preprocessing, the server's 90 %-area
    /// centre crop. OpenVLA-OFT augments a *pretrained* backbone (the paper's preset keeps it);
    /// on the small preset's backbone, trained from scratch, it makes the policy discard the
    /// scene (docs/results.md, "What the policy reads"), so that preset trains without it.
    /// Configs written before the field existed were augmented.
    #[serde(default = "oft_augmentation")]
    pub augment: bool,
    /// SFT updates only the refinement loop's modules (`params::is_refinement`); the backbone,
    /// projectors and action head keep their loaded values. With `pearl train --init` from a
    /// K = 0 run this measures what the rounds can add to a trained policy (a diagnostic; the
    /// paper trains everything in SFT).
    #[serde(default)]
    pub refinement_only: bool,
    /// Weight of the auxiliary future readout (not in the paper; `refine::future_readout`):
    /// `lambda * (1/K) sum_k MSE(readout(s_k), a*)`, the readout reading each round's imagined
    /// future through a stop-gradient. 0 (the default, and every config written before the
    /// field) builds no readout.
    #[serde(default)]
    pub lambda_future_readout: f64,
}

fn oft_augmentation() -> bool {
    true
}

impl TrainingConfig {
    pub fn paper() -> Self {
        Self {
            lr: 2e-4,
            warmup_steps: 200,
            weight_decay: 0.01,
            grad_clip: 1.0,
            batch_size: 32,
            steps: 20_000,
            lambda_mse: 25.0,
            mse_warmup_steps: 1000,
            lambda_dct: 0.1,
            dct_freq_split: 0.125,
            lambda_align: 1.0,
            train_backbone: false,
            augment: true,
            refinement_only: false,
            lambda_future_readout: 0.0,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PearlConfig {
    pub preset: String,
    /// Policy input size (third-person and wrist), px.
    pub image_size: usize,
    /// Dataset feature keys of the cameras, in the order the backbone reads them.
    pub cameras: Vec<String>,
    pub backbone: PrismaticConfig,
    pub proprio: ProprioConfig,
    pub meta_queries: MetaQueryConfig,
    pub refine: RefineConfig,
    pub world_model: UwmConfig,
    pub action_head: ActionHeadConfig,
    pub training: TrainingConfig,
}

pub const PRESETS: [&str; 2] = ["openvla-7b", "small"];

/// OpenVLA-OFT's LIBERO proprio: eef position (3) + axis-angle of the eef quaternion (3) +
/// gripper qpos (2), what its LIBERO client sends as `observation/state`.
pub const LIBERO_STATE_DIM: usize = 8;

fn default_cameras() -> Vec<String> {
    vec![
        "observation.images.image".into(),
        "observation.images.wrist_image".into(),
    ]
}

impl PearlConfig {
    /// The paper: OpenVLA-7B + UWM + SDXL VAE, 224 px, 8-step proprio, K = 4, H = 8, 7-D actions.
    ///
    /// The proprio state is OpenVLA-OFT's 8-D LIBERO state as its client sends it (eef position 3,
    /// axis-angle 3, gripper qpos 2), not Table 9's "7-D": the proprio encoder trains from
    /// scratch, so nothing pretrained fixes its input width, and taking the client's vector
    /// unchanged means no mapping can disagree between training data and serving
    /// (docs/architecture.md, "Proprio state").
    pub fn openvla_7b() -> Self {
        Self {
            preset: "openvla-7b".into(),
            image_size: 224,
            cameras: default_cameras(),
            backbone: PrismaticConfig::paper(),
            proprio: ProprioConfig {
                state_dim: LIBERO_STATE_DIM,
                history: 8,
                width: 256,
                layers: 1,
                heads: 4,
                mlp_ratio: 4,
            },
            meta_queries: MetaQueryConfig::default(),
            refine: RefineConfig::paper(),
            world_model: UwmConfig::paper(),
            action_head: ActionHeadConfig {
                horizon: 8,
                action_dim: 7,
                layers: 2,
                heads: 12,
                mlp_ratio: 4,
            },
            training: TrainingConfig::paper(),
        }
    }

    /// CPU preset: same modules; 64 px, LLM width 128, bottleneck 128, DiT depth 2 (see
    /// docs/architecture.md for the numbers and why). LIBERO's 7-D actions / 8-D state by default.
    pub fn small() -> Self {
        Self {
            preset: "small".into(),
            image_size: 64,
            cameras: default_cameras(),
            backbone: PrismaticConfig::small(),
            proprio: ProprioConfig {
                state_dim: LIBERO_STATE_DIM,
                history: 8,
                width: 64,
                layers: 1,
                heads: 4,
                mlp_ratio: 4,
            },
            meta_queries: MetaQueryConfig::default(),
            refine: RefineConfig::small(),
            world_model: UwmConfig::small(7),
            action_head: ActionHeadConfig {
                horizon: 8,
                action_dim: 7,
                layers: 2,
                heads: 4,
                mlp_ratio: 4,
            },
            training: TrainingConfig {
                train_backbone: true,
                augment: false,
                ..TrainingConfig::paper()
            },
        }
    }

    pub fn preset(name: &str) -> anyhow::Result<Self> {
        match name {
            "openvla-7b" | "paper" => Ok(Self::openvla_7b()),
            "small" => Ok(Self::small()),
            other => anyhow::bail!("unknown preset `{other}` (known: {})", PRESETS.join(", ")),
        }
    }

    /// Set action/state dimensions from a dataset (Meta-World: 4 / 4, LIBERO: 7 / 8).
    pub fn with_dims(mut self, action_dim: usize, state_dim: usize) -> Self {
        self.action_head.action_dim = action_dim;
        self.world_model.action_dim = action_dim;
        self.proprio.state_dim = state_dim;
        self
    }

    pub fn with_vocab(mut self, vocab_size: usize) -> Self {
        self.backbone.llm.vocab_size = vocab_size;
        self
    }

    /// Check that the pieces fit; the error names the offending fields.
    pub fn validate(&self) -> anyhow::Result<()> {
        self.backbone.validate()?;
        self.world_model.validate()?;
        let r = &self.refine;
        if !r.dim.is_multiple_of(r.heads) {
            anyhow::bail!(
                "refine.dim {} is not divisible by refine.heads {}",
                r.dim,
                r.heads
            );
        }
        let l = self.training.lambda_future_readout;
        if !(l.is_finite() && l >= 0.0) {
            anyhow::bail!("training.lambda_future_readout {l}: use a finite weight >= 0");
        }
        if r.k > r.timesteps.len() {
            anyhow::bail!(
                "refine.k = {} exceeds the {} residual timesteps",
                r.k,
                r.timesteps.len()
            );
        }
        if !self.world_model.cond_dim().is_multiple_of(r.query_slots) {
            anyhow::bail!(
                "world-model condition width {} is not divisible by refine.query_slots {}",
                self.world_model.cond_dim(),
                r.query_slots
            );
        }
        if self.cameras.len() != self.world_model.num_views {
            anyhow::bail!(
                "{} cameras but the world model has {} views",
                self.cameras.len(),
                self.world_model.num_views
            );
        }
        if self.backbone.n_meta_queries != self.meta_queries.total() {
            anyhow::bail!(
                "backbone.n_meta_queries {} != meta_queries.num_visual + num_plan = {}",
                self.backbone.n_meta_queries,
                self.meta_queries.total()
            );
        }
        Ok(())
    }

    pub fn to_json(&self) -> anyhow::Result<String> {
        Ok(serde_json::to_string_pretty(self)?)
    }

    pub fn from_json(s: &str) -> anyhow::Result<Self> {
        let c: Self =
            serde_json::from_str(s).map_err(|e| anyhow::anyhow!("invalid Pearl config: {e}"))?;
        c.validate()?;
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip() -> anyhow::Result<()> {
        for name in PRESETS {
            let c = PearlConfig::preset(name)?;
            c.validate()?;
            assert_eq!(PearlConfig::from_json(&c.to_json()?)?, c);
        }
        assert!(PearlConfig::preset("tiny").is_err());
        Ok(())
    }

    /// The paper's preset keeps OFT's augmentation, the small preset trains on the evaluation
    /// crop, and a config written before `training.augment` existed reads back as augmented.
    #[test]
    fn augmentation_defaults_per_preset_and_for_old_configs() -> anyhow::Result<()> {
        assert!(PearlConfig::openvla_7b().training.augment);
        let small = PearlConfig::small();
        assert!(!small.training.augment);
        let mut v: serde_json::Value = serde_json::from_str(&small.to_json()?)?;
        v["training"]
            .as_object_mut()
            .ok_or_else(|| anyhow::anyhow!("no training section"))?
            .remove("augment");
        let old = PearlConfig::from_json(&v.to_string())?;
        assert!(old.training.augment);
        Ok(())
    }
}
