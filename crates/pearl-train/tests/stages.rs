//! Training stages on a tiny synthetic LeRobot dataset: exact resume, frozen parameters stay
//! put while trainable ones move, checkpoints load into a policy.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use pearl_data::{DatasetWriter, FeatureInfo, Frame, FrameValue, WriterConfig};
use pearl_nn::rng::Rng;
use pearl_train::stages::data::setup;
use pearl_train::stages::runner::{self, checkpoint_dir, Optimisation, Stage};
use pearl_train::stages::sft::SftStage;
use pearl_train::stages::world_model::{WmStart, WorldModelStage};
use pearl_train::stages::StageArgs;
use pearl_train::{AdamWConfig, LrSchedule};

fn write_dataset(dir: &Path) -> anyhow::Result<()> {
    let mut feats = BTreeMap::new();
    for cam in ["observation.images.image", "observation.images.wrist_image"] {
        feats.insert(cam.to_string(), FeatureInfo::new("image", &[64, 64, 3]));
    }
    feats.insert(
        "observation.state".to_string(),
        FeatureInfo::new("float32", &[4]),
    );
    feats.insert("action".to_string(), FeatureInfo::new("float32", &[4]));
    let mut w = DatasetWriter::create(dir, WriterConfig::new(10, feats))?;
    let mut rng = Rng::new(0);
    for ep in 0..4u32 {
        for t in 0..10u32 {
            let mut f = Frame::new();
            for (c, cam) in ["observation.images.image", "observation.images.wrist_image"]
                .iter()
                .enumerate()
            {
                let img = image::RgbImage::from_fn(64, 64, |x, y| {
                    image::Rgb([
                        ((x * 3 + t * 11) % 256) as u8,
                        ((y * 3 + ep * 40) % 256) as u8,
                        (c as u32 * 90) as u8,
                    ])
                });
                f.insert(cam.to_string(), FrameValue::Image(img));
            }
            f.insert(
                "observation.state".into(),
                FrameValue::Numeric(rng.normal_vec(4)),
            );
            f.insert(
                "action".into(),
                FrameValue::Numeric(rng.uniform_vec(4, -1.0, 1.0)),
            );
            w.add_frame(f)?;
        }
        w.save_episode(if ep % 2 == 0 {
            "reach the red target"
        } else {
            "push the puck to the goal"
        })?;
    }
    w.finalize()?;
    Ok(())
}

/// A temporary directory holding the tiny dataset under `data/`.
fn fresh_dataset() -> anyhow::Result<(tempfile::TempDir, std::path::PathBuf)> {
    let tmp = tempfile::tempdir()?;
    let data = tmp.path().join("data");
    write_dataset(&data)?;
    Ok((tmp, data))
}

fn args(data: &Path, out: &Path, steps: u64) -> StageArgs {
    let mut a = StageArgs::new("small", data.to_path_buf(), steps, out.to_path_buf());
    a.batch_size = Some(2);
    a.log_every = 1;
    a.ckpt_every = 2;
    a.val_every = 2;
    a.val_batches = 1;
    a.val_fraction = 0.25;
    a.workers = 1;
    a
}

/// Runs SFT and returns (frozen tensors before, frozen tensors after, trainable before).
type Snap = HashMap<String, Tensor>;
/// SFT with LoRA over a frozen base (the paper's adaptation).
fn run_sft(a: &StageArgs) -> anyhow::Result<(Snap, Snap)> {
    run_sft_in(a, DType::F32, false)
}

fn run_sft_in(a: &StageArgs, dtype: DType, train_backbone: bool) -> anyhow::Result<(Snap, Snap)> {
    let data = setup(a, &a.out)?;
    let mut cfg = data.cfg.clone();
    cfg.refine.k = 2;
    cfg.training.train_backbone = train_backbone;
    let stage = SftStage::new(
        &cfg,
        None,
        None,
        a.seed,
        &a.out,
        data.bos_id,
        data.pad_id,
        dtype,
        &a.device,
    )?;
    let snap = |s: &pearl_nn::store::ParamStore| -> Snap {
        s.frozen()
            .into_iter()
            .map(|(k, t)| (k, t.copy().unwrap()))
            .collect()
    };
    let before = snap(pearl_train::stages::runner::Stage::store(&stage));
    let o = Optimisation {
        adamw: AdamWConfig {
            lr: 1e-3,
            ..AdamWConfig::default()
        },
        schedule: LrSchedule::new(1e-3, 1, a.steps),
        grad_clip: 1.0,
        batch_size: 2,
        groups: vec![],
    };
    runner::run(&stage, &data, a, o)?;
    let after = snap(pearl_train::stages::runner::Stage::store(&stage));
    Ok((before, after))
}

fn weights(run: &Path) -> anyhow::Result<HashMap<String, Tensor>> {
    Ok(candle_core::safetensors::load(
        checkpoint_dir(run).join("model.safetensors"),
        &Device::Cpu,
    )?)
}

fn max_diff(a: &HashMap<String, Tensor>, b: &HashMap<String, Tensor>) -> anyhow::Result<f32> {
    assert_eq!(a.len(), b.len());
    let mut m = 0f32;
    for (k, t) in a {
        let d = (t - &b[k])?.abs()?.max_all()?.to_scalar::<f32>()?;
        m = m.max(d);
    }
    Ok(m)
}

#[test]
fn sft_resume_is_exact_and_only_trainable_weights_move() -> anyhow::Result<()> {
    let (tmp, data) = fresh_dataset()?;

    // Uninterrupted: 4 steps.
    let full = tmp.path().join("full");
    let (frozen_before, frozen_after) = run_sft(&args(&data, &full, 4))?;
    assert!(frozen_before.keys().any(|k| k.starts_with("world_model.")));
    assert!(frozen_before
        .keys()
        .any(|k| k.starts_with("language_model.") && !k.contains("lora")));
    assert_eq!(
        max_diff(&frozen_before, &frozen_after)?,
        0.0,
        "frozen parameters must not move"
    );
    // Interrupted at step 2, resumed to step 4 in another directory.
    let half = tmp.path().join("half");
    run_sft(&args(&data, &half, 2))?;
    let first = weights(&half)?;
    let resumed = tmp.path().join("resumed");
    let mut a = args(&data, &resumed, 4);
    a.resume = Some(half.clone());
    run_sft(&a)?;
    assert_eq!(
        max_diff(&weights(&full)?, &weights(&resumed)?)?,
        0.0,
        "resume must be exact"
    );

    // Resuming with the other image preprocessing is refused, not silently switched.
    let mut a = args(&data, &tmp.path().join("flipped"), 4);
    a.resume = Some(half.clone());
    a.augment = Some(true);
    let err = run_sft(&a).unwrap_err();
    assert!(format!("{err:#}").contains("pass --no-augment"), "{err:#}");

    // Trainable weights moved between step 2 and 4.
    assert!(max_diff(&first, &weights(&full)?)? > 0.0);
    let m = pearl_train::metrics::read_metrics(&resumed.join("metrics.jsonl"))?;
    let steps: Vec<u64> = m.iter().map(|r| r.step).collect();
    assert_eq!(
        steps,
        vec![1, 2, 3, 4],
        "metrics carried over without duplicates"
    );
    assert!(m
        .iter()
        .all(|r| r.get("loss").is_some() && r.get("mse").is_some()));

    // The checkpoint holds only trainable names, and loads back into a policy.
    let w = weights(&full)?;
    assert!(w.keys().all(|k| pearl_model::params::trainable_sft(k)));
    let loaded = pearl_model::checkpoint::load(
        &checkpoint_dir(&full),
        None,
        pearl_model::params::trainable_sft,
        DType::F32,
        &Device::Cpu,
    )?;
    assert_eq!(
        loaded.cfg.action_head.action_dim, 4,
        "dims come from the dataset"
    );
    assert_eq!(loaded.manifest.step, 4);
    Ok(())
}

