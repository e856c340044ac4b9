//! Image <-> latent codecs behind [`LatentCodec`].
//!
//! * [`SdxlVae`]: the paper preset. UWM's `VAEDownsample` (`models/common/transforms.py`):
//!   images in [0, 1] -> `Normalize(0.5, 0.5)` -> SDXL `AutoencoderKL` (stabilityai/sdxl-vae)
//!   -> `latent_dist.sample() * scaling_factor (0.13025)` -> `(z - shift) / scale` with the
//!   buffers `shift = 0`, `scale = 3` (state_dict `obs_encoder.vae.{shift,scale}`); `inverse`
//!   undoes it and maps the decoder output back with `(y + 1) / 2`. Decoding uses candle's
//!   `AutoEncoderKL`; encoding assembles the same encoder from candle's public blocks so the
//!   posterior mean is available and sampling uses the seeded `pearl_nn::rng::Rng`.
//! * [`SmallVae`]: the `small` preset's convolutional VAE (stride-2 convs down, nearest
//!   upsample + conv up, GroupNorm / SiLU; no conv_transpose so every op has a backward).

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, GroupNorm, Init, VarBuilder};
use candle_transformers::models::stable_diffusion::unet_2d_blocks::{
    DownEncoderBlock2D, DownEncoderBlock2DConfig, UNetMidBlock2D, UNetMidBlock2DConfig,
};
use candle_transformers::models::stable_diffusion::vae::{AutoEncoderKL, AutoEncoderKLConfig};
use pearl_nn::conv::Conv2d as SmallConv;
use pearl_nn::fused::silu;
use pearl_nn::rng::Rng;

use crate::config::SmallVaeConfig;

/// Per-image codec: images (N, 3, S, S) in [0, 1] <-> latents (N, C, S/f, S/f).
pub trait LatentCodec {
    /// Deterministic latent: the posterior mean, scaled as the world model expects.
    fn encode(&self, images: &Tensor) -> Result<Tensor>;
    /// Latent from a seeded posterior sample (what UWM's `VAEDownsample` does in training).
    fn encode_sample(&self, images: &Tensor, rng: &mut Rng) -> Result<Tensor>;
    /// Images in [0, 1] (clamped).
    fn decode(&self, latent: &Tensor) -> Result<Tensor>;
    fn latent_channels(&self) -> usize;
    /// Spatial downsampling factor (SDXL: 8).
    fn downsample(&self) -> usize;
}

fn split_moments(m: &Tensor, c: usize) -> Result<(Tensor, Tensor)> {
    let mean = m.narrow(1, 0, c)?;
    let logvar = m.narrow(1, c, c)?.clamp(-30f32, 20f32)?;
    Ok((mean, logvar))
}

fn reparameterise(mean: &Tensor, logvar: &Tensor, rng: &mut Rng) -> Result<Tensor> {
    let eps = rng.randn(mean.shape(), mean.dtype(), mean.device())?;
    mean + (logvar * 0.5)?.exp()?.mul(&eps)?
}

fn to_unit(y: &Tensor) -> Result<Tensor> {
    ((y + 1.0)? * 0.5)?.clamp(0f32, 1f32)
}

/// SDXL `AutoencoderKL` config (diffusers `stabilityai/sdxl-vae`).
pub fn sdxl_vae_config() -> AutoEncoderKLConfig {
    AutoEncoderKLConfig {
        block_out_channels: vec![128, 256, 512, 512],
        layers_per_block: 2,
        latent_channels: 4,
        norm_num_groups: 32,
        use_quant_conv: true,
        use_post_quant_conv: true,
    }
}

/// diffusers `Encoder` + `quant_conv` assembled from candle's public blocks (same names).
struct KlEncoder {
    conv_in: Conv2d,
    down: Vec<DownEncoderBlock2D>,
    mid: UNetMidBlock2D,
    norm_out: GroupNorm,
    conv_out: Conv2d,
    quant_conv: Conv2d,
}

