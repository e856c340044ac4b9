//! `pearl rl` and `pearl rl-score` end to end: the RL settings merged from a file and the
//! command line, the data set-up checked against the supervised checkpoint, `c_k` estimated
//! (or read back on resume), the optimizer groups of Table 7 and the loop.

use std::path::{Path, PathBuf};

use pearl_data::BatchTensors;
use pearl_model::checkpoint::{STATS_FILE, TOKENIZER_FILE};
use pearl_model::PearlConfig;
use pearl_nn::optim::{AdamWConfig, LrSchedule};
use pearl_rl::{RewardScorer, RlConfig};
use pearl_runtime::Checkpoint;

use super::{param_groups, write_back, RlStage};
use crate::stages::data::{setup, DataSetup};
use crate::stages::runner::{self, Optimisation};
use crate::stages::{RunSettings, StageArgs};

/// RL settings beside the file: a JSON `RlConfig` (missing fields take the paper's values)
/// and the command line's overrides.
#[derive(Clone, Debug, Default)]
pub struct RlOverrides {
    pub config: Option<PathBuf>,
    /// Task samples per rollout buffer B.
    pub batch: Option<usize>,
    /// Branches per round M.
    pub m: Option<usize>,
    /// Retained imagined frames per branch H_judge.
    pub h_judge: Option<usize>,
}

impl RlOverrides {
    /// The `RlConfig` of a run of `steps` optimizer steps (validated).
    pub fn config(&self, steps: u64) -> anyhow::Result<RlConfig> {
        let mut rl: RlConfig = match &self.config {
            Some(p) => pearl_nn::io::read_json(p)?,
            None => RlConfig::paper(),
        };
        rl.steps = steps as usize;
        if let Some(b) = self.batch {
            rl.batch = b;
        }
        if let Some(m) = self.m {
            rl.m = m;
        }
        if let Some(h) = self.h_judge {
            rl.h_judge = h;
        }
        rl.validate()?;
        Ok(rl)
    }
}

/// The RL data set-up must normalise and tokenise exactly as the supervised run did: the
/// statistics and tokenizer written into `out` must equal the checkpoint `sft`'s.
pub fn check_same_artifacts(sft: &Path, out: &Path) -> anyhow::Result<()> {
    for f in [STATS_FILE, TOKENIZER_FILE] {
        let (a, b) = (sft.join(f), out.join(f));
        let (va, vb): (serde_json::Value, serde_json::Value) =
            (pearl_nn::io::read_json(&a)?, pearl_nn::io::read_json(&b)?);
        if va != vb {
            anyhow::bail!(
                "{} differs from the supervised checkpoint's {}: is --dataset the data the checkpoint was trained on?",
                b.display(),
                a.display()
            );
        }
    }
    Ok(())
}

/// CRG-PRL's optimisation: AdamW with the config's weight decay and clipping, constant rates
/// (the paper names no RL schedule) in the groups of Table 7 (RefineNet at `lr_refine`,
/// FutureEncoder at `lr_future`), one rollout buffer of `rl.batch` samples per step.
pub fn optimisation(rl: &RlConfig, cfg: &PearlConfig, steps: u64) -> Optimisation {
    Optimisation {
        adamw: AdamWConfig {
            lr: 1.0,
            weight_decay: cfg.training.weight_decay,
            ..AdamWConfig::default()
        },
        schedule: LrSchedule::new(1.0, 0, steps).with_min_lr(1.0),
        grad_clip: cfg.training.grad_clip,
        batch_size: rl.batch,
        groups: param_groups(rl),
    }
}

/// A `pearl rl` run ready to train: the stage with `c_k` set, its data and arguments.
pub struct RlRun {
    stage: RlStage,
    data: DataSetup,
    args: StageArgs,
}

