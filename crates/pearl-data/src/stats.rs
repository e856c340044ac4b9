//! Streaming per-feature statistics (one pass, bounded memory) and OFT's `BOUNDS_Q99`
//! normalisation.
//!
//! Per dimension we keep count / min / max / mean / M2 (Welford, f64, population std like
//! `np.std`) and a quantile sketch [`QuantileSketch`]:
//! * the first [`EXACT_CAPACITY`] values are kept verbatim, so small features get *exact*
//!   quantiles (numpy's default linear interpolation, `np.quantile(x, q)`);
//! * past that the values go into a histogram of [`HIST_BINS`] equal bins on a grid whose width
//!   doubles (adjacent bins merge exactly) whenever a value falls outside the window.
//!
//! Error bound: a histogram quantile lies in the bin that holds the true order statistics, so
//! `|q_est - q_true| <= w`, the final bin width, which [`QuantileSketch::error_bound`] reports.
//! The doubling rule keeps `w < 2 (max - min) / (B - 1)`: with B = 4096 that is under 0.05 % of
//! the feature's range. Memory: B counters per dimension, independent of the number of frames.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

/// Values kept verbatim before the sketch switches to its histogram.
pub const EXACT_CAPACITY: usize = 4096;
/// Histogram bins per dimension.
pub const HIST_BINS: usize = 4096;

/// Streaming quantile sketch for one scalar stream (see the module docs for the bound).
#[derive(Clone, Debug)]
pub struct QuantileSketch {
    exact: Vec<f64>,
    hist: Option<Hist>,
    n: u64,
    min: f64,
    max: f64,
}

#[derive(Clone, Debug)]
struct Hist {
    /// Bin `k` covers `[(i0 + k) w, (i0 + k + 1) w)`.
    w: f64,
    i0: i64,
    counts: Vec<u64>,
}

impl Hist {
    fn index(&self, x: f64) -> i64 {
        (x / self.w).floor() as i64
    }

    fn covers(&self, lo: f64, hi: f64) -> bool {
        self.index(lo) >= self.i0 && self.index(hi) < self.i0 + HIST_BINS as i64
    }

    /// Make the window cover `[lo, hi]`: shift it, doubling the width only as often as needed
    /// (old bin `i` goes to `floor(i / 2^k)`, an exact merge).
    fn grow_to(&mut self, lo: f64, hi: f64) {
        if self.covers(lo, hi) {
            return;
        }
        // Shift the window if the span still fits at this width, else double until it does.
        let mut factor: i64 = 1;
        let mut w = self.w;
        while (hi / w).floor() as i64 - (lo / w).floor() as i64 >= HIST_BINS as i64 {
            factor *= 2;
            w *= 2.0;
        }
        let new_i0 = (lo / w).floor() as i64;
        let mut merged = vec![0u64; HIST_BINS];
        for (k, &c) in self.counts.iter().enumerate() {
            if c > 0 {
                let j = (self.i0 + k as i64).div_euclid(factor) - new_i0;
                merged[j.clamp(0, HIST_BINS as i64 - 1) as usize] += c;
            }
        }
        self.w = w;
        self.i0 = new_i0;
        self.counts = merged;
    }

    fn add(&mut self, x: f64) {
        let k = (self.index(x) - self.i0).clamp(0, HIST_BINS as i64 - 1) as usize;
        self.counts[k] += 1;
    }

    /// Value of the order statistic of rank `r` (0-based), bin-interpolated.
    fn order_stat(&self, r: u64) -> f64 {
        let mut cum = 0u64;
        for (k, &c) in self.counts.iter().enumerate() {
            if c > 0 && cum + c > r {
                let frac = ((r - cum) as f64 + 0.5) / c as f64;
                return (self.i0 as f64 + k as f64 + frac) * self.w;
            }
            cum += c;
        }
        (self.i0 as f64 + HIST_BINS as f64) * self.w
    }
}

impl Default for QuantileSketch {
    fn default() -> Self {
        Self::new()
    }
}

