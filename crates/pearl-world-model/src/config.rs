//! Serde configs with the `paper()` (UWM as released for LIBERO) and `small()` (CPU) presets.

use serde::{Deserialize, Serialize};

use crate::ddim::{DdimConfig, PredictionType};

/// UWM's observation encoder: per (view, frame) image a ResNet-18 with GroupNorm, fc -> embed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObsEncoderConfig {
    /// Side of the raw renders given to `encode_condition` (LIBERO: 128).
    pub image_size: usize,
    /// Resize (bilinear) to this side first (UWM LIBERO: 240; `None`: no resize).
    pub resize: Option<usize>,
    /// Then centre-crop to this side (UWM: 224, random crop in training; `None`: no crop).
    pub crop: Option<usize>,
    /// Channel widths of the stem / 4 stages (ResNet-18: 64, 128, 256, 512).
    pub widths: Vec<usize>,
    /// Basic blocks per stage (ResNet-18: 2, 2, 2, 2).
    pub blocks: Vec<usize>,
    /// GroupNorm replacing BatchNorm has `channels / group_size` groups (UWM: 16).
    pub group_size: usize,
    /// `fc` output per image (UWM: 768).
    pub embed_dim: usize,
}

impl ObsEncoderConfig {
    /// Side of the images the ResNet sees (after resize and crop).
    pub fn network_size(&self) -> usize {
        self.crop.or(self.resize).unwrap_or(self.image_size)
    }
}

/// Small convolutional VAE (the `small` preset's codec).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SmallVaeConfig {
    pub image_size: usize,
    pub latent_channels: usize,
    /// Channels after `conv_in`, then one width per stride-2 downsample.
    pub widths: Vec<usize>,
    pub groups: usize,
    /// latent = z * latent_scale (UWM's SDXL: 0.13025 / 3).
    pub latent_scale: f64,
    /// Weight of the KL term in the VAE training loss.
    pub beta_kl: f64,
}

/// Which image <-> latent codec the world model uses.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CodecConfig {
    /// SDXL `AutoencoderKL` (stabilityai/sdxl-vae): latent = (z * scaling_factor - shift) / scale.
    SdxlKl {
        scaling_factor: f64,
        shift: f64,
        scale: f64,
    },
    Small(SmallVaeConfig),
}

impl CodecConfig {
    pub fn downsample(&self) -> usize {
        match self {
            CodecConfig::SdxlKl { .. } => 8,
            CodecConfig::Small(c) => 1 << (c.widths.len().saturating_sub(1)),
        }
    }
    pub fn latent_channels(&self) -> usize {
        match self {
            CodecConfig::SdxlKl { .. } => 4,
            CodecConfig::Small(c) => c.latent_channels,
        }
    }
}

/// The whole UWM (observation encoder, codec, dual-diffusion DiT, scheduler).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct UwmConfig {
    pub num_views: usize,
    /// Frames of the observation window (condition) and of the predicted future (UWM: 2 and 2).
    pub num_frames: usize,
    pub action_len: usize,
    pub action_dim: usize,
    /// `(frame, h, w)` patch of the latent video.
    pub patch: [usize; 3],
    pub embed_dim: usize,
    pub timestep_embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_ratio: usize,
    pub qkv_bias: bool,
    pub num_registers: usize,
    pub ddim: DdimConfig,
    /// Action timestep of the action-free rollout (UWM `sample_marginal_next_obs`: the first
    /// inference timestep, 90; 99 = the video-only training value).
    pub rollout_action_t: usize,
    /// UWM zero-initialises every adaLN modulation and the final linear (`true`). `false`
    /// draws them from N(0, 0.02^2) so an untrained model is not the zero map (CPU tests).
    pub adaln_zero_init: bool,
    /// Also condition on the codec latent of the window's last frame per view, embedded per
    /// patch and added to the observation patch tokens (`false`: UWM, whose only condition is
    /// the global ResNet feature vector read by AdaLN). The small preset sets it: a global
    /// vector read by AdaLN does not let a CPU-sized DiT redraw the scene (docs/world_model.md).
    /// The latent block follows the ResNet features in the condition vector, so the policy's
    /// `q_k` steers both.
    #[serde(default)]
    pub latent_condition: bool,
    pub obs_encoder: ObsEncoderConfig,
    pub codec: CodecConfig,
}

impl UwmConfig {
    /// UWM as released for LIBERO-90 (`configs/train_uwm_robomimic.yaml` + `model/uwm.yaml`).
    pub fn paper() -> Self {
        Self {
            num_views: 2,
            num_frames: 2,
            action_len: 16,
            action_dim: 7,
            patch: [2, 4, 4],
            embed_dim: 768,
            timestep_embed_dim: 512,
            depth: 12,
            num_heads: 12,
            mlp_ratio: 4,
            qkv_bias: true,
            num_registers: 24,
            ddim: DdimConfig::uwm(),
            rollout_action_t: 90,
            adaln_zero_init: true,
            latent_condition: false,
            obs_encoder: ObsEncoderConfig {
                image_size: 128,
                resize: Some(240),
                crop: Some(224),
                widths: vec![64, 128, 256, 512],
                blocks: vec![2, 2, 2, 2],
                group_size: 16,
                embed_dim: 768,
            },
            codec: CodecConfig::SdxlKl {
                scaling_factor: 0.13025,
                shift: 0.0,
                scale: 3.0,
            },
        }
    }

