//! Training curves from `metrics.jsonl` as a PNG (plotters): one figure with a panel per family
//! of metrics that is present: loss terms (`loss*`), learning rate (`lr*`), gradient norm
//! (`grad_norm*`), validation (`val*`) and, for CRG-PRL runs, the per-round score and group std
//! (`score[k]`, `group_std[k]`), the guardrails (`kl`, `edit`, `bc`), the PPO clip fraction and
//! the normalised write-back diagnostic (`edit_rms[k]`); for SFT runs the refinement diagnostics
//! (`beta[k]`, `plan_to_anchor[k]`, `writeback_rms[k]`, `plan_sensitivity`). Loss panels use
//! `log10` when every value is positive.
//!
//! Text needs a system font (plotters' `ttf` feature, e.g. Debian's `fonts-dejavu-core`). When no
//! font can be loaded the curves are drawn without captions, tick labels or legends.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};
use plotters::prelude::*;

use crate::metrics::{read_metrics, MetricRecord, METRICS_FILE};

/// File name of the figure, written to `<run_dir>/plots/`.
pub const CURVES_FILE: &str = "training_curves.png";

/// Whether plotters can load a sans-serif system font (needed for any text).
pub fn font_available() -> bool {
    ("sans-serif", 12).into_font().box_size("0").is_ok()
}

#[derive(Debug)]
struct Panel {
    title: &'static str,
    series: BTreeMap<String, Vec<(f64, f64)>>,
    log10: bool,
}

const TITLES: [&str; 13] = [
    "loss terms",
    "learning rate",
    "gradient norm",
    "validation",
    "CRG-PRL score per round (running mean)",
    "group reward std per round",
    "guardrails (KL, edit, BC)",
    "PPO clip fraction",
    "RMS((u_k - u_k^SFT) / c_k) per round",
    "composer beta_k per round",
    "||beta_k P_plan(z_k)|| / ||q_anchor|| per round",
    "write-back RMS(w_k delta_k) per round",
    "plan sensitivity (held-out)",
];

fn family(key: &str) -> Option<usize> {
    let base = key.split('[').next().unwrap_or(key);
    if key.starts_with("val") {
        Some(3)
    } else if key.starts_with("loss") {
        Some(0)
    } else if key == "lr" || key.starts_with("lr/") {
        Some(1)
    } else if key.starts_with("grad_norm") {
        Some(2)
    } else {
        match base {
            "score" => Some(4),
            "group_std" => Some(5),
            "kl" | "edit" | "bc" => Some(6),
            "clip_frac" => Some(7),
            "edit_rms" => Some(8),
            "mse" | "dct" | "align" => Some(0),
            "beta" => Some(9),
            "plan_to_anchor" => Some(10),
            "writeback_rms" => Some(11),
            "plan_sensitivity" => Some(12),
            _ => None,
        }
    }
}

fn panels(records: &[MetricRecord]) -> Vec<Panel> {
    let mut ps: Vec<Panel> = TITLES
        .iter()
        .map(|t| Panel {
            title: t,
            series: BTreeMap::new(),
            log10: false,
        })
        .collect();
    for r in records {
        for (k, v) in r.series() {
            if let Some(f) = family(&k) {
                if v.is_finite() {
                    ps[f].series.entry(k).or_default().push((r.step as f64, v));
                }
            }
        }
    }
    let raw = std::mem::take(&mut ps[4].series);
    ps[4].series = raw
        .into_iter()
        .map(|(k, pts)| {
            (
                format!("{k} (mean of {SCORE_WINDOW})"),
                running_mean(&pts, SCORE_WINDOW),
            )
        })
        .collect();
    for (i, p) in ps.iter_mut().enumerate() {
        let all_pos = p.series.values().flatten().all(|(_, y)| *y > 0.0);
        if (i == 0 || i == 3) && all_pos && !p.series.is_empty() {
            p.log10 = true;
            for pts in p.series.values_mut() {
                for pt in pts.iter_mut() {
                    pt.1 = pt.1.log10();
                }
            }
        }
    }
    ps.into_iter().filter(|p| !p.series.is_empty()).collect()
}

