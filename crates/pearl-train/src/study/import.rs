//! Continuing a study from its committed report: `pearl study --import study.json` takes the
//! results of arms finished elsewhere (another machine, a deleted `runs/`) so only the arms the
//! report lacks are run. An arm is imported only when the report's study shares this one's data,
//! world model, recipe and evaluation and its arm is specified identically; its episodes then
//! pair with the new arms' exactly as if it had run here (same tasks, same sim seed).

use std::path::Path;

use anyhow::Context;
use serde::Deserialize;

use super::config::StudyConfig;
use super::report::ArmResult;
use super::run::{arm_paths, evaluated};

/// The part of a `study.json` report an import reads.
#[derive(Deserialize)]
struct Report {
    config: StudyConfig,
    arms: Vec<ArmResult>,
}

/// What [`import`] did.
#[derive(Debug, Default)]
pub struct Imported {
    /// Arms whose results were taken from the report.
    pub arms: Vec<String>,
    /// Arms the report holds but that are not taken: `(name, why)`.
    pub skipped: Vec<(String, String)>,
}

/// The shared settings two studies must agree on for their episodes to pair.
fn shared_mismatch(a: &StudyConfig, b: &StudyConfig) -> Option<&'static str> {
    [
        ("dataset", a.dataset == b.dataset),
        ("world_model", a.world_model == b.world_model),
        ("preset", a.preset == b.preset),
        ("recipe", a.recipe == b.recipe),
        ("tasks", a.tasks == b.tasks),
        ("episodes", a.episodes == b.episodes),
        ("sim_seed", a.sim_seed == b.sim_seed),
    ]
    .into_iter()
    .find(|&(_, same)| !same)
    .map(|(field, _)| field)
}

/// Write `OUT/arms/<name>/imported.json` for every arm of `study` that `report` finished and
/// `out` has not evaluated itself. Errors when the two studies do not share their settings.
pub fn import(out: &Path, study: &StudyConfig, report: &Path) -> anyhow::Result<Imported> {
    let text = std::fs::read_to_string(report)
        .with_context(|| format!("reading study report {}", report.display()))?;
    let r: Report = serde_json::from_str(&text)
        .with_context(|| format!("parsing study report {}", report.display()))?;
    if let Some(field) = shared_mismatch(study, &r.config) {
        anyhow::bail!(
            "cannot import {}: its `{field}` differs from this study's, so its episodes would not pair",
            report.display()
        );
    }
    let mut done = Imported::default();
    for result in r.arms {
        let name = result.name.clone();
        let (Some(arm), Some(theirs)) = (study.arm(&name), r.config.arm(&name)) else {
            done.skipped.push((name, "not an arm of this study".into()));
            continue;
        };
        if arm != theirs {
            done.skipped
                .push((name, "specified differently in this study".into()));
            continue;
        }
        let paths = arm_paths(out, study, arm);
        if evaluated(study, &paths) {
            done.skipped.push((name, "already evaluated here".into()));
            continue;
        }
        std::fs::create_dir_all(&paths.dir)?;
        let result = ArmResult {
            imported: true,
            paired: None,
            ..result
        };
        pearl_nn::io::write_json_atomic(&paths.imported, &result)?;
        done.arms.push(name);
    }
    Ok(done)
}

/// The imported result of an arm, if `out` holds one.
pub fn imported_result(path: &Path) -> Option<ArmResult> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}
