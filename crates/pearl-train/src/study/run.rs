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

use super::config::{Arm, RlSpec, StudyConfig};
use crate::stages::runner::{resume_dir, TRAINER_STATE_FILE};

/// Where a study writes one arm.
pub struct ArmPaths {
    pub dir: PathBuf,
    /// The SFT run directory (`from` arms: the source arm's).
    pub sft: PathBuf,
    /// The CRG-PRL run directory (arms with `rl`).
    pub rl: PathBuf,
    /// The checkpoint the arm evaluates: its RL run, else its SFT run.
    pub policy: PathBuf,
    pub eval: PathBuf,
    pub eval_json: PathBuf,
    pub timing: PathBuf,
    /// `pearl rl-score` of the RL checkpoint and of the SFT one it started from.
    pub rl_score: PathBuf,
    pub rl_score_sft: PathBuf,
    /// The arm's result taken from an earlier report (`pearl study --import`).
    pub imported: PathBuf,
}

pub fn arm_paths(out: &Path, study: &StudyConfig, arm: &Arm) -> ArmPaths {
    let dir = out.join("arms").join(&arm.name);
    let sft = out
        .join("arms")
        .join(&study.trained_arm(arm).name)
        .join("sft");
    let rl = dir.join("rl");
    ArmPaths {
        policy: if arm.rl.is_some() {
            rl.clone()
        } else {
            sft.clone()
        },
        sft,
        rl,
        rl_score: dir.join("rl_score.json"),
        rl_score_sft: dir.join("rl_score_sft.json"),
        eval: dir.join("eval"),
        eval_json: dir.join("eval").join("eval_metaworld.json"),
        timing: dir.join("timing.json"),
        imported: dir.join("imported.json"),
        dir,
    }
}

/// The step a run directory's checkpoint is at (what a resume would continue from; 0 without
/// one).
fn checkpoint_step(run: &Path) -> u64 {
    let Ok(dir) = resume_dir(run) else {
        return 0;
    };
    let state = dir.join(TRAINER_STATE_FILE);
    std::fs::read_to_string(state)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v["step"].as_u64())
        .unwrap_or(0)
}

/// The arm's SFT run (its source's, for `from` arms) has reached the recipe's steps.
pub fn trained(study: &StudyConfig, paths: &ArmPaths) -> bool {
    checkpoint_step(&paths.sft) >= study.recipe.steps
}

/// Everything the arm evaluates exists: its SFT run and, with `rl`, its CRG-PRL run.
pub fn ready_to_evaluate(study: &StudyConfig, arm: &Arm, paths: &ArmPaths) -> bool {
    trained(study, paths)
        && arm
            .rl
            .as_ref()
            .is_none_or(|rl| checkpoint_step(&paths.rl) >= rl.steps)
}

/// Nothing left to run for this arm (also when its result was imported).
pub fn complete(study: &StudyConfig, arm: &Arm, paths: &ArmPaths) -> bool {
    paths.imported.is_file()
        || ready_to_evaluate(study, arm, paths)
            && evaluated(study, paths)
            && (arm.rl.is_none() || paths.rl_score.is_file() && paths.rl_score_sft.is_file())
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
    pearl_nn::io::write_json_atomic(&paths.timing, &v)?;
    Ok(())
}

/// Run `pearl ARGS` with stderr (and stdout, unless `stdout_to`) in `log`; `stdout_to` is
/// written only when the command succeeds; `fused` is its `PEARL_FUSED` unless the caller set one.
fn run_child(
    exe: &Path,
    fused: Option<&str>,
    args: &[String],
    log: &Path,
    stdout_to: Option<&Path>,
) -> anyhow::Result<()> {
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    let mut cmd = Command::new(exe);
    cmd.args(args)
        .stdin(Stdio::null())
        .stdout(if stdout_to.is_some() {
            Stdio::piped()
        } else {
            file.try_clone()?.into()
        })
        .stderr(file);
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // Several single-threaded arms use the cores better than one two-threaded one.
        cmd.env("RAYON_NUM_THREADS", "1");
    }
    if let (Some(f), None) = (fused, std::env::var_os("PEARL_FUSED")) {
        cmd.env("PEARL_FUSED", f);
    }
    let child = cmd
        .spawn()
        .with_context(|| format!("cannot run {}", exe.display()))?;
    let output = child.wait_with_output()?;
    if !output.status.success() {
        anyhow::bail!(
            "`pearl {}` failed ({}); see {}",
            args[0],
            output.status,
            log.display()
        );
    }
    if let Some(path) = stdout_to {
        pearl_nn::io::write_bytes_atomic(path, &output.stdout)?;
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
    opt("--refine-out-init", arm.refine_out_init.clone());
    opt("--lambda-align", arm.lambda_align.map(|l| l.to_string()));
    if checkpoint_step(&paths.sft) > 0 {
        opt("--resume", Some(paths.sft.display().to_string()));
    }
    if arm.detach_trunk {
        a.push("--detach-trunk".into());
    }
    if arm.fixed_rollout_template {
        a.push("--fixed-rollout-template".into());
    }
    a
}

