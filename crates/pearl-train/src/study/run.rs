//! Running a study: each arm's `pearl train` and `pearl eval` as child processes of the `pearl`
//! binary (one thread each, `jobs` at once), skipping what is already done so an interrupted
//! study resumes where it stopped.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Instant;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde_json::json;

use super::config::{Arm, StudyConfig};
use crate::stages::runner::{checkpoint_dir, resume_dir};

/// Where a study writes one arm.
pub struct ArmPaths {
    pub dir: PathBuf,
    /// The SFT run directory (`from` arms: the source arm's).
    pub sft: PathBuf,
    pub eval: PathBuf,
    pub eval_json: PathBuf,
    pub timing: PathBuf,
}

pub fn arm_paths(out: &Path, study: &StudyConfig, arm: &Arm) -> ArmPaths {
    let dir = out.join("arms").join(&arm.name);
    let sft = out
        .join("arms")
        .join(&study.trained_arm(arm).name)
        .join("sft");
    ArmPaths {
        sft,
        eval: dir.join("eval"),
        eval_json: dir.join("eval").join("eval_metaworld.json"),
        timing: dir.join("timing.json"),
        dir,
    }
}

/// The step a run directory's checkpoint is at (0 without one).
fn checkpoint_step(run: &Path) -> u64 {
    let state = checkpoint_dir(run).join("trainer_state.json");
    std::fs::read_to_string(state)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v["step"].as_u64())
        .unwrap_or(0)
}

pub fn trained(study: &StudyConfig, paths: &ArmPaths) -> bool {
    checkpoint_step(&paths.sft) >= study.recipe.steps
}

/// An evaluation is done when its results hold every task's episodes.
pub fn evaluated(study: &StudyConfig, paths: &ArmPaths) -> bool {
    let Ok(text) = std::fs::read_to_string(&paths.eval_json) else {
        return false;
    };
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else {
        return false;
    };
    let rows = crate::eval::task_results(&v);
    let tasks = study.tasks.split(',').filter(|t| !t.is_empty()).count();
    rows.len() == tasks && rows.iter().all(|r| r.trials as usize == study.episodes)
}

/// Record how long a phase of an arm took (`train_s` / `eval_s`) in its `timing.json`.
fn record_time(paths: &ArmPaths, key: &str, seconds: f64) -> anyhow::Result<()> {
    let mut v: serde_json::Value = std::fs::read_to_string(&paths.timing)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_else(|| json!({}));
    v[key] = json!(seconds);
    std::fs::write(&paths.timing, serde_json::to_string_pretty(&v)?)?;
    Ok(())
}

/// Run `pearl ARGS` with its output in `log`; an error names the log.
fn run_logged(exe: &Path, args: &[String], log: &Path) -> anyhow::Result<()> {
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    let mut cmd = Command::new(exe);
    cmd.args(args)
        .stdin(Stdio::null())
        .stdout(file.try_clone()?)
        .stderr(file);
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // Several single-threaded arms use the cores better than one two-threaded one.
        cmd.env("RAYON_NUM_THREADS", "1");
    }
    let status = cmd
        .status()
        .with_context(|| format!("cannot run {}", exe.display()))?;
    if !status.success() {
        anyhow::bail!(
            "`pearl {}` failed ({status}); see {}",
            args[0],
            log.display()
        );
    }
    Ok(())
}

fn train_args(study: &StudyConfig, arm: &Arm, paths: &ArmPaths) -> Vec<String> {
    let r = &study.recipe;
    let mut a: Vec<String> = vec![
        "train".into(),
        "--preset".into(),
        study.preset.clone(),
        "--dataset".into(),
        study.dataset.display().to_string(),
        "--world-model".into(),
        study.world_model.display().to_string(),
        "--steps".into(),
        r.steps.to_string(),
        "--batch-size".into(),
        r.batch_size.to_string(),
        "--lr".into(),
        r.lr.to_string(),
        "--warmup".into(),
        r.warmup.to_string(),
        "--mse-warmup".into(),
        r.mse_warmup.to_string(),
        "--val-every".into(),
        r.val_every.to_string(),
        "--ckpt-every".into(),
        r.ckpt_every.to_string(),
        "--seed".into(),
        arm.seed.to_string(),
        "--k".into(),
        arm.k.to_string(),
        "--out".into(),
        paths.sft.display().to_string(),
    ];
    let mut opt = |flag: &str, v: Option<String>| {
        if let Some(v) = v {
            a.push(flag.into());
            a.push(v);
        }
    };
    opt("--horizon", arm.horizon.map(|h| h.to_string()));
    opt("--refine-memory", arm.refine_memory.clone());
    opt("--future-control", arm.future_control.clone());
    if resume_dir(&paths.sft).is_ok() {
        opt("--resume", Some(paths.sft.display().to_string()));
    }
    a
}