/// The small preset's default: the whole backbone trains (no pretrained small backbone), the
/// world model stays frozen, the checkpoint holds the backbone and loads back; the refinement
/// diagnostics are logged per round.
#[test]
fn sft_with_the_full_backbone_trains_and_saves_it() -> anyhow::Result<()> {
    let (tmp, data) = fresh_dataset()?;
    let run = tmp.path().join("full_backbone");
    let a = args(&data, &run, 2);
    let (frozen_before, frozen_after) = run_sft_in(&a, DType::F32, true)?;
    assert!(frozen_before
        .keys()
        .all(|k| !pearl_model::params::is_backbone(k)));
    assert!(frozen_before.keys().any(|k| k.starts_with("world_model.")));
    assert_eq!(max_diff(&frozen_before, &frozen_after)?, 0.0);
    let w = weights(&run)?;
    assert!(w
        .keys()
        .any(|k| k.starts_with("language_model.") && !k.contains("lora")));
    let loaded = pearl_model::checkpoint::load(
        &checkpoint_dir(&run),
        None,
        pearl_model::params::trainable_sft,
        DType::F32,
        &Device::Cpu,
    )?;
    assert!(loaded.cfg.training.train_backbone);
    let m = pearl_train::metrics::read_metrics(&run.join("metrics.jsonl"))?;
    for r in &m {
        for name in ["beta", "plan_to_anchor", "writeback_rms"] {
            let l = r
                .lists
                .get(name)
                .ok_or_else(|| anyhow::anyhow!("no {name}"))?;
            assert_eq!(l.len(), 2, "{name}: one value per round");
            assert!(l.iter().all(|x| x.is_finite()), "{name}: {l:?}");
        }
    }
    let last = m.last().ok_or_else(|| anyhow::anyhow!("no metrics"))?;
    let ps = last
        .get("plan_sensitivity")
        .ok_or_else(|| anyhow::anyhow!("no plan_sensitivity"))?;
    assert!(ps.is_finite() && ps >= 0.0, "{ps}");
    Ok(())
}

/// `--train-part`: parts 1/2 and 2/2 split the training episodes into disjoint halves under the
/// same validation episodes and statistics (so `--init` across them is accepted); a resume
/// onto another part, or a part with no episode, is refused.
#[test]
fn train_parts_are_disjoint_halves_of_one_split() -> anyhow::Result<()> {
    let (tmp, data) = fresh_dataset()?;
    let part = |s: &str| pearl_data::EpisodePart::parse(s).map_err(anyhow::Error::msg);
    let all = setup(
        &args(&data, &tmp.path().join("all"), 2),
        &tmp.path().join("all"),
    )?;
    let mut halves = vec![];
    for p in ["1/2", "2/2"] {
        let mut a = args(&data, &tmp.path().join(p.replace('/', "of")), 2);
        a.train_part = Some(part(p)?);
        let d = setup(&a, &a.out)?;
        assert_eq!(
            d.val_rows, all.val_rows,
            "{p}: the same validation episodes"
        );
        for f in ["dataset_statistics.json", "tokenizer.json"] {
            assert_eq!(
                std::fs::read(a.out.join(f))?,
                std::fs::read(tmp.path().join("all").join(f))?,
                "{p}: {f}"
            );
        }
        assert!(!d.train_rows.is_empty());
        halves.push((a, d.train_rows));
    }
    let (a, b) = (&halves[0].1, &halves[1].1);
    assert!(a.iter().all(|r| !b.contains(r)), "disjoint");
    let mut both: Vec<usize> = a.iter().chain(b).copied().collect();
    both.sort_unstable();
    assert_eq!(both, all.train_rows, "together every training row");
    // The fixture has 3 training episodes: part 1/2 gets two, 2/2 one.
    assert_eq!((a.len(), b.len()), (20, 10));
    let split: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(
        halves[0].0.out.join("data_split.json"),
    )?)?;
    assert_eq!(split["train_part"], "1/2");
    assert_eq!(split["train_episodes"], 2);
    // Resuming the 1/2 run as 2/2 (or on all episodes) is refused, as 1/2 is accepted.
    let mut r = halves[0].0.clone();
    r.resume = Some(r.out.clone());
    setup(&r, &r.out)?;
    for other in [Some(part("2/2")?), None] {
        r.train_part = other;
        let e = setup(&r, &r.out)
            .err()
            .expect("another part must be refused");
        assert!(e.to_string().contains("--train-part"), "{e}");
    }
    let mut empty = args(&data, &tmp.path().join("empty"), 2);
    empty.train_part = Some(part("4/4")?);
    let e = setup(&empty, &empty.out)
        .err()
        .expect("an empty part must be refused");
    assert!(e.to_string().contains("no training episode"), "{e}");
    Ok(())
}