fn rl_args(study: &StudyConfig, arm: &Arm, rl: &RlSpec, paths: &ArmPaths) -> Vec<String> {
    let mut a: Vec<String> = vec![
        "rl".into(),
        "--checkpoint".into(),
        paths.sft.display().to_string(),
        "--dataset".into(),
        study.dataset.display().to_string(),
        "--scorer".into(),
        rl.scorer.clone(),
        "--steps".into(),
        rl.steps.to_string(),
        "--seed".into(),
        arm.seed.to_string(),
        "--out".into(),
        paths.rl.display().to_string(),
    ];
    if let Some(b) = rl.batch_size {
        a.extend(["--batch-size".into(), b.to_string()]);
    }
    if let Some(c) = &rl.config {
        a.extend(["--config".into(), c.display().to_string()]);
    }
    if checkpoint_step(&paths.rl) > 0 {
        a.extend(["--resume".into(), paths.rl.display().to_string()]);
    }
    a
}

fn rl_score_args(study: &StudyConfig, rl: &RlSpec, checkpoint: &Path, setup: &Path) -> Vec<String> {
    vec![
        "rl-score".into(),
        "--checkpoint".into(),
        checkpoint.display().to_string(),
        "--dataset".into(),
        study.dataset.display().to_string(),
        "--scorer".into(),
        rl.scorer.clone(),
        "--batches".into(),
        rl.score_batches.to_string(),
        "--out".into(),
        setup.display().to_string(),
    ]
}

fn eval_args(study: &StudyConfig, arm: &Arm, paths: &ArmPaths) -> Vec<String> {
    let mut a: Vec<String> = vec![
        "eval".into(),
        "--checkpoint".into(),
        paths.policy.display().to_string(),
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
    ];
    if let Some(c) = &arm.eval_future_control {
        a.extend(["--future-control".into(), c.clone()]);
    }
    if let Some(r) = crate::eval::recorded_goal_render(&study.dataset) {
        a.extend(["--goal-marker".into(), r.marker.to_string()]);
        a.extend(["--goal-color".into(), r.color]);
    }
    a
}

/// One child command an arm still needs.
pub struct Step {
    pub args: Vec<String>,
    pub log: PathBuf,
    /// Where its stdout goes (`pearl rl-score`'s JSON); else into `log`.
    pub stdout_to: Option<PathBuf>,
    /// The `timing.json` key its wall time is recorded under.
    pub timing_key: Option<&'static str>,
    /// Rough wall time on the 2-core CPU this study was sized on, in minutes.
    pub estimate_min: f64,
}

