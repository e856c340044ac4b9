//! `pearl train-reward`: the learned reward scorer of CRG-PRL (`pearl_train::stages::reward`).

use std::path::PathBuf;

use clap::Args;
use pearl_train::stages::reward::RewardOptions;

use super::args::RunArgs;

#[derive(Args)]
#[command(mut_arg("ckpt_every", |a| a.default_value("100")))]
pub struct TrainRewardArgs {
    /// LeRobot v3 dataset directory.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Optimizer steps in total (a resumed run continues up to this step).
    #[arg(long, default_value_t = 300)]
    pub steps: u64,
    #[command(flatten)]
    pub run: RunArgs,
    #[arg(long, default_value_t = 16)]
    pub batch_size: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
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
}

pub fn run(a: TrainRewardArgs) -> anyhow::Result<()> {
    let run = a.run.settings(a.steps)?;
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
    for p in pearl_train::plot::plot_run(&run.out)? {
        eprintln!("plot: {}", p.display());
    }
    eprintln!("scorer: {}", scorer.display());
    Ok(())
}
