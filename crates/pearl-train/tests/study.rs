//! `pearl study`'s orchestration against a stand-in `pearl` binary (a shell script that writes
//! what `pearl train` / `pearl eval` write): which commands run, resumption, pairing, failures.

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};

use pearl_train::study::{self, StudyConfig};

/// `train` writes a checkpoint at `--steps`; `eval` writes a driver's results JSON where
/// episode e of every task succeeds when (e + K) % 3 == 0; `--horizon 99` fails, and so does
/// `--resume` of a directory without a checkpoint (as `pearl train` does).
const FAKE_PEARL: &str = r#"#!/usr/bin/env bash
set -eu
echo "$*" >> "$(dirname "$0")/calls.log"
echo "${PEARL_FUSED:-unset}" >> "$(dirname "$0")/fused.log"
all="$*"; cmd=$1; shift
out=""; steps=0; k=0; episodes=0; tasks=""; horizon=8
while [ $# -gt 0 ]; do
  case "$1" in
    --out) out=$2; shift;; --steps) steps=$2; shift;; --k) k=$2; shift;;
    --episodes) episodes=$2; shift;; --tasks) tasks=$2; shift;; --horizon) horizon=$2; shift;;
    --resume) [ -f "$2/checkpoint/trainer_state.json" ] || { echo "cannot resume $2" >&2; exit 4; }; shift;;
  esac
  shift
done
if [ "$horizon" = 99 ]; then echo "bad horizon" >&2; exit 3; fi
mkdir -p "$out"
if [ "$cmd" = rl-score ]; then
  case "$all" in *"k4_rl/rl --dataset"*) echo '{"rewards": [0.5, 0.7, 0.4]}';; *) echo '{"rewards": [0.4, 0.6, 0.4]}';; esac
  exit 0
fi
if [ "$cmd" = train ] || [ "$cmd" = rl ]; then
  mkdir -p "$out/checkpoint"
  echo "{\"step\": $steps, \"total_steps\": $steps}" > "$out/checkpoint/trainer_state.json"
  echo "{\"step\": $steps, \"val_loss\": 0.5, \"plan_to_anchor\": [1.0, 3.0]}" > "$out/metrics.jsonl"
else
  json="{\"tasks\": {"; sep=""
  for t in ${tasks//,/ }; do
    eps=""; s=0; esep=""
    for e in $(seq 0 $((episodes - 1))); do
      ok=false; if [ $(( (e + k) % 3 )) = 0 ]; then ok=true; s=$((s + 1)); fi
      eps="$eps$esep{\"episode\": $e, \"success\": $ok}"; esep=", "
    done
    json="$json$sep\"$t\": {\"successes\": $s, \"trials\": $episodes, \"success_rate\": 0, \"wilson95\": [0, 1], \"episodes\": [$eps]}"; sep=", "
  done
  echo "$json}}" > "$out/eval_metaworld.json"
fi
"#;

fn setup(arms: serde_json::Value) -> anyhow::Result<(tempfile::TempDir, PathBuf, PathBuf)> {
    let dir = tempfile::tempdir()?;
    let exe = dir.path().join("pearl");
    std::fs::write(&exe, FAKE_PEARL)?;
    std::fs::set_permissions(&exe, std::fs::Permissions::from_mode(0o755))?;
    let cfg = dir.path().join("study.json");
    std::fs::write(
        &cfg,
        serde_json::to_string(&serde_json::json!({
            "dataset": "data", "world_model": "wm", "tasks": "a-v3,b-v3", "episodes": 6,
            "recipe": {"steps": 5, "batch_size": 2, "lr": 1e-3, "warmup": 1, "mse_warmup": 1,
                       "val_every": 5, "ckpt_every": 5},
            "bench_k": [], "jobs": 2, "arms": arms
        }))?,
    )?;
    Ok((dir, exe, cfg))
}

fn calls(dir: &Path) -> Vec<String> {
    std::fs::read_to_string(dir.join("calls.log"))
        .unwrap_or_default()
        .lines()
        .map(str::to_string)
        .collect()
}

#[test]
fn every_command_runs_with_the_study_kernels() -> anyhow::Result<()> {
    let (dir, exe, cfg) = setup(serde_json::json!([{"name": "k0", "k": 0}]))?;
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&cfg)?)?;
    v["fused"] = "attention,linear".into();
    std::fs::write(&cfg, serde_json::to_string(&v)?)?;
    let out = dir.path().join("study");
    assert!(study::dry_run(&cfg, &out)?.contains("PEARL_FUSED=attention,linear"));
    study::run(&exe, &cfg, &out, 1)?;
    // The caller's PEARL_FUSED wins over the study's.
    let want = std::env::var("PEARL_FUSED").unwrap_or_else(|_| "attention,linear".into());
    let seen = std::fs::read_to_string(dir.path().join("fused.log"))?;
    assert_eq!(seen.lines().count(), calls(dir.path()).len());
    assert!(seen.lines().all(|l| l == want), "{seen}");
    Ok(())
}