fn range(vals: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in vals {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = if hi > lo {
        0.05 * (hi - lo)
    } else {
        lo.abs().max(1.0) * 0.05
    };
    (lo - pad, hi + pad)
}

/// A y tick label that stays readable for tiny ranges (learning rates, KL near 0).
fn tick_label(y: f64, span: f64) -> String {
    if y.abs() <= span.abs() * 1e-6 {
        "0".into()
    } else if y.abs() < 1e-3 {
        format!("{y:.2e}")
    } else if span < 1.0 {
        // Enough decimals to tell neighbouring ticks apart.
        let d = (-(span.max(1e-12)).log10()).ceil() as usize + 2;
        format!("{y:.*}", d.clamp(3, 8))
    } else {
        format!("{y:.1}")
    }
}

/// Trailing running mean over `window` points (CRG-PRL's per-step scores vary with the batch's
/// samples far more than between rounds; the mean shows the trend).
fn running_mean(pts: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(pts.len());
    let mut sum = 0.0;
    for (i, &(x, y)) in pts.iter().enumerate() {
        sum += y;
        if i >= window {
            sum -= pts[i - window].1;
        }
        out.push((x, sum / (i + 1).min(window) as f64));
    }
    out
}

/// Score panel: running mean over this many steps.
const SCORE_WINDOW: usize = 10;

/// Draw the panels into `path`; `text == false` draws no text at all (no font available).
fn draw(path: &Path, panels: &[Panel], text: bool) -> Result<()> {
    let e = |e: &dyn std::fmt::Display| anyhow!("plotting `{}`: {e}", path.display());
    let cols = if panels.len() > 1 { 2 } else { 1 };
    let rows = panels.len().div_ceil(cols);
    let root = BitMapBackend::new(path, (640 * cols as u32, 400 * rows as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let areas = root.split_evenly((rows, cols));
    for (area, p) in areas.iter().zip(panels) {
        let (x0, x1) = range(p.series.values().flatten().map(|(x, _)| *x));
        let (y0, y1) = range(p.series.values().flatten().map(|(_, y)| *y));
        let mut b = ChartBuilder::on(area);
        b.margin(12);
        if text {
            let title = if p.log10 {
                format!("{} (log10)", p.title)
            } else {
                p.title.to_string()
            };
            b.caption(title, ("sans-serif", 20))
                .x_label_area_size(32)
                .y_label_area_size(64);
        }
        let mut chart = b.build_cartesian_2d(x0..x1, y0..y1).map_err(|x| e(&x))?;
        let yfmt = |y: &f64| tick_label(*y, y1 - y0);
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc("step")
                .x_labels(6)
                .y_labels(6)
                .x_label_formatter(&|x| format!("{x:.0}"))
                .y_label_formatter(&yfmt);
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(|x| e(&x))?;
        for (i, (name, pts)) in p.series.iter().enumerate() {
            let color = Palette99::pick(i).to_rgba();
            let s = chart
                .draw_series(LineSeries::new(pts.iter().copied(), color.stroke_width(2)))
                .map_err(|x| e(&x))?;
            if text {
                s.label(name.as_str()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
            }
        }
        if text {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(|x| e(&x))?;
        }
    }
    root.present().map_err(|x| e(&x))?;
    Ok(())
}

/// Plot `<run_dir>/metrics.jsonl` to `<run_dir>/plots/training_curves.png`; returns the files
/// written (empty when the log has no plottable metric).
pub fn plot_run(run_dir: &Path) -> Result<Vec<PathBuf>> {
    let records = read_metrics(&run_dir.join(METRICS_FILE))?;
    let ps = panels(&records);
    if ps.is_empty() {
        return Ok(vec![]);
    }
    let dir = run_dir.join("plots");
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create `{}`", dir.display()))?;
    let out = dir.join(CURVES_FILE);
    let text = font_available();
    if !text {
        eprintln!(
            "pearl plot: no system font found (install fonts-dejavu-core); drawing without text"
        );
    }
    match draw(&out, &ps, text) {
        Ok(()) => {}
        // A font that is found but fails to render: fall back to a figure without text.
        Err(_) if text => draw(&out, &ps, false)?,
        Err(err) => return Err(err),
    }
    Ok(vec![out])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::MetricsWriter;

    fn write_run(dir: &Path) -> Result<()> {
        let mut w = MetricsWriter::create(dir)?;
        for s in 1..=50u64 {
            let x = s as f64;
            w.log(
                s,
                &[
                    ("loss", 2.0 / x),
                    ("loss/mse", 1.5 / x),
                    ("loss/dct", 0.2 / x.sqrt()),
                    ("lr", 2e-4 * (x / 50.0)),
                    ("grad_norm", 1.0 + (x * 0.3).sin()),
                    ("samples_per_s", 100.0),
                ],
            )?;
            if s % 10 == 0 {
                w.log(s, &[("val/loss", 1.0 / x)])?;
            }
        }
        Ok(())
    }

    #[test]
    fn plot_run_writes_png_with_and_without_text() -> Result<()> {
        let dir = tempfile::tempdir()?;
        write_run(dir.path())?;
        let files = plot_run(dir.path())?;
        assert_eq!(files.len(), 1);
        let bytes = std::fs::read(&files[0])?;
        assert_eq!(&bytes[1..4], b"PNG");
        // The no-font path also renders.
        let records = read_metrics(&dir.path().join(METRICS_FILE))?;
        let ps = panels(&records);
        assert_eq!(ps.len(), 4);
        assert!(ps[0].log10 && !ps[2].log10);
        let p2 = dir.path().join("plain.png");
        draw(&p2, &ps, false)?;
        assert!(std::fs::metadata(&p2)?.len() > 100);
        Ok(())
    }

    #[test]
    fn running_mean_and_tick_labels() {
        let pts: Vec<(f64, f64)> = (0..5).map(|i| (i as f64, i as f64)).collect();
        let m = running_mean(&pts, 2);
        assert_eq!(
            m.iter().map(|p| p.1).collect::<Vec<_>>(),
            vec![0.0, 0.5, 1.5, 2.5, 3.5]
        );
        assert_eq!(tick_label(1e-5, 1e-5), "1.00e-5");
        assert_eq!(tick_label(0.25, 0.5), "0.250");
        assert_eq!(tick_label(-1.4171, 0.002), "-1.41710");
        assert_eq!(tick_label(12.0, 30.0), "12.0");
        assert_eq!(tick_label(6.9e-18, 0.08), "0", "float noise at a zero tick");
    }

    #[test]
    fn empty_or_missing_logs() -> Result<()> {
        let dir = tempfile::tempdir()?;
        assert!(plot_run(dir.path()).is_err());
        let mut w = MetricsWriter::create(dir.path())?;
        w.log(1, &[("samples_per_s", 3.0)])?;
        assert!(plot_run(dir.path())?.is_empty());
        Ok(())
    }
}
