//! `pearl train-vae | train-wm | train`: the stages before CRG-PRL.

use std::path::{Path, PathBuf};

use clap::Args;
use pearl_model::refine::{FutureControl, RefineMemory};
use pearl_train::stages::runner::checkpoint_dir;
use pearl_train::stages::sft::SftOptions;
use pearl_train::stages::StageArgs;

use super::args::LoaderRunArgs;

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
    #[command(flatten)]
    pub run: LoaderRunArgs,
    /// Batch size (default: the config's, 32).
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Peak learning rate (default: the config's, 2e-4).
    #[arg(long)]
    pub lr: Option<f64>,
    /// LR warm-up steps (default: the config's, 200).
    #[arg(long)]
    pub warmup: Option<u64>,
    /// Train on OFT's augmentation (random crop, colour jitter; the teacher stretch) whatever
    /// the preset's `training.augment` says (default: openvla-7b yes, small no).
    #[arg(long, conflicts_with = "no_augment")]
    pub augment: bool,
    /// Train on the evaluation preprocessing (the server's 90 %-area centre crop) whatever the
    /// preset's `training.augment` says.
    #[arg(long)]
    pub no_augment: bool,
    /// JSON file with a whole `UwmConfig` replacing the preset's world-model section
    /// (`train-vae`, `train-wm`: e.g. other sizes; `train-wm` still takes the codec from the VAE
    /// run, `train` the whole section from the world-model run).
    #[arg(long)]
    pub world_model_config: Option<PathBuf>,
    /// Train on part I of N of the training episodes (`1/2`: every second one from the first),
    /// keeping the whole dataset's statistics and validation episodes, so that a `--init` run
    /// on `2/2` sees episodes its start never trained on. Default: all of them.
    #[arg(long, value_name = "I/N", value_parser = pearl_data::EpisodePart::parse)]
    pub train_part: Option<pearl_data::EpisodePart>,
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
    #[arg(long, required_unless_present = "init")]
    pub vae: Option<PathBuf>,
    /// Post-train a finished `train-wm` run's world model on these datasets instead (paper
    /// Sec. 4.1: UWM post-trained on action-free video): its weights, config and VAE, a fresh
    /// optimiser and schedule.
    #[arg(long, conflicts_with = "vae")]
    pub init: Option<PathBuf>,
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
    /// Action-chunk length H (paper 8; the serve and eval path follows the checkpoint's).
    #[arg(long)]
    pub horizon: Option<usize>,
    /// What RefineNet cross-attends to: `future` (s_k, the paper's) or `future_and_visual`
    /// (`[s_k, z_vis]`, an ablation).
    #[arg(long)]
    pub refine_memory: Option<String>,
    /// The future the FutureEncoder reads: `imagined` (the method), or the ablation controls
    /// `shuffled` (another sample's) and `zeros`; the checkpoint keeps it for evaluation.
    /// `real` (the sample's recorded future, an oracle) trains a policy that is measured on
    /// held-out batches only: it cannot act where no future is recorded.
    #[arg(long)]
    pub future_control: Option<String>,
    /// RefineNet's output projection at initialisation: `zeros` (the default: delta_k = 0 at
    /// step 0) or `default` (PyTorch's init; an ablation).
    #[arg(long, value_parser = ["zeros", "default"])]
    pub refine_out_init: Option<String>,
    /// Weight of the teacher-alignment loss lambda_align (the SFT objective, paper Sec. 3.5;
    /// default: the preset's, 1). 0 trains the rounds on the action losses alone.
    #[arg(long)]
    pub lambda_align: Option<f64>,
    /// Weight of the auxiliary future readout (not in the paper; docs/training.md): a linear
    /// head reads the chunk from each round's future summary s_k, through a stop-gradient at
    /// the imagined future, teaching the FutureEncoder to read it. 0 (default): no readout.
    #[arg(long)]
    pub lambda_future_readout: Option<f64>,
    /// The refinement rounds read the trunk (z_vis, z_k) through a stop-gradient, so the action
    /// loss reaches the trunk only along z_K's identity path (an ablation control).
    #[arg(long)]
    pub detach_trunk: bool,
    /// Roll the world model out from one fixed noise template for every row and step, so the
    /// imagined future is a deterministic function of the world query (an ablation control).
    #[arg(long)]
    pub fixed_rollout_template: bool,
    /// The FutureEncoder's patch over the future latent as `F,H,W` (e.g. `2,2,2`; default: the
    /// world model's DiT patch): a finer patch reads the future at a higher resolution (an
    /// ablation).
    #[arg(long, value_name = "F,H,W", value_parser = parse_patch)]
    pub future_patch: Option<[usize; 3]>,
    /// Patch size of both vision towers (small preset 8: an 8 x 8 grid per 64 px view; 4 gives
    /// 16 x 16). Must divide the towers' image size.
    #[arg(long)]
    pub vision_patch: Option<usize>,
    /// Proprio states per query (paper 8; 1 = the current state only). The checkpoint keeps
    /// it, and the server keeps that many per session.
    #[arg(long)]
    pub proprio_history: Option<usize>,
    /// Update only the refinement loop's modules (composer, P_plan, FutureEncoder, RefineNet);
    /// the rest of the policy keeps its values. With `--init` from a K = 0 run it measures what
    /// the rounds add to a trained policy (a diagnostic).
    #[arg(long)]
    pub refinement_only: bool,
    /// Start from a finished `pearl train` run's policy (its weights and architecture; a fresh
    /// optimiser and schedule), e.g. `--k 4` from a K = 0 run: the paper's SFT starts from a
    /// trained VLA, which the small preset does not have. Same dataset required.
    #[arg(long)]
    pub init: Option<PathBuf>,
}

