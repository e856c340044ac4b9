//! Stage `pearl train-vae` (small preset only): the small convolutional VAE that gives the small
//! world model its latent space (the paper preset uses the frozen SDXL VAE instead).

use std::path::Path;

use candle_core::{DType, Tensor};
use pearl_data::BatchTensors;
use pearl_model::checkpoint::CONFIG_FILE;
use pearl_model::PearlConfig;
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use pearl_world_model::{CodecConfig, SmallVae};

use super::runner::{save_weights_and_config, Optimisation, Stage, StepLoss};
use super::StageArgs;

pub const VAE_FILE: &str = "vae.safetensors";
pub const VAE_PREFIX: &str = "world_model.obs_encoder.vae.";

pub struct VaeStage {
    store: ParamStore,
    vae: SmallVae,
    vae_cfg: pearl_world_model::SmallVaeConfig,
    cfg: PearlConfig,
}

impl VaeStage {
    pub fn new(cfg: &PearlConfig, seed: u64, dev: &candle_core::Device) -> anyhow::Result<Self> {
        let CodecConfig::Small(vc) = &cfg.world_model.codec else {
            anyhow::bail!(
                "train-vae trains the small preset's VAE; preset `{}` uses the frozen SDXL VAE",
                cfg.preset
            );
        };
        let store = ParamStore::new(seed, |n| n.starts_with(VAE_PREFIX));
        let vae = SmallVae::new(
            vc,
            store
                .vb(DType::F32, dev)
                .pp("world_model")
                .pp("obs_encoder")
                .pp("vae"),
        )?;
        Ok(Self {
            store,
            vae,
            vae_cfg: vc.clone(),
            cfg: cfg.clone(),
        })
    }

    /// The codec config being trained.
    pub fn vae_config(&self) -> &pearl_world_model::SmallVaeConfig {
        &self.vae_cfg
    }

    /// Current camera frames (B * cams, 3, S, S).
    fn frames(b: &BatchTensors) -> candle_core::Result<Tensor> {
        let (n, c, ch, h, w) = b.images.dims5()?;
        b.images.reshape((n * c, ch, h, w))
    }
}

impl Stage for VaeStage {
    fn name(&self) -> &'static str {
        "train-vae"
    }
    fn store(&self) -> &ParamStore {
        &self.store
    }
    fn weights_file(&self) -> &'static str {
        VAE_FILE
    }
    fn loss(&self, b: &BatchTensors, _step: u64, rng: &mut Rng) -> anyhow::Result<StepLoss> {
        let l = self.vae.loss(&Self::frames(b)?, rng)?;
        Ok(StepLoss::new(
            l.total,
            vec![("recon".into(), l.recon), ("kl".into(), l.kl)],
        ))
    }
    fn val_loss(&self, b: &BatchTensors, rng: &mut Rng) -> anyhow::Result<f64> {
        Ok(self.vae.loss(&Self::frames(b)?, rng)?.recon)
    }
    fn save(&self, dir: &Path, _step: u64) -> anyhow::Result<()> {
        save_weights_and_config(dir, VAE_FILE, &self.store.trainable_tensors(), &self.cfg)
    }
}

/// File (in the run directory) with the measured latent statistics of a trained small VAE.
pub const LATENT_STATS_FILE: &str = "latent_stats.json";

/// Standard deviation the world model's latents are scaled to. UWM scales SDXL latents to unit
/// variance (`scaling_factor` 0.13025) and then divides by `scale = 3`, so its DiT sees latents
/// of std ~1/3 and DDIM's x0 clip at [-1, 1] sits at ~3 sigma; the small codec reproduces that.
pub const LATENT_TARGET_STD: f64 = 1.0 / 3.0;

/// Statistics of the posterior means of a trained small VAE over held-out (or training) frames.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct LatentStats {
    pub frames: usize,
    pub mean: f64,
    pub std: f64,
    pub per_channel_mean: Vec<f64>,
    pub per_channel_std: Vec<f64>,
    /// `LATENT_TARGET_STD / std`: written into the checkpoint's codec config.
    pub latent_scale: f64,
    /// Fraction of scaled latent elements outside DDIM's x0 clip [-1, 1].
    pub frac_outside_clip: f64,
}

