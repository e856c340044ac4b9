//! `pearl study`: the paper's ablations at small scale (Tables 3, 4, 5 and 8) as one resumable
//! command. Every arm trains from the same world model, data, recipe and seed list
//! ([`config`]), is evaluated on the same simulator episodes ([`run`]), and the results are
//! pooled, paired and drawn ([`report`], [`stats`], [`plot`]).

pub mod config;
pub mod import;
pub mod plot;
pub mod report;
pub mod run;
pub mod stats;

use std::path::{Path, PathBuf};

pub use config::{Arm, Recipe, StudyConfig};
pub use report::{LatencyRow, StudyReport};

use crate::bench::{query_latencies, BenchSpec};

/// What a finished (or interrupted) study wrote.
pub struct StudyOutputs {
    pub json: PathBuf,
    pub markdown: PathBuf,
    pub plot: PathBuf,
    pub report: StudyReport,
}

/// Latency per K at batch 1 on the first K = 4 method arm with a checkpoint here, cached in
/// `OUT/latency.json`. Measured only with `measure` set (timings want an otherwise idle
/// machine: `run` measures after its last arm, `--report-only` only with `--bench`); else the
/// cached rows, if any.
fn latency(
    out: &Path,
    study: &StudyConfig,
    iters: usize,
    measure: bool,
) -> anyhow::Result<Vec<LatencyRow>> {
    let cache = out.join("latency.json");
    if !measure {
        return Ok(std::fs::read_to_string(&cache)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_default());
    }
    // The first such arm with a checkpoint here (imported arms have none).
    let Some(paths) = study
        .arms
        .iter()
        .filter(|a| a.k == 4 && a.from.is_none() && a.is_method() && a.horizon.is_none())
        .map(|a| run::arm_paths(out, study, a))
        .find(|p| run::trained(study, p))
    else {
        return Ok(vec![]);
    };
    if study.bench_k.is_empty() {
        return Ok(vec![]);
    }
    let spec = BenchSpec {
        preset: study.preset.clone(),
        checkpoint: Some(paths.sft.clone()),
        ks: study.bench_k.clone(),
        horizons: vec![],
        batches: vec![1],
        iters,
        device: candle_core::Device::Cpu,
    };
    let mut rows = vec![];
    query_latencies(&spec, |r| {
        rows.push(LatencyRow {
            k: r.k,
            horizon: r.horizon,
            median_ms: r.median_ms,
            p90_ms: r.p90_ms,
            world_model_pct: r.share.world_model,
        })
    })?;
    pearl_nn::io::write_json_atomic(&cache, &rows)?;
    Ok(rows)
}

/// Write `study.json`, `study.md` and `study.png` from what `out` holds now; with
/// `bench_iters`, measure the latency table first (see [`latency`]).
pub fn write_report(
    out: &Path,
    study: &StudyConfig,
    bench_iters: Option<usize>,
) -> anyhow::Result<StudyOutputs> {
    let lat = latency(out, study, bench_iters.unwrap_or(1), bench_iters.is_some())?;
    let report = report::collect(out, study, lat)?;
    let json = out.join("study.json");
    let markdown = out.join("study.md");
    let png = out.join("study.png");
    std::fs::write(&json, serde_json::to_string_pretty(&report)?)?;
    std::fs::write(&markdown, report.markdown())?;
    if !report.variants.is_empty() {
        plot::plot(&report, &png)?;
    }
    Ok(StudyOutputs {
        json,
        markdown,
        plot: png,
        report,
    })
}

/// `--dry-run`: every command the study would still run, arm by arm, with a rough wall time
/// each and in all (`jobs` arms at once); nothing is run or written.
pub fn dry_run(config: &Path, out: &Path) -> anyhow::Result<String> {
    let study = StudyConfig::load(config)?;
    let h0 = study.preset_horizon()?;
    let mut text = String::new();
    if let Some(f) = &study.fused {
        text.push_str(&format!("every command with PEARL_FUSED={f}\n"));
    }
    let mut total = 0.0;
    for arm in &study.arms {
        let steps = run::pending_steps(out, &study, arm);
        let status = if run::arm_paths(out, &study, arm).imported.is_file() {
            "imported"
        } else if steps.is_empty() {
            "done"
        } else {
            "to run"
        };
        text.push_str(&format!("{} ({}): {status}\n", arm.name, arm.variant(h0)));
        for s in &steps {
            total += s.estimate_min;
            text.push_str(&format!(
                "  ~{:.0} min  pearl {}\n",
                s.estimate_min,
                s.args.join(" ")
            ));
        }
    }
    text.push_str(&format!(
        "estimated: {:.0} min of single-threaded runs, ~{:.1} h with {} at once (rates measured on a 2-core CPU)\n",
        total,
        total / 60.0 / study.jobs as f64,
        study.jobs
    ));
    Ok(text)
}

/// Run every arm not done yet with the `pearl` binary `exe`, then write the report (also when
/// some arms failed: the error comes after the report).
pub fn run(
    exe: &Path,
    config: &Path,
    out: &Path,
    bench_iters: usize,
) -> anyhow::Result<StudyOutputs> {
    let study = StudyConfig::load(config)?;
    std::fs::create_dir_all(out)?;
    std::fs::write(
        out.join("study_config.json"),
        serde_json::to_string_pretty(&study)?,
    )?;
    let arms = run::run_arms(exe, out, &study);
    // The latency table is timed once every arm has finished (the machine is then idle).
    let outputs = write_report(out, &study, arms.is_ok().then_some(bench_iters))?;
    arms?;
    Ok(outputs)
}
