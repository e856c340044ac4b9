//! `study.json`: the arms of an ablation study and the recipe they share.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::{Deserialize, Serialize};

/// The SFT recipe every trained arm shares (the quickstart's by default).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recipe {
    pub steps: u64,
    pub batch_size: usize,
    pub lr: f64,
    pub warmup: u64,
    pub mse_warmup: usize,
    pub val_every: u64,
    pub ckpt_every: u64,
}

impl Default for Recipe {
    fn default() -> Self {
        Self {
            steps: 1000,
            batch_size: 8,
            lr: 5e-4,
            warmup: 50,
            mse_warmup: 100,
            val_every: 100,
            ckpt_every: 200,
        }
    }
}

/// CRG-PRL (`pearl rl`) on the `from` arm's SFT checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RlSpec {
    /// `learned:RUN_DIR` (a `pearl train-reward` run) or `robometer:http://HOST:PORT`.
    pub scorer: String,
    pub steps: u64,
    /// Task samples per rollout buffer B (default: the paper's 8).
    #[serde(default)]
    pub batch_size: Option<usize>,
    /// `pearl rl --config` JSON (fields of `RlConfig`: m, h_judge, min_group_std, ...).
    #[serde(default)]
    pub config: Option<PathBuf>,
    /// Held-out batches `pearl rl-score` scores for the paired reward difference.
    #[serde(default = "default_score_batches")]
    pub score_batches: usize,
}

fn default_score_batches() -> usize {
    8
}

/// One arm: a trained policy (or another arm's, with `from`) and its evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Arm {
    /// Directory name under `OUT/arms/` (letters, digits, `_`, `-`).
    pub name: String,
    /// Refinement rounds K the arm trains with.
    pub k: usize,
    /// Training seed (also the policy's plan-noise seed at evaluation).
    #[serde(default)]
    pub seed: u64,
    /// Action-chunk length H (default: the preset's, 8).
    #[serde(default)]
    pub horizon: Option<usize>,
    /// `future` (default) or `future_and_visual`.
    #[serde(default)]
    pub refine_memory: Option<String>,
    /// `imagined` (default), `shuffled` or `zeros`.
    #[serde(default)]
    pub future_control: Option<String>,
    /// RefineNet's output projection at initialisation: `zeros` (default) or `default`
    /// (PyTorch's init; `pearl train --refine-out-init`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refine_out_init: Option<String>,
    /// Weight of the teacher-alignment loss (default: the preset's, 1; `pearl train
    /// --lambda-align`). 0 trains K rounds on the action losses alone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lambda_align: Option<f64>,
    /// The rounds read the trunk through a stop-gradient (`pearl train --detach-trunk`): does
    /// the action gradient through the rounds cost the shared trunk?
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub detach_trunk: bool,
    /// One fixed rollout template for every row and step (`pearl train
    /// --fixed-rollout-template`): is the rollout's sampling noise what RefineNet learns to
    /// ignore?
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub fixed_rollout_template: bool,
    /// Evaluate this other arm's checkpoint instead of training one (with `eval_k`).
    #[serde(default)]
    pub from: Option<String>,
    /// K at evaluation (default: the trained K).
    #[serde(default)]
    pub eval_k: Option<usize>,
    /// The future the policy reads at evaluation (`imagined`, `shuffled`, `zeros`), overriding
    /// the trained one: with `from`, how much a trained policy relies on its imagined future.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eval_future_control: Option<String>,
    /// CRG-PRL on the `from` arm's checkpoint; this arm evaluates the RL checkpoint.
    #[serde(default)]
    pub rl: Option<RlSpec>,
    /// The arm its paired difference is taken against (default: the K = 0 arm of the same
    /// seed and horizon, trained with the default memory and future).
    #[serde(default)]
    pub compare: Option<String>,
}