impl KlEncoder {
    fn new(cfg: &AutoEncoderKLConfig, vb: VarBuilder) -> Result<Self> {
        let ve = vb.pp("encoder");
        let ch = &cfg.block_out_channels;
        let p1 = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        let conv_in = candle_nn::conv2d(3, ch[0], 3, p1, ve.pp("conv_in"))?;
        let mut down = vec![];
        for (i, &out) in ch.iter().enumerate() {
            let cin = if i == 0 { ch[0] } else { ch[i - 1] };
            let c = DownEncoderBlock2DConfig {
                num_layers: cfg.layers_per_block,
                resnet_eps: 1e-6,
                resnet_groups: cfg.norm_num_groups,
                add_downsample: i + 1 != ch.len(),
                downsample_padding: 0,
                ..Default::default()
            };
            down.push(DownEncoderBlock2D::new(
                ve.pp("down_blocks").pp(i.to_string()),
                cin,
                out,
                c,
            )?);
        }
        let last = *ch
            .last()
            .ok_or_else(|| candle_core::Error::Msg("empty VAE widths".into()))?;
        let mid_cfg = UNetMidBlock2DConfig {
            resnet_eps: 1e-6,
            output_scale_factor: 1.0,
            attn_num_head_channels: None,
            resnet_groups: Some(cfg.norm_num_groups),
            ..Default::default()
        };
        let mid = UNetMidBlock2D::new(ve.pp("mid_block"), last, None, mid_cfg)?;
        let norm_out =
            candle_nn::group_norm(cfg.norm_num_groups, last, 1e-6, ve.pp("conv_norm_out"))?;
        let zc = 2 * cfg.latent_channels;
        let conv_out = candle_nn::conv2d(last, zc, 3, p1, ve.pp("conv_out"))?;
        let quant_conv = candle_nn::conv2d(zc, zc, 1, Default::default(), vb.pp("quant_conv"))?;
        Ok(Self {
            conv_in,
            down,
            mid,
            norm_out,
            conv_out,
            quant_conv,
        })
    }

    fn moments(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = self.conv_in.forward(x)?;
        for d in &self.down {
            h = d.forward(&h)?;
        }
        let h = self.norm_out.forward(&self.mid.forward(&h, None)?)?;
        self.quant_conv
            .forward(&self.conv_out.forward(&h.apply(&silu)?)?)
    }
}

/// UWM's frozen SDXL VAE with its latent normalisation. Build with `vb` at `obs_encoder.vae`.
pub struct SdxlVae {
    encoder: KlEncoder,
    vae: AutoEncoderKL,
    scaling_factor: f64,
    shift: Tensor,
    scale: Tensor,
}

impl SdxlVae {
    pub fn new(scaling_factor: f64, shift: f64, scale: f64, vb: VarBuilder) -> Result<Self> {
        let shift = vb.get_with_hints((1, 4, 1, 1), "shift", Init::Const(shift))?;
        let scale = vb.get_with_hints((1, 4, 1, 1), "scale", Init::Const(scale))?;
        let cfg = sdxl_vae_config();
        let encoder = KlEncoder::new(&cfg, vb.pp("vae"))?;
        let vae = AutoEncoderKL::new(vb.pp("vae"), 3, 3, cfg)?;
        Ok(Self {
            encoder,
            vae,
            scaling_factor,
            shift,
            scale,
        })
    }

    fn normalise(&self, z: &Tensor) -> Result<Tensor> {
        (z * self.scaling_factor)?
            .broadcast_sub(&self.shift)?
            .broadcast_div(&self.scale)
    }
}

impl LatentCodec for SdxlVae {
    fn encode(&self, images: &Tensor) -> Result<Tensor> {
        let m = self.encoder.moments(&((images * 2.0)? - 1.0)?)?;
        self.normalise(&split_moments(&m, 4)?.0)
    }
    fn encode_sample(&self, images: &Tensor, rng: &mut Rng) -> Result<Tensor> {
        let m = self.encoder.moments(&((images * 2.0)? - 1.0)?)?;
        let (mean, logvar) = split_moments(&m, 4)?;
        self.normalise(&reparameterise(&mean, &logvar, rng)?)
    }
    fn decode(&self, latent: &Tensor) -> Result<Tensor> {
        let z = (latent
            .broadcast_mul(&self.scale)?
            .broadcast_add(&self.shift)?
            / self.scaling_factor)?;
        to_unit(&self.vae.decode(&z)?)
    }
    fn latent_channels(&self) -> usize {
        4
    }
    fn downsample(&self) -> usize {
        8
    }
}

