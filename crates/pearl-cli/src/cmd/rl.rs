//! `pearl rl` (CRG-PRL, paper Sec. 3.5, App. B, on a supervised checkpoint) and
//! `pearl rl-score` (`pearl_train::stages::rl`).

use std::path::PathBuf;

use clap::Args;
use pearl_rl::scorer_from_spec;
use pearl_train::stages::rl::{RlOverrides, RlRun, ScoreOptions};

use super::args::{DeviceArg, LoaderRunArgs};

#[derive(Args)]
#[command(
    mut_arg("log_every", |a| a.default_value("5")),
    mut_arg("ckpt_every", |a| a.default_value("50")),
    mut_arg("val_every", |a| a.default_value("50"))
)]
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
    /// `learned:RUN_DIR` (a `pearl train-reward` run) or `robometer:http://HOST:PORT`.
    #[arg(long)]
    pub scorer: String,
    #[command(flatten)]
    pub run: LoaderRunArgs,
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
}

pub fn run(x: RlArgs) -> anyhow::Result<()> {
    let run = x.run.settings(x.steps)?;
    let rl = RlOverrides {
        config: x.config,
        batch: x.batch_size,
        m: x.m,
        h_judge: x.h_judge,
    }
    .config(x.steps)?;
    let scorer = scorer_from_spec(&x.scorer, &run.device)?;
    if run.resume.is_none() {
        eprintln!(
            "estimating c_k on {} batches of frozen SFT rollouts",
            x.c_batches.max(1)
        );
    }
    let r = RlRun::prepare(&x.checkpoint, &x.dataset, &run, rl, scorer, x.c_batches)?;
    eprintln!(
        "c_k = {:?}, sigma_k = {:?}, world-model calls per sample = {}",
        r.write_back_scale()?,
        r.stage().sigmas(),
        r.wm_calls_per_sample()
    );
    let ckpt = r.train()?;
    for p in pearl_train::plot::plot_run(&run.out)? {
        eprintln!("plot: {}", p.display());
    }
    eprintln!("checkpoint: {}", ckpt.display());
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
    #[command(flatten)]
    pub device: DeviceArg,
}

/// `pearl rl-score`: mean process reward of a checkpoint's own final plan on held-out samples
/// (the quantity CRG-PRL raises, measured without exploration), printed as JSON.
pub fn run_score(x: RlScoreArgs) -> anyhow::Result<()> {
    let device = x.device.device()?;
    let scorer = scorer_from_spec(&x.scorer, &device)?;
    let o = ScoreOptions {
        checkpoint: x.checkpoint,
        dataset: x.dataset,
        batches: x.batches,
        batch_size: x.batch_size,
        h_judge: x.h_judge,
        seed: x.seed,
        out: x.out,
        device,
    };
    let report = pearl_train::stages::rl::score(&o, scorer)?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}
