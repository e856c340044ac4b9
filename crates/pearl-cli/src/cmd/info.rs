use clap::Args;
use pearl_model::info::info_json;
use pearl_model::PearlConfig;

#[derive(Args)]
pub struct InfoArgs {
    /// Preset name (`openvla-7b` or `small`).
    #[arg(long, default_value = "openvla-7b")]
    pub preset: String,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: InfoArgs) -> anyhow::Result<()> {
    let cfg = PearlConfig::preset(&a.preset)?;
    let info = info_json(&cfg)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&info)?);
        return Ok(());
    }
    println!("preset {}", cfg.preset);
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
    Ok(())
}
