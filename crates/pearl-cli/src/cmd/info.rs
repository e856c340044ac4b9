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
    let (cfg, ckpt) = match &a.checkpoint {
        Some(dir) => {
            let c = pearl_runtime::Checkpoint::open(dir)?;
            let m = pearl_model::checkpoint::read_manifest(&c.dir)?;
            let j = serde_json::json!({
                "dir": c.dir,
                "step": m.step,
                "format": m.format,
                "frozen": m.frozen,
                "vocab_size": c.tokenizer.vocab_size(),
            });
            (c.config, Some(j))
        }
        None => (PearlConfig::preset(&a.preset)?, None),
    };
    let mut info = info_json(&cfg)?;
    if let Some(j) = &ckpt {
        info["checkpoint"] = j.clone();
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&info)?);
        return Ok(());
    }
    match &ckpt {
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
    if let Some(j) = &ckpt {
        println!("frozen {}", j["frozen"]);
    }
    Ok(())
}