impl QuantileSketch {
    pub fn new() -> Self {
        Self {
            exact: Vec::new(),
            hist: None,
            n: 0,
            min: f64::INFINITY,
            max: f64::NEG_INFINITY,
        }
    }

    pub fn count(&self) -> u64 {
        self.n
    }

    pub fn push(&mut self, x: f64) {
        if !x.is_finite() {
            return;
        }
        self.n += 1;
        self.min = self.min.min(x);
        self.max = self.max.max(x);
        match &mut self.hist {
            Some(h) => {
                h.grow_to(self.min, self.max);
                h.add(x);
            }
            None => {
                self.exact.push(x);
                if self.exact.len() >= EXACT_CAPACITY {
                    self.switch_to_histogram();
                }
            }
        }
    }

    fn switch_to_histogram(&mut self) {
        let span = (self.max - self.min).max(self.min.abs().max(1.0) * 1e-9);
        let w = span / (HIST_BINS as f64 - 2.0);
        let mut h = Hist {
            w,
            i0: (self.min / w).floor() as i64,
            counts: vec![0; HIST_BINS],
        };
        h.grow_to(self.min, self.max);
        for &x in &self.exact {
            h.add(x);
        }
        self.exact = Vec::new();
        self.hist = Some(h);
    }

    /// Upper bound on `|estimate - exact sample quantile|` (0 while the values are kept exactly).
    pub fn error_bound(&self) -> f64 {
        self.hist.as_ref().map_or(0.0, |h| h.w)
    }

    /// Quantile `q` in [0, 1] with numpy's default (linear) interpolation; NaN when empty.
    pub fn quantile(&self, q: f64) -> f64 {
        if self.n == 0 {
            return f64::NAN;
        }
        let q = q.clamp(0.0, 1.0);
        let r = q * (self.n - 1) as f64;
        let (lo, hi) = (r.floor() as u64, r.ceil() as u64);
        let frac = r - lo as f64;
        let v = match &self.hist {
            None => {
                let mut s = self.exact.clone();
                s.sort_by(|a, b| a.total_cmp(b));
                s[lo as usize] + frac * (s[hi as usize] - s[lo as usize])
            }
            Some(h) => {
                let a = h.order_stat(lo);
                let b = h.order_stat(hi);
                a + frac * (b - a)
            }
        };
        v.clamp(self.min, self.max)
    }
}

/// Quantiles written to `stats.json` (lerobot writes q01, q10, q50, q90, q99).
pub const QUANTILES: [(f64, &str); 5] = [
    (0.01, "q01"),
    (0.10, "q10"),
    (0.50, "q50"),
    (0.90, "q90"),
    (0.99, "q99"),
];

/// Running statistics of a vector feature (one [`QuantileSketch`] per dimension).
#[derive(Clone, Debug)]
pub struct RunningStats {
    dim: usize,
    n: u64,
    min: Vec<f64>,
    max: Vec<f64>,
    mean: Vec<f64>,
    m2: Vec<f64>,
    sketches: Vec<QuantileSketch>,
}