impl Arm {
    /// K the policy runs with at evaluation.
    pub fn eval_rounds(&self) -> usize {
        self.eval_k.unwrap_or(self.k)
    }

    pub fn horizon_or(&self, preset: usize) -> usize {
        self.horizon.unwrap_or(preset)
    }

    fn memory(&self) -> &str {
        self.refine_memory.as_deref().unwrap_or("future")
    }

    fn control(&self) -> &str {
        self.future_control.as_deref().unwrap_or("imagined")
    }

    fn out_init(&self) -> &str {
        self.refine_out_init.as_deref().unwrap_or("zeros")
    }

    /// Trained with the paper's RefineNet memory, the real imagined future, the default
    /// RefineNet initialisation and the preset's loss weights.
    pub fn is_method(&self) -> bool {
        self.memory() == "future"
            && self.control() == "imagined"
            && self.out_init() == "zeros"
            && self.lambda_align.is_none()
            && !self.detach_trunk
            && !self.fixed_rollout_template
    }

    /// What the arm measures, seed left out: arms with the same variant pool across seeds.
    pub fn variant(&self, preset_horizon: usize) -> String {
        let mut v = format!("K={}", self.k);
        if let Some(e) = self.eval_k.filter(|&e| e != self.k) {
            v = format!("K={} (eval K={e})", self.k);
        }
        if self.horizon_or(preset_horizon) != preset_horizon {
            v.push_str(&format!(", H={}", self.horizon_or(preset_horizon)));
        }
        if self.control() != "imagined" {
            v.push_str(&format!(", {} future", self.control()));
        }
        if self.memory() != "future" {
            v.push_str(", memory [s_k, z_vis]");
        }
        if self.out_init() != "zeros" {
            v.push_str(&format!(", RefineNet out-proj {} init", self.out_init()));
        }
        if let Some(l) = self.lambda_align {
            v.push_str(&format!(", lambda_align {l}"));
        }
        if self.detach_trunk {
            v.push_str(", rounds detached from the trunk");
        }
        if self.fixed_rollout_template {
            v.push_str(", fixed rollout template");
        }
        if self.rl.is_some() {
            v.push_str(" + CRG-PRL");
        }
        if let Some(c) = self
            .eval_future_control
            .as_deref()
            .filter(|&c| c != self.control())
        {
            v.push_str(&format!(" (eval: {c} future)"));
        }
        v
    }
}

/// A whole study: shared data, world model, recipe and evaluation, and its arms.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudyConfig {
    /// The policy's demonstrations (LeRobot v3).
    pub dataset: PathBuf,
    /// The frozen world model every arm trains against.
    pub world_model: PathBuf,
    #[serde(default = "default_preset")]
    pub preset: String,
    #[serde(default)]
    pub recipe: Recipe,
    /// Meta-World tasks (comma separated).
    pub tasks: String,
    /// Episodes per task per arm.
    #[serde(default = "default_episodes")]
    pub episodes: usize,
    /// Seed of the episode list: the same for every arm, so evaluations pair.
    #[serde(default = "default_sim_seed")]
    pub sim_seed: u64,
    /// Arms run at once (each a single-threaded process).
    #[serde(default = "default_jobs")]
    pub jobs: usize,
    /// Rounds `pearl bench` times at batch 1 on the first K = 4 method arm's checkpoint.
    #[serde(default = "default_bench_k")]
    pub bench_k: Vec<usize>,
    /// `PEARL_FUSED` for every command the study runs: the CPU kernels, hence the rounding, its
    /// arms train and evaluate with (each kernel sums in its own order, so other kernels give
    /// another trajectory from the same seed). A comma-separated list of `pearl_nn::fused::OPS`,
    /// `0` (none) or `1` (all); unset: the binary's default. `PEARL_FUSED` in the caller's
    /// environment wins.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fused: Option<String>,
    pub arms: Vec<Arm>,
}

