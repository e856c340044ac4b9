//! `c_k` before RL (paper App. B.1): `c_k = EMA[RMS(w_k mu_SFT(x_k))] + eps_c` on frozen SFT
//! rollouts, estimated once and stored with the run (`write_back_scale.json`).

use std::path::Path;

use pearl_data::BatchTensors;
use pearl_model::PearlPolicy;
use pearl_nn::rng::Rng;
use pearl_rl::{RlConfig, WriteBackScale};

use super::collect::base_path;
use super::prompt_input;

/// File of the estimate inside the run directory (and every RL checkpoint).
pub const WRITE_BACK_FILE: &str = "write_back_scale.json";

/// Run the frozen SFT policy's deterministic refinement on `batches` and feed every round's
/// residual `mu_SFT(x_k)` into a [`WriteBackScale`]. Plan and rollout noise come from
/// `Rng::derive(seed, "c_k/<i>")`, so the estimate is a function of the seed and the batches.
pub fn estimate_write_back_scale<'a>(
    policy: &PearlPolicy,
    batches: impl IntoIterator<Item = &'a BatchTensors>,
    rl: &RlConfig,
    seed: u64,
    bos_id: u32,
    pad_id: u32,
) -> anyhow::Result<WriteBackScale> {
    let k_rounds = policy.config().refine.k;
    if k_rounds == 0 {
        anyhow::bail!("CRG-PRL needs K >= 1 refinement rounds (the checkpoint has K = 0)");
    }
    let mut scale = WriteBackScale::from_config(k_rounds, rl)?;
    let w = policy.refinement().schedule.write_backs();
    let wm = policy.world_model().as_ref();
    for (i, b) in batches.into_iter().enumerate() {
        let mut rng = Rng::derive(seed, &format!("c_k/{i}"));
        let input = prompt_input(b, bos_id, pad_id)?;
        let noise = policy.rollout_noise(b.images.dim(0)?, &mut rng, candle_core::DType::F32)?;
        let base = base_path(policy, &input, wm, &noise, &mut rng)?;
        for (k, st) in base.states.iter().enumerate() {
            scale.update(k, &st.mu, w[k])?;
        }
    }
    scale.finish()?; // every round has data
    Ok(scale)
}

pub fn save(scale: &WriteBackScale, dir: &Path) -> anyhow::Result<()> {
    pearl_nn::io::write_json_atomic(&dir.join(WRITE_BACK_FILE), scale)
}

pub fn load(dir: &Path) -> anyhow::Result<WriteBackScale> {
    pearl_nn::io::read_json(&dir.join(WRITE_BACK_FILE))
}
