//! `pearl wm-eval`: imagined vs real futures on held-out episodes (`pearl_train::wm_eval`).

use std::path::PathBuf;

use clap::Args;
use pearl_train::stages::data::setup;
use pearl_train::stages::world_model::load_world_model;
use pearl_train::stages::StageArgs;
use pearl_train::wm_eval::{evaluate, WmEvalConfig};

#[derive(Args)]
pub struct WmEvalArgs {
    /// A finished `train-wm` run directory.
    #[arg(long)]
    pub world_model: PathBuf,
    /// LeRobot v3 dataset; its held-out episodes (seeded split, as in training) are evaluated.
    #[arg(long)]
    pub dataset: PathBuf,
    /// A trained policy (run or checkpoint directory) whose plan sensitivity to report.
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Held-out samples.
    #[arg(long, default_value_t = 64)]
    pub samples: usize,
    /// Seed of the episode split (the training run's `--seed`) and of the rollout templates.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Timestep the denoising sanity check starts from.
    #[arg(long, default_value_t = 50)]
    pub denoise_t: usize,
    /// Write `wm_eval.json` and `wm_eval.png` (real | imagined futures) here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: WmEvalArgs) -> anyhow::Result<()> {
    let dev = candle_core::Device::Cpu;
    let (cfg, uwm) = load_world_model(&a.world_model, &dev)?;
    let mut sa = StageArgs::new(
        &cfg.preset,
        a.dataset.clone(),
        1,
        a.out.clone().unwrap_or_default(),
    );
    sa.seed = a.seed;
    // setup() writes the statistics / tokenizer it derives; they are not needed afterwards.
    let artifacts = match &a.out {
        Some(o) => o.join("artifacts"),
        None => std::env::temp_dir().join(format!("pearl-wm-eval-{}", std::process::id())),
    };
    let data = setup(&sa, &artifacts)?;
    if a.out.is_none() {
        let _ = std::fs::remove_dir_all(&artifacts);
    }
    let policy = match &a.policy {
        Some(p) => {
            let dir = pearl_model::checkpoint::resolve_dir(p);
            let l = pearl_model::checkpoint::load(
                &dir,
                None,
                |_: &str| false,
                candle_core::DType::F32,
                &dev,
            )?;
            if l.cfg.backbone.llm.vocab_size != data.cfg.backbone.llm.vocab_size {
                anyhow::bail!(
                    "policy {} has vocabulary {} but {} gives {}: was it trained on this dataset?",
                    dir.display(),
                    l.cfg.backbone.llm.vocab_size,
                    a.dataset.display(),
                    data.cfg.backbone.llm.vocab_size
                );
            }
            Some(l.policy)
        }
        None => None,
    };
    let ec = WmEvalConfig {
        samples: a.samples,
        seed: a.seed,
        denoise_t: a.denoise_t,
        ..WmEvalConfig::default()
    };
    let (report, frames) = evaluate(&uwm, &data, &ec, policy.as_ref(), &dev)?;
    let json = serde_json::to_string_pretty(&report)?;
    if let Some(out) = &a.out {
        std::fs::create_dir_all(out)?;
        std::fs::write(out.join("wm_eval.json"), &json)?;
        let n = frames.real.dim(0)?.min(8);
        let png = out.join("wm_eval.png");
        pearl_train::imagery::save_pair_sheet(
            &frames.real.narrow(0, 0, n)?,
            &frames.imagined.narrow(0, 0, n)?,
            &png,
        )?;
        eprintln!(
            "wrote {} and {}",
            out.join("wm_eval.json").display(),
            png.display()
        );
    }
    if a.json {
        println!("{json}");
    } else {
        println!(
            "{} held-out samples from {} episodes: imagined {:.5} | codec {:.5} | copy current {:.5} | mismatched {:.5} | mean frame {:.5} | denoise from t={} {:.5}",
            report.samples,
            report.episodes,
            report.imagined_mse,
            report.vae_recon_mse,
            report.copy_current_mse,
            report.mismatched_future_mse,
            report.mean_frame_mse,
            report.denoise_t,
            report.denoise_mse
        );
        if let Some(p) = report.plan_sensitivity {
            println!("plan sensitivity {p:.4}");
        }
    }
    Ok(())
}
