//! `pearl wm-eval --dump-latents DIR`: the world model's latents of every dataset row (or of the
//! held-out episodes' rows, `--dump-held-out`), as
//! NumPy arrays, for probes outside the policy (`scripts/future_information.py --latents`).
//!
//! The question they answer: does the codec's latent of a frame still hold what the policy
//! needs from it (where the hand is, to about a centimetre), and does the imagined latent hold
//! it? Per row t of the first dataset (every episode, training and held-out alike; the probe
//! splits by episode):
//!
//! * `current_latents.npy`: the codec's latent of frame t (the last frame of the observation
//!   window), all views: `(N, V * C * h * w)`;
//! * `future_latents.npy`: the codec's latent of the recorded future frames t+H, t+H+1 (what
//!   `FutureControl::Real` feeds the FutureEncoder): `(N, V * C * F * h * w)`;
//! * `imagined_latents.npy`: the world model's imagination of them from the real window, with
//!   the rollout the policy uses (a seeded template per batch), same shape;
//! * `episode_index.npy`, `frame_index.npy` (within the episode), `index.npy` (the dataset
//!   row): `(N,)` float32, to join with the dataset's rows; `held_out.npy`: 1 for the rows of
//!   the episodes the seeded split holds out (a policy trained with the same `--seed` never
//!   trained on them), else 0;
//! * with a policy (`pearl wm-eval --policy CKPT --dump-latents DIR`): `policy_chunks.npy`, the
//!   policy's action chunk for the row (its own K, plan noise and rollout template seeded per
//!   batch, normalised units) and `action_chunks.npy`, the recorded chunk it is trained on, both
//!   `(N, H * D)`: a probe fits the policy's residual from the latents, which says whether a
//!   future holds what this policy does not already get from its observation;
//! * `latents.json`: shapes, the world model's latent layout, the dataset.

use std::path::Path;

use candle_core::{DType, Tensor};
use pearl_model::{ForwardOptions, PearlPolicy};
use pearl_nn::rng::Rng;
use pearl_world_model::{LatentWorldModel, SmallVae, Uwm};
use serde::Serialize;

use crate::stages::data::DataSetup;

/// What `latents.json` records.
#[derive(Clone, Debug, Serialize)]
pub struct LatentDump {
    pub rows: usize,
    /// `[V, C, F, h, w]` of one imagined / future latent.
    pub latent_shape: [usize; 5],
    pub current_dim: usize,
    pub future_dim: usize,
    pub seed: u64,
    pub dataset: String,
    /// `H * D` of `policy_chunks.npy` / `action_chunks.npy`; 0 without a policy.
    pub chunk_dim: usize,
}

fn flatten(t: &Tensor) -> anyhow::Result<Vec<f32>> {
    Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
}

fn write_npy(path: &Path, shape: &[usize], data: &[f32]) -> anyhow::Result<()> {
    let bytes = pearl_rl::npy::encode_f32(shape, data)?;
    pearl_nn::io::write_bytes_atomic(path, &bytes)
}

/// How [`dump_latents`] runs.
#[derive(Clone, Debug)]
pub struct DumpOptions {
    pub batch_size: usize,
    /// Seeds the rollout templates and the policy's draws, per batch.
    pub seed: u64,
    /// Only the rows of the held-out episodes (all the policy-residual probe reads).
    pub held_out_only: bool,
}

