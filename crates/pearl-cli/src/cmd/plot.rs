use std::path::PathBuf;

use clap::Args;

#[derive(Args)]
pub struct PlotArgs {
    /// Run directory holding metrics.jsonl.
    pub run_dir: PathBuf,
}

pub fn run(a: PlotArgs) -> anyhow::Result<()> {
    for p in pearl_train::plot::plot_run(&a.run_dir)? {
        println!("{}", p.display());
    }
    Ok(())
}
