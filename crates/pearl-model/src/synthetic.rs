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
