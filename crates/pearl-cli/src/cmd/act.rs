//! `pearl act`: one policy forward on a generated observation (a smoke test of a preset or a
//! checkpoint).

use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::{DType, Device};
use clap::Args;
use pearl_model::params::trainable_sft;
use pearl_model::synthetic::synthetic_input;
use pearl_model::{ForwardOptions, PearlConfig, PearlPolicy};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use pearl_runtime::{ImageU8, Policy};

#[derive(Args)]
pub struct ActArgs {
    /// A checkpoint directory (a run's `checkpoint/`, or the run directory itself) to act
    /// with (`pearl_runtime::Policy`: its preprocessing and un-normalised actions).
    #[arg(long, conflicts_with_all = ["random_init", "preset"])]
    pub checkpoint: Option<PathBuf>,
    /// Preset of the freshly initialised weights (without `--checkpoint`).
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Freshly initialised (seeded) `--preset` weights: the default without `--checkpoint`.
    #[arg(long)]
    pub random_init: bool,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Refinement rounds K (default: the config's).
    #[arg(long)]
    pub k: Option<usize>,
    /// Act on a generated observation: the only kind `pearl act` reads (accepted for old
    /// command lines).
    #[arg(long)]
    pub synthetic_obs: bool,
    /// Instruction of the generated observation (with `--checkpoint`).
    #[arg(long, default_value = "pick up the object")]
    pub prompt: String,
    #[arg(long)]
    pub json: bool,
}

/// The checkpoint's chunk for one frame per camera of seeded pseudo-random pixels, the state
/// at zero and `--prompt`.
fn checkpoint_actions(a: &ActArgs, dir: &Path) -> anyhow::Result<(Vec<Vec<f32>>, usize)> {
    let policy = Policy::from_checkpoint(dir, &Device::Cpu)?.with_seed(a.seed);
    let policy = match a.k {
        Some(k) => policy.with_k(k).context("--k")?,
        None => policy,
    };
    let meta = policy.metadata();
    let s = meta.image_size;
    let mut rng = Rng::new(a.seed);
    let frames = (0..meta.cameras.len())
        .map(|_| {
            let px: Vec<u8> = rng
                .uniform_vec(s * s * 3, 0.0, 255.0)
                .into_iter()
                .map(|x| x as u8)
                .collect();
            ImageU8::new(s, s, px)
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let obs = policy.observation(frames, vec![0.0; meta.state_dim], a.prompt.clone());
    Ok((policy.act(&obs)?, policy.k()))
}

/// The forward of freshly initialised `--preset` weights on `synthetic_input`.
fn random_init_actions(a: &ActArgs) -> anyhow::Result<(Vec<Vec<f32>>, usize)> {
    let cfg = PearlConfig::preset(&a.preset)?;
    let dev = Device::Cpu;
    let store = ParamStore::new(a.seed, trainable_sft);
    let policy = PearlPolicy::new(&cfg, store.vb(DType::F32, &dev))?;
    let k = a.k.unwrap_or(cfg.refine.k);
    let mut rng = Rng::new(a.seed);
    let input = synthetic_input(&cfg, 1, 12, &mut rng, &dev)?;
    let out = policy.forward(
        &input,
        ForwardOptions {
            k,
            train: false,
            plan_noise: true,
        },
        &mut rng,
    )?;
    Ok((out.actions.squeeze(0)?.to_vec2::<f32>()?, k))
}

pub fn run(a: ActArgs) -> anyhow::Result<()> {
    let (actions, k) = match &a.checkpoint {
        Some(dir) => checkpoint_actions(&a, dir)?,
        None => random_init_actions(&a)?,
    };
    if a.json {
        println!("{}", serde_json::json!({ "actions": actions, "k": k }));
    } else {
        for (i, row) in actions.iter().enumerate() {
            println!("t+{i}: {row:?}");
        }
    }
    Ok(())
}