impl RunningStats {
    pub fn new(dim: usize) -> Self {
        Self {
            dim,
            n: 0,
            min: vec![f64::INFINITY; dim],
            max: vec![f64::NEG_INFINITY; dim],
            mean: vec![0.0; dim],
            m2: vec![0.0; dim],
            sketches: vec![QuantileSketch::new(); dim],
        }
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn count(&self) -> u64 {
        self.n
    }

    /// Add one observation of `dim` values.
    pub fn push(&mut self, x: &[f32]) -> Result<()> {
        if x.len() != self.dim {
            bail!("stats: expected {} values, got {}", self.dim, x.len());
        }
        self.n += 1;
        let n = self.n as f64;
        for (d, &v) in x.iter().enumerate() {
            let v = v as f64;
            self.min[d] = self.min[d].min(v);
            self.max[d] = self.max[d].max(v);
            let delta = v - self.mean[d];
            self.mean[d] += delta / n;
            self.m2[d] += delta * (v - self.mean[d]);
            self.sketches[d].push(v);
        }
        Ok(())
    }

    /// Add `x` laid out as `[rows, dim]`.
    pub fn push_rows(&mut self, x: &[f32]) -> Result<()> {
        if self.dim == 0 || !x.len().is_multiple_of(self.dim) {
            bail!(
                "stats: {} values is not a multiple of {}",
                x.len(),
                self.dim
            );
        }
        for row in x.chunks_exact(self.dim) {
            self.push(row)?;
        }
        Ok(())
    }

    /// Per-channel image statistics: `hwc` is an interleaved image with `dim` channels, values
    /// already on the 0-1 scale. Every pixel is one observation (as lerobot's per-channel stats).
    pub fn push_pixels(&mut self, hwc: &[f32]) -> Result<()> {
        self.push_rows(hwc)
    }

    /// Largest quantile error bound over the dimensions.
    pub fn quantile_error_bound(&self) -> f64 {
        self.sketches
            .iter()
            .map(|s| s.error_bound())
            .fold(0.0, f64::max)
    }

    pub fn finish(&self) -> FeatureStats {
        let q = |p: f64| self.sketches.iter().map(|s| s.quantile(p)).collect();
        let std = self
            .m2
            .iter()
            .map(|m| {
                if self.n > 0 {
                    (m / self.n as f64).sqrt()
                } else {
                    f64::NAN
                }
            })
            .collect();
        FeatureStats {
            min: self.min.clone(),
            max: self.max.clone(),
            mean: self.mean.clone(),
            std,
            count: self.n,
            q01: q(0.01),
            q10: q(0.10),
            q50: q(0.50),
            q90: q(0.90),
            q99: q(0.99),
        }
    }
}

/// Final statistics of one feature (each vector has the feature's flattened dimension, or the
/// channel count for images).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FeatureStats {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub count: u64,
    pub q01: Vec<f64>,
    pub q10: Vec<f64>,
    pub q50: Vec<f64>,
    pub q90: Vec<f64>,
    pub q99: Vec<f64>,
}

impl FeatureStats {
    pub fn dim(&self) -> usize {
        self.min.len()
    }

    pub fn get(&self, name: &str) -> Option<&[f64]> {
        Some(match name {
            "min" => &self.min,
            "max" => &self.max,
            "mean" => &self.mean,
            "std" => &self.std,
            "q01" => &self.q01,
            "q10" => &self.q10,
            "q50" => &self.q50,
            "q90" => &self.q90,
            "q99" => &self.q99,
            _ => return None,
        })
    }

    fn set(&mut self, key: &str, v: Vec<f64>) {
        match key {
            "q01" => self.q01 = v,
            "q10" => self.q10 = v,
            "q50" => self.q50 = v,
            "q90" => self.q90 = v,
            "q99" => self.q99 = v,
            _ => {}
        }
    }

    fn push_q(&mut self, key: &str, v: f64) {
        match key {
            "q01" => self.q01.push(v),
            "q10" => self.q10.push(v),
            "q50" => self.q50.push(v),
            "q90" => self.q90.push(v),
            "q99" => self.q99.push(v),
            _ => {}
        }
    }

