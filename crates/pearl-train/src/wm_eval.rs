//! `pearl wm-eval`: does the small world model imagine the future, and does the policy's plan
//! steer it?
//!
//! On held-out episodes (the same seeded episode split the training stages use), from the real
//! observation window the world model imagines the future with the policy's rollout
//! (`imagine`: 10 DDIM steps, action channel at `rollout_action_t`, a seeded template), and the
//! decoded frames are compared with the real future frames (pixel MSE in [0, 1], all views and
//! frames). Baselines: the codec's own reconstruction of the real future (`vae_recon_mse`, the
//! floor), the current frame as the prediction (`copy_current_mse`), the real future of another
//! held-out sample of the same task (`mismatched_future_mse`) and the mean future frame
//! (`mean_frame_mse`). `denoise_mse` is the sanity check: DDIM started from the real future
//! latent noised to `denoise_t` must land near the real future.

use candle_core::{DType, Tensor};
use pearl_model::PearlPolicy;
use pearl_nn::rng::Rng;
use pearl_world_model::{LatentWorldModel, SmallVae, Uwm};
use serde::Serialize;

use crate::stages::data::DataSetup;

/// What to evaluate.
#[derive(Clone, Debug)]
pub struct WmEvalConfig {
    /// Held-out samples (frames), spread evenly over the held-out rows.
    pub samples: usize,
    pub batch_size: usize,
    pub seed: u64,
    /// Start of the denoising sanity check (an inference timestep, e.g. 50).
    pub denoise_t: usize,
}

impl Default for WmEvalConfig {
    fn default() -> Self {
        Self {
            samples: 64,
            batch_size: 16,
            seed: 0,
            denoise_t: 50,
        }
    }
}

/// The report (`--json` prints it).
#[derive(Clone, Debug, Serialize)]
pub struct WmEvalReport {
    pub episodes: usize,
    pub samples: usize,
    pub imagined_mse: f64,
    pub vae_recon_mse: f64,
    pub copy_current_mse: f64,
    /// Over the samples that have a same-task donor from another held-out episode.
    pub mismatched_future_mse: f64,
    pub mismatched_samples: usize,
    pub mean_frame_mse: f64,
    pub psnr_imagined: f64,
    pub psnr_copy_current: f64,
    pub denoise_t: usize,
    pub denoise_mse: f64,
    /// Per view (third-person, wrist): imagined / copy-current MSE.
    pub imagined_mse_per_view: Vec<f64>,
    pub copy_current_mse_per_view: Vec<f64>,
    pub vae_recon_mse_per_view: Vec<f64>,
    /// `--policy`: RMS change of the imagined latent with another sample's plan, divided by the
    /// change with another sample's anchor (`pearl_model::refine::diagnostics`).
    pub plan_sensitivity: Option<f64>,
    pub plan_swap_rms: Option<f64>,
    pub anchor_swap_rms: Option<f64>,
    /// `--policy` at its K > 0: RMS of the rounds' edit `z_K - z_0`, RMS change of `z_K` with
    /// another rollout template, and their ratio over sqrt 2 (the edit's share of template noise;
    /// `pearl_model::refine::diagnostics::EditSpread`).
    pub edit_rms: Option<f64>,
    pub edit_template_rms: Option<f64>,
    pub edit_noise_ratio: Option<f64>,
    /// The same template change at round 0: RMS change of the imagined latent, of the
    /// FutureEncoder's summary tokens, and the summary tokens' RMS.
    pub future_template_rms: Option<f64>,
    pub summary_template_rms: Option<f64>,
    pub summary_rms: Option<f64>,
    /// RMS change of `z_K` with a zero future, over `edit_rms`: how much of the edit reads the
    /// future at all.
    pub edit_future_share: Option<f64>,
    /// `--policy`, at any K: the held-out action MSE of the checkpoint as it is served (its K,
    /// its configured future; normalised units, the whole chunk, plan noise on): a K = 0 trunk
    /// and a K > 0 policy on one scale. At K > 0 it equals `action_mse_imagined` for a policy
    /// that reads the imagined future (the same draws).
    pub action_mse: Option<f64>,
    /// `--policy` at its K > 0: the held-out action MSE (normalised units, the whole chunk, the
    /// same plan noise and template) with the FutureEncoder reading the imagined future, a
    /// zero future, and the sample's recorded future (`FutureControl::Real`): what each future
    /// is worth to this checkpoint.
    pub action_mse_imagined: Option<f64>,
    pub action_mse_zeros: Option<f64>,
    pub action_mse_real: Option<f64>,
    /// `--policy` at its K > 0: `[scale, held-out action MSE]` with every write-back
    /// `w_k delta_k` multiplied by `scale` (`EDIT_SCALES`; imagined future, the same draws as
    /// `action_mse_imagined`, which scale 1 reproduces): does the edit's direction help at
    /// another size? Scale 0 runs the rounds and keeps the initial plan.
    pub action_mse_by_edit_scale: Option<Vec<[f64; 2]>>,
}

