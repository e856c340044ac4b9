//! `pearl study` end to end with the real binary: a Meta-World dataset of two recorded episodes,
//! two arms of a few SFT steps against the committed world model, one evaluation episode each;
//! a second run finds every arm done and redoes nothing. Needs the simulator venv (`.venv`,
//! which `.ci/run` installs); skipped without it.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::SystemTime;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .expect("repository root")
}

fn mtime(p: &Path) -> SystemTime {
    std::fs::metadata(p)
        .and_then(|m| m.modified())
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn study_trains_evaluates_and_resumes_with_the_real_binary() -> anyhow::Result<()> {
    let root = root();
    let sim = root.join(".venv/bin/pearl-sim");
    if !sim.exists() {
        eprintln!("skipped: no simulator venv at {}", sim.display());
        return Ok(());
    }
    let tmp = tempfile::tempdir()?;
    let data = tmp.path().join("data");
    let rec = Command::new(&sim)
        .args(["record-metaworld", "--tasks", "reach-v3", "--episodes", "2"])
        .args(["--seed", "0", "--image-size", "64", "--out"])
        .arg(&data)
        .env("MUJOCO_GL", "egl")
        .output()?;
    assert!(
        rec.status.success(),
        "{}",
        String::from_utf8_lossy(&rec.stderr)
    );
    let cfg = tmp.path().join("study.json");
    std::fs::write(
        &cfg,
        serde_json::to_string(&serde_json::json!({
            "dataset": data,
            "world_model": root.join("assets/small-world-model"),
            "tasks": "reach-v3", "episodes": 1, "jobs": 1, "bench_k": [],
            "recipe": {"steps": 2, "batch_size": 2, "lr": 1e-3, "warmup": 1, "mse_warmup": 1,
                       "val_every": 2, "ckpt_every": 2},
            "arms": [{"name": "k0", "k": 0}, {"name": "k1", "k": 1}]
        }))?,
    )?;
    let out = tmp.path().join("study");
    let study = || {
        Command::new(env!("CARGO_BIN_EXE_pearl"))
            .arg("study")
            .arg("--config")
            .arg(&cfg)
            .arg("--out")
            .arg(&out)
            .current_dir(&root)
            .env("MUJOCO_GL", "egl")
            .output()
    };
    let first = study()?;
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("study.json"))?)?;
    let arms = report["arms"].as_array().expect("arms");
    assert_eq!(arms.len(), 2, "{report}");
    for a in arms {
        assert_eq!(a["trials"], 1, "{a}");
        assert_eq!(a["episodes"].as_array().map(Vec::len), Some(1));
        assert_eq!(a["train"]["step"], 2, "{a}");
    }
    assert_eq!(report["pending"], serde_json::json!([]));
    assert_eq!(arms[1]["paired"]["against"], "k0");

    // Everything is done: a second run trains and evaluates nothing.
    let files = |arm: &str| {
        let d = out.join("arms").join(arm);
        [
            d.join("sft/checkpoint/model.safetensors"),
            d.join("eval/eval_metaworld.json"),
        ]
    };
    let before: Vec<SystemTime> = ["k0", "k1"]
        .iter()
        .flat_map(|a| files(a).map(|p| mtime(&p)))
        .collect();
    let again = study()?;
    assert!(
        again.status.success(),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    let after: Vec<SystemTime> = ["k0", "k1"]
        .iter()
        .flat_map(|a| files(a).map(|p| mtime(&p)))
        .collect();
    assert_eq!(before, after, "a finished study redoes nothing");
    Ok(())
}