    /// lerobot's aggregation of per-episode statistics (`aggregate_stats`): min of mins, max of
    /// maxes, count-weighted mean, pooled variance, and *count-weighted averages of the
    /// per-episode quantiles* (so these are not quantiles of the pooled data).
    pub fn aggregate(parts: &[FeatureStats]) -> Result<FeatureStats> {
        let Some(first) = parts.first() else {
            bail!("stats: nothing to aggregate");
        };
        let d = first.dim();
        if parts.iter().any(|p| p.dim() != d) {
            bail!("stats: per-episode statistics have different dimensions");
        }
        let total: u64 = parts.iter().map(|p| p.count).sum();
        let tn = total.max(1) as f64;
        let mut out = FeatureStats {
            min: vec![f64::INFINITY; d],
            max: vec![f64::NEG_INFINITY; d],
            mean: vec![0.0; d],
            std: vec![0.0; d],
            count: total,
            q01: vec![0.0; d],
            q10: vec![0.0; d],
            q50: vec![0.0; d],
            q90: vec![0.0; d],
            q99: vec![0.0; d],
        };
        for p in parts {
            let wt = p.count as f64 / tn;
            for i in 0..d {
                out.min[i] = out.min[i].min(p.min[i]);
                out.max[i] = out.max[i].max(p.max[i]);
                out.mean[i] += wt * p.mean[i];
                out.q01[i] += wt * p.q01[i];
                out.q10[i] += wt * p.q10[i];
                out.q50[i] += wt * p.q50[i];
                out.q90[i] += wt * p.q90[i];
                out.q99[i] += wt * p.q99[i];
            }
        }
        for p in parts {
            let wt = p.count as f64 / tn;
            for i in 0..d {
                let dm = p.mean[i] - out.mean[i];
                out.std[i] += wt * (p.std[i] * p.std[i] + dm * dm);
            }
        }
        for s in &mut out.std {
            *s = s.sqrt();
        }
        Ok(out)
    }

    /// The LeRobot `stats.json` entry for this feature. `shape` is the shape each statistic
    /// takes there (`[C, 1, 1]` for images, the feature shape otherwise).
    pub fn to_lerobot_json(&self, shape: &[usize]) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        for key in ["min", "max", "mean", "std"] {
            m.insert(key.into(), nest(self.get(key).unwrap_or(&[]), shape));
        }
        m.insert("count".into(), serde_json::json!([self.count]));
        for (_, key) in QUANTILES {
            m.insert(key.into(), nest(self.get(key).unwrap_or(&[]), shape));
        }
        serde_json::Value::Object(m)
    }

    /// Parse a LeRobot `stats.json` entry (nested lists are flattened).
    pub fn from_lerobot_json(v: &serde_json::Value) -> Result<FeatureStats> {
        let get = |k: &str| -> Vec<f64> {
            let mut out = Vec::new();
            if let Some(x) = v.get(k) {
                flatten_json(x, &mut out);
            }
            out
        };
        let count = get("count").first().copied().unwrap_or(0.0) as u64;
        let min = get("min");
        let fill = |x: Vec<f64>| {
            if x.is_empty() {
                vec![f64::NAN; min.len()]
            } else {
                x
            }
        };
        Ok(FeatureStats {
            max: fill(get("max")),
            mean: fill(get("mean")),
            std: fill(get("std")),
            count,
            q01: fill(get("q01")),
            q10: fill(get("q10")),
            q50: fill(get("q50")),
            q90: fill(get("q90")),
            q99: fill(get("q99")),
            min,
        })
    }
}

fn flatten_json(v: &serde_json::Value, out: &mut Vec<f64>) {
    match v {
        serde_json::Value::Array(xs) => xs.iter().for_each(|x| flatten_json(x, out)),
        serde_json::Value::Number(n) => out.push(n.as_f64().unwrap_or(f64::NAN)),
        _ => {}
    }
}

/// Reshape a flat vector into nested JSON lists of `shape` (flat if the sizes disagree).
fn nest(x: &[f64], shape: &[usize]) -> serde_json::Value {
    fn rec(x: &[f64], shape: &[usize]) -> serde_json::Value {
        if shape.len() <= 1 {
            return serde_json::json!(x);
        }
        let step = x.len() / shape[0].max(1);
        serde_json::Value::Array(x.chunks(step.max(1)).map(|c| rec(c, &shape[1..])).collect())
    }
    if shape.iter().product::<usize>() != x.len() {
        return serde_json::json!(x);
    }
    rec(x, shape)
}

/// Bins of lerobot's per-episode quantile histogram (`RunningQuantileStats`).
pub const LEROBOT_QUANTILE_BINS: usize = 5000;