#[test]
fn trains_evaluates_pairs_and_resumes() -> anyhow::Result<()> {
    let (dir, exe, cfg) = setup(serde_json::json!([
        {"name": "k0", "k": 0},
        {"name": "k4", "k": 4, "future_control": "zeros"},
        {"name": "k4_at_k2", "k": 4, "future_control": "zeros", "from": "k4", "eval_k": 2},
        {"name": "k4_eval_shuffled", "k": 4, "future_control": "zeros", "from": "k4",
         "eval_future_control": "shuffled", "compare": "k4"},
        {"name": "k4_rl", "k": 4, "future_control": "zeros", "from": "k4",
         "rl": {"scorer": "learned:r", "steps": 3, "batch_size": 2}}
    ]))?;
    let out = dir.path().join("study");
    let plan = study::dry_run(&cfg, &out)?;
    assert!(
        plan.contains("k4_rl (K=4, zeros future + CRG-PRL): to run"),
        "{plan}"
    );
    assert!(
        plan.contains("pearl rl --checkpoint") && plan.contains("pearl rl-score"),
        "{plan}"
    );
    assert!(calls(dir.path()).is_empty(), "a dry run runs nothing");
    let o = study::run(&exe, &cfg, &out, 1)?;
    let c = calls(dir.path());
    assert_eq!(
        c.iter().filter(|l| l.starts_with("train")).count(),
        2,
        "{c:#?}"
    );
    assert_eq!(
        c.iter().filter(|l| l.starts_with("eval")).count(),
        5,
        "{c:#?}"
    );
    // The inference-time control evaluates the trained checkpoint with another future.
    assert!(c.iter().any(|l| l.starts_with("eval")
        && l.contains("arms/k4/sft")
        && l.contains("--future-control shuffled")));
    // CRG-PRL starts from the source arm's SFT checkpoint; the RL checkpoint is evaluated and
    // both are scored.
    assert!(c
        .iter()
        .any(|l| l.starts_with("rl ") && l.contains("arms/k4/sft") && l.contains("--steps 3")));
    assert!(c
        .iter()
        .any(|l| l.starts_with("eval") && l.contains("arms/k4_rl/rl")));
    assert_eq!(c.iter().filter(|l| l.starts_with("rl-score")).count(), 2);
    assert!(c
        .iter()
        .any(|l| l.starts_with("train") && l.contains("--future-control zeros")));
    assert!(c
        .iter()
        .any(|l| l.starts_with("eval") && l.contains("arms/k4/sft") && l.contains("--k 2")));
    let r = &o.report;
    assert!(r.pending.is_empty());
    let arm = |n: &str| r.arms.iter().find(|a| a.name == n).unwrap();
    // Successes: (e + K) % 3 == 0 over 6 episodes x 2 tasks: 2 per task at every K.
    assert_eq!((arm("k0").successes, arm("k0").trials), (4, 12));
    let p = arm("k4").paired.as_ref().unwrap();
    assert_eq!(p.against, "k0");
    // K = 4 succeeds at e = 2, 5; K = 0 at e = 0, 3: 4 discordant each way.
    assert_eq!((p.diff.a_only, p.diff.b_only), (4, 4));
    assert_eq!(arm("k4_at_k2").eval_k, 2);
    assert_eq!(
        arm("k4_eval_shuffled").variant,
        "K=4, zeros future (eval: shuffled future)"
    );
    assert_eq!(
        arm("k4_eval_shuffled").paired.as_ref().unwrap().against,
        "k4"
    );
    assert_eq!(arm("k0").train.as_ref().unwrap().plan_to_anchor, Some(2.0));
    assert_eq!(arm("k4_rl").paired.as_ref().unwrap().against, "k4");
    let s = arm("k4_rl").rl_score.as_ref().unwrap_or_else(|| {
        panic!(
            "no rl-score: {:?}",
            std::fs::read_to_string(out.join("arms/k4_rl/rl_score.json"))
        )
    });
    // d = [0.1, 0.1, 0]: mean 0.0667, sample sd 0.0577, se 0.0333.
    assert!((s.diff - 0.2 / 3.0).abs() < 1e-9 && (s.se - 0.1 / 3.0).abs() < 1e-9);
    assert_eq!((s.samples, s.rl_higher), (3, 2));
    let n = calls(dir.path()).len();
    assert!(o.markdown.exists() && o.json.exists() && o.plot.exists());
    // Everything done: a rerun runs nothing; a lost evaluation is redone alone.
    study::run(&exe, &cfg, &out, 1)?;
    assert_eq!(calls(dir.path()).len(), n);
    let plan = study::dry_run(&cfg, &out)?;
    assert!(
        plan.contains("k0 (K=0): done") && plan.contains("estimated: 0 min"),
        "{plan}"
    );
    std::fs::remove_file(out.join("arms/k4_at_k2/eval/eval_metaworld.json"))?;
    study::run(&exe, &cfg, &out, 1)?;
    let c = calls(dir.path());
    assert_eq!(c.len(), n + 1);
    assert!(c[n].starts_with("eval") && c[n].contains("--k 2"));
    Ok(())
}