/// What is left of `arm`, in order: train (unless done or `from`), CRG-PRL and its scores
/// (`rl` arms), evaluation (unless done). `run_arm` executes it; `--dry-run` prints it.
pub fn pending_steps(out: &Path, study: &StudyConfig, arm: &Arm) -> Vec<Step> {
    let paths = arm_paths(out, study, arm);
    let mut steps = vec![];
    if complete(study, arm, &paths) {
        return steps;
    }
    if arm.from.is_none() && !trained(study, &paths) {
        // Measured here (1 thread, another arm on the other core, fused kernels, the
        // no-augmentation study): 10 min per 1000 steps at K = 0, 27-29 at K = 4.
        let per_1000 = 10.0 + 4.5 * arm.k as f64;
        let left = study
            .recipe
            .steps
            .saturating_sub(checkpoint_step(&paths.sft));
        steps.push(Step {
            args: train_args(study, arm, &paths),
            log: paths.dir.join("train.log"),
            stdout_to: None,
            timing_key: Some("train_s"),
            estimate_min: per_1000 * left as f64 / 1000.0,
        });
    }
    if let Some(rl) = &arm.rl {
        if checkpoint_step(&paths.rl) < rl.steps {
            // Measured: 12 s per step at B = 2, M = 4, H_judge = 2 (scaled by B).
            let b = rl.batch_size.unwrap_or(8) as f64;
            let left = rl.steps.saturating_sub(checkpoint_step(&paths.rl));
            steps.push(Step {
                args: rl_args(study, arm, rl, &paths),
                log: paths.dir.join("rl.log"),
                stdout_to: None,
                timing_key: Some("rl_s"),
                estimate_min: left as f64 * 12.0 * b / 2.0 / 60.0,
            });
        }
        for (ckpt, to) in [
            (&paths.rl, &paths.rl_score),
            (&paths.sft, &paths.rl_score_sft),
        ] {
            if !to.is_file() {
                let setup = paths.dir.join("rl_score_setup");
                steps.push(Step {
                    args: rl_score_args(study, rl, ckpt, &setup),
                    log: paths.dir.join("rl_score.log"),
                    stdout_to: Some(to.clone()),
                    timing_key: None,
                    estimate_min: 1.0,
                });
            }
        }
    }
    if !evaluated(study, &paths) {
        // Measured: 2-6 min for 50 Meta-World episodes.
        let episodes = study.episodes * study.tasks.split(',').filter(|t| !t.is_empty()).count();
        steps.push(Step {
            args: eval_args(study, arm, &paths),
            log: paths.dir.join("eval.log"),
            stdout_to: None,
            timing_key: Some("eval_s"),
            estimate_min: 5.0 * episodes as f64 / 50.0,
        });
    }
    steps
}

/// Run what is left of one arm.
fn run_arm(exe: &Path, out: &Path, study: &StudyConfig, arm: &Arm) -> anyhow::Result<()> {
    let paths = arm_paths(out, study, arm);
    std::fs::create_dir_all(&paths.dir)?;
    let source = study.trained_arm(arm);
    let source_paths = arm_paths(out, study, source);
    if source.name != arm.name && source_paths.imported.is_file() && !trained(study, &source_paths)
    {
        anyhow::bail!(
            "arm {} evaluates arm {}'s checkpoint, but {} was imported from a report and has no \
             checkpoint here; delete {} to train it",
            arm.name,
            source.name,
            source.name,
            source_paths.imported.display()
        );
    }
    for step in pending_steps(out, study, arm) {
        let t = Instant::now();
        run_child(
            exe,
            study.fused.as_deref(),
            &step.args,
            &step.log,
            step.stdout_to.as_deref(),
        )?;
        if let Some(key) = step.timing_key {
            record_time(&paths, key, t.elapsed().as_secs_f64())?;
        }
    }
    Ok(())
}

/// An arm taken by a running study process: `arms/<name>/.lock` holds its pid, so a second
/// `pearl study` on the same directory leaves the arm alone while that process lives.
struct ArmLock(PathBuf);

impl ArmLock {
    fn path(out: &Path, arm: &Arm) -> PathBuf {
        out.join("arms").join(&arm.name).join(".lock")
    }

    /// Whether another live process holds the arm (Linux: `/proc/<pid>`; elsewhere a lock
    /// file is taken as live until removed).
    fn held_by_other(out: &Path, arm: &Arm) -> bool {
        let Ok(text) = std::fs::read_to_string(Self::path(out, arm)) else {
            return false;
        };
        match text.trim().parse::<u32>() {
            Ok(pid) if pid == std::process::id() => false,
            Ok(pid) if Path::new("/proc").is_dir() => {
                Path::new("/proc").join(pid.to_string()).exists()
            }
            Ok(_) => true,
            Err(_) => false,
        }
    }

