//! `pearl probe`: what a trained policy reads, open loop on a dataset (`pearl_train::probe`).

use std::path::PathBuf;

use clap::Args;
use pearl_train::probe::{markdown, probe, ProbePoint};

use super::args::DeviceArg;

#[derive(Args)]
pub struct ProbeArgs {
    /// A trained policy (run or checkpoint directory).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// LeRobot v3 dataset whose recorded frames the policy is fed (its demonstrations or
    /// another recording of the same tasks).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Episodes per task at most.
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub device: DeviceArg,
}

pub fn run(a: ProbeArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.episodes >= 2,
        "--episodes must be at least 2 (a spread needs two)"
    );
    let policy = pearl_runtime::Policy::from_checkpoint(&a.checkpoint, &a.device.device()?)?;
    let ds = pearl_data::LeRobotDataset::open(&a.dataset)?;
    let rows = probe(
        &policy,
        &ds,
        &[ProbePoint::Start, ProbePoint::Middle],
        a.episodes,
    )?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        print!("{}", markdown(&rows));
    }
    Ok(())
}