    /// CPU preset: 64 px, 4 x 16 x 16 latents (a 4x VAE, so the codec's reconstruction error
    /// stays below the frame-to-frame change it must resolve), 16 patch tokens per view, DiT
    /// depth 2 / width 128. Trained video-only, so the action-free rollout feeds the action
    /// channel at the timestep it was trained at (`T - 1 = 99`, `rollout_action_t`).
    pub fn small(action_dim: usize) -> Self {
        Self {
            num_views: 2,
            num_frames: 2,
            action_len: 4,
            action_dim,
            patch: [2, 4, 4],
            embed_dim: 128,
            timestep_embed_dim: 64,
            depth: 2,
            num_heads: 4,
            mlp_ratio: 4,
            qkv_bias: true,
            num_registers: 4,
            // x0-prediction: an epsilon model's x0 estimate at t = 90 amplifies its error by
            // 1/sqrt(a_90) ~ 6.4, which a CPU-sized DiT does not get small (docs/world_model.md).
            ddim: DdimConfig {
                prediction_type: PredictionType::Sample,
                ..DdimConfig::uwm()
            },
            rollout_action_t: 99,
            adaln_zero_init: false,
            latent_condition: true,
            obs_encoder: ObsEncoderConfig {
                image_size: 64,
                resize: None,
                crop: None,
                widths: vec![16, 32, 64, 128],
                blocks: vec![1, 1, 1, 1],
                group_size: 16,
                embed_dim: 64,
            },
            codec: CodecConfig::Small(SmallVaeConfig {
                image_size: 64,
                latent_channels: 4,
                widths: vec![32, 64, 64],
                groups: 8,
                // Replaced by `train-vae`'s measurement (1 / (3 std) of the trained latents).
                latent_scale: 1.0,
                beta_kl: 1e-3,
            }),
        }
    }

    /// Global (AdaLN) condition width: views x frames x per-image embedding (paper 3072,
    /// small 256).
    pub fn global_cond_dim(&self) -> usize {
        self.num_views * self.num_frames * self.obs_encoder.embed_dim
    }

    /// Width of the latent block of the condition: views x `C * h * w` of one frame (0 unless
    /// `latent_condition`; small 2048).
    pub fn latent_cond_dim(&self) -> usize {
        if self.latent_condition {
            let hw = self.latent_hw();
            self.num_views * self.codec.latent_channels() * hw * hw
        } else {
            0
        }
    }

    /// Condition vector width `[global | latent]` (paper 3072, small 256 + 2048).
    pub fn cond_dim(&self) -> usize {
        self.global_cond_dim() + self.latent_cond_dim()
    }

    /// AdaLN input width: global condition + timestep embedding (paper 3584).
    pub fn adaln_dim(&self) -> usize {
        self.global_cond_dim() + self.timestep_embed_dim
    }

    /// Latent side per frame (paper 224 / 8 = 28, small 64 / 8 = 8).
    pub fn latent_hw(&self) -> usize {
        self.obs_encoder.network_size() / self.codec.downsample()
    }

    /// `(V, C, F, h, w)` of the predicted next-observation latent.
    pub fn latent_shape(&self) -> [usize; 5] {
        let hw = self.latent_hw();
        [
            self.num_views,
            self.codec.latent_channels(),
            self.num_frames,
            hw,
            hw,
        ]
    }

    /// `C * pf * ph * pw` (paper 128).
    pub fn patch_dim(&self) -> usize {
        self.codec.latent_channels() * self.patch.iter().product::<usize>()
    }

    /// Patch tokens per view.
    pub fn patches_per_view(&self) -> usize {
        let hw = self.latent_hw();
        (self.num_frames / self.patch[0]) * (hw / self.patch[1]) * (hw / self.patch[2])
    }

    /// `(patch_dim, tokens)` of the latent cut into `patch` = `[pf, ph, pw]` patches (the DiT's
    /// own: [`Self::patch_dim`], [`Self::num_patch_tokens`]); an error when it does not divide.
    pub fn patch_layout(&self, patch: [usize; 3]) -> anyhow::Result<(usize, usize)> {
        let [v, c, f, h, w] = self.latent_shape();
        let [pf, ph, pw] = patch;
        if pf == 0 || ph == 0 || pw == 0 || f % pf != 0 || h % ph != 0 || w % pw != 0 {
            anyhow::bail!("patch {patch:?} does not divide the latent (F, h, w) = ({f}, {h}, {w})");
        }
        Ok((c * pf * ph * pw, v * (f / pf) * (h / ph) * (w / pw)))
    }

