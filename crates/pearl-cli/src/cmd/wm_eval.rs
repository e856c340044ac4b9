//! `pearl wm-eval`: imagined vs real futures on held-out episodes (`pearl_train::wm_eval`).

use std::path::PathBuf;

use clap::Args;
use pearl_train::wm_eval::{WmEvalConfig, WmEvalRun};

use super::args::DeviceArg;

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
    /// Also write the codec's and the world model's latents of every dataset row here, as
    /// NumPy arrays (current frame, recorded future, imagined future; with `--policy`, its
    /// chunks and the recorded ones; for `scripts/future_information.py --latents`).
    #[arg(long)]
    pub dump_latents: Option<PathBuf>,
    /// With `--dump-latents`: only the rows of the held-out episodes (with `--policy`, all that
    /// the policy-residual probe of `scripts/future_information.py --residual-only` reads).
    #[arg(long, requires = "dump_latents")]
    pub dump_held_out: bool,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub device: DeviceArg,
}

pub fn run(a: WmEvalArgs) -> anyhow::Result<()> {
    let r = WmEvalRun {
        world_model: a.world_model,
        dataset: a.dataset,
        policy: a.policy,
        eval: WmEvalConfig {
            samples: a.samples,
            seed: a.seed,
            denoise_t: a.denoise_t,
            ..WmEvalConfig::default()
        },
        out: a.out,
        dump_latents: a.dump_latents,
        dump_held_out: a.dump_held_out,
        device: a.device.device()?,
    };
    let report = pearl_train::wm_eval::run(&r)?;
    if let Some(out) = &r.out {
        eprintln!(
            "wrote {} and {}",
            out.join("wm_eval.json").display(),
            out.join("wm_eval.png").display()
        );
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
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
        if let (Some(e), Some(t), Some(r)) = (
            report.edit_rms,
            report.edit_template_rms,
            report.edit_noise_ratio,
        ) {
            println!("rounds' edit: RMS {e:.4}, change with another rollout template {t:.6} (noise share {r:.4})");
        }
        if let (Some(f), Some(st), Some(s)) = (
            report.future_template_rms,
            report.summary_template_rms,
            report.summary_rms,
        ) {
            println!("another rollout template at round 0 moves the imagined latent by {f:.4} (RMS), the future summary by {st:.6} (summary RMS {s:.4})");
        }
        if let Some(f) = report.edit_future_share {
            println!("a zero future changes the rounds' edit by {f:.5} of its size");
        }
        if let Some(a) = report.action_mse {
            println!("held-out action MSE of the policy as served: {a:.5}");
        }
        if let (Some(i), Some(z), Some(r)) = (
            report.action_mse_imagined,
            report.action_mse_zeros,
            report.action_mse_real,
        ) {
            println!(
                "held-out action MSE with the imagined future {i:.5} | a zero future {z:.5} | the recorded future {r:.5}"
            );
        }
        if let Some(rows) = &report.action_mse_by_edit_scale {
            let cells: Vec<String> = rows
                .iter()
                .map(|[scale, mse]| format!("x{scale}: {mse:.5}"))
                .collect();
            println!(
                "held-out action MSE with the rounds' write-back scaled by {}",
                cells.join(" | ")
            );
        }
    }
    Ok(())
}