/// One episode's statistics computed the way lerobot computes them (`compute_episode_stats` ->
/// `get_feature_stats` -> one `RunningQuantileStats.update` on the whole episode):
/// f32 accumulation of the mean and the mean of squares, `std = sqrt(max(0, E[x^2] - mean^2))`,
/// quantiles from a 5000-bin histogram over `[min - 1e-10, max + 1e-10]` with target count
/// `q * n` and linear interpolation inside the bin. With fewer than 2 rows the quantiles are the
/// mean (`_compute_basic_stats`). `rows` is `[n, dim]`; `count` is what lerobot records as the
/// sample count (frames; for images also frames although every pixel is a row).
pub fn lerobot_episode_stats(rows: &[f32], dim: usize, count: u64) -> Result<FeatureStats> {
    if dim == 0 || !rows.len().is_multiple_of(dim) || rows.is_empty() {
        bail!(
            "stats: {} values is not a non-empty multiple of {dim}",
            rows.len()
        );
    }
    let n = rows.len() / dim;
    let mut min = vec![f32::INFINITY; dim];
    let mut max = vec![f32::NEG_INFINITY; dim];
    let mut sum = vec![0f32; dim];
    let mut sum2 = vec![0f32; dim];
    for r in rows.chunks_exact(dim) {
        for d in 0..dim {
            let v = r[d];
            min[d] = min[d].min(v);
            max[d] = max[d].max(v);
            sum[d] += v;
            sum2[d] += v * v;
        }
    }
    let mean: Vec<f32> = sum.iter().map(|s| s / n as f32).collect();
    let mut out = FeatureStats {
        min: min.iter().map(|&v| v as f64).collect(),
        max: max.iter().map(|&v| v as f64).collect(),
        mean: mean.iter().map(|&v| v as f64).collect(),
        std: Vec::with_capacity(dim),
        count,
        q01: Vec::new(),
        q10: Vec::new(),
        q50: Vec::new(),
        q90: Vec::new(),
        q99: Vec::new(),
    };
    if n < 2 {
        // np.std of one row is 0; quantiles are set to the mean.
        out.std = vec![0.0; dim];
        for (_, key) in QUANTILES {
            out.set(key, out.mean.clone());
        }
        return Ok(out);
    }
    for d in 0..dim {
        let mos = sum2[d] / n as f32;
        out.std
            .push(((mos - mean[d] * mean[d]).max(0.0)).sqrt() as f64);
    }
    let nb = LEROBOT_QUANTILE_BINS;
    for d in 0..dim {
        let a = min[d] as f64 - 1e-10;
        let b = max[d] as f64 + 1e-10;
        let step = (b - a) / nb as f64;
        let edge = |i: usize| if i == nb { b } else { a + i as f64 * step };
        let mut hist = vec![0u64; nb];
        for r in rows.chunks_exact(dim) {
            let x = r[d] as f64;
            let mut k = (((x - a) * nb as f64 / (b - a)).floor() as i64).clamp(0, nb as i64 - 1);
            if x < edge(k as usize) {
                k -= 1;
            } else if k < nb as i64 - 1 && x >= edge(k as usize + 1) {
                k += 1;
            }
            hist[k.clamp(0, nb as i64 - 1) as usize] += 1;
        }
        let mut cum = Vec::with_capacity(nb);
        let mut c = 0u64;
        for h in &hist {
            c += h;
            cum.push(c);
        }
        for (q, key) in QUANTILES {
            let target = q * n as f64;
            // np.searchsorted(cumsum, target), side='left'.
            let idx = cum.partition_point(|&v| (v as f64) < target);
            let v = if idx == 0 {
                edge(0)
            } else if idx >= nb {
                edge(nb)
            } else {
                let before = cum[idx - 1];
                let inbin = cum[idx] - before;
                if inbin == 0 {
                    edge(idx)
                } else {
                    let frac = (target - before as f64) / inbin as f64;
                    edge(idx) + frac * (edge(idx + 1) - edge(idx))
                }
            };
            out.push_q(key, v);
        }
    }
    Ok(out)
}

