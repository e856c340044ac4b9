//! The training stages: [`vae`] (small preset only), [`world_model`] (action-free UWM
//! post-training), [`sft`] (paper Sec. 3.4, Sec. 4.1), [`reward`] (the learned scorer of
//! CRG-PRL) and [`rl`] (CRG-PRL, Sec. 3.5). They share the optimisation loop, checkpoints,
//! exact resume and `metrics.jsonl` ([`runner`]); all but [`reward`] also the LeRobot data
//! set-up ([`data`]). Each stage module has the one function its `pearl` command calls.

pub mod data;
pub mod reward;
pub mod rl;
pub mod runner;
pub mod sft;
pub mod vae;
pub mod world_model;

use std::path::PathBuf;

/// What every stage is told on the command line.
#[derive(Clone, Debug)]
pub struct StageArgs {
    pub preset: String,
    pub dataset: PathBuf,
    /// Further datasets (video sources of `train-vae` / `train-wm`): their rows follow the first
    /// dataset's, each split into train / validation episodes the same way.
    pub extra_datasets: Vec<PathBuf>,
    pub steps: u64,
    pub out: PathBuf,
    pub resume: Option<PathBuf>,
    pub seed: u64,
    /// Batch size (default: the config's, 32).
    pub batch_size: Option<usize>,
    pub log_every: u64,
    pub ckpt_every: u64,
    pub val_every: u64,
    /// Held-out batches per validation.
    pub val_batches: usize,
    /// Fraction of episodes held out for validation.
    pub val_fraction: f64,
    /// Train on one part of the training episodes only (`--train-part I/N`); the validation
    /// episodes and the statistics stay the whole dataset's. `None`: all of them.
    pub train_part: Option<pearl_data::EpisodePart>,
    pub workers: usize,
    /// Peak learning rate override.
    pub lr: Option<f64>,
    /// Warm-up steps override.
    pub warmup: Option<u64>,
    /// Override of the preset's `training.augment` (OFT's augmentation, or the evaluation
    /// preprocessing so that training and serving see identical pixels); `None`: the preset's.
    /// The resolved value is written into the run's config.
    pub augment: Option<bool>,
    pub device: candle_core::Device,
}

/// How a training run is driven, whatever the stage: the `pearl` training commands' shared
/// flags (each command has its own defaults for the cadences).
#[derive(Clone, Debug)]
pub struct RunSettings {
    /// Run directory (`metrics.jsonl`, `checkpoint/`, plots).
    pub out: PathBuf,
    /// Optimizer steps in total (a resumed run continues up to this step).
    pub steps: u64,
    /// Continue from the checkpoint of this run directory.
    pub resume: Option<PathBuf>,
    pub seed: u64,
    pub log_every: u64,
    pub ckpt_every: u64,
    pub val_every: u64,
    /// Data-loading threads.
    pub workers: usize,
    pub device: candle_core::Device,
}

impl RunSettings {
    /// `steps` into `out`, every other setting at [`StageArgs::new`]'s defaults.
    pub fn new(out: PathBuf, steps: u64) -> Self {
        let d = StageArgs::new("", PathBuf::new(), steps, out.clone());
        Self {
            out,
            steps,
            resume: None,
            seed: d.seed,
            log_every: d.log_every,
            ckpt_every: d.ckpt_every,
            val_every: d.val_every,
            workers: d.workers,
            device: d.device,
        }
    }
}

impl StageArgs {
    /// The arguments of a run of `preset` on `datasets` (the first defines the statistics,
    /// the others are extra video sources) driven by `run` (cadences and workers at least 1).
    pub fn from_run(preset: &str, datasets: &[PathBuf], run: &RunSettings) -> anyhow::Result<Self> {
        let (first, rest) = datasets
            .split_first()
            .ok_or_else(|| anyhow::anyhow!("a training run needs a --dataset"))?;
        let mut a = Self::new(preset, first.clone(), run.steps, run.out.clone());
        a.extra_datasets = rest.to_vec();
        a.resume = run.resume.clone();
        a.seed = run.seed;
        a.log_every = run.log_every.max(1);
        a.ckpt_every = run.ckpt_every.max(1);
        a.val_every = run.val_every.max(1);
        a.workers = run.workers.max(1);
        a.device = run.device.clone();
        Ok(a)
    }

    pub fn new(preset: &str, dataset: PathBuf, steps: u64, out: PathBuf) -> Self {
        Self {
            preset: preset.into(),
            dataset,
            extra_datasets: Vec::new(),
            steps,
            out,
            resume: None,
            seed: 0,
            batch_size: None,
            log_every: 10,
            ckpt_every: 500,
            val_every: 100,
            val_batches: 2,
            val_fraction: 0.1,
            train_part: None,
            workers: 2,
            lr: None,
            warmup: None,
            augment: None,
            device: candle_core::Device::Cpu,
        }
    }
}