/// Measure the latent range of the trained VAE (posterior means, unscaled) on up to
/// `max_frames` camera frames of the held-out episodes (training rows if none are held out),
/// set `latent_scale` so the scaled latents have std [`LATENT_TARGET_STD`], rewrite the
/// checkpoint's config with it and write [`LATENT_STATS_FILE`] into the run directory.
pub fn calibrate_latent_scale(
    stage: &VaeStage,
    data: &super::data::DataSetup,
    args: &super::StageArgs,
    max_frames: usize,
) -> anyhow::Result<LatentStats> {
    let rows = if data.val_rows.is_empty() {
        &data.train_rows
    } else {
        &data.val_rows
    };
    if rows.is_empty() {
        anyhow::bail!("no frames to measure the VAE's latents on");
    }
    let builder = data.builder(pearl_data::ImageMode::Plain)?;
    let cams = data.spec.cameras.len().max(1);
    let n_rows = (max_frames / cams).clamp(1, rows.len());
    let stride = (rows.len() / n_rows).max(1);
    let picked: Vec<usize> = rows.iter().step_by(stride).take(n_rows).copied().collect();
    let c = stage.vae_config().latent_channels;
    let (mut sum, mut sq, mut n) = (vec![0f64; c], vec![0f64; c], 0usize);
    let mut all: Vec<f32> = vec![];
    for (i, chunk) in picked.chunks(16).enumerate() {
        let b = pearl_data::loader::build_batch(&builder, i as u64, chunk, args.seed)?
            .to_tensors(&args.device)?;
        let (mean, _) = stage.vae.posterior(&VaeStage::frames(&b)?)?;
        let m = mean
            .transpose(0, 1)?
            .flatten_from(1)?
            .to_dtype(DType::F32)?;
        let v: Vec<Vec<f32>> = m.to_vec2()?;
        for (ch, vals) in v.iter().enumerate() {
            for &x in vals {
                sum[ch] += x as f64;
                sq[ch] += (x as f64) * (x as f64);
            }
        }
        n += v[0].len();
        all.extend(v.into_iter().flatten());
    }
    let nf = n as f64;
    let per_channel_mean: Vec<f64> = sum.iter().map(|s| s / nf).collect();
    let per_channel_std: Vec<f64> = sq
        .iter()
        .zip(&per_channel_mean)
        .map(|(q, m)| (q / nf - m * m).max(0.0).sqrt())
        .collect();
    let mean = sum.iter().sum::<f64>() / (nf * c as f64);
    let var = sq.iter().sum::<f64>() / (nf * c as f64) - mean * mean;
    let std = var.max(1e-12).sqrt();
    let latent_scale = LATENT_TARGET_STD / std;
    let outside = all
        .iter()
        .filter(|&&x| (x as f64 * latent_scale).abs() > 1.0)
        .count();
    let stats = LatentStats {
        frames: picked.len() * cams,
        mean,
        std,
        per_channel_mean,
        per_channel_std,
        latent_scale,
        frac_outside_clip: outside as f64 / all.len().max(1) as f64,
    };
    let ckpt = super::runner::checkpoint_dir(&args.out);
    let mut cfg = pearl_model::checkpoint::read_config(&ckpt)?;
    match &mut cfg.world_model.codec {
        CodecConfig::Small(vc) => vc.latent_scale = latent_scale,
        other => anyhow::bail!("checkpoint codec {other:?} is not the small VAE"),
    }
    pearl_nn::io::write_bytes_atomic(&ckpt.join(CONFIG_FILE), cfg.to_json()?.as_bytes())?;
    pearl_nn::io::write_bytes_atomic(
        &args.out.join(LATENT_STATS_FILE),
        serde_json::to_string_pretty(&stats)?.as_bytes(),
    )?;
    Ok(stats)
}

/// `pearl train-vae`: the VAE stage on `args`' datasets (the world-model section replaced by
/// the `UwmConfig` JSON at `world_model_config`, if any), then [`calibrate_latent_scale`] on
/// up to 2048 frames.
pub fn train(args: &StageArgs, world_model_config: Option<&Path>) -> anyhow::Result<LatentStats> {
    let data = super::data::setup_with_world_model(args, world_model_config)?;
    let stage = VaeStage::new(&data.cfg, args.seed, &args.device)?;
    super::runner::run(
        &stage,
        &data,
        args,
        Optimisation::supervised(args, &data.cfg),
    )?;
    calibrate_latent_scale(&stage, &data, args, 2048)
}