/// `train-wm` over two datasets: rows of the second follow the first's, both contribute
/// training and held-out rows, and the world model trains on them.
#[test]
fn world_model_stage_reads_several_datasets() -> anyhow::Result<()> {
    let (tmp, data) = fresh_dataset()?;
    let other = tmp.path().join("other");
    write_dataset(&other)?;
    let mut a = args(&data, &tmp.path().join("vae"), 2);
    a.extra_datasets = vec![other.clone()];
    let d = setup(&a, &a.out)?;
    let n = d.ds.num_frames();
    assert_eq!(d.extra.len(), 1);
    assert!(d.train_rows.iter().any(|&r| r >= n) && d.train_rows.iter().any(|&r| r < n));
    assert!(d.val_rows.iter().any(|&r| r >= n) && d.val_rows.iter().any(|&r| r < n));
    let b = d.builder(pearl_data::ImageMode::Plain)?;
    assert_eq!(b.num_rows(), 2 * n);
    // Row n is the first frame of the second dataset: same content as row 0 here.
    let s0 = b.build(0, &mut Rng::new(0))?;
    let sn = b.build(n, &mut Rng::new(0))?;
    assert_eq!(s0.buffers.future, sn.buffers.future);
    assert!(
        b.build(2 * n, &mut Rng::new(0)).is_err(),
        "past the last dataset"
    );
    let o = |steps| Optimisation {
        adamw: AdamWConfig {
            lr: 1e-3,
            ..AdamWConfig::default()
        },
        schedule: LrSchedule::new(1e-3, 1, steps),
        grad_clip: 1.0,
        batch_size: 2,
        groups: vec![],
    };
    let vae = pearl_train::stages::vae::VaeStage::new(&d.cfg, 0, &Device::Cpu)?;
    runner::run(&vae, &d, &a, o(2))?;
    let stats = pearl_train::stages::vae::calibrate_latent_scale(&vae, &d, &a, 64)?;
    assert!(stats.std > 0.0 && (stats.latent_scale * stats.std - 1.0 / 3.0).abs() < 1e-9);
    let mut w = args(&data, &tmp.path().join("wm"), 2);
    w.extra_datasets = vec![other];
    let wd = setup(&w, &w.out)?;
    let wm = WorldModelStage::new(&wd.cfg, WmStart::Vae(&a.out), 0, &Device::Cpu)?;
    match &wm.world_model().config().codec {
        pearl_world_model::CodecConfig::Small(c) => {
            assert_eq!(
                c.latent_scale, stats.latent_scale,
                "codec scale from the VAE run"
            )
        }
        other => anyhow::bail!("unexpected codec {other:?}"),
    }
    runner::run(&wm, &wd, &w, o(2))?;
    assert!(checkpoint_dir(&w.out)
        .join("world_model.safetensors")
        .exists());

    // Post-training (`train-wm --init`) starts from every trained weight, whatever its seed.
    let post = WorldModelStage::new(&wd.cfg, WmStart::WorldModel(&w.out), 7, &Device::Cpu)?;
    let trained = wm.store().trainable_tensors();
    let started = post.store().trainable_tensors();
    assert_eq!(trained.len(), started.len());
    for (n, t) in &trained {
        let u = started
            .get(n)
            .ok_or_else(|| anyhow::anyhow!("{n} missing"))?;
        let d = (t - u)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert_eq!(d, 0.0, "{n} not loaded from the trained world model");
    }
    assert_eq!(
        post.world_model().config().codec,
        wm.world_model().config().codec
    );

    // `pearl wm-eval`'s report on the held-out episodes of the fixture.
    let ec = pearl_train::wm_eval::WmEvalConfig {
        samples: 6,
        batch_size: 3,
        ..Default::default()
    };
    let (report, frames) =
        pearl_train::wm_eval::evaluate(wm.world_model(), &wd, &ec, None, &Device::Cpu)?;
    let j = serde_json::to_value(&report)?;
    for key in [
        "imagined_mse",
        "vae_recon_mse",
        "copy_current_mse",
        "mismatched_future_mse",
        "mean_frame_mse",
        "psnr_imagined",
        "psnr_copy_current",
        "episodes",
        "samples",
        "plan_sensitivity",
        "denoise_mse",
    ] {
        assert!(j.get(key).is_some(), "wm-eval JSON lacks {key}");
    }
    assert_eq!(report.samples, frames.real.dim(0)?);
    assert!(report.imagined_mse.is_finite() && report.imagined_mse > 0.0);
    assert!(report.copy_current_mse.is_finite() && report.vae_recon_mse.is_finite());
    assert!(report.plan_sensitivity.is_none(), "no policy given");
    assert!(report.action_mse.is_none(), "no policy given");
    // With a policy at K = 2 and at K = 0: the action error as served at both, the rounds'
    // diagnostics only where there are rounds. Two SFT steps move the action head off its zero
    // initialisation (else every chunk is 0 and every action error the same), and RefineNet
    // starts non-zero, so the rounds edit.
    for k in [2, 0] {
        let mut pc = wd.cfg.clone();
        pc.refine.k = k;
        pc.refine.zero_out_proj = false;
        let out = tmp.path().join(format!("policy_k{k}"));
        let stage = SftStage::new(
            &pc,
            None,
            None,
            0,
            &out,
            wd.bos_id,
            wd.pad_id,
            DType::F32,
            &Device::Cpu,
        )?;
        runner::run(&stage, &wd, &args(&data, &out, 2), o(2))?;
        let (r, _) = pearl_train::wm_eval::evaluate(
            wm.world_model(),
            &wd,
            &ec,
            Some(stage.policy()),
            &Device::Cpu,
        )?;
        let a = r.action_mse.expect("action_mse with a policy");
        assert!(a.is_finite() && a > 0.0, "K = {k}: {a}");
        assert!(r.plan_sensitivity.is_some_and(f64::is_finite), "K = {k}");
        if k > 0 {
            // The configured future is the imagined one: the same draws, the same figure.
            assert_eq!(r.action_mse_imagined, Some(a));
            let scales = r.action_mse_by_edit_scale.expect("edit scales at K > 0");
            assert_eq!(scales[1], [1.0, a]);
            for v in [r.action_mse_zeros, r.action_mse_real, r.edit_rms] {
                assert!(v.is_some_and(f64::is_finite), "K = {k}: {v:?}");
            }
            // The controls reach the actions: a zero future and no edit give other errors.
            assert_ne!(
                r.action_mse_zeros,
                Some(a),
                "a zero future changes the chunk"
            );
            assert_ne!(scales[0][1], a, "without the edit the chunk differs");
        } else {
            assert!(r.action_mse_imagined.is_none() && r.edit_rms.is_none());
        }
    }
    // Per-view figures average to the overall ones (both views weigh the same).
    for (per_view, all) in [
        (&report.vae_recon_mse_per_view, report.vae_recon_mse),
        (&report.imagined_mse_per_view, report.imagined_mse),
    ] {
        assert_eq!(per_view.len(), 2);
        let mean = per_view.iter().sum::<f64>() / 2.0;
        assert!(
            (mean - all).abs() < 1e-9 * all.max(1.0),
            "{per_view:?} vs {all}"
        );
    }

    // `--dump-latents`: every row of the first dataset, joinable by (episode, frame), seeded.
    let opts = |held_out_only| pearl_train::wm_latents::DumpOptions {
        batch_size: 4,
        seed: 0,
        held_out_only,
    };
    let dump = |dir: &Path| {
        pearl_train::wm_latents::dump_latents(
            wm.world_model(),
            None,
            &wd,
            &data,
            &opts(false),
            dir,
            &Device::Cpu,
        )
    };
    let d = dump(&tmp.path().join("latents"))?;
    assert_eq!(d.rows, wd.ds.num_frames());
    let [v, c, f, h, lw] = d.latent_shape;
    assert_eq!(
        (d.current_dim, d.future_dim),
        (v * c * h * lw, v * c * f * h * lw)
    );
    let read = |dir: &Path, name: &str| -> anyhow::Result<Vec<f32>> {
        match pearl_rl::npy::decode(&std::fs::read(dir.join(name))?)?.data {
            pearl_rl::npy::NpyData::F32(x) => Ok(x),
            other => anyhow::bail!("{name}: {other:?}"),
        }
    };
    let dir = tmp.path().join("latents");
    let fut = read(&dir, "future_latents.npy")?;
    let imag = read(&dir, "imagined_latents.npy")?;
    assert_eq!(fut.len(), d.rows * d.future_dim);
    assert_eq!(imag.len(), fut.len());
    assert!(fut.iter().chain(&imag).all(|x| x.is_finite()));
    assert_ne!(fut, imag, "the imagined future is not the recorded one");
    let frames = read(&dir, "frame_index.npy")?;
    let episodes = read(&dir, "episode_index.npy")?;
    let mut keys: Vec<(u32, u32)> = episodes
        .iter()
        .zip(&frames)
        .map(|(&e, &f)| (e as u32, f as u32))
        .collect();
    keys.sort_unstable();
    keys.dedup();
    assert_eq!(keys.len(), d.rows, "each (episode, frame) once");
    let held = read(&dir, "held_out.npy")?;
    let n_val = wd.val_rows.iter().filter(|&&r| r < d.rows).count();
    assert!(n_val > 0);
    assert_eq!(held.iter().filter(|&&h| h == 1.0).count(), n_val);
    assert!(held.iter().all(|&h| h == 0.0 || h == 1.0));
    let index = read(&dir, "index.npy")?;
    assert!(index.iter().enumerate().all(|(i, &r)| r as usize == i));
    assert_eq!(
        frames.iter().filter(|&&f| f == 0.0).count(),
        wd.ds.num_episodes()
    );
    dump(&tmp.path().join("again"))?;
    assert_eq!(
        read(&tmp.path().join("again"), "imagined_latents.npy")?,
        imag
    );

    // With a policy: its chunks beside the recorded ones, seeded, the latents undisturbed.
    let mut pc = wd.cfg.clone();
    pc.world_model = wm.world_model().config().clone();
    pc.refine.k = 1;
    let sft = SftStage::new(
        &pc,
        Some(checkpoint_dir(&w.out).join("world_model.safetensors")),
        None,
        0,
        &w.out,
        wd.bos_id,
        wd.pad_id,
        DType::F32,
        &Device::Cpu,
    )?;
    let with_policy = |dir: &Path, held_out_only: bool| {
        pearl_train::wm_latents::dump_latents(
            wm.world_model(),
            Some(sft.policy()),
            &wd,
            &data,
            &opts(held_out_only),
            dir,
            &Device::Cpu,
        )
    };
    let pd = with_policy(&tmp.path().join("policy"), false)?;
    assert_eq!(d.chunk_dim, 0);
    assert!(pd.chunk_dim > 0 && pd.chunk_dim % pc.action_head.horizon == 0);
    let pdir = tmp.path().join("policy");
    let chunks = read(&pdir, "policy_chunks.npy")?;
    let recorded = read(&pdir, "action_chunks.npy")?;
    assert_eq!(chunks.len(), d.rows * pd.chunk_dim);
    assert_eq!(recorded.len(), chunks.len());
    assert!(chunks.iter().chain(&recorded).all(|x| x.is_finite()));
    assert_ne!(
        chunks, recorded,
        "an untrained policy does not act as the recording"
    );
    assert_eq!(read(&pdir, "imagined_latents.npy")?, imag);
    with_policy(&tmp.path().join("policy_again"), false)?;
    assert_eq!(
        read(&tmp.path().join("policy_again"), "policy_chunks.npy")?,
        chunks
    );
    // `--dump-held-out`: the held-out rows alone.
    let hd = with_policy(&tmp.path().join("held"), true)?;
    assert_eq!(hd.rows, n_val);
    let held_only = read(&tmp.path().join("held"), "held_out.npy")?;
    assert!(held_only.len() == n_val && held_only.iter().all(|&h| h == 1.0));
    Ok(())
}

