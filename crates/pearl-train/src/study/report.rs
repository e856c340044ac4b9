//! The study's results: per arm, pooled over seeds, paired against the reference arm, and the
//! latency per K; written as `study.json` and `study.md`.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::config::StudyConfig;
use super::import::imported_result;
use super::run::{arm_paths, evaluated};
use super::stats::{mean_se, paired, wilson95, PairedDiff};
use crate::metrics::{read_metrics, METRICS_FILE};

/// The last validation row's diagnostics of a training run.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct TrainDiagnostics {
    pub step: u64,
    pub val_loss: Option<f64>,
    pub plan_sensitivity: Option<f64>,
    /// Means over the rounds.
    pub plan_to_anchor: Option<f64>,
    pub writeback_rms: Option<f64>,
    pub beta: Option<f64>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Paired {
    pub against: String,
    #[serde(flatten)]
    pub diff: PairedDiff,
}

/// `pearl rl-score` of a CRG-PRL arm's checkpoint against its SFT start, over the same
/// held-out samples and seeds: the scorer's reward of each policy's own final plan.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RlScoreDiff {
    pub samples: usize,
    pub rl_mean: f64,
    pub sft_mean: f64,
    /// Mean of `rl_i - sft_i` and its standard error.
    pub diff: f64,
    pub se: f64,
    /// Samples the RL checkpoint scores higher on.
    pub rl_higher: usize,
}

fn rewards(path: &Path) -> Option<Vec<f64>> {
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()?;
    v["rewards"]
        .as_array()?
        .iter()
        .map(|x| x.as_f64())
        .collect()
}