#[test]
fn a_checkpoint_part_way_is_resumed() -> anyhow::Result<()> {
    let (dir, exe, cfg) = setup(serde_json::json!([{"name": "k0", "k": 0}]))?;
    let out = dir.path().join("study");
    let ckpt = out.join("arms/k0/sft/checkpoint");
    std::fs::create_dir_all(&ckpt)?;
    std::fs::write(
        ckpt.join("trainer_state.json"),
        r#"{"step": 2, "total_steps": 5}"#,
    )?;
    study::run(&exe, &cfg, &out, 1)?;
    let c = calls(dir.path());
    assert!(
        c[0].starts_with("train") && c[0].contains("--resume"),
        "{c:#?}"
    );
    Ok(())
}

#[test]
fn an_arm_another_live_process_holds_is_left_alone() -> anyhow::Result<()> {
    let (dir, exe, cfg) = setup(serde_json::json!([{"name": "a", "k": 0}, {"name": "b", "k": 0}]))?;
    let out = dir.path().join("study");
    // A live process (this test's parent) holds `b`; a dead pid's lock on `a` is stale.
    let lock = |arm: &str, pid: u32| -> anyhow::Result<()> {
        std::fs::create_dir_all(out.join("arms").join(arm))?;
        Ok(std::fs::write(
            out.join("arms").join(arm).join(".lock"),
            pid.to_string(),
        )?)
    };
    lock("a", u32::MAX - 1)?;
    let parent = std::os::unix::process::parent_id();
    lock("b", parent)?;
    let study = StudyConfig::load(&cfg)?;
    let handle = std::thread::spawn({
        let (exe, out, study) = (exe.clone(), out.clone(), study.clone());
        move || study::run::run_arms(&exe, &out, &study)
    });
    // `a` runs; `b` waits for its holder.
    std::thread::sleep(std::time::Duration::from_secs(3));
    let c = calls(dir.path());
    assert!(c.iter().all(|l| !l.contains("arms/b/")), "{c:#?}");
    assert!(c.iter().any(|l| l.contains("arms/a/")), "{c:#?}");
    assert!(!out.join("arms/a/.lock").exists(), "released after the arm");
    // The holder lets go: the waiting study takes `b` at its next poll.
    std::fs::remove_file(out.join("arms/b/.lock"))?;
    handle.join().expect("study thread")?;
    assert!(calls(dir.path()).iter().any(|l| l.contains("arms/b/")));
    Ok(())
}