/// Progress = mean brightness of each frame: a reward the branches can differ on.
struct Brightness;

impl pearl_rl::RewardScorer for Brightness {
    fn score_samples(
        &self,
        frames: &[Vec<pearl_rl::FrameRgb>],
        _instructions: &[String],
    ) -> anyhow::Result<Vec<pearl_rl::FrameScores>> {
        Ok(frames
            .iter()
            .map(|seq| {
                let p: Vec<f32> = seq
                    .iter()
                    .map(|f| {
                        f.data.iter().map(|&x| x as f32).sum::<f32>()
                            / (255.0 * f.data.len() as f32)
                    })
                    .collect();
                pearl_rl::FrameScores {
                    success: vec![0.0; p.len()],
                    progress: p,
                }
            })
            .collect())
    }
}

fn rl_stage(
    sft: &Path,
    data: &pearl_train::stages::data::DataSetup,
    a: &StageArgs,
) -> anyhow::Result<pearl_train::stages::rl::RlStage> {
    let rl = pearl_rl::RlConfig {
        m: 3,
        h_judge: 2,
        batch: 2,
        min_group_std: 0.0,
        ..pearl_rl::RlConfig::paper()
    };
    let mut stage = pearl_train::stages::rl::RlStage::load(
        sft,
        rl,
        Box::new(Brightness),
        data.ds.tasks().to_vec(),
        &Device::Cpu,
    )?
    .with_prompt_ids(data.bos_id, data.pad_id);
    let batches: Vec<_> = data
        .val_batches(a, 2)?
        .iter()
        .map(|b| b.to_tensors(&Device::Cpu))
        .collect::<candle_core::Result<_>>()?;
    let scale = stage.estimate_write_back_scale(&batches, 0)?;
    stage.set_write_back_scale(scale)?;
    Ok(stage)
}

fn rl_optimisation(stage: &pearl_train::stages::rl::RlStage, steps: u64) -> Optimisation {
    // Large rates so that two steps visibly move the weights.
    let mut rl = stage.rl_config().clone();
    rl.lr_refine = 1e-3;
    rl.lr_future = 5e-4;
    Optimisation {
        adamw: AdamWConfig {
            lr: 1.0,
            ..AdamWConfig::default()
        },
        schedule: LrSchedule::new(1.0, 0, steps).with_min_lr(1.0),
        grad_clip: 1.0,
        batch_size: 2,
        groups: pearl_train::stages::rl::param_groups(&rl),
    }
}

#[test]
fn rl_updates_only_refinement_and_writes_a_loadable_policy_checkpoint() -> anyhow::Result<()> {
    use pearl_train::stages::runner::Stage;
    let (tmp, data_dir) = fresh_dataset()?;
    let sft = tmp.path().join("sft");
    run_sft(&args(&data_dir, &sft, 2))?;

    let out = tmp.path().join("rl");
    let a = args(&data_dir, &out, 2);
    let data = setup(&a, &a.out)?;
    let stage = rl_stage(&checkpoint_dir(&sft), &data, &a)?;
    let c = stage.write_back_scale().finish()?;
    assert_eq!(c.len(), 2);
    assert!(c.iter().all(|&x| x.is_finite() && x > 0.0), "{c:?}");
    let frozen_before: Snap = stage
        .store()
        .frozen()
        .into_iter()
        .map(|(k, t)| (k, t.copy().unwrap()))
        .collect();
    assert!(frozen_before.keys().any(|k| k.starts_with("action_head.")));
    assert!(stage
        .store()
        .vars()
        .iter()
        .all(|(n, _)| pearl_model::params::trainable_rl(n)));
    runner::run(&stage, &data, &a, rl_optimisation(&stage, 2))?;
    let frozen_after: Snap = stage.store().frozen().into_iter().collect();
    assert_eq!(
        max_diff(&frozen_before, &frozen_after)?,
        0.0,
        "frozen weights moved"
    );

    // Metrics: the required fields, per-round lists of length K, the measured call count equals
    // App. B.2's formula K + K M + K M (H_judge - 1) = 2 + 6 + 6.
    let m = pearl_train::metrics::read_metrics(&out.join("metrics.jsonl"))?;
    assert_eq!(m.len(), 2);
    for r in &m {
        for key in ["loss", "kl", "edit", "bc", "clip_frac", "skipped_groups"] {
            assert!(
                r.get(key).is_some_and(f64::is_finite),
                "{key} missing in step {}",
                r.step
            );
        }
        assert_eq!(r.get("wm_calls_per_sample"), Some(14.0));
        assert_eq!(r.get("wm_calls_formula"), Some(14.0));
        assert_eq!(r.get("skipped_groups"), Some(0.0));
        for key in ["score", "group_std", "edit_rms"] {
            assert_eq!(r.lists[key].len(), 2, "{key}");
        }
    }
    // At step 1 the policy is the SFT policy: no edit relative to it, ratio 1 (no clipping).
    assert_eq!(m[0].lists["edit_rms"], vec![0.0, 0.0]);
    assert_eq!(m[0].get("clip_frac"), Some(0.0));
    assert!(m[0].get("kl").unwrap() < 1e-6);

    // The RL checkpoint is a full policy checkpoint: the SFT weights, with only RefineNet and
    // FutureEncoder changed.
    let (w_sft, w_rl) = (weights(&sft)?, weights(&out)?);
    assert_eq!(
        w_sft.keys().collect::<std::collections::BTreeSet<_>>(),
        w_rl.keys().collect::<std::collections::BTreeSet<_>>()
    );
    let mut moved = false;
    for (k, t) in &w_sft {
        let d = (t - &w_rl[k])?.abs()?.max_all()?.to_scalar::<f32>()?;
        if pearl_model::params::trainable_rl(k) {
            moved |= d > 0.0;
        } else {
            assert_eq!(d, 0.0, "{k} changed in RL");
        }
    }
    assert!(moved, "RefineNet / FutureEncoder did not move");
    let loaded = pearl_model::checkpoint::load(
        &checkpoint_dir(&out),
        None,
        |_| false,
        DType::F32,
        &Device::Cpu,
    )?;
    assert_eq!(loaded.manifest.step, 2);
    assert!(checkpoint_dir(&out).join("write_back_scale.json").exists());
    Ok(())
}