fn rl_score_diff(rl: &Path, sft: &Path) -> Option<RlScoreDiff> {
    let (a, b) = (rewards(rl)?, rewards(sft)?);
    if a.len() != b.len() || a.is_empty() {
        return None;
    }
    let n = a.len() as f64;
    let d: Vec<f64> = a.iter().zip(&b).map(|(x, y)| x - y).collect();
    let (diff, se) = mean_se(&d);
    Some(RlScoreDiff {
        samples: a.len(),
        rl_mean: a.iter().sum::<f64>() / n,
        sft_mean: b.iter().sum::<f64>() / n,
        diff,
        se,
        rl_higher: d.iter().filter(|&&x| x > 0.0).count(),
    })
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ArmResult {
    pub name: String,
    pub variant: String,
    pub seed: u64,
    pub k: usize,
    pub eval_k: usize,
    pub horizon: usize,
    pub successes: u64,
    pub trials: u64,
    pub success_rate: f64,
    pub wilson95: (f64, f64),
    /// Successes per task, in the study's task order.
    pub per_task: Vec<(String, u64, u64)>,
    /// Every episode's success, tasks in order (what pairs across arms).
    pub episodes: Vec<bool>,
    pub train: Option<TrainDiagnostics>,
    pub train_s: Option<f64>,
    /// CRG-PRL wall time (arms with `rl`).
    pub rl_s: Option<f64>,
    pub eval_s: Option<f64>,
    pub paired: Option<Paired>,
    pub rl_score: Option<RlScoreDiff>,
    /// Taken from an earlier report (`pearl study --import`), not run in this directory.
    #[serde(default)]
    pub imported: bool,
}

/// Arms of one variant pooled over their seeds.
#[derive(Clone, Debug, Serialize)]
pub struct VariantResult {
    pub variant: String,
    pub arms: Vec<String>,
    pub seeds: Vec<u64>,
    pub k: usize,
    pub eval_k: usize,
    pub successes: u64,
    pub trials: u64,
    pub success_rate: f64,
    pub wilson95: (f64, f64),
}

/// One `pearl bench` row (batch 1).
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct LatencyRow {
    pub k: usize,
    pub horizon: usize,
    pub median_ms: f64,
    pub p90_ms: f64,
    pub world_model_pct: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct StudyReport {
    pub config: StudyConfig,
    pub arms: Vec<ArmResult>,
    pub variants: Vec<VariantResult>,
    /// Arms without a finished evaluation yet.
    pub pending: Vec<String>,
    pub latency: Vec<LatencyRow>,
}

fn episodes_of(v: &serde_json::Value, tasks: &[&str]) -> (Vec<bool>, Vec<(String, u64, u64)>) {
    let mut all = vec![];
    let mut per_task = vec![];
    for t in tasks {
        let eps = v["tasks"][*t]["episodes"]
            .as_array()
            .cloned()
            .unwrap_or_default();
        let s: Vec<bool> = eps
            .iter()
            .map(|e| e["success"].as_bool().unwrap_or(false))
            .collect();
        per_task.push((
            t.to_string(),
            s.iter().filter(|&&x| x).count() as u64,
            s.len() as u64,
        ));
        all.extend(s);
    }
    (all, per_task)
}

fn diagnostics(run: &Path) -> Option<TrainDiagnostics> {
    let rows = read_metrics(&run.join(METRICS_FILE)).ok()?;
    let last = rows
        .iter()
        .rev()
        .find(|r| r.values.contains_key("val_loss"))?;
    let mean = |k: &str| {
        last.lists
            .get(k)
            .filter(|xs| !xs.is_empty())
            .map(|xs| xs.iter().sum::<f64>() / xs.len() as f64)
    };
    Some(TrainDiagnostics {
        step: last.step,
        val_loss: last.values.get("val_loss").copied(),
        plan_sensitivity: last.values.get("plan_sensitivity").copied(),
        plan_to_anchor: mean("plan_to_anchor"),
        writeback_rms: mean("writeback_rms"),
        beta: mean("beta"),
    })
}

fn seconds(timing: &Path, key: &str) -> Option<f64> {
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(timing).ok()?).ok()?;
    v[key].as_f64()
}

/// Collect what the study directory holds (finished evaluations only) and the latency rows.
pub fn collect(
    out: &Path,
    study: &StudyConfig,
    latency: Vec<LatencyRow>,
) -> anyhow::Result<StudyReport> {
    let h0 = study.preset_horizon()?;
    let tasks: Vec<&str> = study.tasks.split(',').filter(|t| !t.is_empty()).collect();
    let mut arms = vec![];
    let mut pending = vec![];
    for arm in &study.arms {
        let p = arm_paths(out, study, arm);
        if !evaluated(study, &p) {
            match imported_result(&p.imported) {
                Some(r) => arms.push(r),
                None => pending.push(arm.name.clone()),
            }
            continue;
        }
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p.eval_json)?)?;
        let (episodes, per_task) = episodes_of(&v, &tasks);
        let successes = episodes.iter().filter(|&&x| x).count() as u64;
        let trials = episodes.len() as u64;
        let trained = arm_paths(out, study, study.trained_arm(arm));
        arms.push(ArmResult {
            name: arm.name.clone(),
            variant: arm.variant(h0),
            seed: arm.seed,
            k: arm.k,
            eval_k: arm.eval_rounds(),
            horizon: arm.horizon_or(h0),
            successes,
            trials,
            success_rate: successes as f64 / trials.max(1) as f64,
            wilson95: wilson95(successes, trials),
            per_task,
            episodes,
            train: diagnostics(&p.sft),
            train_s: seconds(&trained.timing, "train_s"),
            rl_s: seconds(&p.timing, "rl_s"),
            eval_s: seconds(&p.timing, "eval_s"),
            paired: None,
            rl_score: arm
                .rl
                .as_ref()
                .and_then(|_| rl_score_diff(&p.rl_score, &p.rl_score_sft)),
            imported: false,
        });
    }
    for i in 0..arms.len() {
        let arm = study.arm(&arms[i].name).expect("arm of the study");
        let Some(r) = study.reference(arm, h0) else {
            continue;
        };
        if let Some(b) = arms.iter().find(|a| a.name == r.name) {
            if let Some(d) = paired(&arms[i].episodes, &b.episodes) {
                arms[i].paired = Some(Paired {
                    against: b.name.clone(),
                    diff: d,
                });
            }
        }
    }
    let mut by_variant: BTreeMap<String, Vec<&ArmResult>> = BTreeMap::new();
    for a in &arms {
        by_variant.entry(a.variant.clone()).or_default().push(a);
    }
    let mut variants: Vec<VariantResult> = by_variant
        .into_iter()
        .map(|(variant, xs)| {
            let s: u64 = xs.iter().map(|a| a.successes).sum();
            let n: u64 = xs.iter().map(|a| a.trials).sum();
            VariantResult {
                variant,
                arms: xs.iter().map(|a| a.name.clone()).collect(),
                seeds: xs.iter().map(|a| a.seed).collect(),
                k: xs[0].k,
                eval_k: xs[0].eval_k,
                successes: s,
                trials: n,
                success_rate: s as f64 / n.max(1) as f64,
                wilson95: wilson95(s, n),
            }
        })
        .collect();
    // In the study's arm order.
    let order = |v: &VariantResult| {
        study
            .arms
            .iter()
            .position(|a| v.arms.contains(&a.name))
            .unwrap_or(usize::MAX)
    };
    variants.sort_by_key(order);
    Ok(StudyReport {
        config: study.clone(),
        arms,
        variants,
        pending,
        latency,
    })
}

fn opt(x: Option<f64>, digits: usize) -> String {
    x.map(|v| format!("{v:.digits$}"))
        .unwrap_or_else(|| "-".into())
}

fn minutes(x: Option<f64>) -> String {
    x.map(|s| format!("{:.0}", s / 60.0))
        .unwrap_or_else(|| "-".into())
}