/// Losses of one small-VAE step.
#[derive(Clone, Debug)]
pub struct VaeLoss {
    /// `recon + beta_kl * kl` (scalar tensor, differentiable).
    pub total: Tensor,
    pub recon: f64,
    pub kl: f64,
}

/// The `small` preset's VAE. Names: `encoder.{conv_in,down.N.{norm,conv},norm_out,conv_out}`,
/// `decoder.{conv_in,up.N.{norm,conv},norm_out,conv_out}`.
#[derive(Clone, Debug)]
pub struct SmallVae {
    cfg: SmallVaeConfig,
    enc_in: SmallConv,
    enc_down: Vec<(GroupNorm, SmallConv)>,
    enc_norm: GroupNorm,
    enc_out: SmallConv,
    dec_in: SmallConv,
    dec_up: Vec<(GroupNorm, SmallConv)>,
    dec_norm: GroupNorm,
    dec_out: SmallConv,
}

impl SmallVae {
    pub fn new(cfg: &SmallVaeConfig, vb: VarBuilder) -> Result<Self> {
        let w = &cfg.widths;
        let g = cfg.groups;
        let conv = |cin, cout, stride, vb| SmallConv::new(cin, cout, 3, stride, 1, true, vb);
        let (ve, vd) = (vb.pp("encoder"), vb.pp("decoder"));
        let enc_in = conv(3, w[0], 1, ve.pp("conv_in"))?;
        let mut enc_down = vec![];
        for i in 1..w.len() {
            let v = ve.pp("down").pp((i - 1).to_string());
            enc_down.push((
                candle_nn::group_norm(g, w[i - 1], 1e-6, v.pp("norm"))?,
                conv(w[i - 1], w[i], 2, v.pp("conv"))?,
            ));
        }
        let last = w[w.len() - 1];
        let enc_norm = candle_nn::group_norm(g, last, 1e-6, ve.pp("norm_out"))?;
        let enc_out = conv(last, 2 * cfg.latent_channels, 1, ve.pp("conv_out"))?;
        let dec_in = conv(cfg.latent_channels, last, 1, vd.pp("conv_in"))?;
        let mut dec_up = vec![];
        for (k, i) in (1..w.len()).rev().enumerate() {
            let v = vd.pp("up").pp(k.to_string());
            dec_up.push((
                candle_nn::group_norm(g, w[i], 1e-6, v.pp("norm"))?,
                conv(w[i], w[i - 1], 1, v.pp("conv"))?,
            ));
        }
        let dec_norm = candle_nn::group_norm(g, w[0], 1e-6, vd.pp("norm_out"))?;
        let dec_out = conv(w[0], 3, 1, vd.pp("conv_out"))?;
        Ok(Self {
            cfg: cfg.clone(),
            enc_in,
            enc_down,
            enc_norm,
            enc_out,
            dec_in,
            dec_up,
            dec_norm,
            dec_out,
        })
    }

    /// (mean, logvar) of the posterior for images in [0, 1].
    pub fn posterior(&self, images: &Tensor) -> Result<(Tensor, Tensor)> {
        let mut h = self.enc_in.forward(&((images * 2.0)? - 1.0)?)?;
        for (n, c) in &self.enc_down {
            h = c.forward(&n.forward(&h)?.apply(&silu)?)?;
        }
        let m = self
            .enc_out
            .forward(&self.enc_norm.forward(&h)?.apply(&silu)?)?;
        split_moments(&m, self.cfg.latent_channels)
    }

