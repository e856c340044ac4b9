//! Contact sheet of an episode: a grid of frames (one row per camera, evenly spaced frames), the
//! instruction as a title and the action curves below, drawn with plotters into an RGB buffer
//! and saved as PNG. Text needs a system font (plotters' `ttf` feature through font-kit, e.g.
//! `fonts-dejavu-core`); without one the sheet is drawn without text and
//! [`ContactSheet::text_drawn`] says so.

use crate::dataset::LeRobotDataset;
use anyhow::{bail, Context, Result};
use image::RgbImage;
use plotters::prelude::*;
use std::path::Path;

/// What was drawn.
#[derive(Clone, Debug, PartialEq)]
pub struct ContactSheet {
    pub width: u32,
    pub height: u32,
    pub frames_shown: usize,
    pub cameras: Vec<String>,
    pub text_drawn: bool,
}

const CELL: u32 = 96;
const TITLE_H: u32 = 36;
const PLOT_H: u32 = 260;

/// Draw episode `episode_index` (the `episode_index` of the episodes table) of `ds` to `out`.
pub fn contact_sheet(
    ds: &LeRobotDataset,
    episode_index: usize,
    action_key: &str,
    max_frames: usize,
    out: &Path,
) -> Result<ContactSheet> {
    let pos = ds
        .episodes()
        .iter()
        .position(|e| e.episode_index == episode_index)
        .with_context(|| {
            format!(
                "episode {episode_index} is not in {} ({} episodes)",
                ds.root().display(),
                ds.num_episodes()
            )
        })?;
    let ep = ds.episodes()[pos].clone();
    if ep.length == 0 {
        bail!("episode {episode_index} has no frames");
    }
    let cameras: Vec<String> = ds
        .features()
        .iter()
        .filter(|(_, f)| f.is_visual())
        .map(|(k, _)| k.clone())
        .collect();
    let n = max_frames.clamp(1, ep.length);
    let picks: Vec<usize> = (0..n)
        .map(|i| {
            if n == 1 {
                0
            } else {
                i * (ep.length - 1) / (n - 1)
            }
        })
        .collect();
    let width = (n as u32 * CELL).max(640);
    let grid_h = cameras.len() as u32 * CELL;
    let height = TITLE_H + grid_h + PLOT_H;
    let mut buf = vec![255u8; (width * height * 3) as usize];
    let actions: Vec<Vec<f32>> = match ds.numeric(action_key) {
        Ok((d, _)) => (0..d)
            .map(|k| {
                (ep.from..ep.to)
                    .map(|r| ds.row(action_key, r).map(|v| v[k]).unwrap_or(f32::NAN))
                    .collect()
            })
            .collect(),
        Err(_) => Vec::new(),
    };
    let task = ds.task(ep.from).to_string();
    let mut text_drawn = true;
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        let title = format!("episode {episode_index} ({} frames): {task}", ep.length);
        if root
            .draw(&Text::new(title, (8, 8), ("sans-serif", 18).into_font()))
            .is_err()
        {
            text_drawn = false;
        }
        let (_, plot) = root.split_vertically(TITLE_H + grid_h);
        if !actions.is_empty() {
            let (lo, hi) = actions
                .iter()
                .flatten()
                .filter(|v| v.is_finite())
                .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
            let (lo, hi) = if lo < hi {
                (lo, hi)
            } else {
                (lo - 1.0, lo + 1.0)
            };
            let x_max = (ep.length.max(2) - 1) as f32;
            let draw_chart = |with_text: bool| -> Result<()> {
                let mut b = ChartBuilder::on(&plot);
                b.margin(10);
                if with_text {
                    b.caption(action_key, ("sans-serif", 14))
                        .x_label_area_size(24)
                        .y_label_area_size(40);
                }
                let mut chart = b
                    .build_cartesian_2d(0f32..x_max, lo..hi)
                    .map_err(|e| anyhow::anyhow!("chart: {e}"))?;
                if with_text {
                    chart
                        .configure_mesh()
                        .x_desc("frame")
                        .draw()
                        .map_err(|e| anyhow::anyhow!("mesh: {e}"))?;
                }
                for (k, series) in actions.iter().enumerate() {
                    let color = Palette99::pick(k).to_rgba();
                    chart
                        .draw_series(LineSeries::new(
                            series.iter().enumerate().map(|(t, &v)| (t as f32, v)),
                            color.stroke_width(2),
                        ))
                        .map_err(|e| anyhow::anyhow!("series: {e}"))?;
                }
                Ok(())
            };
            if text_drawn && draw_chart(true).is_err() {
                text_drawn = false;
            }
            if !text_drawn {
                plot.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
                draw_chart(false)?;
            }
        }
        root.present()
            .map_err(|e| anyhow::anyhow!("drawing the contact sheet: {e}"))?;
    }
    let mut sheet = RgbImage::from_raw(width, height, buf).context("contact sheet buffer")?;
    for (ci, cam) in cameras.iter().enumerate() {
        for (i, &t) in picks.iter().enumerate() {
            let img = ds.image(cam, ep.from + t)?;
            let img = crate::augment::resize_rgb(&img, CELL - 4, CELL - 4);
            image::imageops::overlay(
                &mut sheet,
                &img,
                (i as u32 * CELL + 2) as i64,
                (TITLE_H + ci as u32 * CELL + 2) as i64,
            );
        }
    }
    if let Some(d) = out.parent() {
        if !d.as_os_str().is_empty() {
            std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
        }
    }
    sheet
        .save(out)
        .with_context(|| format!("cannot write {}", out.display()))?;
    Ok(ContactSheet {
        width,
        height,
        frames_shown: n,
        cameras,
        text_drawn,
    })
}