impl StudyReport {
    /// The Markdown tables of `study.md`.
    pub fn markdown(&self) -> String {
        let c = &self.config;
        let mut md = format!(
            "# Ablation study\n\nMeta-World tasks {} x {} episodes per arm (sim seed {}, the same episodes for every arm); recipe: {} SFT steps, batch {}, lr {}, world model `{}`.\n\n",
            c.tasks, c.episodes, c.sim_seed, c.recipe.steps, c.recipe.batch_size, c.recipe.lr, c.world_model.display()
        );
        md.push_str("## Pooled over seeds\n\n| variant | seeds | success | 95% Wilson |\n|---|---|---|---|\n");
        for v in &self.variants {
            md.push_str(&format!(
                "| {} | {} | {}/{} = {:.2} | [{:.2}, {:.2}] |\n",
                v.variant,
                v.seeds.len(),
                v.successes,
                v.trials,
                v.success_rate,
                v.wilson95.0,
                v.wilson95.1
            ));
        }
        md.push_str("\n## Per arm\n\n| arm | variant | seed | success | 95% Wilson | paired diff (SE) vs | discordant +/- | sign p | val MSE | plan_sensitivity | plan_to_anchor | writeback_rms | train min | eval min |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
        for a in &self.arms {
            let (pd, disc, p) = match &a.paired {
                Some(p) => (
                    format!("{:+.2} ({:.3}) vs {}", p.diff.diff, p.diff.se, p.against),
                    format!("{}/{}", p.diff.a_only, p.diff.b_only),
                    format!("{:.2}", p.diff.sign_p),
                ),
                None => ("-".into(), "-".into(), "-".into()),
            };
            let t = a.train.clone().unwrap_or_default();
            md.push_str(&format!(
                "| {}{} | {} | {} | {}/{} = {:.2} | [{:.2}, {:.2}] | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                a.name,
                if a.imported { " *" } else { "" },
                a.variant,
                a.seed,
                a.successes,
                a.trials,
                a.success_rate,
                a.wilson95.0,
                a.wilson95.1,
                pd,
                disc,
                p,
                opt(t.val_loss, 4),
                opt(t.plan_sensitivity, 2),
                opt(t.plan_to_anchor, 2),
                opt(t.writeback_rms, 4),
                minutes(a.train_s),
                minutes(a.eval_s),
            ));
        }
        if self.arms.iter().any(|a| a.imported) {
            md.push_str("\n\\* imported from an earlier report of this study (`pearl study --import`): trained and evaluated there with the same data, world model, recipe and episodes.\n");
        }
        let rl: Vec<&ArmResult> = self.arms.iter().filter(|a| a.rl_score.is_some()).collect();
        if !rl.is_empty() {
            md.push_str("\n## CRG-PRL against its SFT start (`pearl rl-score`, held-out samples, same seeds)\n\n| arm | samples | RL reward | SFT reward | paired diff (SE) | RL higher | RL min |\n|---|---|---|---|---|---|---|\n");
            for a in rl {
                let r = a.rl_score.as_ref().expect("filtered");
                md.push_str(&format!(
                    "| {} | {} | {:.5} | {:.5} | {:+.2e} ({:.2e}) | {}/{} | {} |\n",
                    a.name,
                    r.samples,
                    r.rl_mean,
                    r.sft_mean,
                    r.diff,
                    r.se,
                    r.rl_higher,
                    r.samples,
                    minutes(a.rl_s)
                ));
            }
        }
        let tasks: Vec<&str> = c.tasks.split(',').collect();
        md.push_str(&format!(
            "\n## Per task\n\n| arm | {} |\n|---|{}\n",
            tasks.join(" | "),
            "---|".repeat(tasks.len())
        ));
        for a in &self.arms {
            let cells: Vec<String> = a
                .per_task
                .iter()
                .map(|(_, s, n)| format!("{s}/{n}"))
                .collect();
            md.push_str(&format!("| {} | {} |\n", a.name, cells.join(" | ")));
        }
        if !self.latency.is_empty() {
            md.push_str("\n## Latency per K (`pearl bench`, batch 1, 1 thread)\n\n| K | H | median ms | p90 ms | world model share | vs K=0 |\n|---|---|---|---|---|---|\n");
            let k0 = self.latency.iter().find(|r| r.k == 0).map(|r| r.median_ms);
            for r in &self.latency {
                md.push_str(&format!(
                    "| {} | {} | {:.1} | {:.1} | {:.0}% | {} |\n",
                    r.k,
                    r.horizon,
                    r.median_ms,
                    r.p90_ms,
                    r.world_model_pct,
                    k0.map(|b| format!("{:.2}x", r.median_ms / b))
                        .unwrap_or_default()
                ));
            }
        }
        if !self.pending.is_empty() {
            md.push_str(&format!(
                "\nNot evaluated yet (rerun `pearl study` to continue): {}.\n",
                self.pending.join(", ")
            ));
        }
        md
    }
}
