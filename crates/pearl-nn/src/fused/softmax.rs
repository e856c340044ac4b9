//! Fused softmax over the last dimension with a one-pass backward.
//!
//! `y_j = exp(x_j - max x) / sum_k exp(x_k - max x)` per row, as `candle_nn::ops::softmax`.
//! Exists because candle's fused `softmax_last_dim` records no backward, while the composite
//! (max, sub, exp, sum, div) makes four full-size temporaries; the backward here is
//! `dx = y * (dy - sum(dy * y))`, one pass over `y` and `dy`.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, D};

use super::{for_rows, slice, storage, supported, unsupported, Real};

/// Softmax over the last dim; fused on the CPU for f32/f64, composite otherwise.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if supported(&[x]) && x.rank() > 0 {
        x.contiguous()?.apply_op1(Softmax)
    } else {
        softmax_last_dim_composite(x)
    }
}

/// The differentiable composite expression.
pub fn softmax_last_dim_composite(x: &Tensor) -> Result<Tensor> {
    candle_nn::ops::softmax(x, D::Minus1)
}

/// Softmax of `x` into `o` (same length).
#[inline]
pub(crate) fn softmax_row<T: Real>(x: &[T], o: &mut [T]) {
    let Some(&first) = x.first() else {
        return;
    };
    let m = x.iter().fold(first, |m, &v| m.maxf(v));
    let mut s = T::zero();
    for (o, &v) in o.iter_mut().zip(x) {
        *o = (v - m).exp();
        s += *o;
    }
    for o in o.iter_mut() {
        *o /= s;
    }
}

fn last_dim(l: &Layout) -> usize {
    l.shape().dims().last().copied().unwrap_or(1)
}

struct Softmax;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "fused-softmax-last-dim"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(s: &CpuStorage, l: &Layout) -> Result<Vec<T>> {
            let x = slice::<T>(s, l, Softmax.name())?;
            let d = last_dim(l);
            let mut out = vec![T::zero(); x.len()];
            for_rows(&mut out, d, |r, o| softmax_row(&x[r * d..(r + 1) * d], o));
            Ok(out)
        }
        match s {
            CpuStorage::F32(_) => Ok(storage(run::<f32>(s, l)?, l.shape().clone())),
            CpuStorage::F64(_) => Ok(storage(run::<f64>(s, l)?, l.shape().clone())),
            _ => unsupported(self.name(), s),
        }
    }

    fn bwd(&self, _x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            res.apply_op2_no_bwd(&grad.contiguous()?, &SoftmaxBwd)?,
        ))
    }
}

/// `(y, dy) -> y * (dy - sum(dy * y))` per row.
struct SoftmaxBwd;

impl CustomOp2 for SoftmaxBwd {
    fn name(&self) -> &'static str {
        "fused-softmax-last-dim-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(
            s1: &CpuStorage,
            l1: &Layout,
            s2: &CpuStorage,
            l2: &Layout,
        ) -> Result<Vec<T>> {
            let y = slice::<T>(s1, l1, SoftmaxBwd.name())?;
            let g = slice::<T>(s2, l2, SoftmaxBwd.name())?;
            if y.len() != g.len() {
                candle_core::bail!("{}: gradient size mismatch", SoftmaxBwd.name());
            }
            let d = last_dim(l1);
            let mut out = vec![T::zero(); y.len()];
            for_rows(&mut out, d, |r, o| {
                let (yr, gr) = (&y[r * d..(r + 1) * d], &g[r * d..(r + 1) * d]);
                let mut dot = T::zero();
                for j in 0..d {
                    dot += yr[j] * gr[j];
                }
                for j in 0..d {
                    o[j] = yr[j] * (gr[j] - dot);
                }
            });
            Ok(out)
        }
        match s1 {
            CpuStorage::F32(_) => Ok(storage(run::<f32>(s1, l1, s2, l2)?, l1.shape().clone())),
            CpuStorage::F64(_) => Ok(storage(run::<f64>(s1, l1, s2, l2)?, l1.shape().clone())),
            _ => unsupported(self.name(), s1),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::testutil::{compare, finite_diff, randn};
    use candle_core::DType;

    const SHAPES: &[&[usize]] = &[&[2, 3, 16], &[1, 1, 7], &[3, 13], &[1, 2, 5, 1], &[9]];

    #[test]
    fn matches_composite() -> Result<()> {
        for (i, s) in SHAPES.iter().enumerate() {
            let x = (randn(i as u64, s, DType::F32)? * 4.0)?;
            compare(
                &[x],
                &|t| softmax_last_dim(&t[0]),
                &|t| softmax_last_dim_composite(&t[0]),
                1e-5,
                1e-4,
            )?;
        }
        Ok(())
    }

    #[test]
    fn finite_differences_f64() -> Result<()> {
        for (i, s) in SHAPES.iter().enumerate() {
            let x = (randn(i as u64, s, DType::F64)? * 2.0)?;
            finite_diff(&[x], &|t| softmax_last_dim(&t[0]))?;
        }
        Ok(())
    }
}