#[test]
fn rl_step_is_deterministic_given_the_seed() -> anyhow::Result<()> {
    let (tmp, data_dir) = fresh_dataset()?;
    let sft = tmp.path().join("sft");
    run_sft(&args(&data_dir, &sft, 1))?;
    let a = args(&data_dir, &tmp.path().join("rl"), 1);
    let data = setup(&a, &a.out)?;
    let stage = rl_stage(&checkpoint_dir(&sft), &data, &a)?;
    let b = data.val_batches(&a, 2)?[0].to_tensors(&Device::Cpu)?;
    let run = |seed: u64| -> anyhow::Result<Vec<f64>> {
        let l = stage.step_loss(&b, &mut Rng::new(seed))?;
        let mut v = vec![l.loss.to_scalar::<f32>()? as f64];
        v.extend(l.lists.iter().flat_map(|(_, x)| x.clone()));
        Ok(v)
    };
    let (x, y, z) = (run(3)?, run(3)?, run(4)?);
    assert_eq!(x, y, "same seed, same rollout buffer and loss");
    assert_ne!(x, z, "another seed draws other branches");
    // The policy's own final-plan reward: one per sample, finite, seeded.
    let r = stage.final_reward(&b, &mut Rng::new(5))?;
    assert_eq!(r.len(), 2);
    assert!(r.iter().all(|x| x.is_finite()));
    assert_eq!(r, stage.final_reward(&b, &mut Rng::new(5))?);
    Ok(())
}

#[test]
fn bf16_sft_trains_and_its_checkpoint_loads_in_f32() -> anyhow::Result<()> {
    let (tmp, data) = fresh_dataset()?;
    let out = tmp.path().join("bf16");
    let (before, after) = run_sft_in(&args(&data, &out, 2), DType::BF16, false)?;
    assert_eq!(max_diff_any(&before, &after)?, 0.0, "frozen weights moved");
    let m = pearl_train::metrics::read_metrics(&out.join("metrics.jsonl"))?;
    assert!(m.iter().all(|r| r.get("loss").is_some_and(f64::is_finite)));
    let w = weights(&out)?;
    assert!(w.values().all(|t| t.dtype() == DType::BF16));
    let loaded = pearl_model::checkpoint::load(
        &checkpoint_dir(&out),
        None,
        |_| false,
        DType::F32,
        &Device::Cpu,
    )?;
    assert_eq!(loaded.manifest.step, 2);
    Ok(())
}

/// `max_diff` for tensors of any float dtype.
fn max_diff_any(a: &Snap, b: &Snap) -> anyhow::Result<f32> {
    let f = |s: &Snap| -> anyhow::Result<Snap> {
        s.iter()
            .map(|(k, t)| Ok((k.clone(), t.to_dtype(DType::F32)?)))
            .collect()
    };
    max_diff(&f(a)?, &f(b)?)
}

/// The committed world model (`assets/small-world-model`, the quickstart's default) loads with
/// its measured latent scale, the trained rollout timestep, x0-prediction and current-frame
/// conditioning, and its rollout follows the scene it is shown: each of two different windows
/// is imagined closer to its own last frame than to the other's.
#[test]
fn committed_world_model_loads_and_imagines() -> anyhow::Result<()> {
    use pearl_world_model::{LatentWorldModel, PredictionType};
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/small-world-model");
    let (cfg, uwm) = pearl_train::stages::world_model::load_world_model(&dir, &Device::Cpu)?;
    let wm = &cfg.world_model;
    assert_eq!(wm.rollout_action_t, 99);
    assert!(wm.latent_condition);
    assert_eq!(wm.ddim.prediction_type, PredictionType::Sample);
    match &wm.codec {
        pearl_world_model::CodecConfig::Small(c) => assert!(c.latent_scale != 1.0),
        other => anyhow::bail!("unexpected codec {other:?}"),
    }
    // Two smooth scenes: a horizontal and a vertical colour ramp, repeated over the window.
    let dev = Device::Cpu;
    let ramp = Tensor::arange(0f32, 64.0, &dev)?.affine(1.0 / 63.0, 0.0)?;
    let a = ramp.reshape((1, 1, 64))?.broadcast_as((3, 64, 64))?;
    let b = ramp.reshape((1, 64, 1))?.broadcast_as((3, 64, 64))?;
    let b = Tensor::cat(&[&b.narrow(0, 0, 1)?, &(1.0 - b.narrow(0, 1, 2)?)?], 0)?;
    let window = |x: &Tensor| x.unsqueeze(0)?.broadcast_as((4, 3, 64, 64))?.contiguous();
    let windows = Tensor::stack(&[window(&a)?, window(&b)?], 0)?;
    let cond = uwm.encode_condition(&windows, false)?;
    let noise = uwm.rollout_noise(2, &mut Rng::new(1))?;
    let frames = uwm.decode_frames(&uwm.imagine(&cond, &noise, false)?)?;
    assert_eq!(frames.dims(), &[2, 2, 2, 3, 64, 64]);
    let mse = |x: &Tensor, y: &Tensor| -> anyhow::Result<f32> {
        Ok(x.broadcast_sub(y)?.sqr()?.mean_all()?.to_scalar::<f32>()?)
    };
    let (fa, fb) = (frames.get(0)?, frames.get(1)?);
    assert!(mse(&fa, &a)? < mse(&fa, &b)?, "window a imagined nearer b");
    assert!(mse(&fb, &b)? < mse(&fb, &a)?, "window b imagined nearer a");
    Ok(())
}

