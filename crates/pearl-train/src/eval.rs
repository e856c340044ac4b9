//! `pearl eval`: a policy behind an in-process `pearl_serve` server, a simulator driver from
//! `python/` (`pearl-sim eval-metaworld | eval-libero`) as its client, the driver's results JSON
//! read back into per-task rows and drawn as a bar chart.

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;

use anyhow::Context;
use pearl_serve::{PolicyRunner, ServerConfig};
use plotters::prelude::*;

/// The simulators `python/pearl_sim` drives.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Simulator {
    MetaWorld,
    Libero,
}

impl Simulator {
    /// The `--sim` name (also in the output file names).
    pub fn name(self) -> &'static str {
        match self {
            Self::MetaWorld => "metaworld",
            Self::Libero => "libero",
        }
    }
}

impl FromStr for Simulator {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        match s {
            "metaworld" => Ok(Self::MetaWorld),
            "libero" => Ok(Self::Libero),
            other => anyhow::bail!("unknown --sim `{other}` (metaworld or libero)"),
        }
    }
}

/// What an evaluation runs: the simulator, its tasks and episodes, where the server listens
/// and where the results go.
#[derive(Clone, Debug)]
pub struct SimEval {
    pub sim: Simulator,
    /// Meta-World task names, or LIBERO task ids (comma separated).
    pub tasks: String,
    /// Episodes per task (Meta-World) / trials per task (LIBERO).
    pub episodes: usize,
    /// LIBERO suite.
    pub suite: String,
    /// Seed of the Meta-World task list.
    pub sim_seed: u64,
    /// Actions executed per chunk (0: the whole chunk; Meta-World).
    pub replan_steps: usize,
    /// Rendered radius of Meta-World's goal marker in metres (`None`: the driver's default,
    /// 0.04; recordings made before it existed used Meta-World's 0.02).
    pub goal_marker: Option<f64>,
    /// Colour of Meta-World's goal marker (`native` or `green`; `None`: the driver's default,
    /// `native`).
    pub goal_color: Option<String>,
    /// Output directory: `eval_<sim>.json` (the driver's results) and `eval_<sim>.png`.
    pub out: PathBuf,
    /// The `pearl-sim` driver (default: [`default_driver`]).
    pub driver: Option<PathBuf>,
    /// Save rollout videos / GIFs here.
    pub video_dir: Option<PathBuf>,
    /// Where the in-process server listens (port 0: any free port).
    pub host: String,
    pub port: u16,
}

/// One task of a driver's results JSON.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskResult {
    pub task: String,
    pub successes: u64,
    pub trials: u64,
    pub success_rate: f64,
    /// 95 % Wilson interval of the success rate.
    pub wilson95: (f64, f64),
}

/// A finished evaluation.
#[derive(Clone, Debug)]
pub struct EvalReport {
    /// The driver's results JSON.
    pub results: PathBuf,
    /// The bar chart.
    pub plot: PathBuf,
    pub tasks: Vec<TaskResult>,
}

impl EvalReport {
    /// Successes and trials over every task.
    pub fn totals(&self) -> (u64, u64) {
        self.tasks
            .iter()
            .fold((0, 0), |acc, t| (acc.0 + t.successes, acc.1 + t.trials))
    }
}

/// `.venv/bin/pearl-sim` when it exists (what `scripts/setup.sh` installs), else `pearl-sim`
/// on `PATH`.
pub fn default_driver() -> PathBuf {
    let local = PathBuf::from(".venv/bin/pearl-sim");
    if local.exists() {
        local
    } else {
        PathBuf::from("pearl-sim")
    }
}

/// The rows of a driver's results JSON (`tasks.<name>.{successes, trials, success_rate,
/// wilson95}`), in its order.
pub fn task_results(v: &serde_json::Value) -> Vec<TaskResult> {
    let Some(tasks) = v["tasks"].as_object() else {
        return vec![];
    };
    let f = |x: &serde_json::Value| x.as_f64().unwrap_or(0.0);
    tasks
        .iter()
        .map(|(name, t)| TaskResult {
            task: name.clone(),
            successes: t["successes"].as_u64().unwrap_or(0),
            trials: t["trials"].as_u64().unwrap_or(0),
            success_rate: f(&t["success_rate"]),
            wilson95: (f(&t["wilson95"][0]), f(&t["wilson95"][1])),
        })
        .collect()
}