    fn take(out: &Path, arm: &Arm) -> anyhow::Result<Option<Self>> {
        if Self::held_by_other(out, arm) {
            return Ok(None);
        }
        let path = Self::path(out, arm);
        std::fs::create_dir_all(path.parent().expect("arm directory"))?;
        // A stale lock (its process is gone) is replaced.
        let _ = std::fs::remove_file(&path);
        match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
        {
            Ok(mut f) => {
                use std::io::Write;
                write!(f, "{}", std::process::id())?;
                Ok(Some(Self(path)))
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(None),
            Err(e) => Err(e).with_context(|| format!("creating {}", path.display())),
        }
    }
}

impl Drop for ArmLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

#[derive(Default)]
struct Queue {
    /// Arm indices not started yet, in study order.
    pending: Vec<usize>,
    /// Arms this process is running.
    running: Vec<usize>,
    /// Arms run by this process and finished (successfully or not).
    finished: Vec<usize>,
    failed: Vec<(String, String)>,
}

/// Run every arm of `study` into `out` with the `pearl` binary `exe`, `study.jobs` at once. An
/// arm that evaluates another's checkpoint waits for that arm; an arm another `pearl study`
/// process holds is left to it (and waited for). Failures are collected, not fatal to the other
/// arms.
pub fn run_arms(exe: &Path, out: &Path, study: &StudyConfig) -> anyhow::Result<()> {
    let todo: Vec<usize> = (0..study.arms.len())
        .filter(|&i| {
            !complete(
                study,
                &study.arms[i],
                &arm_paths(out, study, &study.arms[i]),
            )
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
    // An arm can start when its `from` source is trained, failed here, or will not be run by
    // anyone (then it fails with the reason).
    let ready = |q: &Queue, i: usize| -> bool {
        let Some(src) = study.arms[i].from.as_deref() else {
            return true;
        };
        let Some(j) = study.arms.iter().position(|a| a.name == src) else {
            return true;
        };
        let source = &study.arms[j];
        trained(study, &arm_paths(out, study, source))
            || q.finished.contains(&j)
            || !q.pending.contains(&j)
                && !q.running.contains(&j)
                && !ArmLock::held_by_other(out, source)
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
                        let pos = q.pending.iter().position(|&i| {
                            ready(&q, i) && !ArmLock::held_by_other(out, &study.arms[i])
                        });
                        if let Some(pos) = pos {
                            let i = q.pending.remove(pos);
                            match ArmLock::take(out, &study.arms[i]) {
                                Ok(Some(l)) => {
                                    q.running.push(i);
                                    break Some((i, Ok(l)));
                                }
                                Ok(None) => q.pending.insert(pos, i),
                                Err(e) => {
                                    q.running.push(i);
                                    break Some((i, Err(e)));
                                }
                            }
                        }
                        // Wait for an arm of this process, or poll other processes' locks.
                        q = cv
                            .wait_timeout(q, std::time::Duration::from_secs(5))
                            .expect("study queue")
                            .0;
                    }
                };
                let Some((i, taken)) = next else {
                    cv.notify_all();
                    return;
                };
                let arm = &study.arms[i];
                say(
                    &bar,
                    format!("[study] arm {}: {}", arm.name, arm.variant(preset_horizon)),
                );
                let result = taken.and_then(|_lock| run_arm(exe, out, study, arm));
                let mut q = lock.lock().expect("study queue");
                match result {
                    Err(e) => {
                        say(&bar, format!("[study] arm {} failed: {e:#}", arm.name));
                        q.failed.push((arm.name.clone(), format!("{e:#}")));
                    }
                    Ok(()) => say(&bar, format!("[study] arm {} done", arm.name)),
                }
                q.running.retain(|&r| r != i);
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn train_args_pass_the_arm_variant_to_pearl_train() -> anyhow::Result<()> {
        let study: StudyConfig = serde_json::from_value(serde_json::json!({
            "dataset": "d", "world_model": "w", "tasks": "reach-v3",
            "arms": [
                {"name": "a", "k": 4},
                {"name": "b", "k": 4, "refine_out_init": "default", "refine_memory": "future_and_visual",
                 "lambda_align": 0.0, "detach_trunk": true, "fixed_rollout_template": true}
            ]
        }))?;
        study.validate()?;
        let args = |n: &str| {
            let arm = study.arm(n).unwrap();
            train_args(&study, arm, &arm_paths(Path::new("out"), &study, arm)).join(" ")
        };
        assert!(!args("a").contains("--refine-out-init"), "{}", args("a"));
        assert!(
            args("b").contains("--refine-out-init default"),
            "{}",
            args("b")
        );
        assert!(args("b").contains("--refine-memory future_and_visual"));
        assert!(args("b").contains("--lambda-align 0"), "{}", args("b"));
        assert!(!args("a").contains("--lambda-align"));
        assert!(args("b").contains("--detach-trunk"), "{}", args("b"));
        assert!(!args("a").contains("--detach-trunk"));
        assert!(args("b").contains("--fixed-rollout-template"));
        assert!(!args("a").contains("--fixed-rollout-template"));
        Ok(())
    }
}
