//! Fused RMSNorm over the last dimension with a weight.
//!
//! Computes `y = x / sqrt(mean(x^2) + eps) * weight` per row, exactly as
//! [`crate::norm::RmsNorm`]. Exists because candle's fused `ops::rms_norm` records no backward
//! and the composite expression is four broadcast passes plus temporaries.

use candle_core::{CustomOp2, CustomOp3, Layout, Result, Tensor, D};

use super::kernel::{fused2, kernel_op, packed_grads, Args, Kernel, Out};
use super::{for_rows_acc, packed, rows, supported, Real};

/// RMSNorm over the last dim with `weight` of shape (D,). Fused on the CPU for f32/f64.
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64) -> Result<Tensor> {
    let d = x.dim(D::Minus1)?;
    fused2(
        (supported("rms_norm", &[x, weight]) && weight.dims() == [d]).then_some(RmsNormOp { eps }),
        (x, weight),
        || rms_norm_composite(x, weight, eps),
    )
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
    rows(x.len(), d, |r, o| {
        let xr = &x[r * d..(r + 1) * d];
        let rs = rstd(xr, eps);
        for j in 0..d {
            o[j] = xr[j] * rs * w[j];
        }
    })
}

/// Packed `[dx (N*D), dw (D)]`.
fn bwd<T: Real>(x: &[T], w: &[T], g: &[T], eps: f64) -> Vec<T> {
    let d = w.len();
    packed(x.len(), d, |dx| {
        for_rows_acc(dx, d, d, |r, o, acc| {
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
        })
    })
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

impl Kernel<2> for RmsNormOp {
    const NAME: &'static str = "fused-rms-norm";

    fn run<T: Real>(&self, [(x, l), (w, _)]: Args<T, 2>) -> Out<T> {
        check_d(self.op_name(), l, w.len())?;
        Ok((fwd(x, w, self.eps), l.shape().clone()))
    }
}

impl CustomOp2 for RmsNormOp {
    kernel_op!(2);

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let op = RmsNormBwd { eps: self.eps };
        let [dx, dw] = packed_grads((x, w), grad, &op, [x.shape(), w.shape()])?;
        Ok((Some(dx), Some(dw)))
    }
}

struct RmsNormBwd {
    eps: f64,
}

impl Kernel<3> for RmsNormBwd {
    const NAME: &'static str = "fused-rms-norm-bwd";

    fn run<T: Real>(&self, [(x, l), (w, lw), (g, _)]: Args<T, 3>) -> Out<T> {
        check_d(self.op_name(), l, w.len())?;
        let n = l.shape().elem_count() + lw.shape().elem_count();
        Ok((bwd(x, w, g, self.eps), n.into()))
    }
}

impl CustomOp3 for RmsNormBwd {
    kernel_op!(3);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::testutil::{compare, finite_diff, inputs};
    use candle_core::DType;

    const SHAPES: &[&[usize]] = &[&[2, 3, 16], &[1, 1, 7], &[3, 13], &[1, 5, 33], &[4, 1, 1]];

    /// `[x, w]` (seeds `i`, `10 + i`) of shape `i`, f32 unless `dt` says otherwise.
    fn case(i: usize, dt: DType) -> Result<Vec<Tensor>> {
        let d = *SHAPES[i].last().unwrap();
        inputs(i as u64, &[SHAPES[i], &[d]], dt)
    }

    #[test]
    fn matches_composite() -> Result<()> {
        for (i, s) in SHAPES.iter().enumerate() {
            // With D = 1 the x-gradient is ~eps / |x|^3: pure cancellation noise in f32, so
            // that case is compared in f64.
            let dt = if s.last() == Some(&1) {
                DType::F64
            } else {
                DType::F32
            };
            let mut v = case(i, dt)?;
            v[0] = v[0].affine(3.0, 0.5)?;
            compare(&v, &|t| rms_norm(&t[0], &t[1], 1e-6), &|t| {
                rms_norm_composite(&t[0], &t[1], 1e-6)
            })?;
        }
        Ok(())
    }

    #[test]
    fn finite_differences_f64() -> Result<()> {
        for i in 0..SHAPES.len() {
            finite_diff(&case(i, DType::F64)?, &|t| rms_norm(&t[0], &t[1], 1e-5))?;
        }
        Ok(())
    }
}
