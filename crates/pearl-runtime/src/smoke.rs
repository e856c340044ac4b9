//! Action chunks on generated observations: `pearl act`'s smoke test of a checkpoint
//! ([`synthetic_chunk`]) or of a preset's fresh weights ([`random_init_chunk`]).

use candle_core::{DType, Device};
use pearl_model::params::trainable_sft;
use pearl_model::synthetic::synthetic_input;
use pearl_model::{ForwardOptions, PearlConfig, PearlPolicy};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use pearl_serve::ImageU8;

use crate::Policy;

/// `policy`'s chunk (robot units) for one frame per camera of pixels drawn from `seed`, the
/// state at zero and `prompt`.
pub fn synthetic_chunk(policy: &Policy, seed: u64, prompt: &str) -> anyhow::Result<Vec<Vec<f32>>> {
    let meta = policy.metadata();
    let s = meta.image_size;
    let mut rng = Rng::new(seed);
    let frames = (0..meta.cameras.len())
        .map(|_| {
            let px: Vec<u8> = rng
                .uniform_vec(s * s * 3, 0.0, 255.0)
                .into_iter()
                .map(|x| x as u8)
                .collect();
            ImageU8::new(s, s, px)
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let obs = policy.observation(frames, vec![0.0; meta.state_dim], prompt);
    policy.act(&obs)
}

/// One forward of `cfg`'s freshly initialised weights (seeded by `seed`) on
/// [`synthetic_input`] with `k` refinement rounds (default: the config's): the chunk in
/// normalised units and the `K` used.
pub fn random_init_chunk(
    cfg: &PearlConfig,
    seed: u64,
    k: Option<usize>,
    dev: &Device,
) -> anyhow::Result<(Vec<Vec<f32>>, usize)> {
    let store = ParamStore::new(seed, trainable_sft);
    let policy = PearlPolicy::new(cfg, store.vb(DType::F32, dev))?;
    let k = k.unwrap_or(cfg.refine.k);
    let mut rng = Rng::new(seed);
    let input = synthetic_input(cfg, 1, 12, &mut rng, dev)?;
    let opts = ForwardOptions {
        k,
        train: false,
        plan_noise: true,
    };
    let out = policy.forward(&input, opts, &mut rng)?;
    Ok((out.actions.squeeze(0)?.to_vec2::<f32>()?, k))
}
