//! Stand-in for `pearl data ...` until the integrator wires `pearl-cli/src/cmd/data.rs` into
//! the `pearl` binary: `cargo run -p pearl-data --example datacli -- stats DIR --json`.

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