    /// Decoder output in [-1, 1] image space, unclamped (training).
    pub fn decode_raw(&self, z: &Tensor) -> Result<Tensor> {
        let mut h = self.dec_in.forward(z)?;
        for (n, c) in &self.dec_up {
            let (_, _, hh, ww) = h.dims4()?;
            let u = n
                .forward(&h)?
                .apply(&silu)?
                .upsample_nearest2d(2 * hh, 2 * ww)?;
            h = c.forward(&u)?;
        }
        self.dec_out
            .forward(&self.dec_norm.forward(&h)?.apply(&silu)?)
    }

    /// Training loss: reconstruction MSE (in [-1, 1] space) + `beta_kl` * KL(q(z|x) || N(0, I))
    /// (mean over latent elements), with a seeded reparameterised sample.
    pub fn loss(&self, images: &Tensor, rng: &mut Rng) -> Result<VaeLoss> {
        let (mean, logvar) = self.posterior(images)?;
        let z = reparameterise(&mean, &logvar, rng)?;
        let target = ((images * 2.0)? - 1.0)?;
        let recon = (self.decode_raw(&z)? - target)?.sqr()?.mean_all()?;
        let kl = ((mean.sqr()? + logvar.exp()?)? - 1.0)?
            .sub(&logvar)?
            .mean_all()?
            .affine(0.5, 0.0)?;
        let total = (&recon + (&kl * self.cfg.beta_kl)?)?;
        Ok(VaeLoss {
            recon: recon.to_dtype(DType::F64)?.to_scalar::<f64>()?,
            kl: kl.to_dtype(DType::F64)?.to_scalar::<f64>()?,
            total,
        })
    }
}

impl LatentCodec for SmallVae {
    fn encode(&self, images: &Tensor) -> Result<Tensor> {
        self.posterior(images)?.0 * self.cfg.latent_scale
    }
    fn encode_sample(&self, images: &Tensor, rng: &mut Rng) -> Result<Tensor> {
        let (m, lv) = self.posterior(images)?;
        reparameterise(&m, &lv, rng)? * self.cfg.latent_scale
    }
    fn decode(&self, latent: &Tensor) -> Result<Tensor> {
        to_unit(&self.decode_raw(&(latent / self.cfg.latent_scale)?)?)
    }
    fn latent_channels(&self) -> usize {
        self.cfg.latent_channels
    }
    fn downsample(&self) -> usize {
        1 << (self.cfg.widths.len() - 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use pearl_nn::store::ParamStore;

    /// The SDXL codec path runs end to end (randomly initialised weights, 16 px so it is quick)
    /// and applies UWM's latent normalisation `(z * 0.13025 - shift) / scale`.
    #[test]
    fn sdxl_codec_shapes_and_latent_normalisation() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let store = ParamStore::all_frozen(0);
        let vb = store.vb(DType::F32, &dev);
        let vae = SdxlVae::new(0.13025, 0.0, 3.0, vb.clone())?;
        let img = Rng::new(1).rand((1, 3, 16, 16), 0.0, 1.0, DType::F32, &dev)?;
        let lat = vae.encode(&img)?;
        assert_eq!(lat.dims(), &[1, 4, 2, 2]);
        // Same encoder weights, raw posterior mean: latent = mean * 0.13025 / 3.
        let m = vae
            .encoder
            .moments(&((&img * 2.0)? - 1.0)?)?
            .narrow(1, 0, 4)?;
        let d = (lat - (m * (0.13025 / 3.0))?)?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert!(d < 1e-6, "{d}");
        let a = vae.encode_sample(&img, &mut Rng::new(3))?;
        let b = vae.encode_sample(&img, &mut Rng::new(3))?;
        assert_eq!(
            (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?,
            0.0,
            "seeded sampling"
        );
        let out = vae.decode(&Tensor::zeros((1, 4, 2, 2), DType::F32, &dev)?)?;
        assert_eq!(out.dims(), &[1, 3, 16, 16]);
        assert!(
            out.min_all()?.to_scalar::<f32>()? >= 0.0 && out.max_all()?.to_scalar::<f32>()? <= 1.0
        );
        assert_eq!(
            store.frozen().iter().filter(|(k, _)| k == "scale").count(),
            1
        );
        Ok(())
    }
}
