//! `pearl study`'s orchestration against a stand-in `pearl` binary (a shell script that writes
//! what `pearl train` / `pearl eval` write): which commands run, resumption, pairing, failures.

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};

use pearl_train::study::{self, StudyConfig};

/// `train` writes a checkpoint at `--steps`; `eval` writes a driver's results JSON where
/// episode e of every task succeeds when (e + K) % 3 == 0; `--horizon 99` fails.
const FAKE_PEARL: &str = r#"#!/usr/bin/env bash
set -eu
echo "$*" >> "$(dirname "$0")/calls.log"
cmd=$1; shift
out=""; steps=0; k=0; episodes=0; tasks=""; horizon=8
while [ $# -gt 0 ]; do
  case "$1" in
    --out) out=$2; shift;; --steps) steps=$2; shift;; --k) k=$2; shift;;
    --episodes) episodes=$2; shift;; --tasks) tasks=$2; shift;; --horizon) horizon=$2; shift;;
  esac
  shift
done
if [ "$horizon" = 99 ]; then echo "bad horizon" >&2; exit 3; fi
mkdir -p "$out"
if [ "$cmd" = train ]; then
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
fn trains_evaluates_pairs_and_resumes() -> anyhow::Result<()> {
    let (dir, exe, cfg) = setup(serde_json::json!([
        {"name": "k0", "k": 0},
        {"name": "k4", "k": 4, "future_control": "zeros"},
        {"name": "k4_at_k2", "k": 4, "future_control": "zeros", "from": "k4", "eval_k": 2}
    ]))?;
    let out = dir.path().join("study");
    let o = study::run(&exe, &cfg, &out, 1)?;
    let c = calls(dir.path());
    assert_eq!(
        c.iter().filter(|l| l.starts_with("train")).count(),
        2,
        "{c:#?}"
    );
    assert_eq!(
        c.iter().filter(|l| l.starts_with("eval")).count(),
        3,
        "{c:#?}"
    );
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
    assert_eq!(arm("k0").train.as_ref().unwrap().plan_to_anchor, Some(2.0));
    assert!(o.markdown.exists() && o.json.exists() && o.plot.exists());
    // Everything done: a rerun runs nothing; a lost evaluation is redone alone.
    study::run(&exe, &cfg, &out, 1)?;
    assert_eq!(calls(dir.path()).len(), 5);
    std::fs::remove_file(out.join("arms/k4_at_k2/eval/eval_metaworld.json"))?;
    study::run(&exe, &cfg, &out, 1)?;
    let c = calls(dir.path());
    assert_eq!(c.len(), 6);
    assert!(c[5].starts_with("eval") && c[5].contains("--k 2"));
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
    let report = study::write_report(&out, &cfg, 1)?.report;
    assert_eq!(report.pending, vec!["bad".to_string()]);
    assert_eq!(report.arms.len(), 1);
    Ok(())
}
