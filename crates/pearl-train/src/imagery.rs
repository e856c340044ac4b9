//! Contact sheets of frames (real vs imagined futures) as PNG.

use std::path::Path;

use candle_core::Tensor;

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
