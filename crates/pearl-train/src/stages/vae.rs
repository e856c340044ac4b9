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

use super::runner::{Stage, StepLoss};

pub const VAE_FILE: &str = "vae.safetensors";
pub const VAE_PREFIX: &str = "world_model.obs_encoder.vae.";

pub struct VaeStage {
    store: ParamStore,
    vae: SmallVae,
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
            cfg: cfg.clone(),
        })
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
        candle_core::safetensors::save(&self.store.trainable_tensors(), dir.join(VAE_FILE))?;
        std::fs::write(dir.join(CONFIG_FILE), self.cfg.to_json()?)?;
        Ok(())
    }
}
