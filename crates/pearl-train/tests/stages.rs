//! Training stages on a tiny synthetic LeRobot dataset: exact resume, frozen parameters stay
//! put while trainable ones move, checkpoints load into a policy.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use pearl_data::{DatasetWriter, FeatureInfo, Frame, FrameValue, WriterConfig};
use pearl_nn::rng::Rng;
use pearl_train::stages::data::setup;
use pearl_train::stages::runner::{self, checkpoint_dir, Optimisation};
use pearl_train::stages::sft::SftStage;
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
fn run_sft(a: &StageArgs) -> anyhow::Result<(Snap, Snap)> {
    let data = setup(a, &a.out)?;
    let mut cfg = data.cfg.clone();
    cfg.refine.k = 2;
    let stage = SftStage::new(
        &cfg,
        None,
        a.seed,
        &a.out,
        data.bos_id,
        data.pad_id,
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
    let tmp = tempfile::tempdir()?;
    let data = tmp.path().join("data");
    write_dataset(&data)?;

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
