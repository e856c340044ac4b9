//! Bicubic resize of a position-embedding grid, matching PyTorch's
//! `F.interpolate(size=..., mode="bicubic", align_corners=False)`:
//! - `antialias=False` (HF SigLIP): separable cubic convolution with `A = -0.75`, unclamped
//!   source coordinates and border-clamped taps;
//! - `antialias=True` (HF DINOv2-with-registers, timm's `resample_abs_pos_embed`): PIL-style
//!   filter with `A = -0.5`, support widened by the scale when downsampling, taps truncated at
//!   the border and weights renormalised.
//!
//! Built as two interpolation matrices, so the resize is two matmuls and differentiable.

use candle_core::{DType, Device, Result, Tensor};

const A: f64 = -0.75;

fn cubic1(x: f64) -> f64 {
    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
}

fn cubic2(x: f64) -> f64 {
    ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A
}

/// `(n_out, n_in)` matrix `M` with `out = M @ in` along one axis. `scale` is the source step
/// per output pixel: `n_in / n_out` when interpolating to a size, `1 / scale_factor` when
/// PyTorch is given a `scale_factor`.
pub fn bicubic_matrix(n_in: usize, n_out: usize, scale: f64) -> Vec<f64> {
    let mut m = vec![0.0; n_out * n_in];
    if n_in == 0 {
        return m;
    }
    let last = n_in as i64 - 1;
    for i in 0..n_out {
        let src = (i as f64 + 0.5) * scale - 0.5;
        let fl = src.floor();
        let t = src - fl;
        let w = [cubic2(t + 1.0), cubic1(t), cubic1(1.0 - t), cubic2(2.0 - t)];
        for (k, wk) in w.iter().enumerate() {
            let j = (fl as i64 + k as i64 - 1).clamp(0, last) as usize;
            m[i * n_in + j] += wk;
        }
    }
    m
}

/// PIL / PyTorch antialiased cubic filter (`A = -0.5`).
fn aa_cubic(x: f64) -> f64 {
    const AA: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((AA + 2.0) * x - (AA + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * AA
    } else {
        0.0
    }
}

/// `(n_out, n_in)` matrix of PyTorch's antialiased bicubic resize (`scale = n_in / n_out`).
pub fn bicubic_aa_matrix(n_in: usize, n_out: usize) -> Vec<f64> {
    let mut m = vec![0.0; n_out * n_in];
    if n_in == 0 || n_out == 0 {
        return m;
    }
    let scale = n_in as f64 / n_out as f64;
    let support = if scale >= 1.0 { 2.0 * scale } else { 2.0 };
    let invscale = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
    for i in 0..n_out {
        let center = scale * (i as f64 + 0.5);
        // C++ casts truncate toward zero.
        let xmin = ((center - support + 0.5).trunc() as i64).max(0) as usize;
        let xmax = ((center + support + 0.5).trunc() as i64)
            .min(n_in as i64)
            .max(0) as usize;
        let w: Vec<f64> = (xmin..xmax)
            .map(|j| aa_cubic((j as f64 - center + 0.5) * invscale))
            .collect();
        let total: f64 = w.iter().sum();
        for (j, wj) in (xmin..xmax).zip(w) {
            m[i * n_in + j] = if total != 0.0 { wj / total } else { wj };
        }
    }
    m
}

/// Resize a `(gh * gw, D)` row-major grid of embeddings to `(oh * ow, D)` with
/// `F.interpolate(size=(oh, ow), mode="bicubic", align_corners=False, antialias=antialias)`.
pub fn resize_grid(
    pos: &Tensor,
    (gh, gw): (usize, usize),
    (oh, ow): (usize, usize),
    antialias: bool,
) -> Result<Tensor> {
    let d = pos.dim(1)?;
    if (gh, gw) == (oh, ow) {
        return Ok(pos.clone());
    }
    let mat = |n_in: usize, n_out: usize| {
        if antialias {
            bicubic_aa_matrix(n_in, n_out)
        } else {
            bicubic_matrix(n_in, n_out, n_in as f64 / n_out as f64)
        }
    };
    let dev: &Device = pos.device();
    let dtype = pos.dtype();
    // Interpolate in f32 (or f64 when the model runs in f64), as HF casts the grid to float32.
    let work = if dtype == DType::F64 {
        DType::F64
    } else {
        DType::F32
    };
    let my = Tensor::from_vec(mat(gh, oh), (oh, gh), dev)?.to_dtype(work)?;
    let mx = Tensor::from_vec(mat(gw, ow), (ow, gw), dev)?.to_dtype(work)?;
    // (gh*gw, D) -> (D, gh, gw)
    let p = pos.to_dtype(work)?.t()?.reshape((d, gh, gw))?;
    let p = p.broadcast_matmul(&mx.t()?)?; // (D, gh, ow)
    let p = my.unsqueeze(0)?.broadcast_matmul(&p)?; // (D, oh, ow)
    p.reshape((d, oh * ow))?.t()?.contiguous()?.to_dtype(dtype)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_sum_to_one_and_identity_at_same_size() {
        for (i, o) in [(4, 7), (7, 4), (5, 5), (2, 9)] {
            let m = bicubic_matrix(i, o, i as f64 / o as f64);
            for r in 0..o {
                let s: f64 = m[r * i..(r + 1) * i].iter().sum();
                assert!((s - 1.0).abs() < 1e-12);
            }
        }
        let m = bicubic_matrix(5, 5, 1.0);
        for r in 0..5 {
            for c in 0..5 {
                assert!((m[r * 5 + c] - if r == c { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn matches_torch_reference_values() -> anyhow::Result<()> {
        // torch.nn.functional.interpolate(torch.arange(4.).view(1,1,1,4), size=(1,6),
        // mode="bicubic", align_corners=False)[0,0,0]
        let want = [
            -0.086805582,
            0.40625,
            1.2129627,
            1.7870371,
            2.59375,
            3.0868058,
        ];
        let pos = Tensor::from_vec(vec![0f32, 1., 2., 3.], (4, 1), &Device::Cpu)?;
        let out = resize_grid(&pos, (1, 4), (1, 6), false)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        for (a, b) in out.iter().zip(want) {
            assert!((*a as f64 - b).abs() < 1e-6, "{out:?}");
        }
        Ok(())
    }
}
