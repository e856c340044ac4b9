//! `pearl train-reward`: the learned reward scorer of CRG-PRL (`pearl_train::stages::reward`).

use std::path::PathBuf;

use clap::Args;
use pearl_train::stages::reward::RewardOptions;
use pearl_train::stages::RunSettings;

#[derive(Args)]
pub struct TrainRewardArgs {
    /// LeRobot v3 dataset directory.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Run directory (metrics.jsonl, checkpoint/, the finished scorer.safetensors and
    /// scorer_config.json that `pearl rl --scorer learned:RUN_DIR` reads).
    #[arg(long)]
    pub out: PathBuf,
    /// Optimizer steps in total (a resumed run continues up to this step).
    #[arg(long, default_value_t = 300)]
    pub steps: u64,
    #[arg(long, default_value_t = 16)]
    pub batch_size: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Camera feature the scorer reads.
    #[arg(long, default_value = "observation.images.image")]
    pub camera: String,
    /// Keep every n-th frame of each episode.
    #[arg(long, default_value_t = 2)]
    pub frame_stride: usize,
    /// A `pearl train-wm` run: also train on frames this world model imagines.
    #[arg(long)]
    pub world_model: Option<PathBuf>,
    /// Fraction of episodes held out for the validation check.
    #[arg(long, default_value_t = 0.1)]
    pub val_fraction: f64,
    #[arg(long, default_value_t = 100)]
    pub val_every: u64,
    #[arg(long, default_value_t = 10)]
    pub log_every: u64,
    #[arg(long, default_value_t = 100)]
    pub ckpt_every: u64,
    /// Continue from the checkpoint of this run directory.
    #[arg(long)]
    pub resume: Option<PathBuf>,
}

pub fn run(a: TrainRewardArgs) -> anyhow::Result<()> {
    let run = RunSettings {
        resume: a.resume,
        seed: a.seed,
        log_every: a.log_every,
        ckpt_every: a.ckpt_every,
        val_every: a.val_every,
        ..RunSettings::new(a.out.clone(), a.steps)
    };
    let o = RewardOptions {
        batch_size: a.batch_size,
        lr: a.lr,
        camera: a.camera,
        frame_stride: a.frame_stride,
        world_model: a.world_model,
        val_fraction: a.val_fraction,
        ..RewardOptions::new(a.dataset)
    };
    if let Some(wm) = &o.world_model {
        eprintln!("imagining a twin of each episode with {}", wm.display());
    }
    let scorer = pearl_train::stages::reward::train(&run, &o)?;
    for p in pearl_train::plot::plot_run(&a.out)? {
        eprintln!("plot: {}", p.display());
    }
    eprintln!("scorer: {}", scorer.display());
    Ok(())
}