impl RlRun {
    /// Open the supervised checkpoint `sft` (a run directory or its `checkpoint/`), set up
    /// `dataset` (it must give the checkpoint's statistics and tokenizer), load the stage with
    /// `scorer`, set `c_k` (read back from `run.resume`, else estimated on `c_batches` batches
    /// of frozen SFT rollouts) and write the RL settings into `run.out`.
    pub fn prepare(
        sft: &Path,
        dataset: &Path,
        run: &RunSettings,
        rl: RlConfig,
        scorer: Box<dyn RewardScorer>,
        c_batches: usize,
    ) -> anyhow::Result<Self> {
        rl.validate()?;
        // The checkpoint's artifacts (config, tokenizer, statistics), checked before the data
        // set-up; `RlStage::load` derives the prompt ids from them as the runtime does.
        let ckpt = Checkpoint::open(sft)?;
        let mut args = StageArgs::from_run(&ckpt.config.preset, &[dataset.to_path_buf()], run)?;
        args.batch_size = Some(rl.batch);
        let data = setup(&args, &args.out)?;
        check_same_artifacts(&ckpt.dir, &args.out)?;
        let dev = args.device.clone();
        let mut stage = RlStage::load(
            &ckpt.dir,
            rl.clone(),
            scorer,
            data.ds.tasks().to_vec(),
            &dev,
        )?;
        // c_k: estimated once before RL on frozen SFT rollouts, stored with the run and its
        // checkpoints; a resumed run reads the checkpoint's copy back (hash-verified).
        let scale = match &args.resume {
            Some(r) => write_back::load_for_resume(r)?,
            None => {
                let mut ca = args.clone();
                ca.steps = c_batches.max(1) as u64;
                ca.seed = args.seed ^ 0xc0ffee;
                let batches: Vec<BatchTensors> = data
                    .train_loader(&ca, rl.batch, 0)?
                    .map(|b| b.and_then(|b| Ok(b.to_tensors(&dev)?)))
                    .collect::<anyhow::Result<_>>()?;
                stage.estimate_write_back_scale(&batches, args.seed)?
            }
        };
        stage.set_write_back_scale(scale)?;
        stage.save_settings(&args.out)?;
        Ok(Self { stage, data, args })
    }

    pub fn stage(&self) -> &RlStage {
        &self.stage
    }

    /// `c_k` per round.
    pub fn write_back_scale(&self) -> anyhow::Result<Vec<f32>> {
        self.stage.write_back_scale().finish()
    }

    /// World-model calls per sample and step (App. B.2).
    pub fn wm_calls_per_sample(&self) -> usize {
        let rl = self.stage.rl_config();
        pearl_rl::wm_calls_per_sample(self.stage.config().refine.k, rl.m, rl.h_judge)
    }

    /// Train to `run.steps`; returns the checkpoint directory.
    pub fn train(self) -> anyhow::Result<PathBuf> {
        let o = optimisation(self.stage.rl_config(), self.stage.config(), self.args.steps);
        runner::run(&self.stage, &self.data, &self.args, o)?;
        Ok(runner::checkpoint_dir(&self.args.out))
    }
}

/// What `pearl rl-score` measures.
#[derive(Clone, Debug)]
pub struct ScoreOptions {
    /// A policy checkpoint (SFT or RL run, or its `checkpoint/`).
    pub checkpoint: PathBuf,
    pub dataset: PathBuf,
    /// Held-out batches to score.
    pub batches: usize,
    pub batch_size: usize,
    /// Imagined frames per score.
    pub h_judge: usize,
    pub seed: u64,
    /// Where the data set-up writes its statistics / tokenizer (compared with the checkpoint's).
    pub out: PathBuf,
    /// Where the policy runs.
    pub device: candle_core::Device,
}

/// `pearl rl-score`'s result.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ScoreReport {
    pub checkpoint: PathBuf,
    pub samples: usize,
    pub mean_reward: f64,
    /// Standard error of the mean.
    pub sem: f64,
    pub rewards: Vec<f32>,
}

/// Mean process reward of a checkpoint's own final plan ([`RlStage::final_reward`]) on
/// held-out samples of `o.dataset`: the quantity CRG-PRL raises, measured without exploration.
pub fn score(o: &ScoreOptions, scorer: Box<dyn RewardScorer>) -> anyhow::Result<ScoreReport> {
    let dev = o.device.clone();
    let ckpt = Checkpoint::open(&o.checkpoint)?;
    let mut a = StageArgs::new(&ckpt.config.preset, o.dataset.clone(), 1, o.out.clone());
    a.seed = o.seed;
    a.val_batches = o.batches.max(1);
    let data = setup(&a, &a.out)?;
    check_same_artifacts(&ckpt.dir, &a.out)?;
    let rl = RlConfig {
        h_judge: o.h_judge,
        ..RlConfig::paper()
    };
    let stage = RlStage::load(&ckpt.dir, rl, scorer, data.ds.tasks().to_vec(), &dev)?;
    let mut rewards = vec![];
    for (i, b) in data.val_batches(&a, o.batch_size)?.iter().enumerate() {
        let b = b.to_tensors(&dev)?;
        let mut rng = pearl_nn::rng::Rng::derive(o.seed, &format!("rl-score/{i}"));
        rewards.extend(stage.final_reward(&b, &mut rng)?);
    }
    if rewards.is_empty() {
        anyhow::bail!("no held-out samples to score in {}", o.dataset.display());
    }
    let n = rewards.len() as f64;
    let mean = rewards.iter().map(|&r| r as f64).sum::<f64>() / n;
    let var = rewards
        .iter()
        .map(|&r| (r as f64 - mean).powi(2))
        .sum::<f64>()
        / (n - 1.0).max(1.0);
    Ok(ScoreReport {
        checkpoint: ckpt.dir,
        samples: rewards.len(),
        mean_reward: mean,
        sem: (var / n).sqrt(),
        rewards,
    })
}