fn eval_args(study: &StudyConfig, arm: &Arm, paths: &ArmPaths) -> Vec<String> {
    vec![
        "eval".into(),
        "--checkpoint".into(),
        paths.sft.display().to_string(),
        "--sim".into(),
        "metaworld".into(),
        "--tasks".into(),
        study.tasks.clone(),
        "--episodes".into(),
        study.episodes.to_string(),
        "--sim-seed".into(),
        study.sim_seed.to_string(),
        "--seed".into(),
        arm.seed.to_string(),
        "--k".into(),
        arm.eval_rounds().to_string(),
        "--out".into(),
        paths.eval.display().to_string(),
        "--port".into(),
        "0".into(),
    ]
}

/// Train (unless done or `from`) and evaluate (unless done) one arm.
fn run_arm(exe: &Path, out: &Path, study: &StudyConfig, arm: &Arm) -> anyhow::Result<()> {
    let paths = arm_paths(out, study, arm);
    std::fs::create_dir_all(&paths.dir)?;
    if arm.from.is_none() && !trained(study, &paths) {
        let t = Instant::now();
        run_logged(
            exe,
            &train_args(study, arm, &paths),
            &paths.dir.join("train.log"),
        )?;
        record_time(&paths, "train_s", t.elapsed().as_secs_f64())?;
    }
    if !evaluated(study, &paths) {
        let t = Instant::now();
        run_logged(
            exe,
            &eval_args(study, arm, &paths),
            &paths.dir.join("eval.log"),
        )?;
        record_time(&paths, "eval_s", t.elapsed().as_secs_f64())?;
    }
    Ok(())
}

#[derive(Default)]
struct Queue {
    /// Arm indices not started yet, in study order.
    pending: Vec<usize>,
    /// Arms finished (successfully or not).
    finished: Vec<usize>,
    failed: Vec<(String, String)>,
}

/// Run every arm of `study` into `out` with the `pearl` binary `exe`, `study.jobs` at once; an
/// arm that evaluates another's checkpoint waits for that arm. Failures are collected, not
/// fatal to the other arms.
pub fn run_arms(exe: &Path, out: &Path, study: &StudyConfig) -> anyhow::Result<()> {
    let todo: Vec<usize> = (0..study.arms.len())
        .filter(|&i| {
            let a = &study.arms[i];
            let p = arm_paths(out, study, a);
            !(evaluated(study, &p) && (a.from.is_some() || trained(study, &p)))
        })
        .collect();
    let bar = ProgressBar::with_draw_target(
        Some(study.arms.len() as u64),
        if crate::progress::interactive() {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        },
    );
    bar.set_style(
        ProgressStyle::with_template(
            "[{elapsed_precise}] {bar:30.cyan/blue} arms {pos}/{len} {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_position((study.arms.len() - todo.len()) as u64);
    // A line per event: above the bar on a terminal, plain on stderr in a log.
    let say = |bar: &ProgressBar, line: String| {
        if bar.is_hidden() {
            eprintln!("{line}");
        } else {
            bar.println(line);
        }
    };
    let say = &say;
    let state = Arc::new((
        Mutex::new(Queue {
            pending: todo,
            ..Queue::default()
        }),
        Condvar::new(),
    ));
    let ready = |q: &Queue, i: usize| -> bool {
        match study.arms[i].from.as_deref() {
            None => true,
            Some(src) => {
                let j = study.arms.iter().position(|a| a.name == src);
                j.is_none_or(|j| {
                    q.finished.contains(&j)
                        || !q.pending.contains(&j) && {
                            let p = arm_paths(out, study, &study.arms[j]);
                            trained(study, &p)
                        }
                })
            }
        }
    };
    let ready = &ready;
    let preset_horizon = study.preset_horizon()?;
    std::thread::scope(|scope| {
        for _ in 0..study.jobs.min(study.arms.len()) {
            let state = state.clone();
            let bar = bar.clone();
            scope.spawn(move || loop {
                let (lock, cv) = &*state;
                let next = {
                    let mut q = lock.lock().expect("study queue");
                    loop {
                        if q.pending.is_empty() {
                            break None;
                        }
                        if let Some(pos) = q.pending.iter().position(|&i| ready(&q, i)) {
                            break Some(q.pending.remove(pos));
                        }
                        q = cv.wait(q).expect("study queue");
                    }
                };
                let Some(i) = next else {
                    cv.notify_all();
                    return;
                };
                let arm = &study.arms[i];
                bar.println(format!(
                    "[study] arm {}: {}",
                    arm.name,
                    arm.variant(preset_horizon)
                ));
                let result = run_arm(exe, out, study, arm);
                let mut q = lock.lock().expect("study queue");
                if let Err(e) = result {
                    say(&bar, format!("[study] arm {} failed: {e:#}", arm.name));
                    q.failed.push((arm.name.clone(), format!("{e:#}")));
                } else {
                    say(&bar, format!("[study] arm {} done", arm.name));
                }
                q.finished.push(i);
                bar.inc(1);
                cv.notify_all();
            });
        }
    });
    bar.finish_and_clear();
    let q = state.0.lock().expect("study queue");
    if !q.failed.is_empty() {
        let list: Vec<String> = q.failed.iter().map(|(n, e)| format!("{n}: {e}")).collect();
        anyhow::bail!("{} arm(s) failed:\n{}", list.len(), list.join("\n"));
    }
    Ok(())
}
