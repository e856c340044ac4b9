//! Fused LayerNorm over the last dimension, with or without affine `(weight, bias)`.
//!
//! Computes `y = (x - mean) / sqrt(var + eps) * weight + bias` per row (biased variance, `eps`
//! inside the square root, exactly as [`crate::norm::LayerNorm`]). Exists because candle's
//! fused `ops::layer_norm` records no backward and the composite expression allocates five
//! broadcast temporaries per call; here forward and backward are one pass each.

use candle_core::{CustomOp1, CustomOp2, CustomOp3, Layout, Result, Tensor, D};

use super::kernel::{
    all3, fused1, fused3, grad1, kernel_op, last_dim, packed_grads, Args, Kernel, Out,
};
use super::{for_rows_acc, packed, rows, supported, Real};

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
        (None, None) => layer_norm_no_affine(x, eps),
        (Some(w), Some(b)) => fused3(
            (supported("layer_norm", &[x, w, b]) && w.dims() == [d] && b.dims() == [d])
                .then_some(LayerNormAffine { eps }),
            (x, w, b),
            || layer_norm_composite(x, weight, bias, eps),
        ),
        _ => layer_norm_composite(x, weight, bias, eps),
    }
}

/// LayerNorm without affine (`elementwise_affine=False`).
pub fn layer_norm_no_affine(x: &Tensor, eps: f64) -> Result<Tensor> {
    fused1(
        supported("layer_norm", &[x]).then_some(LayerNormPlain { eps }),
        x,
        || layer_norm_composite(x, None, None, eps),
    )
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
    rows(x.len(), d, |r, o| {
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
    })
}

/// Packed `[dx (N*D), dw (D), db (D)]` (the last two only when `w` is given).
fn bwd<T: Real>(x: &[T], w: Option<&[T]>, g: &[T], d: usize, eps: f64) -> Vec<T> {
    let extra = if w.is_some() { 2 * d } else { 0 };
    packed(x.len(), extra, |dx| {
        for_rows_acc(dx, d, extra, |r, o, acc| {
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
        })
    })
}

/// Last dim of `l`, erroring unless the affine parameters `params` have that many elements.
fn row_dim(op: &str, l: &Layout, params: &[&[impl Sized]]) -> Result<usize> {
    let d = last_dim(op, l)?;
    if params.iter().any(|p| p.len() != d) {
        candle_core::bail!("{op}: weight/bias must have {d} elements");
    }
    Ok(d)
}

struct LayerNormPlain {
    eps: f64,
}

impl Kernel<1> for LayerNormPlain {
    const NAME: &'static str = "fused-layer-norm";

    fn run<T: Real>(&self, [(x, l)]: Args<T, 1>) -> Out<T> {
        let d = last_dim(self.op_name(), l)?;
        Ok((fwd(x, None, None, d, self.eps), l.shape().clone()))
    }
}

impl CustomOp1 for LayerNormPlain {
    kernel_op!(1);

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        grad1(x, grad, &LayerNormPlainBwd { eps: self.eps })
    }
}

struct LayerNormPlainBwd {
    eps: f64,
}

impl Kernel<2> for LayerNormPlainBwd {
    const NAME: &'static str = "fused-layer-norm-bwd";

    fn run<T: Real>(&self, [(x, l), (g, _)]: Args<T, 2>) -> Out<T> {
        let d = last_dim(self.op_name(), l)?;
        Ok((bwd(x, None, g, d, self.eps), l.shape().clone()))
    }
}

impl CustomOp2 for LayerNormPlainBwd {
    kernel_op!(2);
}

struct LayerNormAffine {
    eps: f64,
}

impl Kernel<3> for LayerNormAffine {
    const NAME: &'static str = "fused-layer-norm-affine";

    fn run<T: Real>(&self, [(x, l), (w, _), (b, _)]: Args<T, 3>) -> Out<T> {
        let d = row_dim(self.op_name(), l, &[w, b])?;
        Ok((fwd(x, Some(w), Some(b), d, self.eps), l.shape().clone()))
    }
}

impl CustomOp3 for LayerNormAffine {
    kernel_op!(3);

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let op = LayerNormAffineBwd { eps: self.eps };
        let shapes = [x.shape(), w.shape(), b.shape()];
        Ok(all3(packed_grads((x, w), grad, &op, shapes)?))
    }
}

struct LayerNormAffineBwd {
    eps: f64,
}

impl Kernel<3> for LayerNormAffineBwd {
    const NAME: &'static str = "fused-layer-norm-affine-bwd";

    fn run<T: Real>(&self, [(x, l), (w, _), (g, _)]: Args<T, 3>) -> Out<T> {
        let d = last_dim(self.op_name(), l)?;
        let n = l.shape().elem_count() + 2 * d;
        Ok((bwd(x, Some(w), g, d, self.eps), n.into()))
    }
}

impl CustomOp3 for LayerNormAffineBwd {
    kernel_op!(3);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::testutil::{assert_close, compare, finite_diff, inputs, randn};
    use candle_core::DType;

    const SHAPES: &[&[usize]] = &[&[2, 3, 16], &[1, 1, 7], &[3, 13], &[1, 5, 33], &[4, 1, 1]];

    /// `[x, w, b]` (seeds `i`, `10 + i`, `20 + i`) per shape.
    fn cases(dt: DType) -> Result<Vec<Vec<Tensor>>> {
        let case = |(i, s): (usize, &&[usize])| {
            let d = [*s.last().unwrap()];
            inputs(i as u64, &[s, &d, &d], dt)
        };
        SHAPES.iter().enumerate().map(case).collect()
    }

    fn affine(t: &[Tensor]) -> Result<Tensor> {
        layer_norm(&t[0], Some(&t[1]), Some(&t[2]), 1e-5)
    }

    #[test]
    fn affine_matches_composite() -> Result<()> {
        for mut v in cases(DType::F32)? {
            v[0] = v[0].affine(3.0, 0.5)?;
            compare(&v, &affine, &|t| {
                layer_norm_composite(&t[0], Some(&t[1]), Some(&t[2]), 1e-5)
            })?;
        }
        Ok(())
    }

    #[test]
    fn no_affine_matches_composite() -> Result<()> {
        for v in cases(DType::F32)? {
            let x = v[0].affine(2.0, -1.0)?;
            compare(&[x], &|t| layer_norm_no_affine(&t[0], 1e-6), &|t| {
                layer_norm_composite(&t[0], None, None, 1e-6)
            })?;
        }
        Ok(())
    }

    #[test]
    fn finite_differences_f64() -> Result<()> {
        for v in cases(DType::F64)? {
            finite_diff(&v, &affine)?;
            finite_diff(&v[..1], &|t| layer_norm_no_affine(&t[0], 1e-5))?;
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
        assert_close(&a, &c, 1e-5)?;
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
