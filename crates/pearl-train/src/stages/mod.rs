//! The training stages that precede CRG-PRL (paper Sec. 3.4, Sec. 4.1):
//! [`vae`] (small preset only), [`world_model`] (action-free UWM post-training) and [`sft`].
//! They share the data set-up, the optimisation loop, checkpoints and resume ([`runner`]).

pub mod data;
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
    pub workers: usize,
    /// Peak learning rate override.
    pub lr: Option<f64>,
    /// Warm-up steps override.
    pub warmup: Option<u64>,
    pub device: candle_core::Device,
}

impl StageArgs {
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
            workers: 2,
            lr: None,
            warmup: None,
            device: candle_core::Device::Cpu,
        }
    }
}