/// lerobot's frame subsampling for image statistics (`sample_indices`): all frames below 100,
/// else `n^0.75` frames (at most 10000) evenly spaced, rounded half to even like `np.round`.
pub fn lerobot_sample_indices(n: usize) -> Vec<usize> {
    if n == 0 {
        return Vec::new();
    }
    let min_samples = if n < 100 { n } else { 100 };
    let num = min_samples.max(((n as f64).powf(0.75) as usize).min(10_000));
    if num == 1 {
        return vec![0];
    }
    (0..num)
        .map(|i| {
            let x = i as f64 * (n - 1) as f64 / (num - 1) as f64;
            x.round_ties_even() as usize
        })
        .collect()
}

/// lerobot's image downsampling for statistics (`auto_downsample_height_width`): a stride of
/// `int(max_side / 150)` when the larger side is at least 300 pixels, else 1.
pub fn lerobot_image_stride(height: usize, width: usize) -> usize {
    if height.max(width) < 300 {
        1
    } else if width > height {
        (width / 150).max(1)
    } else {
        (height / 150).max(1)
    }
}

/// Per-dimension `BOUNDS_Q99` normaliser, exactly as OpenVLA-OFT: masked dimensions map
/// `clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)`; unmasked dimensions pass through.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BoundsQ99 {
    pub q01: Vec<f32>,
    pub q99: Vec<f32>,
    pub mask: Vec<bool>,
}

impl BoundsQ99 {
    pub fn new(q01: Vec<f32>, q99: Vec<f32>, mask: Vec<bool>) -> Result<Self> {
        if q01.len() != q99.len() || q01.len() != mask.len() {
            bail!(
                "BOUNDS_Q99: q01 ({}), q99 ({}) and mask ({}) lengths differ",
                q01.len(),
                q99.len(),
                mask.len()
            );
        }
        Ok(Self { q01, q99, mask })
    }

    pub fn from_stats(stats: &FeatureStats, mask: Option<Vec<bool>>) -> Result<Self> {
        let q01: Vec<f32> = stats.q01.iter().map(|&v| v as f32).collect();
        let q99: Vec<f32> = stats.q99.iter().map(|&v| v as f32).collect();
        let mask = mask.unwrap_or_else(|| vec![true; q01.len()]);
        Self::new(q01, q99, mask)
    }

    pub fn dim(&self) -> usize {
        self.q01.len()
    }

    /// Normalise rows of `dim` values in place (training direction, clipped).
    pub fn normalize(&self, x: &mut [f32]) -> Result<()> {
        self.map_masked(x, |v, lo, hi| {
            (2.0 * (v - lo) / (hi - lo + 1e-8) - 1.0).clamp(-1.0, 1.0)
        })
    }

    /// Inverse (inference direction, OFT: `0.5 (a + 1) (q99 - q01 + 1e-8) + q01`, no clipping).
    pub fn unnormalize(&self, x: &mut [f32]) -> Result<()> {
        self.map_masked(x, |v, lo, hi| 0.5 * (v + 1.0) * (hi - lo + 1e-8) + lo)
    }

    /// `f(value, q01, q99)` over the masked dimensions of rows of `dim` values, in place.
    fn map_masked(&self, x: &mut [f32], f: impl Fn(f32, f32, f32) -> f32) -> Result<()> {
        let d = self.dim();
        if d == 0 || !x.len().is_multiple_of(d) {
            bail!(
                "BOUNDS_Q99: {} values is not a multiple of dim {d}",
                x.len()
            );
        }
        for row in x.chunks_exact_mut(d) {
            for (i, v) in row.iter_mut().enumerate() {
                if self.mask[i] {
                    *v = f(*v, self.q01[i], self.q99[i]);
                }
            }
        }
        Ok(())
    }
}

/// OFT's default action mask: `6 x true + false` for 7-D end-effector actions (gripper kept
/// raw), all true otherwise.
pub fn default_action_mask(dim: usize) -> Vec<bool> {
    if dim == 7 {
        let mut m = vec![true; 7];
        m[6] = false;
        m
    } else {
        vec![true; dim]
    }
}

