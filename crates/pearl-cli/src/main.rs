//! `pearl`: the PearlVLA command line.

mod cmd;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "pearl",
    version,
    about = "PearlVLA in Rust: latent-refinement VLA policy"
)]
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
    /// Train the small preset's VAE on a dataset's frames.
    TrainVae(cmd::train::TrainVaeArgs),
    /// Action-free world-model training on a dataset's video.
    TrainWm(cmd::train::TrainWmArgs),
    /// Imagined vs real futures of a world model on held-out episodes (and a policy's plan
    /// sensitivity).
    WmEval(cmd::wm_eval::WmEvalArgs),
    /// Supervised PearlVLA training (paper Sec. 3.4).
    Train(cmd::train::TrainArgs),
    /// Train the learned reward scorer (CRG-PRL's CPU default) on a dataset.
    TrainReward(cmd::train_reward::TrainRewardArgs),
    /// CRG-PRL reinforcement of a supervised checkpoint's refinement (paper Sec. 3.5).
    Rl(cmd::rl::RlArgs),
    /// Mean process reward of a checkpoint's own final plan on held-out samples.
    RlScore(cmd::rl::RlScoreArgs),
    /// Serve a policy (openpi websocket at `/`, OFT `POST /act`, `GET /healthz`).
    Serve(cmd::serve::ServeArgs),
    /// Evaluate a policy in Meta-World or LIBERO (server + simulator driver).
    Eval(cmd::eval::EvalArgs),
    /// Policy-query latency table (paper Table 8 shape).
    Bench(cmd::bench::BenchArgs),
    /// PNG training curves of a run directory.
    Plot(cmd::plot::PlotArgs),
    /// Datasets: statistics and contact sheets.
    #[command(subcommand)]
    Data(cmd::data::DataCmd),
}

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
    let result = match cli.command {
        Command::Info(a) => cmd::info::run(a),
        Command::Act(a) => cmd::act::run(a),
        Command::TrainVae(a) => cmd::train::run_vae(a),
        Command::TrainWm(a) => cmd::train::run_wm(a),
        Command::Train(a) => cmd::train::run_sft(a),
        Command::WmEval(a) => cmd::wm_eval::run(a),
        Command::Plot(a) => cmd::plot::run(a),
        Command::Bench(a) => cmd::bench::run(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Serve(a) => cmd::serve::run(a),
        Command::TrainReward(a) => cmd::train_reward::run(a),
        Command::Rl(a) => cmd::rl::run(a),
        Command::RlScore(a) => cmd::rl::run_score(a),
        Command::Data(c) => cmd::data::run(c),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
