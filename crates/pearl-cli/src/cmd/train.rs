//! `pearl train-vae | train-wm | train`: the stages before CRG-PRL.

use std::path::PathBuf;

use clap::Args;
use pearl_nn::optim::{AdamWConfig, LrSchedule};
use pearl_train::stages::data::setup;
use pearl_train::stages::runner::{self, checkpoint_dir, Optimisation};
use pearl_train::stages::sft::SftStage;
use pearl_train::stages::vae::VaeStage;
use pearl_train::stages::world_model::{stage_file, WorldModelStage, WORLD_MODEL_FILE};
use pearl_train::stages::StageArgs;

#[derive(Args, Clone)]
pub struct CommonArgs {
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// LeRobot v3 dataset directory.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Optimizer steps in total (a resumed run continues up to this step).
    #[arg(long)]
    pub steps: u64,
    /// Run directory (metrics.jsonl, checkpoint/, plots).
    #[arg(long)]
    pub out: PathBuf,
    /// Continue from the checkpoint of this run directory.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Batch size (default: the config's, 32).
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Peak learning rate (default: the config's, 2e-4).
    #[arg(long)]
    pub lr: Option<f64>,
    /// LR warm-up steps (default: the config's, 200).
    #[arg(long)]
    pub warmup: Option<u64>,
    #[arg(long, default_value_t = 10)]
    pub log_every: u64,
    #[arg(long, default_value_t = 500)]
    pub ckpt_every: u64,
    #[arg(long, default_value_t = 100)]
    pub val_every: u64,
    /// Data-loading threads.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// `cpu` (default) or `cuda` (needs the `cuda` build feature).
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

#[derive(Args)]
pub struct TrainVaeArgs {
    #[command(flatten)]
    pub common: CommonArgs,
}

#[derive(Args)]
pub struct TrainWmArgs {
    #[command(flatten)]
    pub common: CommonArgs,
    /// The `train-vae` run whose VAE the world model builds on.
    #[arg(long)]
    pub vae: PathBuf,
}

#[derive(Args)]
pub struct TrainArgs {
    #[command(flatten)]
    pub common: CommonArgs,
    /// The `train-wm` run whose world model stays frozen.
    #[arg(long)]
    pub world_model: Option<PathBuf>,
    /// Train against a freshly initialised frozen world model (tests and smoke runs only).
    #[arg(long)]
    pub allow_untrained_wm: bool,
    /// Override the number of refinement rounds K.
    #[arg(long)]
    pub k: Option<usize>,
    /// Steps of the action-MSE warm-up omega(n) (paper: 1000; shorten for short CPU runs).
    #[arg(long)]
    pub mse_warmup: Option<usize>,
    /// Compute precision: `f32`, or `bf16` (bf16 weights / activations / gradients, f32 loss and
    /// AdamW master weights; meant for `--device cuda`, also runs on the CPU).
    #[arg(long, default_value = "f32")]
    pub precision: String,
}

fn precision(name: &str) -> anyhow::Result<candle_core::DType> {
    match name {
        "f32" => Ok(candle_core::DType::F32),
        "bf16" => Ok(candle_core::DType::BF16),
        other => anyhow::bail!("unknown --precision `{other}` (f32 or bf16)"),
    }
}

pub fn device(name: &str) -> anyhow::Result<candle_core::Device> {
    match name {
        "cpu" => Ok(candle_core::Device::Cpu),
        "cuda" => {
            #[cfg(feature = "cuda")]
            {
                Ok(candle_core::Device::new_cuda(0)?)
            }
            #[cfg(not(feature = "cuda"))]
            {
                anyhow::bail!("this binary was built without CUDA: rebuild with `--features cuda`")
            }
        }
        other => anyhow::bail!("unknown device `{other}` (cpu or cuda)"),
    }
}

fn stage_args(c: &CommonArgs) -> anyhow::Result<StageArgs> {
    let mut a = StageArgs::new(&c.preset, c.dataset.clone(), c.steps, c.out.clone());
    a.resume = c.resume.clone();
    a.seed = c.seed;
    a.batch_size = c.batch_size;
    a.lr = c.lr;
    a.warmup = c.warmup;
    a.log_every = c.log_every.max(1);
    a.ckpt_every = c.ckpt_every.max(1);
    a.val_every = c.val_every.max(1);
    a.workers = c.workers.max(1);
    a.device = device(&c.device)?;
    Ok(a)
}

fn optimisation(a: &StageArgs, cfg: &pearl_model::PearlConfig) -> Optimisation {
    let t = &cfg.training;
    let lr = a.lr.unwrap_or(t.lr);
    let warmup = a.warmup.unwrap_or(t.warmup_steps as u64);
    Optimisation {
        adamw: AdamWConfig {
            lr,
            weight_decay: t.weight_decay,
            ..AdamWConfig::default()
        },
        schedule: LrSchedule::new(lr, warmup.min(a.steps), a.steps),
        grad_clip: t.grad_clip,
        batch_size: a.batch_size.unwrap_or(t.batch_size),
        groups: vec![],
    }
}

fn finish(a: &StageArgs) -> anyhow::Result<()> {
    let plots = pearl_train::plot::plot_run(&a.out)?;
    eprintln!("checkpoint: {}", checkpoint_dir(&a.out).display());
    for p in plots {
        eprintln!("plot: {}", p.display());
    }
    Ok(())
}

pub fn run_vae(x: TrainVaeArgs) -> anyhow::Result<()> {
    let a = stage_args(&x.common)?;
    let data = setup(&a, &a.out)?;
    let stage = VaeStage::new(&data.cfg, a.seed, &a.device)?;
    runner::run(&stage, &data, &a, optimisation(&a, &data.cfg))?;
    finish(&a)
}

pub fn run_wm(x: TrainWmArgs) -> anyhow::Result<()> {
    let a = stage_args(&x.common)?;
    let data = setup(&a, &a.out)?;
    let stage = WorldModelStage::new(&data.cfg, &x.vae, a.seed, &a.device)?;
    runner::run(&stage, &data, &a, optimisation(&a, &data.cfg))?;
    pearl_train::stages::world_model::imagination_sheet(&stage, &data, &a)?;
    finish(&a)
}

pub fn run_sft(x: TrainArgs) -> anyhow::Result<()> {
    let a = stage_args(&x.common)?;
    let data = setup(&a, &a.out)?;
    let mut cfg = data.cfg.clone();
    if let Some(k) = x.k {
        cfg.refine.k = k;
    }
    if let Some(w) = x.mse_warmup {
        cfg.training.mse_warmup_steps = w;
    }
    let wm = match (&x.world_model, x.allow_untrained_wm) {
        (Some(run), _) => Some(stage_file(run, WORLD_MODEL_FILE)?),
        (None, true) => None,
        (None, false) => anyhow::bail!(
            "`pearl train` needs a trained world model (--world-model RUN_DIR from `pearl train-wm`); pass --allow-untrained-wm to train against a freshly initialised one"
        ),
    };
    let stage = SftStage::new(
        &cfg,
        wm,
        a.seed,
        &a.out,
        data.bos_id,
        data.pad_id,
        precision(&x.precision)?,
        &a.device,
    )?;
    runner::run(&stage, &data, &a, optimisation(&a, &cfg))?;
    finish(&a)
}