/// The goal-marker colours the Meta-World driver draws (`python/pearl_sim/metaworld_env.py`
/// `GOAL_COLORS`): Meta-World's own, or reach's red goal in the other tasks' green.
pub const GOAL_COLORS: [&str; 2] = ["native", "green"];

/// How a Meta-World recording drew its goal marker; evaluation must draw it the same way.
#[derive(Clone, Debug, PartialEq)]
pub struct GoalRender {
    /// Radius in metres.
    pub marker: f64,
    /// `native` (Meta-World's colours) or `green`.
    pub color: String,
}

/// The goal marker a dataset was rendered with, from the recorder's `recording_report.json`.
/// A key the report lacks predates its setting: Meta-World's 0.02 m, its native colours.
/// `None` without a readable report (the driver's defaults).
pub fn recorded_goal_render(dataset: &Path) -> Option<GoalRender> {
    let text = std::fs::read_to_string(dataset.join("recording_report.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    Some(GoalRender {
        marker: v
            .get("goal_marker")
            .and_then(|r| r.as_f64())
            .unwrap_or(0.02),
        color: v
            .get("goal_color")
            .and_then(|c| c.as_str())
            .unwrap_or("native")
            .to_string(),
    })
}

impl SimEval {
    /// The driver's command line against a server on `port`, writing `results`.
    fn driver_command(&self, port: u16, results: &Path) -> tokio::process::Command {
        let drv = self.driver.clone().unwrap_or_else(default_driver);
        let mut cmd = tokio::process::Command::new(drv);
        cmd.env(
            "MUJOCO_GL",
            std::env::var("MUJOCO_GL").unwrap_or_else(|_| "egl".into()),
        );
        let episodes = self.episodes.to_string();
        match self.sim {
            Simulator::MetaWorld => cmd.args(["eval-metaworld", "--tasks", &self.tasks]).args([
                "--episodes",
                &episodes,
                "--seed",
                &self.sim_seed.to_string(),
            ]),
            Simulator::Libero => cmd.args(["eval-libero", "--suite", &self.suite]).args([
                "--tasks",
                &self.tasks,
                "--trials",
                &episodes,
            ]),
        };
        cmd.args(["--host", &self.host, "--port", &port.to_string(), "--out"])
            .arg(results);
        if self.sim == Simulator::MetaWorld {
            cmd.args(["--replan-steps", &self.replan_steps.to_string()]);
            if let Some(r) = self.goal_marker {
                cmd.args(["--goal-marker", &r.to_string()]);
            }
            if let Some(c) = &self.goal_color {
                cmd.args(["--goal-color", c]);
            }
        }
        if let Some(v) = &self.video_dir {
            cmd.arg("--video-dir").arg(v);
        }
        cmd
    }
}

/// Serve `policy` on `e.host:e.port`, run the simulator driver against it, then read its
/// results and draw the bar chart (titled `title`) into `e.out`.
pub fn run(policy: Arc<dyn PolicyRunner>, e: &SimEval, title: &str) -> anyhow::Result<EvalReport> {
    if (e.goal_marker.is_some() || e.goal_color.is_some()) && e.sim != Simulator::MetaWorld {
        anyhow::bail!(
            "--goal-marker / --goal-color are Meta-World render settings (--sim metaworld)"
        );
    }
    std::fs::create_dir_all(&e.out)?;
    let results = e.out.join(format!("eval_{}.json", e.sim.name()));
    let rt = tokio::runtime::Runtime::new()?;
    let status = rt.block_on(async {
        let listener = pearl_serve::bind(&e.host, e.port).await?;
        let port = listener.local_addr()?.port();
        let handle = pearl_serve::spawn(policy, ServerConfig::default(), listener)?;
        let mut cmd = e.driver_command(port, &results);
        let status = cmd.status().await.with_context(|| {
            format!(
                "cannot run the driver {} (run scripts/setup.sh)",
                cmd.as_std().get_program().to_string_lossy()
            )
        })?;
        handle.shutdown().await?;
        anyhow::Ok(status)
    })?;
    if !status.success() {
        anyhow::bail!("the {} driver failed ({status})", e.sim.name());
    }
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&results)?)?;
    let tasks = task_results(&v);
    let plot = e.out.join(format!("eval_{}.png", e.sim.name()));
    bar_chart(&tasks, title, &plot)?;
    Ok(EvalReport {
        results,
        plot,
        tasks,
    })
}

