//! Fused LayerNorm over the last dimension, with or without affine `(weight, bias)`.
//!
//! Computes `y = (x - mean) / sqrt(var + eps) * weight + bias` per row (biased variance, `eps`
//! inside the square root, exactly as [`crate::norm::LayerNorm`]). Exists because candle's
//! fused `ops::layer_norm` records no backward and the composite expression allocates five
//! broadcast temporaries per call; here forward and backward are one pass each.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, D};

use super::{for_rows, for_rows_acc, slice, storage, supported, unpack, unsupported, Real};

/// LayerNorm over the last dim; `weight`/`bias` of shape (D,) (both or neither). Fused on the
/// CPU for f32/f64, composite otherwise.
pub fn layer_norm(
    x: &Tensor,
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f64,
) -> Result<Tensor> {
    let d = x.dim(D::Minus1)?;
    match (weight, bias) {
        (Some(w), Some(b)) if supported(&[x, w, b]) && w.dims() == [d] && b.dims() == [d] => x
            .contiguous()?
            .apply_op3(&w.contiguous()?, &b.contiguous()?, LayerNormAffine { eps }),
        (None, None) => layer_norm_no_affine(x, eps),
        _ => layer_norm_composite(x, weight, bias, eps),
    }
}

/// LayerNorm without affine (`elementwise_affine=False`).
pub fn layer_norm_no_affine(x: &Tensor, eps: f64) -> Result<Tensor> {
    if supported(&[x]) {
        x.contiguous()?.apply_op1(LayerNormPlain { eps })
    } else {
        layer_norm_composite(x, None, None, eps)
    }
}

/// The differentiable composite expression (half precision normalised in f32).
pub fn layer_norm_composite(
    x: &Tensor,
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f64,
) -> Result<Tensor> {
    let x32 = super::upcast(x)?;
    let mean = x32.mean_keepdim(D::Minus1)?;
    let xc = x32.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    let mut y = xc
        .broadcast_div(&(var + eps)?.sqrt()?)?
        .to_dtype(x.dtype())?;
    if let Some(w) = weight {
        y = y.broadcast_mul(w)?;
    }
    if let Some(b) = bias {
        y = y.broadcast_add(b)?;
    }
    Ok(y)
}

/// (mean, 1 / sqrt(var + eps)) of one row.
#[inline]
fn stats<T: Real>(x: &[T], eps: f64) -> (T, T) {
    let n = T::from_f64(x.len() as f64);
    let mut s = T::zero();
    for &v in x {
        s += v;
    }
    let mean = s / n;
    let mut var = T::zero();
    for &v in x {
        let c = v - mean;
        var += c * c;
    }
    let var = var / n;
    (mean, T::one() / (var + T::from_f64(eps)).sqrt())
}

fn fwd<T: Real>(x: &[T], w: Option<&[T]>, b: Option<&[T]>, d: usize, eps: f64) -> Vec<T> {
    let mut out = vec![T::zero(); x.len()];
    for_rows(&mut out, d, |r, o| {
        let xr = &x[r * d..(r + 1) * d];
        let (mean, rstd) = stats(xr, eps);
        for j in 0..d {
            let mut y = (xr[j] - mean) * rstd;
            if let Some(w) = w {
                y *= w[j];
            }
            if let Some(b) = b {
                y += b[j];
            }
            o[j] = y;
        }
    });
    out
}

/// Packed `[dx (N*D), dw (D), db (D)]` (the last two only when `w` is given).
fn bwd<T: Real>(x: &[T], w: Option<&[T]>, g: &[T], d: usize, eps: f64) -> Vec<T> {
    let n = x.len();
    let extra = if w.is_some() { 2 * d } else { 0 };
    let mut out = vec![T::zero(); n + extra];
    let (dx, tail) = out.split_at_mut(n);
    let acc = for_rows_acc(dx, d, extra, |r, o, acc| {
        let xr = &x[r * d..(r + 1) * d];
        let gr = &g[r * d..(r + 1) * d];
        let (mean, rstd) = stats(xr, eps);
        let nf = T::from_f64(d as f64);
        let (mut a, mut c) = (T::zero(), T::zero());
        for j in 0..d {
            let xh = (xr[j] - mean) * rstd;
            let dxh = match w {
                Some(w) => gr[j] * w[j],
                None => gr[j],
            };
            a += dxh;
            c += dxh * xh;
            if w.is_some() {
                acc[j] += gr[j] * xh;
                acc[d + j] += gr[j];
            }
        }
        let (a, c) = (a / nf, c / nf);
        for j in 0..d {
            let xh = (xr[j] - mean) * rstd;
            let dxh = match w {
                Some(w) => gr[j] * w[j],
                None => gr[j],
            };
            o[j] = rstd * (dxh - a - xh * c);
        }
    });
    tail.copy_from_slice(&acc);
    out
}

