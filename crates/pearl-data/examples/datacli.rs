//! The `pearl data ...` commands (`pearl-cli/src/cmd/data.rs`) without building the `pearl`
//! binary: `cargo run -p pearl-data --example datacli -- stats DIR --json`.

#[path = "../../pearl-cli/src/cmd/data.rs"]
mod data;

use clap::Parser;

#[derive(Parser)]
struct Cli {
    #[command(subcommand)]
    cmd: data::DataCmd,
}

fn main() -> anyhow::Result<()> {
    data::run(Cli::parse().cmd)
}
