//! Statistics of a whole dataset in one pass over its frames, episode by episode.
//!
//! Two quantile conventions, both computed in the same pass:
//! * [`QuantileMode::LerobotEpisodes`] (what `stats.json` holds): per-episode statistics exactly
//!   as lerobot computes them, aggregated as lerobot does (count-weighted mean of the per-episode
//!   quantiles). Memory: one episode of one feature at a time.
//! * [`QuantileMode::Global`] (what OFT's `dataset_statistics.json` holds): quantiles of the
//!   pooled frames from [`crate::stats::RunningStats`]'s bounded sketch (error bound in
//!   `crate::stats`).
//!
//! min / max / mean / std are the same in both (up to f32 rounding in lerobot's per-episode
//! accumulation).

use crate::dataset::LeRobotDataset;
use crate::stats::{
    lerobot_episode_stats, lerobot_image_stride, lerobot_sample_indices, FeatureStats, RunningStats,
};
use anyhow::{Context, Result};
use std::collections::BTreeMap;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum QuantileMode {
    #[default]
    LerobotEpisodes,
    Global,
}

impl std::str::FromStr for QuantileMode {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "lerobot" | "episodes" => Ok(Self::LerobotEpisodes),
            "global" => Ok(Self::Global),
            _ => anyhow::bail!("unknown quantile mode `{s}` (lerobot | global)"),
        }
    }
}

/// Statistics of the listed features (all numeric and visual features when `keys` is None).
pub fn compute_dataset_stats(
    ds: &LeRobotDataset,
    keys: Option<&[String]>,
    mode: QuantileMode,
) -> Result<BTreeMap<String, FeatureStats>> {
    let keys: Vec<String> = match keys {
        Some(k) => k.to_vec(),
        None => ds
            .features()
            .iter()
            .filter(|(_, f)| f.is_numeric() || f.is_visual())
            .map(|(k, _)| k.clone())
            .collect(),
    };
    let mut out = BTreeMap::new();
    for key in keys {
        let feat = ds.feature(&key)?;
        let stats = if feat.is_visual() {
            image_stats(ds, &key, mode)
        } else {
            numeric_stats(ds, &key, mode)
        }
        .with_context(|| format!("statistics of `{key}`"))?;
        out.insert(key, stats);
    }
    Ok(out)
}

fn numeric_stats(ds: &LeRobotDataset, key: &str, mode: QuantileMode) -> Result<FeatureStats> {
    let (dim, all) = ds.numeric(key)?;
    match mode {
        QuantileMode::Global => {
            let mut rs = RunningStats::new(dim);
            rs.push_rows(all)?;
            Ok(rs.finish())
        }
        QuantileMode::LerobotEpisodes => {
            let mut parts = Vec::new();
            for e in ds.episodes() {
                if e.length == 0 {
                    continue;
                }
                let rows = &all[e.from * dim..e.to * dim];
                parts.push(lerobot_episode_stats(rows, dim, e.length as u64)?);
            }
            FeatureStats::aggregate(&parts)
        }
    }
}

/// Per-channel image statistics on the 0-1 scale. lerobot mode samples frames and strides
/// pixels as lerobot does; global mode uses every pixel of every frame. `count` is in frames.
fn image_stats(ds: &LeRobotDataset, key: &str, mode: QuantileMode) -> Result<FeatureStats> {
    let feat = ds.feature(key)?;
    let (h, w, c) = feat.hwc()?;
    let c = c.min(3);
    let mut global = RunningStats::new(c);
    let mut parts = Vec::new();
    for (pos, e) in ds.episodes().iter().enumerate() {
        if e.length == 0 {
            continue;
        }
        let picks: Vec<usize> = match mode {
            QuantileMode::LerobotEpisodes => lerobot_sample_indices(e.length),
            QuantileMode::Global => (0..e.length).collect(),
        };
        let stride = match mode {
            QuantileMode::LerobotEpisodes => lerobot_image_stride(h, w),
            QuantileMode::Global => 1,
        };
        if feat.is_video() {
            // Decode the episode once.
            ds.video_episode(key, pos)?;
        }
        let mut rows: Vec<f32> = Vec::new();
        for &t in &picks {
            let img = ds.image(key, e.from + t)?;
            let (iw, ih) = img.dimensions();
            for y in (0..ih as usize).step_by(stride) {
                for x in (0..iw as usize).step_by(stride) {
                    let p = img.get_pixel(x as u32, y as u32);
                    for ch in 0..c {
                        rows.push(p[ch] as f32);
                    }
                }
            }
        }
        match mode {
            QuantileMode::Global => {
                let scaled: Vec<f32> = rows.iter().map(|v| v / 255.0).collect();
                global.push_rows(&scaled)?;
            }
            QuantileMode::LerobotEpisodes => {
                let s = lerobot_episode_stats(&rows, c, picks.len() as u64)?;
                parts.push(scale_stats(s, 1.0 / 255.0));
            }
        }
    }
    match mode {
        QuantileMode::Global => {
            let mut s = global.finish();
            s.count = ds.num_frames() as u64;
            Ok(s)
        }
        QuantileMode::LerobotEpisodes => FeatureStats::aggregate(&parts),
    }
}

/// Multiply every statistic but the count by `k` (lerobot divides image stats by 255 in f32).
pub fn scale_stats(mut s: FeatureStats, k: f64) -> FeatureStats {
    let f = |v: &mut Vec<f64>| {
        for x in v.iter_mut() {
            *x = ((*x as f32) * (k as f32)) as f64;
        }
    };
    f(&mut s.min);
    f(&mut s.max);
    f(&mut s.mean);
    f(&mut s.std);
    f(&mut s.q01);
    f(&mut s.q10);
    f(&mut s.q50);
    f(&mut s.q90);
    f(&mut s.q99);
    s
}