fn last_dim(l: &Layout) -> Result<usize> {
    l.shape().dims().last().copied().ok_or_else(|| {
        candle_core::Error::Msg("fused layer norm: input must have at least one dim".into())
    })
}

struct LayerNormPlain {
    eps: f64,
}

impl CustomOp1 for LayerNormPlain {
    fn name(&self) -> &'static str {
        "fused-layer-norm"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(op: &LayerNormPlain, s: &CpuStorage, l: &Layout) -> Result<Vec<T>> {
            let x = slice::<T>(s, l, op.name())?;
            Ok(fwd(x, None, None, last_dim(l)?, op.eps))
        }
        match s {
            CpuStorage::F32(_) => Ok(storage(run::<f32>(self, s, l)?, l.shape().clone())),
            CpuStorage::F64(_) => Ok(storage(run::<f64>(self, s, l)?, l.shape().clone())),
            _ => unsupported(self.name(), s),
        }
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let dx = x.apply_op2_no_bwd(&grad.contiguous()?, &LayerNormPlainBwd { eps: self.eps })?;
        Ok(Some(dx))
    }
}

struct LayerNormPlainBwd {
    eps: f64,
}

impl CustomOp2 for LayerNormPlainBwd {
    fn name(&self) -> &'static str {
        "fused-layer-norm-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(
            op: &LayerNormPlainBwd,
            s1: &CpuStorage,
            l1: &Layout,
            s2: &CpuStorage,
            l2: &Layout,
        ) -> Result<Vec<T>> {
            let x = slice::<T>(s1, l1, op.name())?;
            let g = slice::<T>(s2, l2, op.name())?;
            Ok(bwd(x, None, g, last_dim(l1)?, op.eps))
        }
        match s1 {
            CpuStorage::F32(_) => Ok(storage(
                run::<f32>(self, s1, l1, s2, l2)?,
                l1.shape().clone(),
            )),
            CpuStorage::F64(_) => Ok(storage(
                run::<f64>(self, s1, l1, s2, l2)?,
                l1.shape().clone(),
            )),
            _ => unsupported(self.name(), s1),
        }
    }
}

struct LayerNormAffine {
    eps: f64,
}

impl CustomOp3 for LayerNormAffine {
    fn name(&self) -> &'static str {
        "fused-layer-norm-affine"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(
            op: &LayerNormAffine,
            (s1, l1): (&CpuStorage, &Layout),
            (s2, l2): (&CpuStorage, &Layout),
            (s3, l3): (&CpuStorage, &Layout),
        ) -> Result<Vec<T>> {
            let x = slice::<T>(s1, l1, op.name())?;
            let w = slice::<T>(s2, l2, op.name())?;
            let b = slice::<T>(s3, l3, op.name())?;
            let d = last_dim(l1)?;
            if w.len() != d || b.len() != d {
                candle_core::bail!("{}: weight/bias must have {d} elements", op.name());
            }
            Ok(fwd(x, Some(w), Some(b), d, op.eps))
        }
        let args = ((s1, l1), (s2, l2), (s3, l3));
        match s1 {
            CpuStorage::F32(_) => Ok(storage(
                run::<f32>(self, args.0, args.1, args.2)?,
                l1.shape().clone(),
            )),
            CpuStorage::F64(_) => Ok(storage(
                run::<f64>(self, args.0, args.1, args.2)?,
                l1.shape().clone(),
            )),
            _ => unsupported(self.name(), s1),
        }
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let packed = x.apply_op3_no_bwd(
            w,
            &grad.contiguous()?,
            &LayerNormAffineBwd { eps: self.eps },
        )?;
        let g = unpack(&packed, &[x.shape(), w.shape(), b.shape()])?;
        Ok((Some(g[0].clone()), Some(g[1].clone()), Some(g[2].clone())))
    }
}

