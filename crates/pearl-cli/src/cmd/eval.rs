//! `pearl eval`: start the policy server in-process, run a simulator driver from `python/`
//! against it, print the success table and write a bar chart.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use clap::Args;
use plotters::prelude::*;

use super::serve::ServeArgs;

#[derive(Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub policy: ServeArgs,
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

fn driver(a: &EvalArgs) -> PathBuf {
    if let Some(d) = &a.driver {
        return d.clone();
    }
    let local = PathBuf::from(".venv/bin/pearl-sim");
    if local.exists() {
        local
    } else {
        PathBuf::from("pearl-sim")
    }
}

/// `(task, successes, trials, rate, wilson_lo, wilson_hi)` rows of a driver's results JSON.
pub fn task_rows(v: &serde_json::Value) -> Vec<(String, u64, u64, f64, f64, f64)> {
    let mut rows = vec![];
    if let Some(tasks) = v["tasks"].as_object() {
        for (name, t) in tasks {
            let w = &t["wilson95"];
            rows.push((
                name.clone(),
                t["successes"].as_u64().unwrap_or(0),
                t["trials"].as_u64().unwrap_or(0),
                t["success_rate"].as_f64().unwrap_or(0.0),
                w[0].as_f64().unwrap_or(0.0),
                w[1].as_f64().unwrap_or(0.0),
            ));
        }
    }
    rows
}

fn bar_chart(
    rows: &[(String, u64, u64, f64, f64, f64)],
    title: &str,
    path: &Path,
) -> anyhow::Result<()> {
    let root = BitMapBackend::new(path, (160 + 120 * rows.len() as u32, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(60)
        .y_label_area_size(50)
        .build_cartesian_2d(-0.5f64..(rows.len() as f64 - 0.5), 0f64..1.05)?;
    chart
        .configure_mesh()
        .x_labels(rows.len().max(1))
        .x_label_formatter(&|x| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                rows.get(i as usize)
                    .map(|r| r.0.clone())
                    .unwrap_or_default()
            } else {
                String::new()
            }
        })
        .disable_x_mesh()
        .y_desc("success rate (95% Wilson interval)")
        .draw()?;
    chart.draw_series(rows.iter().enumerate().map(|(i, r)| {
        let x = i as f64;
        Rectangle::new([(x - 0.35, 0.0), (x + 0.35, r.3)], BLUE.mix(0.6).filled())
    }))?;
    chart.draw_series(rows.iter().enumerate().map(|(i, r)| {
        PathElement::new(
            vec![(i as f64, r.4), (i as f64, r.5)],
            BLACK.stroke_width(2),
        )
    }))?;
    root.present()?;
    Ok(())
}

pub fn run(a: EvalArgs) -> anyhow::Result<()> {
    std::fs::create_dir_all(&a.out)?;
    let runner = Arc::new(a.policy.policy()?);
    let results = a.out.join(format!("eval_{}.json", a.sim));
    let drv = driver(&a);
    let rt = tokio::runtime::Runtime::new()?;
    let status = rt.block_on(async {
        let listener =
            tokio::net::TcpListener::bind((a.policy.host.as_str(), a.policy.port)).await?;
        let port = listener.local_addr()?.port();
        let handle = pearl_serve::spawn(runner, pearl_serve::ServerConfig::default(), listener)?;
        let mut cmd = tokio::process::Command::new(&drv);
        cmd.env(
            "MUJOCO_GL",
            std::env::var("MUJOCO_GL").unwrap_or_else(|_| "egl".into()),
        );
        let host = a.policy.host.clone();
        match a.sim.as_str() {
            "metaworld" => cmd.args([
                "eval-metaworld",
                "--tasks",
                &a.tasks,
                "--episodes",
                &a.episodes.to_string(),
                "--seed",
                &a.sim_seed.to_string(),
            ]),
            "libero" => cmd.args([
                "eval-libero",
                "--suite",
                &a.suite,
                "--tasks",
                &a.tasks,
                "--trials",
                &a.episodes.to_string(),
            ]),
            other => anyhow::bail!("unknown --sim `{other}` (metaworld or libero)"),
        };
        cmd.args(["--host", &host, "--port", &port.to_string(), "--out"])
            .arg(&results);
        if a.sim == "metaworld" {
            cmd.args(["--replan-steps", &a.replan_steps.to_string()]);
        }
        if let Some(v) = &a.video_dir {
            cmd.arg("--video-dir").arg(v);
        }
        let status = cmd.status().await.with_context(|| {
            format!(
                "cannot run the driver {} (run scripts/setup.sh)",
                drv.display()
            )
        })?;
        handle.shutdown().await?;
        anyhow::Ok(status)
    })?;
    if !status.success() {
        anyhow::bail!("the {} driver failed ({status})", a.sim);
    }
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&results)?)?;
    let rows = task_rows(&v);
    println!("| task | successes | trials | success | 95% interval |\n|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {} | {} | {:.2} | [{:.2}, {:.2}] |",
            r.0, r.1, r.2, r.3, r.4, r.5
        );
    }
    let (s, n): (u64, u64) = rows
        .iter()
        .fold((0, 0), |acc, r| (acc.0 + r.1, acc.1 + r.2));
    println!(
        "| **all** | {s} | {n} | {:.2} | |",
        if n > 0 { s as f64 / n as f64 } else { 0.0 }
    );
    let png = a.out.join(format!("eval_{}.png", a.sim));
    bar_chart(
        &rows,
        &format!("PearlVLA ({}) on {}", runner_name(&a), a.sim),
        &png,
    )?;
    println!("results: {}\nplot: {}", results.display(), png.display());
    Ok(())
}

fn runner_name(a: &EvalArgs) -> String {
    match &a.policy.checkpoint {
        Some(c) => c.display().to_string(),
        None => format!("{} random init", a.policy.preset),
    }
}