fn default_preset() -> String {
    "small".into()
}
fn default_episodes() -> usize {
    10
}
fn default_sim_seed() -> u64 {
    1000
}
fn default_jobs() -> usize {
    2
}
fn default_bench_k() -> Vec<usize> {
    vec![0, 1, 2, 4]
}

impl StudyConfig {
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading study config {}", path.display()))?;
        let cfg: Self = serde_json::from_str(&text)
            .with_context(|| format!("parsing study config {}", path.display()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The preset's action-chunk length (arms without `horizon` train with it).
    pub fn preset_horizon(&self) -> anyhow::Result<usize> {
        Ok(pearl_model::PearlConfig::preset(&self.preset)?
            .action_head
            .horizon)
    }

    pub fn arm(&self, name: &str) -> Option<&Arm> {
        self.arms.iter().find(|a| a.name == name)
    }

    /// The arm whose checkpoint `arm` evaluates (itself unless `from`).
    pub fn trained_arm<'a>(&'a self, arm: &'a Arm) -> &'a Arm {
        arm.from.as_deref().and_then(|f| self.arm(f)).unwrap_or(arm)
    }

    /// The arm `arm` is compared with: its `compare`; for a CRG-PRL arm the SFT arm it starts
    /// from; else the K = 0 method arm of the same seed and horizon (none for that arm itself).
    pub fn reference(&self, arm: &Arm, preset_horizon: usize) -> Option<&Arm> {
        if let Some(c) = &arm.compare {
            return self.arm(c);
        }
        if arm.rl.is_some() {
            return arm.from.as_deref().and_then(|f| self.arm(f));
        }
        let h = arm.horizon_or(preset_horizon);
        self.arms.iter().find(|r| {
            r.name != arm.name
                && r.k == 0
                && r.from.is_none()
                && r.rl.is_none()
                && r.is_method()
                && r.seed == arm.seed
                && r.horizon_or(preset_horizon) == h
        })
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        if self.arms.is_empty() {
            anyhow::bail!("the study has no arms");
        }
        if self.jobs == 0 || self.episodes == 0 || self.recipe.steps == 0 {
            anyhow::bail!("jobs, episodes and recipe.steps must be at least 1");
        }
        if let Some(f) = self.fused.as_deref().filter(|f| !matches!(*f, "0" | "1")) {
            if let Some(bad) = f
                .split(',')
                .find(|o| !pearl_nn::fused::OPS.contains(&o.trim()))
            {
                anyhow::bail!(
                    "fused: unknown op `{bad}` (use `0`, `1` or a list of {})",
                    pearl_nn::fused::OPS.join(", ")
                );
            }
        }
        let mut seen = HashSet::new();
        for a in &self.arms {
            if a.name.is_empty()
                || !a
                    .name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
            {
                anyhow::bail!(
                    "arm name `{}`: use letters, digits, `_` and `-` only",
                    a.name
                );
            }
            if !seen.insert(a.name.as_str()) {
                anyhow::bail!("two arms are named `{}`", a.name);
            }
            if let Some(m) = &a.refine_memory {
                pearl_model::refine::RefineMemory::parse(m)
                    .with_context(|| format!("arm `{}`", a.name))?;
            }
            for c in [&a.future_control, &a.eval_future_control]
                .into_iter()
                .flatten()
            {
                let control = pearl_model::refine::FutureControl::parse(c)
                    .with_context(|| format!("arm `{}`", a.name))?;
                if control == pearl_model::refine::FutureControl::Real {
                    anyhow::bail!(
                        "arm `{}`: future control `real` needs recorded futures, and every \
                         study arm is evaluated in a simulator; train it with `pearl train \
                         --future-control real` and compare held-out losses",
                        a.name
                    );
                }
            }
            if !matches!(a.out_init(), "zeros" | "default") {
                anyhow::bail!(
                    "arm `{}`: refine_out_init `{}`: use `zeros` or `default`",
                    a.name,
                    a.out_init()
                );
            }
            if let Some(l) = a.lambda_align.filter(|l| !(l.is_finite() && *l >= 0.0)) {
                anyhow::bail!(
                    "arm `{}`: lambda_align {l}: use a finite weight >= 0",
                    a.name
                );
            }
            if let Some(rl) = &a.rl {
                if a.from.is_none() {
                    anyhow::bail!(
                        "arm `{}`: a CRG-PRL arm needs `from` (the SFT arm it starts from)",
                        a.name
                    );
                }
                if rl.steps == 0 {
                    anyhow::bail!("arm `{}`: rl.steps must be at least 1", a.name);
                }
            }
            if a.horizon == Some(0) {
                anyhow::bail!("arm `{}`: horizon must be at least 1", a.name);
            }
        }
        for a in &self.arms {
            for (field, other) in [("from", &a.from), ("compare", &a.compare)] {
                if let Some(o) = other {
                    let Some(src) = self.arm(o) else {
                        anyhow::bail!("arm `{}`: {field} `{o}` is not an arm of the study", a.name);
                    };
                    if field == "from" && (src.from.is_some() || src.rl.is_some()) {
                        anyhow::bail!(
                            "arm `{}`: from `{o}`, which itself evaluates another arm",
                            a.name
                        );
                    }
                }
            }
            if let Some(src) = a.from.as_deref().and_then(|f| self.arm(f)) {
                let same = src.k == a.k
                    && src.seed == a.seed
                    && src.horizon == a.horizon
                    && src.refine_memory == a.refine_memory
                    && src.future_control == a.future_control
                    && src.out_init() == a.out_init()
                    && src.lambda_align == a.lambda_align
                    && src.detach_trunk == a.detach_trunk
                    && src.fixed_rollout_template == a.fixed_rollout_template;
                if !same {
                    anyhow::bail!(
                        "arm `{}`: from `{}` but its k / seed / horizon / refine_memory / future_control / refine_out_init / lambda_align / detach_trunk / fixed_rollout_template differ from that arm's",
                        a.name,
                        src.name
                    );
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn study(arms: serde_json::Value) -> anyhow::Result<StudyConfig> {
        let cfg: StudyConfig = serde_json::from_value(serde_json::json!({
            "dataset": "d", "world_model": "w", "tasks": "reach-v3", "arms": arms
        }))?;
        cfg.validate()?;
        Ok(cfg)
    }

    #[test]
    fn variants_pool_seeds_and_references_pair_within_a_seed() -> anyhow::Result<()> {
        let s = study(serde_json::json!([
            {"name": "k0_s0", "k": 0},
            {"name": "k4_s0", "k": 4},
            {"name": "k0_s1", "k": 0, "seed": 1},
            {"name": "k4_s1", "k": 4, "seed": 1},
            {"name": "k4_zeros", "k": 4, "future_control": "zeros"},
            {"name": "k4_h20", "k": 4, "horizon": 20},
            {"name": "k4_outdef", "k": 4, "refine_out_init": "default"},
            {"name": "k4_noalign", "k": 4, "lambda_align": 0.0},
            {"name": "k4_detach", "k": 4, "detach_trunk": true},
            {"name": "k4_fixed", "k": 4, "fixed_rollout_template": true},
            {"name": "k4_eval0", "k": 4, "from": "k4_s0", "eval_k": 0},
            {"name": "k4_rl", "k": 4, "from": "k4_s0", "rl": {"scorer": "learned:r", "steps": 10}}
        ]))?;
        let v = |n: &str| s.arm(n).unwrap().variant(8);
        assert_eq!(v("k4_s0"), v("k4_s1"));
        assert_eq!(v("k4_zeros"), "K=4, zeros future");
        assert_eq!(v("k4_h20"), "K=4, H=20");
        assert_eq!(v("k4_eval0"), "K=4 (eval K=0)");
        assert_eq!(v("k4_outdef"), "K=4, RefineNet out-proj default init");
        assert!(!s.arm("k4_outdef").unwrap().is_method());
        assert_eq!(v("k4_noalign"), "K=4, lambda_align 0");
        assert!(!s.arm("k4_noalign").unwrap().is_method());
        assert_eq!(v("k4_detach"), "K=4, rounds detached from the trunk");
        assert!(!s.arm("k4_detach").unwrap().is_method());
        assert_eq!(v("k4_fixed"), "K=4, fixed rollout template");
        assert!(!s.arm("k4_fixed").unwrap().is_method());
        assert!(s.arm("k4_s0").unwrap().is_method());
        let r = |n: &str| s.reference(s.arm(n).unwrap(), 8).map(|a| a.name.clone());
        assert_eq!(r("k4_s1").as_deref(), Some("k0_s1"));
        assert_eq!(r("k4_zeros").as_deref(), Some("k0_s0"));
        assert_eq!(r("k4_h20"), None, "no K = 0 arm at H = 20");
        assert_eq!(r("k0_s0"), None);
        assert_eq!(
            r("k4_rl").as_deref(),
            Some("k4_s0"),
            "CRG-PRL against its SFT start"
        );
        assert_eq!(v("k4_rl"), "K=4 + CRG-PRL");
        assert_eq!(s.trained_arm(s.arm("k4_eval0").unwrap()).name, "k4_s0");
        Ok(())
    }

    #[test]
    fn the_fused_kernels_are_checked_by_name() -> anyhow::Result<()> {
        let with = |fused: &str| {
            let mut cfg: StudyConfig = serde_json::from_value(serde_json::json!({
                "dataset": "d", "world_model": "w", "tasks": "reach-v3",
                "arms": [{"name": "a", "k": 0}]
            }))?;
            cfg.fused = Some(fused.into());
            cfg.validate()
        };
        with("0")?;
        with("1")?;
        with("attention,linear")?;
        let e = with("attention,lineer").unwrap_err().to_string();
        assert!(e.contains("unknown op `lineer`"), "{e}");
        Ok(())
    }

    #[test]
    fn bad_studies_are_refused_with_the_reason() {
        let err = |arms| study(arms).unwrap_err().to_string();
        assert!(err(serde_json::json!([])).contains("no arms"));
        assert!(err(serde_json::json!([{"name": "a/b", "k": 0}])).contains("letters"));
        assert!(
            err(serde_json::json!([{"name": "a", "k": 0}, {"name": "a", "k": 1}]))
                .contains("two arms")
        );
        assert!(format!(
            "{:#}",
            study(serde_json::json!([{"name": "a", "k": 4, "future_control": "noise"}]))
                .unwrap_err()
        )
        .contains("unknown future control"));
        assert!(
            err(serde_json::json!([{"name": "a", "k": 4, "future_control": "real"}]))
                .contains("needs recorded futures")
        );
        assert!(err(serde_json::json!([{"name": "a", "k": 4, "from": "b"}])).contains("not an arm"));
        assert!(err(serde_json::json!([
            {"name": "a", "k": 4}, {"name": "b", "k": 2, "from": "a"}
        ]))
        .contains("differ"));
        assert!(err(serde_json::json!([
            {"name": "a", "k": 4, "rl": {"scorer": "learned:r", "steps": 1}}
        ]))
        .contains("needs `from`"));
        assert!(
            err(serde_json::json!([{"name": "a", "k": 4, "refine_out_init": "ones"}]))
                .contains("use `zeros` or `default`")
        );
        assert!(
            err(serde_json::json!([{"name": "a", "k": 4, "lambda_align": -1.0}]))
                .contains("finite weight >= 0")
        );
        assert!(err(serde_json::json!([
            {"name": "a", "k": 4, "refine_out_init": "default"},
            {"name": "b", "k": 4, "from": "a"}
        ]))
        .contains("differ"));
    }
}