struct LayerNormAffineBwd {
    eps: f64,
}

impl CustomOp3 for LayerNormAffineBwd {
    fn name(&self) -> &'static str {
        "fused-layer-norm-affine-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(
            op: &LayerNormAffineBwd,
            (s1, l1): (&CpuStorage, &Layout),
            (s2, l2): (&CpuStorage, &Layout),
            (s3, l3): (&CpuStorage, &Layout),
        ) -> Result<Vec<T>> {
            let x = slice::<T>(s1, l1, op.name())?;
            let w = slice::<T>(s2, l2, op.name())?;
            let g = slice::<T>(s3, l3, op.name())?;
            Ok(bwd(x, Some(w), g, last_dim(l1)?, op.eps))
        }
        let n = l1.shape().elem_count() + 2 * last_dim(l1)?;
        let args = ((s1, l1), (s2, l2), (s3, l3));
        match s1 {
            CpuStorage::F32(_) => Ok(storage(run::<f32>(self, args.0, args.1, args.2)?, n)),
            CpuStorage::F64(_) => Ok(storage(run::<f64>(self, args.0, args.1, args.2)?, n)),
            _ => unsupported(self.name(), s1),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::testutil::{compare, finite_diff, randn};
    use candle_core::DType;

    const SHAPES: &[&[usize]] = &[&[2, 3, 16], &[1, 1, 7], &[3, 13], &[1, 5, 33], &[4, 1, 1]];

    #[test]
    fn affine_matches_composite() -> Result<()> {
        for (i, s) in SHAPES.iter().enumerate() {
            let d = *s.last().unwrap();
            let x = randn(i as u64, s, DType::F32)?.affine(3.0, 0.5)?;
            let w = randn(10 + i as u64, &[d], DType::F32)?;
            let b = randn(20 + i as u64, &[d], DType::F32)?;
            compare(
                &[x, w, b],
                &|t| layer_norm(&t[0], Some(&t[1]), Some(&t[2]), 1e-5),
                &|t| layer_norm_composite(&t[0], Some(&t[1]), Some(&t[2]), 1e-5),
                1e-5,
                1e-4,
            )?;
        }
        Ok(())
    }

    #[test]
    fn no_affine_matches_composite() -> Result<()> {
        for (i, s) in SHAPES.iter().enumerate() {
            let x = randn(i as u64, s, DType::F32)?.affine(2.0, -1.0)?;
            compare(
                &[x],
                &|t| layer_norm_no_affine(&t[0], 1e-6),
                &|t| layer_norm_composite(&t[0], None, None, 1e-6),
                1e-5,
                1e-4,
            )?;
        }
        Ok(())
    }

    #[test]
    fn finite_differences_f64() -> Result<()> {
        for (i, s) in SHAPES.iter().enumerate() {
            let d = *s.last().unwrap();
            let x = randn(i as u64, s, DType::F64)?;
            let w = randn(10 + i as u64, &[d], DType::F64)?;
            let b = randn(20 + i as u64, &[d], DType::F64)?;
            finite_diff(&[x.clone(), w, b], &|t| {
                layer_norm(&t[0], Some(&t[1]), Some(&t[2]), 1e-5)
            })?;
            finite_diff(&[x], &|t| layer_norm_no_affine(&t[0], 1e-5))?;
        }
        Ok(())
    }

    #[test]
    fn strided_input_and_bf16_fallback() -> Result<()> {
        let x = randn(1, &[3, 2, 8], DType::F32)?.transpose(0, 1)?;
        let w = randn(2, &[8], DType::F32)?;
        let b = randn(3, &[8], DType::F32)?;
        let a = layer_norm(&x, Some(&w), Some(&b), 1e-5)?;
        let c = layer_norm_composite(&x, Some(&w), Some(&b), 1e-5)?;
        assert!(crate::fused::testutil::max_rel(&a, &c)? < 1e-5);
        let xb = x.to_dtype(DType::BF16)?;
        let y = layer_norm(
            &xb,
            Some(&w.to_dtype(DType::BF16)?),
            Some(&b.to_dtype(DType::BF16)?),
            1e-5,
        )?;
        assert_eq!(y.dtype(), DType::BF16);
        Ok(())
    }
}