fn precision(name: &str) -> anyhow::Result<candle_core::DType> {
    match name {
        "f32" => Ok(candle_core::DType::F32),
        "bf16" => Ok(candle_core::DType::BF16),
        other => anyhow::bail!("unknown --precision `{other}` (f32 or bf16)"),
    }
}

impl CommonArgs {
    fn stage_args(&self) -> anyhow::Result<StageArgs> {
        let run = self.run.settings(self.steps)?;
        let mut a = StageArgs::from_run(&self.preset, &self.dataset, &run)?;
        a.batch_size = self.batch_size;
        a.lr = self.lr;
        a.warmup = self.warmup;
        a.train_part = self.train_part;
        a.augment = match (self.augment, self.no_augment) {
            (true, _) => Some(true),
            (_, true) => Some(false),
            _ => None,
        };
        Ok(a)
    }
}

/// Print the checkpoint and plot paths of a finished run.
pub fn finish(out: &Path) -> anyhow::Result<()> {
    let plots = pearl_train::plot::plot_run(out)?;
    eprintln!("checkpoint: {}", checkpoint_dir(out).display());
    for p in plots {
        eprintln!("plot: {}", p.display());
    }
    Ok(())
}

pub fn run_vae(x: TrainVaeArgs) -> anyhow::Result<()> {
    let a = x.common.stage_args()?;
    let s = pearl_train::stages::vae::train(&a, x.common.world_model_config.as_deref())?;
    eprintln!(
        "latents: std {:.4} (mean {:.4}) over {} frames -> latent_scale {:.4}, {:.2}% outside the x0 clip",
        s.std,
        s.mean,
        s.frames,
        s.latent_scale,
        100.0 * s.frac_outside_clip
    );
    finish(&a.out)
}

pub fn run_wm(x: TrainWmArgs) -> anyhow::Result<()> {
    let a = x.common.stage_args()?;
    use pearl_train::stages::world_model::WmStart;
    let start = match (&x.init, &x.vae) {
        (Some(run), _) => WmStart::WorldModel(run),
        (None, Some(vae)) => WmStart::Vae(vae),
        (None, None) => anyhow::bail!("give --vae RUN or --init RUN"),
    };
    let sheet =
        pearl_train::stages::world_model::train(&a, start, x.common.world_model_config.as_deref())?;
    eprintln!("imagination: {}", sheet.display());
    finish(&a.out)
}

pub fn run_sft(x: TrainArgs) -> anyhow::Result<()> {
    let a = x.common.stage_args()?;
    let train_backbone = match x.backbone.as_deref() {
        None => None,
        Some("full") => Some(true),
        Some("lora") => Some(false),
        Some(other) => anyhow::bail!("unknown --backbone `{other}` (full or lora)"),
    };
    let o = SftOptions {
        world_model: x.world_model,
        allow_untrained_wm: x.allow_untrained_wm,
        k: x.k,
        mse_warmup: x.mse_warmup,
        train_backbone,
        dtype: precision(&x.precision)?,
        horizon: x.horizon,
        memory: x
            .refine_memory
            .as_deref()
            .map(RefineMemory::parse)
            .transpose()?,
        future_control: x
            .future_control
            .as_deref()
            .map(FutureControl::parse)
            .transpose()?,
        zero_out_proj: x.refine_out_init.as_deref().map(|v| v == "zeros"),
        lambda_align: x.lambda_align,
        lambda_future_readout: x.lambda_future_readout,
        detach_trunk: x.detach_trunk.then_some(true),
        fixed_rollout_template: x.fixed_rollout_template.then_some(true),
        future_patch: x.future_patch,
        vision_patch: x.vision_patch,
        proprio_history: x.proprio_history,
        refinement_only: x.refinement_only.then_some(true),
        init: x.init,
    };
    pearl_train::stages::sft::train(&a, &o)?;
    finish(&a.out)
}

/// `F,H,W` -> `[F, H, W]` (`--future-patch`).
fn parse_patch(s: &str) -> Result<[usize; 3], String> {
    let v: Vec<usize> = s
        .split(',')
        .map(|x| x.trim().parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("`{s}`: {e}"))?;
    <[usize; 3]>::try_from(v).map_err(|_| format!("`{s}`: give three sizes, F,H,W"))
}
