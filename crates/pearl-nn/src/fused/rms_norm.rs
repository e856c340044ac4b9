//! Fused RMSNorm over the last dimension with a weight.
//!
//! Computes `y = x / sqrt(mean(x^2) + eps) * weight` per row, exactly as
//! [`crate::norm::RmsNorm`]. Exists because candle's fused `ops::rms_norm` records no backward
//! and the composite expression is four broadcast passes plus temporaries.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, D};

use super::{for_rows, for_rows_acc, slice, storage, supported, unpack, unsupported, Real};

/// RMSNorm over the last dim with `weight` of shape (D,). Fused on the CPU for f32/f64.
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64) -> Result<Tensor> {
    let d = x.dim(D::Minus1)?;
    if supported(&[x, weight]) && weight.dims() == [d] {
        x.contiguous()?
            .apply_op2(&weight.contiguous()?, RmsNormOp { eps })
    } else {
        rms_norm_composite(x, weight, eps)
    }
}

/// The differentiable composite expression (half precision normalised in f32).
pub fn rms_norm_composite(x: &Tensor, weight: &Tensor, eps: f64) -> Result<Tensor> {
    let x32 = super::upcast(x)?;
    let ms = x32.sqr()?.mean_keepdim(D::Minus1)?;
    let y = x32
        .broadcast_div(&(ms + eps)?.sqrt()?)?
        .to_dtype(x.dtype())?;
    y.broadcast_mul(weight)
}

#[inline]
fn rstd<T: Real>(x: &[T], eps: f64) -> T {
    let mut s = T::zero();
    for &v in x {
        s += v * v;
    }
    T::one() / (s / T::from_f64(x.len() as f64) + T::from_f64(eps)).sqrt()
}

fn fwd<T: Real>(x: &[T], w: &[T], eps: f64) -> Vec<T> {
    let d = w.len();
    let mut out = vec![T::zero(); x.len()];
    for_rows(&mut out, d, |r, o| {
        let xr = &x[r * d..(r + 1) * d];
        let rs = rstd(xr, eps);
        for j in 0..d {
            o[j] = xr[j] * rs * w[j];
        }
    });
    out
}

/// Packed `[dx (N*D), dw (D)]`.
fn bwd<T: Real>(x: &[T], w: &[T], g: &[T], eps: f64) -> Vec<T> {
    let (n, d) = (x.len(), w.len());
    let mut out = vec![T::zero(); n + d];
    let (dx, tail) = out.split_at_mut(n);
    let acc = for_rows_acc(dx, d, d, |r, o, acc| {
        let xr = &x[r * d..(r + 1) * d];
        let gr = &g[r * d..(r + 1) * d];
        let rs = rstd(xr, eps);
        let mut c = T::zero();
        for j in 0..d {
            let xh = xr[j] * rs;
            c += gr[j] * w[j] * xh;
            acc[j] += gr[j] * xh;
        }
        let c = c / T::from_f64(d as f64);
        for j in 0..d {
            o[j] = rs * (gr[j] * w[j] - xr[j] * rs * c);
        }
    });
    tail.copy_from_slice(&acc);
    out
}

fn check_d(op: &str, l: &Layout, d: usize) -> Result<()> {
    if l.shape().dims().last() != Some(&d) {
        candle_core::bail!("{op}: weight has {d} elements, input is {:?}", l.shape());
    }
    Ok(())
}

struct RmsNormOp {
    eps: f64,
}

impl CustomOp2 for RmsNormOp {
    fn name(&self) -> &'static str {
        "fused-rms-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(
            op: &RmsNormOp,
            s1: &CpuStorage,
            l1: &Layout,
            s2: &CpuStorage,
            l2: &Layout,
        ) -> Result<Vec<T>> {
            let x = slice::<T>(s1, l1, op.name())?;
            let w = slice::<T>(s2, l2, op.name())?;
            check_d(op.name(), l1, w.len())?;
            Ok(fwd(x, w, op.eps))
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

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let packed = x.apply_op3_no_bwd(w, &grad.contiguous()?, &RmsNormBwd { eps: self.eps })?;
        let g = unpack(&packed, &[x.shape(), w.shape()])?;
        Ok((Some(g[0].clone()), Some(g[1].clone())))
    }
}

struct RmsNormBwd {
    eps: f64,
}

impl CustomOp3 for RmsNormBwd {
    fn name(&self) -> &'static str {
        "fused-rms-norm-bwd"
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
            op: &RmsNormBwd,
            (s1, l1): (&CpuStorage, &Layout),
            (s2, l2): (&CpuStorage, &Layout),
            (s3, l3): (&CpuStorage, &Layout),
        ) -> Result<Vec<T>> {
            let x = slice::<T>(s1, l1, op.name())?;
            let w = slice::<T>(s2, l2, op.name())?;
            let g = slice::<T>(s3, l3, op.name())?;
            check_d(op.name(), l1, w.len())?;
            Ok(bwd(x, w, g, op.eps))
        }
        let n = l1.shape().elem_count() + l2.shape().elem_count();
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
    fn matches_composite() -> Result<()> {
        for (i, s) in SHAPES.iter().enumerate() {
            let d = *s.last().unwrap();
            // With D = 1 the x-gradient is ~eps / |x|^3: pure cancellation noise in f32, so
            // that case is compared in f64.
            let dt = if d == 1 { DType::F64 } else { DType::F32 };
            let x = randn(i as u64, s, dt)?.affine(3.0, 0.5)?;
            let w = randn(10 + i as u64, &[d], dt)?;
            compare(
                &[x, w],
                &|t| rms_norm(&t[0], &t[1], 1e-6),
                &|t| rms_norm_composite(&t[0], &t[1], 1e-6),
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
            finite_diff(&[x, w], &|t| rms_norm(&t[0], &t[1], 1e-5))?;
        }
        Ok(())
    }
}
