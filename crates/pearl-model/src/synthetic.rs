//! Generated observations for smoke runs (`pearl act --synthetic-obs`) and tests.

use candle_core::{Device, Result, Tensor};
use pearl_nn::rng::Rng;

use crate::config::PearlConfig;
use crate::policy::PolicyInput;

/// A batch of random images in [0, 1], a random normalised history and a random prompt.
pub fn synthetic_input(
    cfg: &PearlConfig,
    batch: usize,
    text_len: usize,
    rng: &mut Rng,
    dev: &Device,
) -> Result<PolicyInput> {
    let s = cfg.image_size;
    let cams = cfg.cameras.len();
    let images = Tensor::from_vec(
        rng.uniform_vec(batch * cams * 3 * s * s, 0.0, 1.0),
        (batch, cams, 3, s, s),
        dev,
    )?;
    let p = cfg.proprio.history;
    let d = cfg.proprio.state_dim;
    let proprio = Tensor::from_vec(
        rng.uniform_vec(batch * p * d, -1.0, 1.0),
        (batch, p, d),
        dev,
    )?;
    let vocab = cfg.backbone.llm.vocab_size;
    let ids: Vec<u32> = (0..batch * text_len)
        .map(|_| (3 + rng.below(vocab.saturating_sub(3).max(1))) as u32)
        .collect();
    let text_ids = Tensor::from_vec(ids, (batch, text_len), dev)?;
    Ok(PolicyInput {
        images,
        proprio,
        text_ids,
        text_len: vec![text_len; batch],
        future: None,
    })
}

/// A random teacher window (B, views * frames, 3, S, S) in [0, 1].
pub fn synthetic_window(
    cfg: &PearlConfig,
    batch: usize,
    rng: &mut Rng,
    dev: &Device,
) -> Result<Tensor> {
    let s = cfg.world_model.obs_encoder.image_size;
    let n = cfg.world_model.num_views * cfg.world_model.num_frames;
    Tensor::from_vec(
        rng.uniform_vec(batch * n * 3 * s * s, 0.0, 1.0),
        (batch, n, 3, s, s),
        dev,
    )
}

/// The small preset shrunk for tests (4-D actions and proprio, a 64-token vocabulary, one LLM
/// layer): every module of the paper's network, fast enough to build per test.
pub fn tiny_config() -> PearlConfig {
    let mut cfg = PearlConfig::small().with_dims(4, 4).with_vocab(64);
    cfg.backbone.llm.num_hidden_layers = 1;
    cfg
}

/// A freshly initialised policy of `cfg` (parameter seed 0, the SFT trainable set), f32 on the CPU.
pub fn tiny_policy(cfg: &PearlConfig) -> anyhow::Result<crate::policy::PearlPolicy> {
    let store = pearl_nn::store::ParamStore::new(0, crate::params::trainable_sft);
    crate::policy::PearlPolicy::new(cfg, store.vb(candle_core::DType::F32, &Device::Cpu))
}
