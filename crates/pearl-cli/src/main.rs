//! `pearl`: the PearlVLA command line.

mod cmd;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "pearl", version, about = "PearlVLA in Rust: latent-refinement VLA policy")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Parameter counts, schedule and shapes of a preset or checkpoint.
    Info(cmd::info::InfoArgs),
    /// One policy forward on an observation (synthetic for smoke tests).
    Act(cmd::act::ActArgs),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Info(a) => cmd::info::run(a),
        Command::Act(a) => cmd::act::run(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