/// The write-back scales of `action_mse_by_edit_scale`.
pub const EDIT_SCALES: [f64; 6] = [0.0, 1.0, 2.0, 4.0, 8.0, 16.0];

/// Held-out frames, their real and imagined futures (for the figure).
pub struct WmEvalFrames {
    /// (B, V, F, 3, S, S)
    pub real: Tensor,
    pub imagined: Tensor,
}

pub fn psnr(mse: f64) -> f64 {
    10.0 * (1.0 / mse.max(1e-12)).log10()
}

/// Sum of squared errors per (sample, view) of two (B, V, F, 3, S, S) tensors, and the number
/// of elements per (sample, view).
fn sq_err(a: &Tensor, b: &Tensor) -> anyhow::Result<(Vec<Vec<f64>>, usize)> {
    let (n, v) = (a.dim(0)?, a.dim(1)?);
    let per = a.elem_count() / (n * v);
    let e = (a.to_dtype(DType::F32)? - b.to_dtype(DType::F32)?)?
        .sqr()?
        .reshape((n, v, per))?
        .sum(2)?
        .to_dtype(DType::F64)?
        .to_vec2::<f64>()?;
    Ok((e, per))
}

#[derive(Default)]
struct Acc {
    per_view: Vec<f64>,
    count: usize,
    elems: usize,
}

impl Acc {
    fn add(&mut self, e: &[Vec<f64>], per: usize, rows: impl Iterator<Item = usize>) {
        for r in rows {
            if self.per_view.is_empty() {
                self.per_view = vec![0.0; e[r].len()];
            }
            for (v, x) in e[r].iter().enumerate() {
                self.per_view[v] += x;
            }
            self.count += 1;
        }
        self.elems = per;
    }
    fn mse(&self) -> f64 {
        self.per_view.iter().sum::<f64>()
            / (self.count * self.elems * self.per_view.len()).max(1) as f64
    }
    fn mse_per_view(&self) -> Vec<f64> {
        self.per_view
            .iter()
            .map(|s| s / (self.count * self.elems).max(1) as f64)
            .collect()
    }
}