/// `pearl train-reward` on the shared loop: a run stopped at step 2 and resumed (into another
/// directory) ends with the same scorer as an uninterrupted run, the metrics carry the
/// held-out keys of both sources (real frames, and the frames the committed world model
/// imagines), and the finished scorer loads as `pearl rl --scorer learned:RUN_DIR` does.
#[test]
fn train_reward_resumes_exactly() -> anyhow::Result<()> {
    use pearl_train::stages::reward::{train, RewardOptions};
    use pearl_train::stages::RunSettings;
    let (tmp, data) = fresh_dataset()?;
    let wm = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/small-world-model");
    let o = RewardOptions {
        batch_size: 4,
        val_fraction: 0.25,
        world_model: Some(wm),
        ..RewardOptions::new(data)
    };
    let settings = |out: &Path, steps: u64, resume: Option<&Path>| RunSettings {
        resume: resume.map(Path::to_path_buf),
        log_every: 1,
        ckpt_every: 2,
        val_every: 2,
        workers: 1,
        ..RunSettings::new(out.to_path_buf(), steps)
    };
    let scorer = |run: &Path| -> anyhow::Result<HashMap<String, Tensor>> {
        Ok(candle_core::safetensors::load(
            run.join(pearl_rl::learned::SCORER_FILE),
            &Device::Cpu,
        )?)
    };
    let full = tmp.path().join("full");
    let written = train(&settings(&full, 4, None), &o)?;
    assert_eq!(written, full.join(pearl_rl::learned::SCORER_FILE));
    assert!(full.join(pearl_rl::learned::SCORER_CONFIG_FILE).is_file());
    let half = tmp.path().join("half");
    train(&settings(&half, 2, None), &o)?;
    assert!(
        max_diff(&scorer(&half)?, &scorer(&full)?)? > 0.0,
        "steps 3-4 moved nothing"
    );
    let resumed = tmp.path().join("resumed");
    train(&settings(&resumed, 4, Some(&half)), &o)?;
    assert_eq!(
        max_diff(&scorer(&full)?, &scorer(&resumed)?)?,
        0.0,
        "resume must be exact"
    );
    // Resuming a finished run has nothing to do.
    assert!(train(&settings(&full, 4, Some(&full)), &o).is_err());

    let m = pearl_train::metrics::read_metrics(&resumed.join("metrics.jsonl"))?;
    assert_eq!(
        m.iter().map(|r| r.step).collect::<Vec<_>>(),
        vec![1, 2, 3, 4]
    );
    for r in &m {
        for key in ["loss", "progress_mse", "success_bce"] {
            assert!(
                r.get(key).is_some_and(f64::is_finite),
                "{key} at {}",
                r.step
            );
        }
    }
    for r in m.iter().filter(|r| r.step % 2 == 0) {
        for src in ["real", "wm"] {
            for key in ["progress_mse", "progress_const_mse", "success_bce"] {
                let k = format!("val/{src}_{key}");
                assert!(r.get(&k).is_some_and(f64::is_finite), "{k} at {}", r.step);
            }
        }
    }
    // What `pearl rl --scorer learned:RUN_DIR` loads.
    let s = pearl_rl::scorer_from_spec(&format!("learned:{}", full.display()), &Device::Cpu)?;
    let f = pearl_rl::FrameRgb {
        width: 64,
        height: 64,
        data: vec![100; 64 * 64 * 3],
    };
    let scores = s.score(&[vec![f.clone(), f]], &["reach the red target".into()])?;
    assert_eq!(scores[0].progress.len(), 2);
    Ok(())
}

fn copy_dir(src: &Path, dst: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dst)?;
    for e in std::fs::read_dir(src)? {
        let e = e?;
        let to = dst.join(e.file_name());
        if e.file_type()?.is_dir() {
            copy_dir(&e.path(), &to)?;
        } else {
            std::fs::copy(e.path(), &to)?;
        }
    }
    Ok(())
}

fn flip_tail(path: &Path) -> anyhow::Result<()> {
    let mut b = std::fs::read(path)?;
    let n = b.len();
    for x in &mut b[n - 8..] {
        *x ^= 0xa5;
    }
    std::fs::write(path, b)?;
    Ok(())
}

/// A save interrupted between its renames leaves the new checkpoint in `.checkpoint.tmp` or
/// only the previous one in `.checkpoint.old`: resume takes whichever is complete and
/// verifies, exactly; a corrupted checkpoint is refused by file name.
#[test]
fn resume_recovers_from_an_interrupted_save() -> anyhow::Result<()> {
    let (tmp, data) = fresh_dataset()?;
    let full = tmp.path().join("full");
    run_sft(&args(&data, &full, 4))?;
    let half = tmp.path().join("half");
    run_sft(&args(&data, &half, 2))?;
    let st = std::fs::read_to_string(checkpoint_dir(&half).join("trainer_state.json"))?;
    assert!(st.contains("optimizer.safetensors"), "{st}");
    let manifest = pearl_model::checkpoint::read_manifest(&checkpoint_dir(&half))?;
    assert!(manifest.hashes.contains_key("optimizer.safetensors"));

    let resume_from = |run: &Path, name: &str| -> anyhow::Result<()> {
        let out = tmp.path().join(name);
        let mut a = args(&data, &out, 4);
        a.resume = Some(run.to_path_buf());
        run_sft(&a)?;
        assert_eq!(max_diff(&weights(&full)?, &weights(&out)?)?, 0.0, "{name}");
        Ok(())
    };

    // Crashed after moving the old checkpoint away, before moving the new one in.
    let r1 = tmp.path().join("r1");
    copy_dir(&half, &r1)?;
    std::fs::rename(checkpoint_dir(&r1), r1.join(".checkpoint.tmp"))?;
    assert_eq!(runner::resume_dir(&r1)?, r1.join(".checkpoint.tmp"));
    resume_from(&r1, "r1_resumed")?;

    // Crashed while writing the new one: `.checkpoint.tmp` is incomplete, the old one stays.
    let r2 = tmp.path().join("r2");
    copy_dir(&half, &r2)?;
    std::fs::rename(checkpoint_dir(&r2), r2.join(".checkpoint.old"))?;
    std::fs::create_dir_all(r2.join(".checkpoint.tmp"))?;
    std::fs::copy(
        r2.join(".checkpoint.old/model.safetensors"),
        r2.join(".checkpoint.tmp/model.safetensors"),
    )?;
    // An incomplete `checkpoint/` (no trainer_state.json) does not count either.
    std::fs::create_dir_all(checkpoint_dir(&r2))?;
    assert_eq!(runner::resume_dir(&r2)?, r2.join(".checkpoint.old"));
    resume_from(&r2, "r2_resumed")?;

    // A complete but corrupted `.checkpoint.tmp` is passed over for `.checkpoint.old`.
    let r3 = tmp.path().join("r3");
    copy_dir(&half, &r3)?;
    copy_dir(&checkpoint_dir(&r3), &r3.join(".checkpoint.old"))?;
    std::fs::rename(checkpoint_dir(&r3), r3.join(".checkpoint.tmp"))?;
    flip_tail(&r3.join(".checkpoint.tmp/optimizer.safetensors"))?;
    assert_eq!(runner::resume_dir(&r3)?, r3.join(".checkpoint.old"));

    // A corrupted `checkpoint/` is refused, naming the file.
    let r4 = tmp.path().join("r4");
    copy_dir(&half, &r4)?;
    flip_tail(&checkpoint_dir(&r4).join("optimizer.safetensors"))?;
    let mut a = args(&data, &tmp.path().join("r4_resumed"), 4);
    a.resume = Some(r4.clone());
    let e = format!("{:#}", run_sft(&a).expect_err("must refuse"));
    assert!(
        e.contains("optimizer.safetensors") && e.contains("does not match its recorded hash"),
        "{e}"
    );
    Ok(())
}

