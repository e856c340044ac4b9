//! Pearl's data layer: LeRobot v3.0 datasets (read and write), streaming statistics and OFT's
//! `BOUNDS_Q99` normalisation, per-frame training samples (images, proprio history, action
//! chunk, world-model teacher/future windows, tokenised instruction), seeded augmentation and a
//! multi-threaded prefetching loader. See `docs/data.md`.

pub mod augment;
pub mod dataset;
pub mod dataset_stats;
pub mod inspect;
pub mod loader;
pub mod meta;
pub mod parquet_io;
pub mod sample;
pub mod stats;
pub mod tokenize;
pub mod video;
pub mod writer;

pub use dataset::LeRobotDataset;
pub use dataset_stats::{compute_dataset_stats, QuantileMode};
pub use loader::{
    split_episodes, Batch, BatchTensors, EpisodePart, InfiniteSampler, Loader, LoaderConfig,
};
pub use meta::{EpisodeMeta, FeatureInfo, Info};
pub use sample::{sample_indices, ImageMode, Sample, SampleBuffers, SampleBuilder, SampleSpec};
pub use stats::{default_action_mask, BoundsQ99, FeatureStats, RunningStats};
pub use tokenize::PromptTokenizer;
pub use writer::{DatasetWriter, Frame, FrameValue, WriterConfig};

use anyhow::Result;

/// The summary `pearl data stats DIR --json` prints:
/// `{"episodes", "frames", "fps", "features": {name: {"dtype", "shape"}},
///   "stats": {name: {"min", "max", "mean", "std", "q01", "q99"}}}`.
pub fn summary_json(ds: &LeRobotDataset, mode: QuantileMode) -> Result<serde_json::Value> {
    let stats = compute_dataset_stats(ds, None, mode)?;
    let features: serde_json::Map<String, serde_json::Value> = ds
        .features()
        .iter()
        .map(|(k, f)| {
            (
                k.clone(),
                serde_json::json!({"dtype": f.dtype, "shape": f.shape}),
            )
        })
        .collect();
    let stats: serde_json::Map<String, serde_json::Value> = stats
        .iter()
        .map(|(k, s)| {
            (
                k.clone(),
                serde_json::json!({"min": s.min, "max": s.max, "mean": s.mean, "std": s.std,
                                   "q01": s.q01, "q99": s.q99}),
            )
        })
        .collect();
    Ok(serde_json::json!({
        "episodes": ds.num_episodes(),
        "frames": ds.num_frames(),
        "fps": ds.fps(),
        "features": features,
        "stats": stats,
    }))
}

/// OFT's `dataset_statistics.json` for a dataset (global quantiles; mask default
/// [`default_action_mask`]).
pub fn oft_statistics_json(
    ds: &LeRobotDataset,
    name: &str,
    action_key: &str,
    state_key: &str,
    mask: Option<Vec<bool>>,
) -> Result<serde_json::Value> {
    let keys = [action_key.to_string(), state_key.to_string()];
    let st = compute_dataset_stats(ds, Some(&keys), QuantileMode::Global)?;
    let a = &st[action_key];
    let mask = mask.unwrap_or_else(|| default_action_mask(a.dim()));
    if mask.len() != a.dim() {
        anyhow::bail!(
            "action mask has {} entries, `{action_key}` has {} dims",
            mask.len(),
            a.dim()
        );
    }
    Ok(stats::oft_dataset_statistics(
        name,
        a,
        &mask,
        &st[state_key],
        ds.num_frames() as u64,
        ds.num_episodes() as u64,
    ))
}

/// An action mask written `1,1,1,1,1,1,0` (or `true` / `false`, `t` / `f`).
pub fn parse_action_mask(s: &str) -> Result<Vec<bool>> {
    s.split(',')
        .map(|t| match t.trim() {
            "1" | "true" | "t" => Ok(true),
            "0" | "false" | "f" => Ok(false),
            x => anyhow::bail!("mask entry `{x}` is not 1/0/true/false"),
        })
        .collect()
}

/// Write [`oft_statistics_json`] of `ds`, named after the dataset's directory, to `path`.
pub fn write_oft_statistics(
    ds: &LeRobotDataset,
    path: &std::path::Path,
    action_key: &str,
    state_key: &str,
    mask: Option<Vec<bool>>,
) -> Result<()> {
    use anyhow::Context as _;
    let name = ds
        .root()
        .file_name()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_else(|| "dataset".into());
    let v = oft_statistics_json(ds, &name, action_key, state_key, mask)?;
    std::fs::write(path, serde_json::to_string_pretty(&v)?)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Normalisers from OFT-style global statistics: `(proprio, action)`; the action mask defaults
/// to [`default_action_mask`].
pub fn normalizers(
    ds: &LeRobotDataset,
    spec: &SampleSpec,
    action_mask: Option<Vec<bool>>,
) -> Result<(BoundsQ99, BoundsQ99)> {
    let keys = [spec.action_key.clone(), spec.state_key.clone()];
    let st = compute_dataset_stats(ds, Some(&keys), QuantileMode::Global)?;
    let a = &st[&spec.action_key];
    let mask = action_mask.unwrap_or_else(|| default_action_mask(a.dim()));
    Ok((
        BoundsQ99::from_stats(&st[&spec.state_key], None)?,
        BoundsQ99::from_stats(a, Some(mask))?,
    ))
}
