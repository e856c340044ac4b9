//! Fused softmax over the last dimension with a one-pass backward.
//!
//! `y_j = exp(x_j - max x) / sum_k exp(x_k - max x)` per row, as `candle_nn::ops::softmax`.
//! Exists because candle's fused `softmax_last_dim` records no backward, while the composite
//! (max, sub, exp, sum, div) makes four full-size temporaries; the backward here is
//! `dx = y * (dy - sum(dy * y))`, one pass over `y` and `dy`.

use candle_core::{CustomOp1, CustomOp2, Result, Tensor, D};

use super::kernel::{fused1, grad1, kernel_op, last_dim, same_len, Args, Kernel, Out};
use super::{rows, supported, Real};

/// Softmax over the last dim; fused on the CPU for f32/f64, composite otherwise.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    fused1(
        (supported("softmax", &[x]) && x.rank() > 0).then_some(Softmax),
        x,
        || softmax_last_dim_composite(x),
    )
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
    // Exponentials in their own loop (it vectorises), then the sum in order.
    for (o, &v) in o.iter_mut().zip(x) {
        *o = (v - m).exp();
    }
    let s = o.iter().fold(T::zero(), |s, &e| s + e);
    for o in o.iter_mut() {
        *o /= s;
    }
}

struct Softmax;

impl Kernel<1> for Softmax {
    const NAME: &'static str = "fused-softmax-last-dim";

    fn run<T: Real>(&self, [(x, l)]: Args<T, 1>) -> Out<T> {
        let d = last_dim(self.op_name(), l)?;
        let y = rows(x.len(), d, |r, o| softmax_row(&x[r * d..(r + 1) * d], o));
        Ok((y, l.shape().clone()))
    }
}

impl CustomOp1 for Softmax {
    kernel_op!(1);

    fn bwd(&self, _x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        grad1(res, grad, &SoftmaxBwd)
    }
}

/// `(y, dy) -> y * (dy - sum(dy * y))` per row.
struct SoftmaxBwd;

impl Kernel<2> for SoftmaxBwd {
    const NAME: &'static str = "fused-softmax-last-dim-bwd";

    fn run<T: Real>(&self, [(y, l), (g, _)]: Args<T, 2>) -> Out<T> {
        same_len(self.op_name(), y, g)?;
        let d = last_dim(self.op_name(), l)?;
        let dx = rows(y.len(), d, |r, o| {
            let (yr, gr) = (&y[r * d..(r + 1) * d], &g[r * d..(r + 1) * d]);
            let mut dot = T::zero();
            for j in 0..d {
                dot += yr[j] * gr[j];
            }
            for j in 0..d {
                o[j] = yr[j] * (gr[j] - dot);
            }
        });
        Ok((dx, l.shape().clone()))
    }
}

impl CustomOp2 for SoftmaxBwd {
    kernel_op!(2);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::testutil::{compare, finite_diff, randn};
    use candle_core::DType;

    const SHAPES: &[&[usize]] = &[&[2, 3, 16], &[1, 1, 7], &[3, 13], &[1, 2, 5, 1], &[9]];

    /// `scale * randn` (seed `i`) of shape `i`.
    fn cases(dt: DType, scale: f64) -> Result<Vec<[Tensor; 1]>> {
        let x = |(i, s): (usize, &&[usize])| Ok([(randn(i as u64, s, dt)? * scale)?]);
        SHAPES.iter().enumerate().map(x).collect()
    }

    #[test]
    fn matches_composite() -> Result<()> {
        for x in cases(DType::F32, 4.0)? {
            compare(&x, &|t| softmax_last_dim(&t[0]), &|t| {
                softmax_last_dim_composite(&t[0])
            })?;
        }
        Ok(())
    }

    #[test]
    fn finite_differences_f64() -> Result<()> {
        for x in cases(DType::F64, 2.0)? {
            finite_diff(&x, &|t| softmax_last_dim(&t[0]))?;
        }
        Ok(())
    }
}
