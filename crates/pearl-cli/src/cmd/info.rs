//! `pearl info`: parameter counts, schedule and shapes of a preset or a checkpoint.

use std::path::PathBuf;

use clap::Args;
use pearl_model::info::info_json;
use pearl_model::PearlConfig;

#[derive(Args)]
pub struct InfoArgs {
    /// Preset name (`openvla-7b` or `small`).
    #[arg(long, default_value = "openvla-7b")]
    pub preset: String,
    /// A checkpoint directory (a run's `checkpoint/`, or the run directory itself): describe
    /// its model (config, step and frozen sources) instead of `--preset`'s.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: InfoArgs) -> anyhow::Result<()> {
    let (cfg, info) = match &a.checkpoint {
        Some(dir) => {
            let c = pearl_runtime::Checkpoint::open(dir)?;
            let info = c.info_json()?;
            (c.config, info)
        }
        None => {
            let cfg = PearlConfig::preset(&a.preset)?;
            let info = info_json(&cfg)?;
            (cfg, info)
        }
    };
    let ckpt = info.get("checkpoint");
    if a.json {
        println!("{}", serde_json::to_string_pretty(&info)?);
        return Ok(());
    }
    match ckpt {
        Some(j) => println!(
            "checkpoint {} (step {}, preset {})",
            j["dir"].as_str().unwrap_or("?"),
            j["step"],
            cfg.preset
        ),
        None => println!("preset {}", cfg.preset),
    }
    if let Some(p) = info["params"].as_object() {
        for (k, v) in p {
            let n = v.as_f64().unwrap_or(0.0);
            println!("  {k:<28} {:>12.3}M", n / 1e6);
        }
    }
    println!("schedule {}", info["schedule"]);
    println!(
        "K {}  H {}  action_dim {}  proprio {}x{}  image {} px  cameras {}",
        info["k"],
        info["horizon"],
        info["action_dim"],
        info["proprio_history"],
        info["proprio_dim"],
        info["image_size"],
        info["cameras"]
    );
    if let Some(j) = ckpt {
        println!("frozen {}", j["frozen"]);
    }
    Ok(())
}
