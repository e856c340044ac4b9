//! `pearl train-vae | train-wm | train`: the stages before CRG-PRL.

use std::path::PathBuf;

use clap::Args;
use pearl_nn::optim::{AdamWConfig, LrSchedule};
use pearl_train::stages::data::setup;
use pearl_train::stages::runner::{self, checkpoint_dir, Optimisation};
use pearl_train::stages::sft::SftStage;
use pearl_train::stages::vae::{calibrate_latent_scale, VaeStage};
use pearl_train::stages::world_model::{stage_file, WorldModelStage, WORLD_MODEL_FILE};
use pearl_train::stages::StageArgs;

#[derive(Args, Clone)]
pub struct CommonArgs {
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// LeRobot v3 dataset directory. `train-vae` and `train-wm` take it repeatedly (several
    /// video sources, e.g. other tasks' videos beside the policy's demonstrations); the first
    /// defines the statistics.
    #[arg(long, required = true)]
    pub dataset: Vec<PathBuf>,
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
    /// JSON file with a whole `UwmConfig` replacing the preset's world-model section
    /// (`train-vae`, `train-wm`: e.g. other sizes; `train-wm` still takes the codec from the VAE
    /// run, `train` the whole section from the world-model run).
    #[arg(long)]
    pub world_model_config: Option<PathBuf>,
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
    /// Backbone adaptation: `full` (every backbone weight trains; the small preset's default,
    /// it has no pretrained backbone) or `lora` (LoRA over a frozen base; the paper's).
    #[arg(long)]
    pub backbone: Option<String>,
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
    let (first, rest) = c
        .dataset
        .split_first()
        .ok_or_else(|| anyhow::anyhow!("--dataset is required"))?;
    let mut a = StageArgs::new(&c.preset, first.clone(), c.steps, c.out.clone());
    a.extra_datasets = rest.to_vec();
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

/// `--world-model-config`: replace the world-model section (the data's action width kept).
fn override_world_model(
    data: &mut pearl_train::stages::data::DataSetup,
    c: &CommonArgs,
) -> anyhow::Result<()> {
    if let Some(p) = &c.world_model_config {
        let s = std::fs::read_to_string(p)
            .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", p.display()))?;
        let mut w = pearl_world_model::UwmConfig::from_json(&s)
            .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
        w.action_dim = data.cfg.world_model.action_dim;
        data.cfg.world_model = w;
        data.cfg.validate()?;
    }
    Ok(())
}

pub fn run_vae(x: TrainVaeArgs) -> anyhow::Result<()> {
    let a = stage_args(&x.common)?;
    let mut data = setup(&a, &a.out)?;
    override_world_model(&mut data, &x.common)?;
    let stage = VaeStage::new(&data.cfg, a.seed, &a.device)?;
    runner::run(&stage, &data, &a, optimisation(&a, &data.cfg))?;
    let s = calibrate_latent_scale(&stage, &data, &a, 2048)?;
    eprintln!(
        "latents: std {:.4} (mean {:.4}) over {} frames -> latent_scale {:.4}, {:.2}% outside the x0 clip",
        s.std,
        s.mean,
        s.frames,
        s.latent_scale,
        100.0 * s.frac_outside_clip
    );
    finish(&a)
}

pub fn run_wm(x: TrainWmArgs) -> anyhow::Result<()> {
    let a = stage_args(&x.common)?;
    let mut data = setup(&a, &a.out)?;
    override_world_model(&mut data, &x.common)?;
    let stage = WorldModelStage::new(&data.cfg, &x.vae, a.seed, &a.device)?;
    runner::run(&stage, &data, &a, optimisation(&a, &data.cfg))?;
    pearl_train::stages::world_model::imagination_sheet(&stage, &data, &a)?;
    finish(&a)
}

pub fn run_sft(x: TrainArgs) -> anyhow::Result<()> {
    let a = stage_args(&x.common)?;
    if !a.extra_datasets.is_empty() {
        anyhow::bail!(
            "`pearl train` takes one --dataset (the policy's demonstrations); several are for train-vae / train-wm"
        );
    }
    let data = setup(&a, &a.out)?;
    let mut cfg = data.cfg.clone();
    if let Some(k) = x.k {
        cfg.refine.k = k;
    }
    if let Some(w) = x.mse_warmup {
        cfg.training.mse_warmup_steps = w;
    }
    match x.backbone.as_deref() {
        None => {}
        Some("full") => cfg.training.train_backbone = true,
        Some("lora") => cfg.training.train_backbone = false,
        Some(other) => anyhow::bail!("unknown --backbone `{other}` (full or lora)"),
    }
    let wm = match (&x.world_model, x.allow_untrained_wm) {
        (Some(run), _) => {
            // The frozen world model is the one that run trained, with its config (codec
            // scale, sizes): the preset's world-model section does not apply.
            cfg.world_model = pearl_model::checkpoint::read_config(&checkpoint_dir(run))?.world_model;
            Some(stage_file(run, WORLD_MODEL_FILE)?)
        }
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