/// The run's checkpoint through the policy runtime, one chunk on two grey 64 px frames.
fn act_on_grey_frames(
    out: &std::path::Path,
) -> anyhow::Result<(pearl_runtime::Policy, Vec<Vec<f32>>)> {
    let policy = pearl_runtime::Policy::from_checkpoint(out, &Device::Cpu)?;
    let frame = pearl_runtime::ImageU8::new(64, 64, vec![90; 64 * 64 * 3])?;
    let obs = policy.observation(
        vec![frame.clone(), frame],
        vec![0.1; 4],
        "reach the red target",
    );
    let chunk = policy.act(&obs)?;
    Ok((policy, chunk))
}

/// `pearl train` with options `o` on `data` fails, and its error names `needle` (bad input is
/// refused with the reason, not a panic).
fn assert_sft_refused(
    data: &Path,
    out: &Path,
    o: &pearl_train::stages::sft::SftOptions,
    needle: &str,
) {
    let err = pearl_train::stages::sft::train(&args(data, out, 1), o).unwrap_err();
    assert!(format!("{err:#}").contains(needle), "{err:#}");
}

/// `pearl train --vision-patch 4`: both towers build a 16 x 16 token grid, the checkpoint's
/// config carries it to the runtime, and a patch that does not divide the image is refused.
#[test]
fn vision_patch_4_trains_a_16x16_grid_and_serves_it() -> anyhow::Result<()> {
    use pearl_train::stages::sft::{train, SftOptions};
    let (tmp, data) = fresh_dataset()?;
    let out = tmp.path().join("sft_p4");
    let mut a = args(&data, &out, 1);
    a.ckpt_every = 1;
    let o = SftOptions {
        allow_untrained_wm: true,
        k: Some(0),
        vision_patch: Some(4),
        ..SftOptions::default()
    };
    train(&a, &o)?;
    let (policy, chunk) = act_on_grey_frames(&out)?;
    let b = &policy.config().backbone;
    assert_eq!((b.featurizer.grid(), b.fused_featurizer.grid()), (16, 16));
    assert!(!chunk.is_empty() && chunk.iter().flatten().all(|x| x.is_finite()));
    let p5 = SftOptions {
        vision_patch: Some(5),
        ..o
    };
    assert_sft_refused(&data, &tmp.path().join("p5"), &p5, "--vision-patch 5");
    Ok(())
}

/// `pearl train --horizon 20 --proprio-history 1` (the study's Table 4 arms; the copycat control):
/// the data's chunks and the head follow H, the data's and encoder's history follow P, and the
/// checkpoint serves 20-step chunks from one state (runtime and server metadata); 0 is refused.
#[test]
fn horizon_20_and_history_1_train_and_serve() -> anyhow::Result<()> {
    use pearl_train::stages::sft::{train, SftOptions};
    let (tmp, data) = fresh_dataset()?;
    let out = tmp.path().join("sft_h20");
    let mut a = args(&data, &out, 2);
    a.ckpt_every = 2;
    let o = SftOptions {
        allow_untrained_wm: true,
        k: Some(1),
        horizon: Some(20),
        proprio_history: Some(1),
        ..SftOptions::default()
    };
    train(&a, &o)?;
    let (policy, chunk) = act_on_grey_frames(&out)?;
    assert_eq!(policy.config().action_head.horizon, 20);
    assert_eq!(policy.metadata().action_horizon, 20);
    assert_eq!(policy.metadata().history, 1);
    assert_eq!(chunk.len(), 20);
    assert!(chunk
        .iter()
        .all(|r| r.len() == 4 && r.iter().all(|x| x.is_finite())));
    let h0 = SftOptions {
        horizon: Some(0),
        ..o.clone()
    };
    assert_sft_refused(&data, &tmp.path().join("h0"), &h0, "--horizon");
    let p0 = SftOptions {
        proprio_history: Some(0),
        ..o
    };
    assert_sft_refused(&data, &tmp.path().join("p0"), &p0, "--proprio-history");
    Ok(())
}

/// `pearl probe` on a trained checkpoint: one row per task and point, the expert's spread
/// computed from the dataset's own action rows (the chunk of H = 8 from frame 0 / 5 of each
/// episode), and every ratio finite; a dataset without two episodes of a task is refused.
#[test]
fn probe_reports_per_task_spreads_from_the_recorded_frames() -> anyhow::Result<()> {
    use pearl_train::probe::{probe, ProbePoint};
    use pearl_train::stages::sft::{train, SftOptions};
    let (tmp, data) = fresh_dataset()?;
    let out = tmp.path().join("sft_probe");
    let o = SftOptions {
        allow_untrained_wm: true,
        k: Some(0),
        ..SftOptions::default()
    };
    train(&args(&data, &out, 2), &o)?;
    let policy = pearl_runtime::Policy::from_checkpoint(&out, &Device::Cpu)?;
    let ds = pearl_data::LeRobotDataset::open(&data)?;
    let rows = probe(&policy, &ds, &[ProbePoint::Start, ProbePoint::Middle], 20)?;
    assert_eq!(rows.len(), 4);
    for r in &rows {
        assert_eq!(r.episodes, 2);
        let t = &r.input_tokens;
        for x in [
            r.spread_ratio,
            r.image_swap,
            r.history_swap,
            r.mae,
            r.plan_image_swap,
            r.plan_history_swap,
            r.vis_image_swap,
            r.vis_history_swap,
            t.vision,
            t.vision_varying,
            t.vision_shared,
            t.proprio,
            t.meta_query,
        ] {
            assert!(x.is_finite() && x >= 0.0, "{r:?}");
        }
        // The vision tokens split into a part that varies over the batch and a shared one, each
        // at most the whole (RMS of a mean and of a centred part).
        assert!(t.vision_varying <= t.vision + 1e-9 && t.vision_shared <= t.vision + 1e-9);
        // The fixture's images differ between episodes, so the visual tokens move with them.
        assert!(r.vis_image_swap > 0.0, "{r:?}");
    }
    // Reach = episodes 0 and 2 (rows 0.. and 20..); frame 0 / frame 5, chunks of up to 8.
    let (_, actions) = ds.numeric("action")?;
    for (point, t) in [(ProbePoint::Start, 0usize), (ProbePoint::Middle, 5)] {
        let mean = |from: usize, k: usize| -> f64 {
            let n = 8.min(10 - t);
            (0..n)
                .map(|i| actions[(from + t + i) * 4 + k] as f64)
                .sum::<f64>()
                / n as f64
        };
        let r = rows
            .iter()
            .find(|r| r.task == "reach the red target" && r.point == point)
            .unwrap();
        for k in 0..4 {
            let want = (mean(0, k) - mean(20, k)).abs() / 2.0;
            assert!(
                (r.expert_std[k] - want).abs() < 1e-6,
                "{point:?} dim {k}: {r:?}"
            );
        }
    }
    let err = probe(&policy, &ds, &[ProbePoint::Start], 1).unwrap_err();
    assert!(format!("{err:#}").contains("two episodes"), "{err:#}");
    Ok(())
}