/// Read OFT's `dataset_statistics.json` (its first dataset entry) back into the
/// `(proprio, action)` normalisers, action mask included (the inverse of
/// [`oft_dataset_statistics`]). Errors name the file and the missing field.
pub fn normalizers_from_oft_file(path: &std::path::Path) -> Result<(BoundsQ99, BoundsQ99)> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{} is not JSON: {e}", path.display()))?;
    let entry = v
        .as_object()
        .and_then(|m| m.values().next())
        .ok_or_else(|| anyhow::anyhow!("{}: no dataset entry", path.display()))?;
    let floats = |x: &serde_json::Value, k: &str| -> Result<Vec<f32>> {
        x[k].as_array()
            .ok_or_else(|| anyhow::anyhow!("{}: missing `{k}`", path.display()))?
            .iter()
            .map(|e| {
                e.as_f64()
                    .map(|f| f as f32)
                    .ok_or_else(|| anyhow::anyhow!("{}: `{k}` is not numeric", path.display()))
            })
            .collect()
    };
    let (a, p) = (&entry["action"], &entry["proprio"]);
    let (aq01, aq99) = (floats(a, "q01")?, floats(a, "q99")?);
    let mask = match a["mask"].as_array() {
        Some(m) => m.iter().map(|b| b.as_bool().unwrap_or(true)).collect(),
        None => vec![true; aq01.len()],
    };
    let (pq01, pq99) = (floats(p, "q01")?, floats(p, "q99")?);
    let pd = pq01.len();
    Ok((
        BoundsQ99::new(pq01, pq99, vec![true; pd])?,
        BoundsQ99::new(aq01, aq99, mask)?,
    ))
}