/// Evaluate `uwm` on the held-out rows of `data`; with `policy`, also its plan sensitivity.
pub fn evaluate(
    uwm: &Uwm<SmallVae>,
    data: &DataSetup,
    cfg: &WmEvalConfig,
    policy: Option<&PearlPolicy>,
    dev: &candle_core::Device,
) -> anyhow::Result<(WmEvalReport, WmEvalFrames)> {
    let rows = &data.val_rows;
    if rows.is_empty() {
        anyhow::bail!("the dataset has no held-out episodes to evaluate on (too few episodes?)");
    }
    let n = cfg.samples.clamp(1, rows.len());
    let stride = rows.len() as f64 / n as f64;
    let picked: Vec<usize> = (0..n).map(|i| rows[(i as f64 * stride) as usize]).collect();
    let builder = data.builder(pearl_data::ImageMode::Eval)?;
    let wcfg = uwm.config();
    let (views, frames) = (wcfg.num_views, wcfg.num_frames);
    let mut real_all = vec![];
    let mut imagined_all = vec![];
    let (mut img, mut rec, mut copy, mut den) = (
        Acc::default(),
        Acc::default(),
        Acc::default(),
        Acc::default(),
    );
    let mut tasks = vec![];
    let mut episodes = vec![];
    let mut ps = (0.0, 0.0, 0usize);
    let mut edit = (0.0, 0.0, 0usize);
    let mut chain = [0.0f64; 4];
    let mut actions = [0.0f64; 3];
    let mut by_scale = [0.0f64; EDIT_SCALES.len()];
    let mut served = (0.0f64, 0usize);
    let mut bar = crate::progress::TrainProgress::new(picked.len() as u64, 0);
    let mut done = 0u64;
    for (bi, chunk) in picked.chunks(cfg.batch_size.max(2)).enumerate() {
        let batch = pearl_data::loader::build_batch(&builder, bi as u64, chunk, cfg.seed)?;
        tasks.extend(batch.tasks.iter().map(|&t| t as usize));
        episodes.extend(batch.episodes.iter().map(|&e| e as usize));
        let b = batch.to_tensors(dev)?;
        let bsz = chunk.len();
        let cond = uwm.encode_condition(&b.teacher, false)?;
        let mut rng = Rng::derive(cfg.seed, &format!("wm-eval/{bi}"));
        let noise = uwm.rollout_noise(bsz, &mut rng)?;
        let imagined = uwm.decode_frames(&uwm.imagine(&cond, &noise, false)?)?;
        let future_lat = uwm.encode_frames(&b.future)?;
        let recon = uwm.decode_frames(&future_lat)?;
        let denoised =
            uwm.decode_frames(&uwm.denoise_from(&cond, &future_lat, cfg.denoise_t, &noise)?)?;
        // The current frame (last of the teacher window) of each view, repeated F times.
        let s = b.teacher.dim(3)?;
        let teacher = b.teacher.reshape((bsz, views, frames, 3, s, s))?;
        let current = teacher
            .narrow(2, frames - 1, 1)?
            .repeat((1, 1, frames, 1, 1, 1))?;
        for (acc, pred) in [
            (&mut img, &imagined),
            (&mut rec, &recon),
            (&mut copy, &current),
            (&mut den, &denoised),
        ] {
            let (e, per) = sq_err(pred, &b.future)?;
            acc.add(&e, per, 0..bsz);
        }
        // Plan sensitivity needs a donor row: a last batch of one row is skipped.
        if let Some(p) = policy.filter(|_| bsz >= 2) {
            let input = crate::stages::sft::policy_input(&b, DType::F32, data.bos_id, data.pad_id)?;
            let s = p.plan_sensitivity(&input, &mut rng)?;
            ps.0 += s.plan_swap_rms * bsz as f64;
            ps.1 += s.anchor_swap_rms * bsz as f64;
            ps.2 += bsz;
            let k = p.config().refine.k;
            // Held-out action MSE (summed over rows) of `p` reading `control` (None: its
            // configured future) with its write-back scaled by `scale`; one stream per batch,
            // so every variant sees the same plan noise and rollout template.
            let ar = |control: Option<pearl_model::refine::FutureControl>,
                      scale: f64|
             -> anyhow::Result<f64> {
                let mut r = Rng::derive(cfg.seed, &format!("wm-eval/actions/{bi}"));
                let opts = pearl_model::ForwardOptions::noisy(k, false);
                let out = match control {
                    None => p.forward(&input, opts, &mut r)?,
                    Some(c) => p.forward_under_scaled(c, scale, &input, opts, &mut r)?,
                };
                let mse = (out.actions.to_dtype(DType::F32)? - &b.actions)?
                    .sqr()?
                    .mean_all()?
                    .to_dtype(DType::F64)?
                    .to_scalar::<f64>()?;
                Ok(mse * bsz as f64)
            };
            served.0 += ar(None, 1.0)?;
            served.1 += bsz;
            if k > 0 {
                // Its own stream, so the other figures keep their draws.
                let mut er = Rng::derive(cfg.seed, &format!("wm-eval/edit/{bi}"));
                let e = p.edit_spread(&input, k, &mut er)?;
                edit.0 += e.edit_rms.powi(2) * bsz as f64;
                edit.1 += e.template_rms.powi(2) * bsz as f64;
                edit.2 += bsz;
                use pearl_model::refine::FutureControl as F;
                for (acc, c) in actions.iter_mut().zip([F::Imagined, F::Zeros, F::Real]) {
                    *acc += ar(Some(c), 1.0)?;
                }
                for (acc, &scale) in by_scale.iter_mut().zip(&EDIT_SCALES) {
                    *acc += ar(Some(F::Imagined), scale)?;
                }
                for (acc, v) in chain.iter_mut().zip([
                    e.future_template_rms,
                    e.summary_template_rms,
                    e.summary_rms,
                    e.zero_future_rms,
                ]) {
                    *acc += v.powi(2) * bsz as f64;
                }
            }
        }
        real_all.push(b.future.to_dtype(DType::F32)?);
        imagined_all.push(imagined.to_dtype(DType::F32)?);
        done += bsz as u64;
        bar.update(done, img.mse(), bsz);
    }
    bar.finish();
    let real = Tensor::cat(&real_all, 0)?;
    let imagined = Tensor::cat(&imagined_all, 0)?;
    // Mean future frame over the held-out samples, per (view, frame).
    let mean = real
        .mean_keepdim(0)?
        .broadcast_as(real.shape())?
        .contiguous()?;
    let mut meanf = Acc::default();
    let (e, per) = sq_err(&mean, &real)?;
    meanf.add(&e, per, 0..real.dim(0)?);
    // Same task, another held-out episode: the first such sample after i (cyclically).
    let mut donors = vec![];
    for i in 0..tasks.len() {
        let j = (1..tasks.len())
            .map(|d| (i + d) % tasks.len())
            .find(|&j| tasks[j] == tasks[i] && episodes[j] != episodes[i]);
        if let Some(j) = j {
            donors.push((i as u32, j as u32));
        }
    }
    let mut mism = Acc::default();
    if !donors.is_empty() {
        let dev = real.device();
        let a = Tensor::new(donors.iter().map(|d| d.0).collect::<Vec<_>>(), dev)?;
        let c = Tensor::new(donors.iter().map(|d| d.1).collect::<Vec<_>>(), dev)?;
        let (e, per) = sq_err(&real.index_select(&c, 0)?, &real.index_select(&a, 0)?)?;
        mism.add(&e, per, 0..donors.len());
    }
    let mut eps: Vec<usize> = episodes.clone();
    eps.sort_unstable();
    eps.dedup();
    let report = WmEvalReport {
        episodes: eps.len(),
        samples: picked.len(),
        imagined_mse: img.mse(),
        vae_recon_mse: rec.mse(),
        copy_current_mse: copy.mse(),
        mismatched_future_mse: if donors.is_empty() {
            f64::NAN
        } else {
            mism.mse()
        },
        mismatched_samples: donors.len(),
        mean_frame_mse: meanf.mse(),
        psnr_imagined: psnr(img.mse()),
        psnr_copy_current: psnr(copy.mse()),
        denoise_t: cfg.denoise_t,
        denoise_mse: den.mse(),
        imagined_mse_per_view: img.mse_per_view(),
        copy_current_mse_per_view: copy.mse_per_view(),
        vae_recon_mse_per_view: rec.mse_per_view(),
        plan_sensitivity: (ps.2 > 0).then(|| ps.0 / ps.1.max(1e-12)),
        plan_swap_rms: (ps.2 > 0).then(|| ps.0 / ps.2 as f64),
        anchor_swap_rms: (ps.2 > 0).then(|| ps.1 / ps.2 as f64),
        edit_rms: (edit.2 > 0).then(|| (edit.0 / edit.2 as f64).sqrt()),
        edit_template_rms: (edit.2 > 0).then(|| (edit.1 / edit.2 as f64).sqrt()),
        edit_noise_ratio: (edit.2 > 0 && edit.0 > 0.0)
            .then(|| (edit.1 / edit.0).sqrt() / std::f64::consts::SQRT_2),
        future_template_rms: (edit.2 > 0).then(|| (chain[0] / edit.2 as f64).sqrt()),
        summary_template_rms: (edit.2 > 0).then(|| (chain[1] / edit.2 as f64).sqrt()),
        summary_rms: (edit.2 > 0).then(|| (chain[2] / edit.2 as f64).sqrt()),
        edit_future_share: (edit.2 > 0 && edit.0 > 0.0).then(|| (chain[3] / edit.0).sqrt()),
        action_mse: (served.1 > 0).then(|| served.0 / served.1 as f64),
        action_mse_imagined: (edit.2 > 0).then(|| actions[0] / edit.2 as f64),
        action_mse_zeros: (edit.2 > 0).then(|| actions[1] / edit.2 as f64),
        action_mse_real: (edit.2 > 0).then(|| actions[2] / edit.2 as f64),
        action_mse_by_edit_scale: (edit.2 > 0).then(|| {
            EDIT_SCALES
                .iter()
                .zip(&by_scale)
                .map(|(&scale, &sum)| [scale, sum / edit.2 as f64])
                .collect()
        }),
    };
    Ok((report, WmEvalFrames { real, imagined }))
}

