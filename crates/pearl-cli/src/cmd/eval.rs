//! `pearl eval`: start the policy server in-process, run a simulator driver from `python/`
//! against it (`pearl_train::eval`), print the success table and the output paths.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use clap::Args;
use pearl_train::eval::SimEval;

use super::serve::ServeArgs;

#[derive(Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub serve: ServeArgs,
    /// `metaworld` or `libero`.
    #[arg(long)]
    pub sim: String,
    /// Meta-World task names, or LIBERO task ids (comma separated).
    #[arg(long)]
    pub tasks: String,
    /// Episodes per task (Meta-World) / trials per task (LIBERO; OFT's default is 50).
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    /// LIBERO suite.
    #[arg(long, default_value = "libero_object")]
    pub suite: String,
    /// Seed of the Meta-World task list (disjoint from the recorder's 0 by default).
    #[arg(long, default_value_t = 1000)]
    pub sim_seed: u64,
    /// Actions executed per chunk (0: the whole chunk).
    #[arg(long, default_value_t = 0)]
    pub replan_steps: usize,
    /// Meta-World goal-marker radius in metres, as the policy's recording rendered it
    /// (default: the one `--recording` gives, else the driver's 0.04).
    #[arg(long)]
    pub goal_marker: Option<f64>,
    /// Meta-World goal-marker colour, `native` or `green`, as the policy's recording rendered it
    /// (default: the one `--recording` gives, else the driver's `native`).
    #[arg(long, value_parser = pearl_train::eval::GOAL_COLORS)]
    pub goal_color: Option<String>,
    /// The Meta-World dataset the policy was trained on: its `recording_report.json` gives the
    /// render settings to evaluate with (the goal marker's radius and colour; 0.02 m and native
    /// colours for recordings that predate them).
    #[arg(long)]
    pub recording: Option<PathBuf>,
    /// Output directory (results JSON, bar chart).
    #[arg(long)]
    pub out: PathBuf,
    /// The `pearl-sim` driver (default: `.venv/bin/pearl-sim`, then `pearl-sim` on PATH).
    #[arg(long)]
    pub driver: Option<PathBuf>,
    /// Save rollout videos/GIFs here.
    #[arg(long)]
    pub video_dir: Option<PathBuf>,
}

pub fn run(a: EvalArgs) -> anyhow::Result<()> {
    let sim = a.sim.parse()?;
    let recorded = match &a.recording {
        Some(ds) => Some(
            pearl_train::eval::recorded_goal_render(ds).with_context(|| {
                format!(
                    "--recording {}: no readable recording_report.json",
                    ds.display()
                )
            })?,
        ),
        None => None,
    };
    let runner = Arc::new(a.serve.policy()?);
    let e = SimEval {
        sim,
        tasks: a.tasks,
        episodes: a.episodes,
        suite: a.suite,
        sim_seed: a.sim_seed,
        replan_steps: a.replan_steps,
        goal_marker: a.goal_marker.or(recorded.as_ref().map(|r| r.marker)),
        goal_color: a.goal_color.or(recorded.map(|r| r.color)),
        out: a.out,
        driver: a.driver,
        video_dir: a.video_dir,
        host: a.serve.host.clone(),
        port: a.serve.port,
    };
    let policy = match &a.serve.policy.checkpoint {
        Some(c) => c.display().to_string(),
        None => format!("{} random init", a.serve.policy.preset),
    };
    let bench = match e.sim {
        pearl_train::eval::Simulator::Libero => e.suite.as_str(),
        pearl_train::eval::Simulator::MetaWorld => "Meta-World",
    };
    let title = format!("PearlVLA ({policy}) on {bench}");
    let report = pearl_train::eval::run(runner, &e, &title)?;
    println!("| task | successes | trials | success | 95% interval |\n|---|---|---|---|---|");
    for t in &report.tasks {
        println!(
            "| {} | {} | {} | {:.2} | [{:.2}, {:.2}] |",
            t.task, t.successes, t.trials, t.success_rate, t.wilson95.0, t.wilson95.1
        );
    }
    let (s, n) = report.totals();
    println!(
        "| **all** | {s} | {n} | {:.2} | |",
        if n > 0 { s as f64 / n as f64 } else { 0.0 }
    );
    println!(
        "results: {}\nplot: {}",
        report.results.display(),
        report.plot.display()
    );
    Ok(())
}