#[test]
fn a_failing_arm_is_reported_and_the_others_finish() -> anyhow::Result<()> {
    let (dir, exe, cfg) = setup(serde_json::json!([
        {"name": "good", "k": 0},
        {"name": "bad", "k": 0, "horizon": 99}
    ]))?;
    let out = dir.path().join("study");
    let err = format!("{:#}", study::run(&exe, &cfg, &out, 1).err().unwrap());
    assert!(err.contains("bad") && err.contains("train.log"), "{err}");
    let cfg = StudyConfig::load(&cfg)?;
    let report = study::write_report(&out, &cfg, None)?.report;
    assert_eq!(report.pending, vec!["bad".to_string()]);
    assert_eq!(report.arms.len(), 1);
    Ok(())
}

#[test]
fn a_report_imported_into_a_fresh_directory_runs_only_the_missing_arms() -> anyhow::Result<()> {
    let (dir, exe, cfg) =
        setup(serde_json::json!([{"name": "k0", "k": 0}, {"name": "k4", "k": 4}]))?;
    let first = dir.path().join("first");
    let earlier = study::run(&exe, &cfg, &first, 1)?.report;
    let report = first.join("study.json");
    // The grown study: `k0` as before, `k4` changed, a new arm, and an arm that evaluates the
    // imported (checkpoint-less) `k0` at another K.
    let text = std::fs::read_to_string(&cfg)?;
    let mut grown: serde_json::Value = serde_json::from_str(&text)?;
    grown["arms"] = serde_json::json!([
        {"name": "k0", "k": 0},
        {"name": "k4", "k": 4, "future_control": "zeros"},
        {"name": "k1", "k": 1},
        {"name": "k0_at_k1", "k": 0, "from": "k0", "eval_k": 1}
    ]);
    let grown_cfg = dir.path().join("grown.json");
    std::fs::write(&grown_cfg, serde_json::to_string(&grown)?)?;
    let study_cfg = StudyConfig::load(&grown_cfg)?;
    let fresh = dir.path().join("fresh");
    let done = study::import::import(&fresh, &study_cfg, &report)?;
    assert_eq!(done.arms, vec!["k0".to_string()]);
    assert!(done
        .skipped
        .iter()
        .any(|(n, why)| n == "k4" && why.contains("differently")));
    let plan = study::dry_run(&grown_cfg, &fresh)?;
    assert!(plan.contains("k0 (K=0): imported"), "{plan}");

    let n = calls(dir.path()).len();
    let err = format!(
        "{:#}",
        study::run(&exe, &grown_cfg, &fresh, 1).err().unwrap()
    );
    assert!(
        err.contains("k0_at_k1") && err.contains("imported from a report"),
        "{err}"
    );
    let c = &calls(dir.path())[n..];
    assert!(c.iter().all(|l| !l.contains("arms/k0/")), "{c:#?}");
    assert_eq!(c.iter().filter(|l| l.starts_with("train")).count(), 2);
    let r = study::write_report(&fresh, &study_cfg, None)?.report;
    let arm = |n: &str| r.arms.iter().find(|a| a.name == n).unwrap();
    let old = earlier.arms.iter().find(|a| a.name == "k0").unwrap();
    assert!(arm("k0").imported && !arm("k1").imported);
    assert_eq!(arm("k0").episodes, old.episodes);
    assert_eq!(arm("k0").train_s, old.train_s);
    // New arms pair with the imported one over the same episodes.
    assert_eq!(arm("k1").paired.as_ref().unwrap().against, "k0");
    assert_eq!(r.pending, vec!["k0_at_k1".to_string()]);
    assert!(std::fs::read_to_string(fresh.join("study.md"))?.contains("| k0 * |"));

    // A report of a study with another recipe does not pair: refused with the reason.
    grown["recipe"]["steps"] = serde_json::json!(7);
    std::fs::write(&grown_cfg, serde_json::to_string(&grown)?)?;
    let other = StudyConfig::load(&grown_cfg)?;
    let err = format!(
        "{:#}",
        study::import::import(&dir.path().join("other"), &other, &report).unwrap_err()
    );
    assert!(err.contains("`recipe` differs"), "{err}");
    Ok(())
}
