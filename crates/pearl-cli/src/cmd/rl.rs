//! `pearl rl`: CRG-PRL (paper Sec. 3.5, App. B) on a supervised checkpoint.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use pearl_data::BatchTensors;
use pearl_model::checkpoint::{STATS_FILE, TOKENIZER_FILE};
use pearl_nn::optim::{AdamWConfig, LrSchedule};
use pearl_rl::learned::LearnedScorer;
use pearl_rl::robometer::{RobometerClient, RobometerConfig};
use pearl_rl::{RewardScorer, RlConfig};
use pearl_runtime::Checkpoint;
use pearl_train::stages::data::setup;
use pearl_train::stages::rl::{param_groups, write_back, RlStage};
use pearl_train::stages::runner::{self, Optimisation};
use pearl_train::stages::StageArgs;

#[derive(Args)]
pub struct RlArgs {
    /// The supervised run (or its `checkpoint/`) to start from.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The LeRobot v3 dataset the supervised run was trained on (same statistics, same prompts).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Optimizer steps (paper: 2000), one rollout buffer each.
    #[arg(long)]
    pub steps: u64,
    #[arg(long)]
    pub out: PathBuf,
    /// `learned:RUN_DIR` (a `pearl train-reward` run) or `robometer:http://HOST:PORT`.
    #[arg(long)]
    pub scorer: String,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Continue from the checkpoint of this run directory.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Task samples per rollout buffer B (paper: 8).
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Branches per round M (paper: 8).
    #[arg(long)]
    pub m: Option<usize>,
    /// Retained imagined frames per branch H_judge (paper: 3).
    #[arg(long)]
    pub h_judge: Option<usize>,
    /// RL settings as JSON (fields of `RlConfig`; missing fields take the paper's values).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Batches of frozen SFT rollouts for the c_k estimate.
    #[arg(long, default_value_t = 8)]
    pub c_batches: usize,
    #[arg(long, default_value_t = 5)]
    pub log_every: u64,
    #[arg(long, default_value_t = 50)]
    pub ckpt_every: u64,
    #[arg(long, default_value_t = 50)]
    pub val_every: u64,
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

/// `learned:RUN_DIR` or `robometer:URL`.
pub fn scorer_from_spec(
    spec: &str,
    dev: &candle_core::Device,
) -> anyhow::Result<Box<dyn RewardScorer>> {
    match spec.split_once(':') {
        Some(("learned", dir)) => Ok(Box::new(LearnedScorer::load(Path::new(dir), dev)?)),
        Some(("robometer", url)) => {
            let client = RobometerClient::new(RobometerConfig {
                url: url.to_string(),
                ..RobometerConfig::default()
            })?;
            client
                .health()
                .with_context(|| format!("Robometer server at {url} is not answering /health"))?;
            Ok(Box::new(client))
        }
        _ => anyhow::bail!(
            "--scorer must be `learned:RUN_DIR` or `robometer:http://HOST:PORT`, got `{spec}`"
        ),
    }
}

/// The RL data set-up must normalise and tokenise exactly as the supervised run did.
fn check_same_artifacts(sft: &Path, out: &Path) -> anyhow::Result<()> {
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

pub fn run(x: RlArgs) -> anyhow::Result<()> {
    let dev = super::train::device(&x.device)?;
    let mut rl: RlConfig = match &x.config {
        Some(p) => pearl_nn::io::read_json(p)?,
        None => RlConfig::paper(),
    };
    rl.steps = x.steps as usize;
    if let Some(b) = x.batch_size {
        rl.batch = b;
    }
    if let Some(m) = x.m {
        rl.m = m;
    }
    if let Some(h) = x.h_judge {
        rl.h_judge = h;
    }
    rl.validate()?;
    // The checkpoint's artifacts (config, tokenizer, statistics), checked before the data
    // set-up; `RlStage::load` derives the prompt ids from them as the runtime does.
    let sft = Checkpoint::open(&x.checkpoint)?;
    let sft_dir = sft.dir.clone();
    let mut a = StageArgs::new(
        &sft.config.preset,
        x.dataset.clone(),
        x.steps,
        x.out.clone(),
    );
    a.resume = x.resume.clone();
    a.seed = x.seed;
    a.batch_size = Some(rl.batch);
    a.log_every = x.log_every.max(1);
    a.ckpt_every = x.ckpt_every.max(1);
    a.val_every = x.val_every.max(1);
    a.workers = x.workers.max(1);
    a.device = dev.clone();
    let data = setup(&a, &a.out)?;
    check_same_artifacts(&sft_dir, &a.out)?;
    let scorer = scorer_from_spec(&x.scorer, &dev)?;
    let mut stage = RlStage::load(&sft_dir, rl.clone(), scorer, data.ds.tasks().to_vec(), &dev)?;
    // c_k: estimated once before RL on frozen SFT rollouts, stored with the run; a resumed run
    // reads it back.
    let stored = a.resume.as_ref().map(|r| write_back::load(r)).transpose()?;
    let scale = match stored {
        Some(s) => s,
        None => {
            let mut ca = a.clone();
            ca.steps = x.c_batches.max(1) as u64;
            ca.seed = x.seed ^ 0xc0ffee;
            let batches: Vec<BatchTensors> = data
                .train_loader(&ca, rl.batch, 0)?
                .map(|b| b.and_then(|b| Ok(b.to_tensors(&dev)?)))
                .collect::<anyhow::Result<_>>()?;
            eprintln!(
                "estimating c_k on {} batches of frozen SFT rollouts",
                batches.len()
            );
            stage.estimate_write_back_scale(&batches, x.seed)?
        }
    };
    stage.set_write_back_scale(scale)?;
    stage.save_settings(&a.out)?;
    eprintln!(
        "c_k = {:?}, sigma_k = {:?}, world-model calls per sample = {}",
        stage.write_back_scale().finish()?,
        stage.sigmas(),
        pearl_rl::wm_calls_per_sample(stage.config().refine.k, rl.m, rl.h_judge)
    );
    let o = Optimisation {
        adamw: AdamWConfig {
            lr: 1.0,
            weight_decay: stage.config().training.weight_decay,
            ..AdamWConfig::default()
        },
        // Constant rates (the paper names no RL schedule); the groups carry Table 7's rates.
        schedule: LrSchedule::new(1.0, 0, x.steps).with_min_lr(1.0),
        grad_clip: stage.config().training.grad_clip,
        batch_size: rl.batch,
        groups: param_groups(&rl),
    };
    runner::run(&stage, &data, &a, o)?;
    for p in pearl_train::plot::plot_run(&a.out)? {
        eprintln!("plot: {}", p.display());
    }
    eprintln!("checkpoint: {}", runner::checkpoint_dir(&a.out).display());
    Ok(())
}

#[derive(Args)]
pub struct RlScoreArgs {
    /// A policy checkpoint (SFT or RL run, or its `checkpoint/`).
    #[arg(long)]
    pub checkpoint: PathBuf,
    #[arg(long)]
    pub dataset: PathBuf,
    /// `learned:RUN_DIR` or `robometer:http://HOST:PORT`.
    #[arg(long)]
    pub scorer: String,
    /// Held-out batches to score.
    #[arg(long, default_value_t = 8)]
    pub batches: usize,
    #[arg(long, default_value_t = 4)]
    pub batch_size: usize,
    /// Imagined frames per score (paper: 3).
    #[arg(long, default_value_t = 3)]
    pub h_judge: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Where the data set-up writes its statistics / tokenizer (compared with the checkpoint's).
    #[arg(long, default_value = "runs/rl_score")]
    pub out: PathBuf,
}

/// `pearl rl-score`: mean process reward of a checkpoint's own final plan on held-out samples
/// (the quantity CRG-PRL raises, measured without exploration), printed as JSON.
pub fn run_score(x: RlScoreArgs) -> anyhow::Result<()> {
    let dev = candle_core::Device::Cpu;
    let ckpt = Checkpoint::open(&x.checkpoint)?;
    let dir = ckpt.dir.clone();
    let mut a = StageArgs::new(&ckpt.config.preset, x.dataset.clone(), 1, x.out.clone());
    a.seed = x.seed;
    a.val_batches = x.batches.max(1);
    let data = setup(&a, &a.out)?;
    check_same_artifacts(&dir, &a.out)?;
    let rl = RlConfig {
        h_judge: x.h_judge,
        ..RlConfig::paper()
    };
    let stage = RlStage::load(
        &dir,
        rl,
        scorer_from_spec(&x.scorer, &dev)?,
        data.ds.tasks().to_vec(),
        &dev,
    )?;
    let mut rewards = vec![];
    for (i, b) in data.val_batches(&a, x.batch_size)?.iter().enumerate() {
        let b = b.to_tensors(&dev)?;
        let mut rng = pearl_nn::rng::Rng::derive(x.seed, &format!("rl-score/{i}"));
        rewards.extend(stage.final_reward(&b, &mut rng)?);
    }
    if rewards.is_empty() {
        anyhow::bail!("no held-out samples to score in {}", x.dataset.display());
    }
    let n = rewards.len() as f64;
    let mean = rewards.iter().map(|&r| r as f64).sum::<f64>() / n;
    let var = rewards
        .iter()
        .map(|&r| (r as f64 - mean).powi(2))
        .sum::<f64>()
        / (n - 1.0).max(1.0);
    let out = serde_json::json!({
        "checkpoint": dir,
        "samples": rewards.len(),
        "mean_reward": mean,
        "sem": (var / n).sqrt(),
        "rewards": rewards,
    });
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(spec: &str) -> String {
        match scorer_from_spec(spec, &candle_core::Device::Cpu) {
            Ok(_) => panic!("`{spec}` was accepted"),
            Err(e) => format!("{e:#}"),
        }
    }

    #[test]
    fn bad_scorer_specs_are_explained() {
        assert!(err("robometer").contains("learned:RUN_DIR"));
        assert!(err("magic:foo").contains("learned:RUN_DIR"));
        assert!(err("learned:/nonexistent/run").contains("scorer_config.json"));
        assert!(err("robometer:ftp://x").contains("http://"));
        // Nothing listens on port 9 of localhost: the health check fails with a clear message.
        assert!(err("robometer:http://127.0.0.1:9").contains("not answering /health"));
    }
}