/// Success rate per task with its 95 % Wilson interval.
fn bar_chart(rows: &[TaskResult], title: &str, path: &Path) -> anyhow::Result<()> {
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
                    .map(|r| r.task.clone())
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
        Rectangle::new(
            [(x - 0.35, 0.0), (x + 0.35, r.success_rate)],
            BLUE.mix(0.6).filled(),
        )
    }))?;
    chart.draw_series(rows.iter().enumerate().map(|(i, r)| {
        let (lo, hi) = r.wilson95;
        PathElement::new(vec![(i as f64, lo), (i as f64, hi)], BLACK.stroke_width(2))
    }))?;
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_json_rows_and_totals() {
        let v = serde_json::json!({ "tasks": {
            "reach-v3": { "successes": 3, "trials": 4, "success_rate": 0.75, "wilson95": [0.3, 0.95] },
            "push-v3": { "successes": 0, "trials": 4, "success_rate": 0.0, "wilson95": [0.0, 0.49] },
        }});
        let tasks = task_results(&v);
        assert_eq!(tasks.len(), 2);
        let reach = tasks.iter().find(|t| t.task == "reach-v3").unwrap();
        assert_eq!((reach.successes, reach.trials), (3, 4));
        assert_eq!(reach.wilson95, (0.3, 0.95));
        let r = EvalReport {
            results: PathBuf::new(),
            plot: PathBuf::new(),
            tasks,
        };
        assert_eq!(r.totals(), (3, 8));
        assert!(task_results(&serde_json::json!({})).is_empty());
        assert!("mujoco".parse::<Simulator>().is_err());
        assert_eq!("libero".parse::<Simulator>().unwrap(), Simulator::Libero);
    }

    /// The marker comes from the dataset's recording report: the recorded values, 0.02 m and
    /// native colours for a report that predates them, `None` (the driver's defaults) without a
    /// report.
    #[test]
    fn goal_marker_follows_the_recording_report() -> anyhow::Result<()> {
        let tmp = tempfile::tempdir()?;
        let ds = tmp.path();
        let render = |marker: f64, color: &str| {
            Some(GoalRender {
                marker,
                color: color.into(),
            })
        };
        assert_eq!(recorded_goal_render(ds), None);
        std::fs::write(ds.join("recording_report.json"), r#"{"seed": 0}"#)?;
        assert_eq!(recorded_goal_render(ds), render(0.02, "native"));
        std::fs::write(
            ds.join("recording_report.json"),
            r#"{"seed": 0, "goal_marker": 0.04}"#,
        )?;
        assert_eq!(recorded_goal_render(ds), render(0.04, "native"));
        std::fs::write(
            ds.join("recording_report.json"),
            r#"{"seed": 0, "goal_marker": 0.04, "goal_color": "green"}"#,
        )?;
        assert_eq!(recorded_goal_render(ds), render(0.04, "green"));
        Ok(())
    }

    /// The driver's command line: the flags `python/pearl_sim/cli.py` reads.
    #[test]
    fn driver_command_lines() {
        let mut e = SimEval {
            sim: Simulator::MetaWorld,
            tasks: "reach-v3".into(),
            episodes: 2,
            suite: "libero_object".into(),
            sim_seed: 1000,
            replan_steps: 4,
            goal_marker: None,
            goal_color: None,
            out: PathBuf::from("out"),
            driver: Some(PathBuf::from("drv")),
            video_dir: None,
            host: "127.0.0.1".into(),
            port: 0,
        };
        let args = |e: &SimEval| -> Vec<String> {
            let c = e.driver_command(9, Path::new("r.json"));
            c.as_std()
                .get_args()
                .map(|a| a.to_string_lossy().into_owned())
                .collect()
        };
        assert_eq!(
            args(&e).join(" "),
            "eval-metaworld --tasks reach-v3 --episodes 2 --seed 1000 --host 127.0.0.1 --port 9 --out r.json --replan-steps 4"
        );
        e.goal_marker = Some(0.02);
        e.goal_color = Some("green".into());
        assert!(args(&e)
            .join(" ")
            .ends_with("--replan-steps 4 --goal-marker 0.02 --goal-color green"));
        e.sim = Simulator::Libero;
        e.video_dir = Some(PathBuf::from("v"));
        assert_eq!(
            args(&e).join(" "),
            "eval-libero --suite libero_object --tasks reach-v3 --trials 2 --host 127.0.0.1 --port 9 --out r.json --video-dir v"
        );
    }
}