/// Encode, imagine and write the latents of the rows of `data` into `dir` (with `policy`, its
/// chunks and the recorded ones too).
pub fn dump_latents(
    uwm: &Uwm<SmallVae>,
    policy: Option<&PearlPolicy>,
    data: &DataSetup,
    dataset: &Path,
    o: &DumpOptions,
    dir: &Path,
    dev: &candle_core::Device,
) -> anyhow::Result<LatentDump> {
    let (batch_size, seed) = (o.batch_size, o.seed);
    // The first dataset's rows only: (episode, frame) identifies a row within one dataset.
    let n_first = data.ds.num_frames();
    let train: &[usize] = if o.held_out_only {
        &[]
    } else {
        &data.train_rows
    };
    let mut rows: Vec<usize> = train
        .iter()
        .chain(&data.val_rows)
        .copied()
        .filter(|&r| r < n_first)
        .collect();
    rows.sort_unstable();
    if rows.is_empty() {
        anyhow::bail!("{}: no rows to encode", dataset.display());
    }
    std::fs::create_dir_all(dir)?;
    let builder = data.builder(pearl_data::ImageMode::Eval)?;
    let shape = uwm.latent_shape();
    let [views, _, frames, _, _] = shape;
    let (mut cur, mut fut, mut img, mut eps, mut frs) = (vec![], vec![], vec![], vec![], vec![]);
    let (mut pol, mut act) = (vec![], vec![]);
    let mut bar = crate::progress::TrainProgress::new(rows.len() as u64, 0);
    let mut done = 0u64;
    for (bi, chunk) in rows.chunks(batch_size.max(1)).enumerate() {
        let batch = pearl_data::loader::build_batch(&builder, bi as u64, chunk, seed)?;
        eps.extend(batch.episodes.iter().map(|&e| e as f32));
        for &row in chunk {
            frs.push(data.ds.locate(row)?.1 as f32);
        }
        let b = batch.to_tensors(dev)?;
        let bsz = chunk.len();
        let s = b.teacher.dim(3)?;
        let current = b
            .teacher
            .reshape((bsz, views, frames, 3, s, s))?
            .narrow(2, frames - 1, 1)?;
        // The codec encodes F frames per view at once: repeat the current frame, keep one.
        let current_lat = uwm
            .encode_frames(&current.repeat((1, 1, frames, 1, 1, 1))?)?
            .narrow(3, 0, 1)?;
        cur.extend(flatten(&current_lat)?);
        fut.extend(flatten(&uwm.encode_frames(&b.future)?)?);
        let cond = uwm.encode_condition(&b.teacher, false)?;
        let mut rng = Rng::derive(seed, &format!("wm-latents/{bi}"));
        let noise = uwm.rollout_noise(bsz, &mut rng)?;
        img.extend(flatten(&uwm.imagine(&cond, &noise, false)?)?);
        if let Some(p) = policy {
            let input = crate::stages::sft::policy_input(&b, DType::F32, data.bos_id, data.pad_id)?;
            let mut pr = Rng::derive(seed, &format!("wm-latents/policy/{bi}"));
            let opts = ForwardOptions {
                k: p.config().refine.k,
                train: false,
                plan_noise: true,
            };
            pol.extend(flatten(&p.forward(&input, opts, &mut pr)?.actions)?);
            act.extend(flatten(&b.actions)?);
        }
        let before = done;
        done += bsz as u64;
        bar.update_with(done, bsz, "rows encoded and imagined");
        // A hidden bar (a log file) still gets a line every tenth of the rows.
        let n = rows.len() as u64;
        if bar.is_hidden() && (before * 10 / n != done * 10 / n || done == n) {
            bar.println(format!(
                "latents: {done}/{n} rows ({:.1} rows/s)",
                bar.samples_per_sec()
            ));
        }
    }
    bar.finish();
    let n = rows.len();
    let (cd, fd) = (cur.len() / n, fut.len() / n);
    write_npy(&dir.join("current_latents.npy"), &[n, cd], &cur)?;
    write_npy(&dir.join("future_latents.npy"), &[n, fd], &fut)?;
    write_npy(&dir.join("imagined_latents.npy"), &[n, fd], &img)?;
    write_npy(&dir.join("episode_index.npy"), &[n], &eps)?;
    write_npy(&dir.join("frame_index.npy"), &[n], &frs)?;
    let index: Vec<f32> = rows.iter().map(|&r| r as f32).collect();
    write_npy(&dir.join("index.npy"), &[n], &index)?;
    let val: std::collections::HashSet<usize> = data.val_rows.iter().copied().collect();
    let held: Vec<f32> = rows
        .iter()
        .map(|r| f32::from(u8::from(val.contains(r))))
        .collect();
    write_npy(&dir.join("held_out.npy"), &[n], &held)?;
    let chunk_dim = pol.len() / n;
    if policy.is_some() {
        write_npy(&dir.join("policy_chunks.npy"), &[n, chunk_dim], &pol)?;
        write_npy(&dir.join("action_chunks.npy"), &[n, chunk_dim], &act)?;
    }
    let rep = LatentDump {
        rows: n,
        latent_shape: shape,
        current_dim: cd,
        future_dim: fd,
        seed,
        dataset: dataset.display().to_string(),
        chunk_dim,
    };
    pearl_nn::io::write_json_atomic(&dir.join("latents.json"), &rep)?;
    Ok(rep)
}