/// `training.augment`: without augmentation (the small preset's default, or `--no-augment`)
/// every training sample holds exactly the evaluation preprocessing of its frame (the server's
/// centre crop); with OFT's augmentation (`--augment`) none does. The resolved choice is the
/// run config's.
#[test]
fn no_augment_trains_on_the_evaluation_preprocessing() -> anyhow::Result<()> {
    use pearl_data::ImageMode;
    let (tmp, data) = fresh_dataset()?;
    for (flag, augment) in [(None, false), (Some(false), false), (Some(true), true)] {
        let out = tmp.path().join(format!("aug_{flag:?}"));
        std::fs::create_dir_all(&out)?;
        let mut a = args(&data, &out, 2);
        a.augment = flag;
        let d = setup(&a, &out)?;
        assert_eq!(d.cfg.training.augment, augment, "flag {flag:?}");
        let batch = d
            .train_loader(&a, 2, 0)?
            .next()
            .ok_or_else(|| anyhow::anyhow!("no batch"))??;
        let eval = d.builder(ImageMode::Eval)?;
        let per = batch.buffers.images.len() / batch.batch_size;
        for i in 0..batch.batch_size {
            let s = eval.build(batch.frames[i] as usize, &mut Rng::new(0))?;
            let same = s.buffers.images[..] == batch.buffers.images[i * per..(i + 1) * per];
            assert_eq!(same, !augment, "sample {i}, flag {flag:?}");
        }
    }
    Ok(())
}

/// `pearl train --init RUN --k 2` from a K = 0 run: every policy weight starts at the run's
/// (the frozen LoRA base drawn from that run's seed, whatever this run's seed is), the new
/// checkpoint keeps the run's architecture with the new K, `--refinement-only` moves the
/// refinement loop's weights alone, and options that would reshape the policy or another
/// dataset's statistics are refused.
#[test]
fn sft_starts_from_a_finished_run_with_init() -> anyhow::Result<()> {
    use pearl_train::stages::sft::{train, SftOptions};
    let (tmp, data) = fresh_dataset()?;
    let base = tmp.path().join("k0");
    let mut a = args(&data, &base, 2);
    a.seed = 3;
    let o0 = SftOptions {
        allow_untrained_wm: true,
        k: Some(0),
        train_backbone: Some(false),
        proprio_history: Some(2),
        ..SftOptions::default()
    };
    train(&a, &o0)?;
    let init_cfg = pearl_model::checkpoint::read_config(&checkpoint_dir(&base))?;
    let mut cfg = init_cfg.clone();
    cfg.refine.k = 2;

    let out = tmp.path().join("k2");
    let mut b = args(&data, &out, 1);
    b.seed = 7;
    let d = setup(&b, &out)?;
    let build = |init: Option<(std::path::PathBuf, u64)>, seed: u64| {
        SftStage::new(
            &cfg,
            None,
            init,
            seed,
            &out,
            d.bos_id,
            d.pad_id,
            DType::F32,
            &b.device,
        )
    };
    let started = build(
        Some((checkpoint_dir(&base).join("model.safetensors"), 3)),
        7,
    )?;
    let trainable: Snap = started.store().trainable_tensors();
    assert_eq!(max_diff(&trainable, &weights(&base)?)?, 0.0);
    let frozen = |s: &SftStage| -> Snap {
        s.store()
            .frozen()
            .into_iter()
            .filter(|(k, _)| pearl_model::params::is_backbone(k))
            .collect()
    };
    let base_frozen = frozen(&build(None, 3)?);
    assert!(!base_frozen.is_empty());
    assert_eq!(max_diff(&frozen(&started), &base_frozen)?, 0.0);
    assert!(max_diff(&frozen(&build(None, 7)?), &base_frozen)? > 0.0);

    let o = SftOptions {
        allow_untrained_wm: true,
        k: Some(2),
        init: Some(base.clone()),
        ..SftOptions::default()
    };
    train(&b, &o)?;
    let trained = pearl_model::checkpoint::read_config(&checkpoint_dir(&out))?;
    assert_eq!(trained.refine.k, 2);
    assert_eq!(trained.proprio.history, 2);
    assert!(!trained.training.train_backbone);

    // `--lambda-future-readout`: a K = 0 run has no readout, so it starts fresh; the loss term is
    // logged, the checkpoint keeps the head, and the policy acts from it.
    let fr = tmp.path().join("k2_future_readout");
    train(
        &args(&data, &fr, 2),
        &SftOptions {
            lambda_future_readout: Some(1.0),
            ..o.clone()
        },
    )?;
    assert!(weights(&base)?
        .keys()
        .all(|k| !pearl_model::refine::future_readout::is_readout(k)));
    assert!(weights(&fr)?
        .keys()
        .any(|k| pearl_model::refine::future_readout::is_readout(k)));
    let m = pearl_train::metrics::read_metrics(&fr.join("metrics.jsonl"))?;
    assert!(m.iter().all(|r| r
        .get("future_readout")
        .is_some_and(|v| v.is_finite() && v > 0.0)));
    let (_, chunk) = act_on_grey_frames(&fr)?;
    assert!(chunk.iter().flatten().all(|x| x.is_finite()));

    // `--refinement-only`: the rounds' modules move, the rest of the policy stays as loaded.
    let ro = tmp.path().join("k2_refinement_only");
    // (Two steps: the warm-up's rate at step 0 is 0.)
    let c = args(&data, &ro, 2);
    let r = SftOptions {
        refinement_only: Some(true),
        ..o.clone()
    };
    train(&c, &r)?;
    let (start, end) = (weights(&base)?, weights(&ro)?);
    let part = |w: &Snap, refine: bool| -> Snap {
        w.iter()
            .filter(|(k, _)| pearl_model::params::is_refinement(k) == refine)
            .map(|(k, t)| (k.clone(), t.clone()))
            .collect()
    };
    assert_eq!(max_diff(&part(&start, false), &part(&end, false))?, 0.0);
    assert!(max_diff(&part(&start, true), &part(&end, true))? > 0.0);
    // A run started from that checkpoint without the flag trains the whole policy again.
    let again = tmp.path().join("k2_from_refinement_only");
    train(
        &args(&data, &again, 2),
        &SftOptions {
            init: Some(ro.clone()),
            ..o.clone()
        },
    )?;
    assert!(max_diff(&part(&end, false), &part(&weights(&again)?, false))? > 0.0);

    let h = SftOptions {
        horizon: Some(4),
        ..o.clone()
    };
    assert_sft_refused(
        &data,
        &tmp.path().join("h"),
        &h,
        "--horizon cannot be combined",
    );
    let other = tmp.path().join("other");
    copy_dir(&base, &other)?;
    let stats = checkpoint_dir(&other).join("dataset_statistics.json");
    let mut s = std::fs::read_to_string(&stats)?;
    s.push(' ');
    std::fs::write(&stats, s)?;
    let x = SftOptions {
        init: Some(other),
        ..o
    };
    assert_sft_refused(
        &data,
        &tmp.path().join("x"),
        &x,
        "differs from this dataset's",
    );
    Ok(())
}
