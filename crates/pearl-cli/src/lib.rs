//! `pearl`, the PearlVLA command line: argument parsing ([`Cli`]) and printing; every command
//! calls one function of the library crates (`pearl_train::stages::*::train`,
//! `pearl_runtime::Policy`, `pearl_serve`, `pearl_data`, ...).

pub mod cmd;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "pearl",
    version,
    about = "PearlVLA in Rust: latent-refinement VLA policy"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// Parameter counts, schedule and shapes of a preset or of a checkpoint.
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
    /// What a trained policy reads: its action chunks on a dataset's recorded frames against
    /// the demonstrations', with the images or the proprio history swapped between episodes.
    Probe(cmd::probe::ProbeArgs),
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
    /// The paper's ablations (K, H, world-model controls, seeds) as one resumable study.
    Study(cmd::study::StudyArgs),
    /// PNG training curves of a run directory.
    Plot(cmd::plot::PlotArgs),
    /// Datasets: statistics and contact sheets.
    #[command(subcommand)]
    Data(cmd::data::DataCmd),
}

/// Run one parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Info(a) => cmd::info::run(a),
        Command::Act(a) => cmd::act::run(a),
        Command::TrainVae(a) => cmd::train::run_vae(a),
        Command::TrainWm(a) => cmd::train::run_wm(a),
        Command::Train(a) => cmd::train::run_sft(a),
        Command::WmEval(a) => cmd::wm_eval::run(a),
        Command::Probe(a) => cmd::probe::run(a),
        Command::Plot(a) => cmd::plot::run(a),
        Command::Bench(a) => cmd::bench::run(a),
        Command::Study(a) => cmd::study::run(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Serve(a) => cmd::serve::run(a),
        Command::TrainReward(a) => cmd::train_reward::run(a),
        Command::Rl(a) => cmd::rl::run(a),
        Command::RlScore(a) => cmd::rl::run_score(a),
        Command::Data(c) => cmd::data::run(c),
    }
}