/// `pearl wm-eval` on a finished `train-wm` run.
#[derive(Clone, Debug)]
pub struct WmEvalRun {
    /// The `train-wm` run directory.
    pub world_model: std::path::PathBuf,
    /// LeRobot v3 dataset; its held-out episodes (seeded split, as in training) are evaluated.
    pub dataset: std::path::PathBuf,
    /// A trained policy (run or checkpoint directory) whose plan sensitivity to report.
    pub policy: Option<std::path::PathBuf>,
    pub eval: WmEvalConfig,
    /// Write `wm_eval.json` and `wm_eval.png` (real | imagined futures) here.
    pub out: Option<std::path::PathBuf>,
    /// Also write the latents of every dataset row here (`crate::wm_latents`).
    pub dump_latents: Option<std::path::PathBuf>,
    /// Dump only the held-out episodes' rows.
    pub dump_held_out: bool,
    /// Where the world model (and the policy) run.
    pub device: candle_core::Device,
}

/// [`evaluate`] the world model of `r.world_model` on the held-out episodes of `r.dataset`
/// (with the plan sensitivity of `r.policy`, which must have been trained on that dataset);
/// with `r.out`, write `wm_eval.json` and the figure `wm_eval.png` (up to 8 samples) there.
pub fn run(r: &WmEvalRun) -> anyhow::Result<WmEvalReport> {
    let dev = r.device.clone();
    let (cfg, uwm) = crate::stages::world_model::load_world_model(&r.world_model, &dev)?;
    let mut sa = crate::stages::StageArgs::new(
        &cfg.preset,
        r.dataset.clone(),
        1,
        r.out.clone().unwrap_or_default(),
    );
    sa.seed = r.eval.seed;
    // setup() writes the statistics / tokenizer it derives; they are not needed afterwards.
    // Without --out they go to a private temporary directory (unique, 0700), removed after.
    let scratch = tempfile::tempdir()?;
    let artifacts = match &r.out {
        Some(o) => o.join("artifacts"),
        None => scratch.path().to_path_buf(),
    };
    let data = crate::stages::data::setup(&sa, &artifacts)?;
    drop(scratch);
    let policy = match &r.policy {
        Some(p) => {
            let dir = pearl_model::checkpoint::resolve_dir(p);
            let l = pearl_model::checkpoint::load(&dir, None, |_: &str| false, DType::F32, &dev)?;
            if l.cfg.backbone.llm.vocab_size != data.cfg.backbone.llm.vocab_size {
                anyhow::bail!(
                    "policy {} has vocabulary {} but {} gives {}: was it trained on this dataset?",
                    dir.display(),
                    l.cfg.backbone.llm.vocab_size,
                    r.dataset.display(),
                    data.cfg.backbone.llm.vocab_size
                );
            }
            Some(l.policy)
        }
        None => None,
    };
    let (report, frames) = evaluate(&uwm, &data, &r.eval, policy.as_ref(), &dev)?;
    if let Some(dir) = &r.dump_latents {
        let d = crate::wm_latents::dump_latents(
            &uwm,
            policy.as_ref(),
            &data,
            &r.dataset,
            &crate::wm_latents::DumpOptions {
                batch_size: r.eval.batch_size,
                seed: r.eval.seed,
                held_out_only: r.dump_held_out,
            },
            dir,
            &dev,
        )?;
        eprintln!(
            "wrote the latents of {} rows ({} + {} values each) to {}",
            d.rows,
            d.current_dim,
            d.future_dim,
            dir.display()
        );
    }
    if let Some(out) = &r.out {
        std::fs::create_dir_all(out)?;
        pearl_nn::io::write_json_atomic(&out.join("wm_eval.json"), &report)?;
        let n = frames.real.dim(0)?.min(8);
        crate::imagery::save_pair_sheet(
            &frames.real.narrow(0, 0, n)?,
            &frames.imagined.narrow(0, 0, n)?,
            &out.join("wm_eval.png"),
        )?;
    }
    Ok(report)
}