/// OFT's `dataset_statistics.json`:
/// `{name: {action: {mean,std,max,min,q01,q99,mask}, proprio: {...}, num_transitions,
/// num_trajectories}}`.
pub fn oft_dataset_statistics(
    name: &str,
    action: &FeatureStats,
    action_mask: &[bool],
    proprio: &FeatureStats,
    num_transitions: u64,
    num_trajectories: u64,
) -> serde_json::Value {
    let block = |s: &FeatureStats| {
        serde_json::json!({
            "mean": s.mean, "std": s.std, "max": s.max, "min": s.min, "q01": s.q01, "q99": s.q99,
        })
    };
    let mut a = block(action);
    a["mask"] = serde_json::json!(action_mask);
    serde_json::json!({
        name: {
            "action": a,
            "proprio": block(proprio),
            "num_transitions": num_transitions,
            "num_trajectories": num_trajectories,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use pearl_nn::rng::Rng;

    fn np_quantile(xs: &[f64], q: f64) -> f64 {
        let mut s = xs.to_vec();
        s.sort_by(|a, b| a.total_cmp(b));
        let r = q * (s.len() - 1) as f64;
        let (lo, hi) = (r.floor() as usize, r.ceil() as usize);
        s[lo] + (r - lo as f64) * (s[hi] - s[lo])
    }

    #[test]
    fn small_streams_are_exact() {
        let xs: Vec<f64> = (0..101).map(|i| (i as f64) * 0.5 - 3.0).collect();
        let mut sk = QuantileSketch::new();
        xs.iter().for_each(|&x| sk.push(x));
        for q in [0.0, 0.01, 0.37, 0.5, 0.99, 1.0] {
            assert!((sk.quantile(q) - np_quantile(&xs, q)).abs() < 1e-12);
        }
        assert_eq!(sk.error_bound(), 0.0);
    }

    #[test]
    fn histogram_quantiles_within_reported_bound() {
        let mut rng = Rng::new(3);
        // Growing range on both sides forces several doublings.
        let xs: Vec<f64> = (0..60_000)
            .map(|i| rng.normal_vec(1)[0] as f64 * (1.0 + i as f64 / 6000.0) + 0.3)
            .collect();
        let mut sk = QuantileSketch::new();
        xs.iter().for_each(|&x| sk.push(x));
        let (mn, mx) = xs
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), &x| (a.min(x), b.max(x)));
        let bound = sk.error_bound();
        assert!(bound > 0.0 && bound < 2.0 * (mx - mn) / (HIST_BINS as f64 - 1.0));
        for q in [0.01, 0.1, 0.5, 0.9, 0.99] {
            let err = (sk.quantile(q) - np_quantile(&xs, q)).abs();
            assert!(err <= bound, "q={q} err={err} bound={bound}");
        }
    }

    #[test]
    fn running_stats_match_direct_computation() {
        let mut rng = Rng::new(5);
        let data = rng.uniform_vec(3 * 500, -2.0, 5.0);
        let mut st = RunningStats::new(3);
        st.push_rows(&data).unwrap();
        let f = st.finish();
        for d in 0..3 {
            let col: Vec<f64> = data.iter().skip(d).step_by(3).map(|&v| v as f64).collect();
            let mean = col.iter().sum::<f64>() / col.len() as f64;
            let var = col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / col.len() as f64;
            assert!((f.mean[d] - mean).abs() < 1e-9);
            assert!((f.std[d] - var.sqrt()).abs() < 1e-9);
            assert!((f.q99[d] - np_quantile(&col, 0.99)).abs() < 1e-9);
        }
        assert!(st.push(&[1.0]).is_err());
    }

    #[test]
    fn aggregate_pools_mean_and_std() {
        let mut rng = Rng::new(9);
        let a = rng.uniform_vec(40, 0.0, 1.0);
        let b = rng.uniform_vec(60, 3.0, 4.0);
        let stats = |x: &[f32]| {
            let mut s = RunningStats::new(1);
            s.push_rows(x).unwrap();
            s.finish()
        };
        let all: Vec<f32> = a.iter().chain(b.iter()).copied().collect();
        let agg = FeatureStats::aggregate(&[stats(&a), stats(&b)]).unwrap();
        let full = stats(&all);
        assert!((agg.mean[0] - full.mean[0]).abs() < 1e-9);
        assert!((agg.std[0] - full.std[0]).abs() < 1e-9);
        assert_eq!(agg.count, 100);
    }

    #[test]
    fn bounds_q99_round_trip_with_mask() {
        let q01 = vec![-1.0, 0.0, 2.0, -0.5, -0.5, -0.5, 0.0];
        let q99 = vec![1.0, 4.0, 3.0, 0.5, 0.5, 0.5, 1.0];
        let n = BoundsQ99::new(q01, q99, default_action_mask(7)).unwrap();
        let orig = vec![0.5f32, 1.0, 2.5, 0.0, 0.25, -0.25, 0.7];
        let mut x = orig.clone();
        n.normalize(&mut x).unwrap();
        assert!((x[0] - 0.5).abs() < 1e-6);
        assert!((x[1] + 0.5).abs() < 1e-6);
        assert!((x[2] - 0.0).abs() < 1e-6);
        assert_eq!(x[6], 0.7, "gripper (mask false) passes through");
        n.unnormalize(&mut x).unwrap();
        for (a, b) in x.iter().zip(&orig) {
            assert!((a - b).abs() < 1e-5);
        }
        // Outside [q01, q99] the training direction clips.
        let mut y = vec![10.0f32, -10.0, 2.5, 0.0, 0.0, 0.0, 5.0];
        n.normalize(&mut y).unwrap();
        assert_eq!(y[0], 1.0);
        assert_eq!(y[1], -1.0);
        assert_eq!(y[6], 5.0);
        assert!(n.normalize(&mut [1.0; 5]).is_err());
        assert_eq!(default_action_mask(4), vec![true; 4]);
    }

    #[test]
    fn oft_json_has_mask() {
        let mut s = RunningStats::new(7);
        s.push(&[0.0; 7]).unwrap();
        let f = s.finish();
        let j = oft_dataset_statistics("libero", &f, &default_action_mask(7), &f, 1, 1);
        assert_eq!(j["libero"]["action"]["mask"][6], false);
        assert_eq!(j["libero"]["num_transitions"], 1);
        let back = FeatureStats::from_lerobot_json(&f.to_lerobot_json(&[7])).unwrap();
        assert_eq!(back, f);
    }
}
