//! `pearl`: the PearlVLA command line (see the `pearl_cli` library).

use clap::Parser;
use pearl_cli::{run, Cli};

/// Log lines go to stderr, filtered by `RUST_LOG` (e.g. `info`, `pearl_serve=debug`);
/// warnings and errors only when it is unset.
fn init_logging() {
    use std::io::IsTerminal as _;
    let filter = tracing_subscriber::EnvFilter::builder()
        .with_default_directive(tracing::level_filters::LevelFilter::WARN.into())
        .from_env_lossy();
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
}

fn main() {
    init_logging();
    let cli = Cli::parse();
    tracing::info!(
        version = env!("CARGO_PKG_VERSION"),
        args = ?std::env::args().skip(1).collect::<Vec<_>>(),
        "pearl starting"
    );
    if let Err(e) = run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