    /// All observation patch tokens (paper 98, small 32).
    pub fn num_patch_tokens(&self) -> usize {
        self.num_views * self.patches_per_view()
    }

    /// Sequence length of the DiT: action + observation + register tokens (paper 138).
    pub fn seq_len(&self) -> usize {
        self.action_len + self.num_patch_tokens() + self.num_registers
    }

    /// Check divisibility and ranges; errors name the offending field.
    pub fn validate(&self) -> anyhow::Result<()> {
        let hw = self.latent_hw();
        let [pf, ph, pw] = self.patch;
        if pf == 0 || ph == 0 || pw == 0 {
            anyhow::bail!("patch {:?} has a zero extent", self.patch);
        }
        if !self.num_frames.is_multiple_of(pf) || !hw.is_multiple_of(ph) || !hw.is_multiple_of(pw) {
            anyhow::bail!(
                "latent (frames {}, {hw} x {hw}) is not divisible by patch {:?}",
                self.num_frames,
                self.patch
            );
        }
        let net = self.obs_encoder.network_size();
        if !net.is_multiple_of(self.codec.downsample()) {
            anyhow::bail!(
                "image side {net} is not divisible by the codec's downsampling {}",
                self.codec.downsample()
            );
        }
        if let CodecConfig::Small(c) = &self.codec {
            if c.image_size != net {
                anyhow::bail!(
                    "codec.image_size {} != observation network size {net}",
                    c.image_size
                );
            }
            if c.widths.is_empty()
                || c.widths
                    .iter()
                    .any(|w| c.groups == 0 || !w.is_multiple_of(c.groups))
            {
                anyhow::bail!(
                    "codec widths {:?} must be non-empty multiples of groups {}",
                    c.widths,
                    c.groups
                );
            }
        }
        if !self.embed_dim.is_multiple_of(self.num_heads) {
            anyhow::bail!(
                "embed_dim {} not divisible by num_heads {}",
                self.embed_dim,
                self.num_heads
            );
        }
        if self.timestep_embed_dim < 4 || !self.timestep_embed_dim.is_multiple_of(2) {
            anyhow::bail!(
                "timestep_embed_dim {} must be even and >= 4",
                self.timestep_embed_dim
            );
        }
        let oe = &self.obs_encoder;
        if oe.widths.len() != 4 || oe.blocks.len() != 4 {
            anyhow::bail!("obs_encoder needs 4 stage widths and 4 block counts");
        }
        if oe.group_size == 0
            || oe
                .widths
                .iter()
                .any(|w| *w < oe.group_size || !w.is_multiple_of(w / oe.group_size))
        {
            anyhow::bail!(
                "obs_encoder widths {:?} incompatible with group_size {}",
                oe.widths,
                oe.group_size
            );
        }
        if self.rollout_action_t >= self.ddim.num_train_steps {
            anyhow::bail!(
                "rollout_action_t {} >= num_train_steps {}",
                self.rollout_action_t,
                self.ddim.num_train_steps
            );
        }
        if self.num_views == 0
            || self.num_frames == 0
            || self.action_len == 0
            || self.action_dim == 0
        {
            anyhow::bail!("num_views, num_frames, action_len and action_dim must be positive");
        }
        Ok(())
    }

    pub fn from_json(s: &str) -> anyhow::Result<Self> {
        let c: Self =
            serde_json::from_str(s).map_err(|e| anyhow::anyhow!("invalid UWM config JSON: {e}"))?;
        c.validate()?;
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn preset_shapes() {
        let p = UwmConfig::paper();
        p.validate().unwrap();
        assert_eq!(p.cond_dim(), 3072);
        assert_eq!(p.adaln_dim(), 3584);
        assert_eq!(p.latent_shape(), [2, 4, 2, 28, 28]);
        assert_eq!(p.num_patch_tokens(), 98);
        assert_eq!(p.patch_dim(), 128);
        assert_eq!(p.seq_len(), 16 + 98 + 24);
        let s = UwmConfig::small(4);
        s.validate().unwrap();
        assert_eq!(s.global_cond_dim(), 256);
        assert_eq!(s.cond_dim(), 256 + 2 * 4 * 16 * 16);
        assert_eq!(s.adaln_dim(), 256 + 64);
        assert_eq!(p.latent_cond_dim(), 0);
        assert_eq!(s.latent_shape(), [2, 4, 2, 16, 16]);
        assert_eq!(s.num_patch_tokens(), 32);
        assert_eq!(s.seq_len(), 4 + 32 + 4);
        let j = serde_json::to_string(&s).unwrap();
        assert_eq!(UwmConfig::from_json(&j).unwrap(), s);
        let mut bad = s.clone();
        bad.patch = [2, 3, 4];
        assert!(bad.validate().is_err());
        assert!(UwmConfig::from_json("{").is_err());
    }
}
