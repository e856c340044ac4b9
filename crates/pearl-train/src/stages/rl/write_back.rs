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

/// Record in the manifest of RL checkpoint `dir` the SHA-256 of its side files (config,
/// statistics, tokenizer, `rl_config.json`, `write_back_scale.json`), next to the weights'
/// (written by `checkpoint::save_weights`) and the optimizer's (by the runner).
pub fn record_checkpoint_hashes(dir: &Path) -> anyhow::Result<()> {
    use pearl_model::checkpoint::{record_hash, CONFIG_FILE, STATS_FILE, TOKENIZER_FILE};
    for f in [
        CONFIG_FILE,
        STATS_FILE,
        TOKENIZER_FILE,
        super::RL_CONFIG_FILE,
        WRITE_BACK_FILE,
    ] {
        if dir.join(f).is_file() {
            record_hash(dir, f)?;
        }
    }
    Ok(())
}

/// `c_k` of an RL run being resumed from `run_dir`: the copy in the checkpoint the runner
/// resumes from ([`runner::resume_dir`](crate::stages::runner::resume_dir)), verified against
/// the hash its manifest records (a damaged file is refused by name; the runner then verifies
/// the rest of the checkpoint). A checkpoint without the file falls back to the run
/// directory's copy.
pub fn load_for_resume(run_dir: &Path) -> anyhow::Result<WriteBackScale> {
    use pearl_model::checkpoint::{read_manifest, verify_hashes_where};
    let dir = crate::stages::runner::resume_dir(run_dir)?;
    if !dir.join(WRITE_BACK_FILE).is_file() {
        return load(run_dir);
    }
    let manifest = read_manifest(&dir)?;
    verify_hashes_where(&dir, &manifest, |rel| rel == WRITE_BACK_FILE)?;
    if !manifest.hashes.contains_key(WRITE_BACK_FILE) {
        tracing::warn!(
            "{}: its manifest records no hash for {WRITE_BACK_FILE} (an older checkpoint): read \
             unverified",
            dir.display()
        );
    }
    load(&dir)
}

#[cfg(test)]
mod tests {
    use super::*;
    use pearl_model::checkpoint::{Manifest, MANIFEST_FILE};

    /// An RL checkpoint's side files (no weights: the weights' hash is the model crate's).
    fn fake_checkpoint(run: &Path) -> std::path::PathBuf {
        let dir = crate::stages::runner::checkpoint_dir(run);
        std::fs::create_dir_all(&dir).unwrap();
        let m = Manifest::new(3, Default::default());
        std::fs::write(dir.join(MANIFEST_FILE), serde_json::to_string(&m).unwrap()).unwrap();
        std::fs::write(dir.join("trainer_state.json"), "{}").unwrap();
        let mut scale = WriteBackScale::new(2, 0.9, 1e-3).unwrap();
        scale.ema = vec![0.25, 0.5];
        scale.count = vec![4, 4];
        save(&scale, &dir).unwrap();
        pearl_nn::io::write_json_atomic(
            &dir.join(super::super::RL_CONFIG_FILE),
            &RlConfig::paper(),
        )
        .unwrap();
        record_checkpoint_hashes(&dir).unwrap();
        dir
    }

    #[test]
    fn a_damaged_rl_checkpoint_is_refused_on_resume() {
        let run = tempfile::tempdir().unwrap();
        let dir = fake_checkpoint(run.path());
        let m = pearl_model::checkpoint::read_manifest(&dir).unwrap();
        assert!(m.hashes.contains_key(WRITE_BACK_FILE), "{:?}", m.hashes);
        assert!(m.hashes.contains_key(super::super::RL_CONFIG_FILE));
        let ok = load_for_resume(run.path()).unwrap();
        assert_eq!(ok.ema, vec![0.25, 0.5]);
        // Still valid JSON, another c_k: refused by its hash.
        let p = dir.join(WRITE_BACK_FILE);
        let text = std::fs::read_to_string(&p).unwrap().replace("0.25", "0.75");
        std::fs::write(&p, text).unwrap();
        let e = format!("{:#}", load_for_resume(run.path()).unwrap_err());
        assert!(e.contains(WRITE_BACK_FILE), "{e}");
        // The files beside it: refused by the manifest check the runner's resume runs.
        let dir = fake_checkpoint(run.path());
        let p = dir.join(super::super::RL_CONFIG_FILE);
        let mut b = std::fs::read(&p).unwrap();
        b.push(b' ');
        std::fs::write(&p, b).unwrap();
        let m = pearl_model::checkpoint::read_manifest(&dir).unwrap();
        let e = format!(
            "{:#}",
            pearl_model::checkpoint::verify_hashes(&dir, &m).unwrap_err()
        );
        assert!(e.contains(super::super::RL_CONFIG_FILE), "{e}");
    }
}
