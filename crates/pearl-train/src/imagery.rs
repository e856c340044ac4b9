//! Contact sheets of frames (real vs imagined futures) as PNG.

use std::path::Path;

use candle_core::{DType, Tensor};
use pearl_rl::FrameRgb;

/// `real`, `imagined`: (B, V, F, 3, S, S) in [0, 1]. One row per sample: the V x F real frames,
/// a gap, then the V x F imagined frames.
pub fn save_pair_sheet(real: &Tensor, imagined: &Tensor, path: &Path) -> anyhow::Result<()> {
    let d = real.dims();
    if d.len() != 6 || imagined.dims() != d {
        anyhow::bail!(
            "expected two (B, V, F, 3, S, S) tensors, got {:?} and {:?}",
            d,
            imagined.dims()
        );
    }
    let (b, v, f, s) = (d[0], d[1], d[2], d[4]);
    let n = v * f;
    let gap = 8;
    let (w, h) = ((2 * n * s + gap) as u32, (b * s) as u32);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    for (col0, t) in [(0usize, real), (n * s + gap, imagined)] {
        let data = flat(t, b, n, s)?;
        for bi in 0..b {
            for fi in 0..n {
                for y in 0..s {
                    for x in 0..s {
                        let idx = |c: usize| (((bi * n + fi) * 3 + c) * s + y) * s + x;
                        let px = [0, 1, 2].map(|c| (data[idx(c)] * 255.0).round() as u8);
                        img.put_pixel(
                            (col0 + fi * s + x) as u32,
                            (bi * s + y) as u32,
                            image::Rgb(px),
                        );
                    }
                }
            }
        }
    }
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d)?;
    }
    img.save(path)
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))?;
    Ok(())
}

fn flat(t: &Tensor, b: usize, n: usize, s: usize) -> anyhow::Result<Vec<f32>> {
    Ok(t.clamp(0f32, 1f32)?
        .reshape((b * n * 3 * s * s,))?
        .to_dtype(candle_core::DType::F32)?
        .to_vec1::<f32>()?)
}

/// World-model images `(N, V, F, 3, S, S)` in [0, 1] -> frame `(view, frame)` of each row.
pub fn frames_rgb(images: &Tensor, view: usize, frame: usize) -> anyhow::Result<Vec<FrameRgb>> {
    let d = images.dims();
    if d.len() != 6 || view >= d[1] || frame >= d[2] || d[3] != 3 {
        anyhow::bail!("frames_rgb: images {d:?}, view {view}, frame {frame}");
    }
    let (n, h, w) = (d[0], d[4], d[5]);
    let px = images
        .narrow(1, view, 1)?
        .narrow(2, frame, 1)?
        .reshape((n, 3, h, w))?
        .permute((0, 2, 3, 1))?
        .clamp(0f32, 1f32)?
        .affine(255.0, 0.5)?
        .to_dtype(DType::U8)?
        .flatten_all()?
        .to_vec1::<u8>()?;
    px.chunks(h * w * 3)
        .map(|c| FrameRgb::new(w, h, c.to_vec()))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_rgb_picks_view_and_frame_as_hwc_bytes() -> anyhow::Result<()> {
        // (N=1, V=2, F=2, 3, 2, 2): value = view * 0.5 + frame * 0.25 + channel * 0.1.
        let mut v = vec![];
        for view in 0..2 {
            for frame in 0..2 {
                for c in 0..3 {
                    for _ in 0..4 {
                        v.push(view as f32 * 0.5 + frame as f32 * 0.25 + c as f32 * 0.1);
                    }
                }
            }
        }
        let t = Tensor::from_vec(v, (1, 2, 2, 3, 2, 2), &candle_core::Device::Cpu)?;
        let f = frames_rgb(&t, 1, 0)?;
        assert_eq!((f.len(), f[0].width, f[0].height), (1, 2, 2));
        // view 1, frame 0: channels 0.5, 0.6, 0.7 -> 128, 153, 179 at every pixel.
        assert_eq!(&f[0].data[..6], &[128, 153, 179, 128, 153, 179]);
        assert!(frames_rgb(&t, 2, 0).is_err());
        Ok(())
    }
}
