//! Fused rotary position embedding in HF's `rotate_half` layout, with its backward.
//!
//! `y = x * [cos, cos] + rotate_half(x) * [sin, sin]` with `rotate_half(x) = [-x2, x1]` (HF
//! `apply_rotary_pos_emb`; candle's `rotary_emb::rope` is the same layout but records no
//! backward). The composite builds six full-size temporaries per call (two `cat`s of the tables,
//! the halves, their negation and concatenation, two broadcast products) and as many again in
//! its backward. A rotation's gradient is the inverse rotation, `dx = rope(dy, cos, -sin)`: one
//! pass each way. The tables are constants of the positions: they get no gradient.

use candle_core::{bail, CustomOp3, Result, Tensor, D};

use super::kernel::{fused3, kernel_op, Args, Kernel, Out};
use super::{for_rows, supported, Real};

/// RoPE of `x` (B, H, T, Dh) with tables `cos`, `sin` (B or 1, T, Dh / 2); fused on the CPU for
/// f32/f64, [`rope_composite`] otherwise.
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    fused3(
        fusable(x, cos, sin).then_some(Rope { sign: 1.0 }),
        (x, cos, sin),
        || rope_composite(x, cos, sin),
    )
}

/// HF `apply_rotary_pos_emb` with `rotate_half`, from differentiable candle ops (the
/// reference of [`rope`]).
pub fn rope_composite(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let dh = x.dim(D::Minus1)?;
    let cos = Tensor::cat(&[cos, cos], D::Minus1)?.unsqueeze(1)?;
    let sin = Tensor::cat(&[sin, sin], D::Minus1)?.unsqueeze(1)?;
    let x1 = x.narrow(D::Minus1, 0, dh / 2)?;
    let x2 = x.narrow(D::Minus1, dh / 2, dh - dh / 2)?;
    let rot = Tensor::cat(&[&x2.neg()?, &x1], D::Minus1)?;
    x.broadcast_mul(&cos)? + rot.broadcast_mul(&sin)?
}

fn fusable(x: &Tensor, cos: &Tensor, sin: &Tensor) -> bool {
    if !supported("rope", &[x, cos, sin]) || cos.dims() != sin.dims() {
        return false;
    }
    match (x.dims(), cos.dims()) {
        (&[b, _, t, dh], &[cb, ct, h]) => {
            dh % 2 == 0 && h * 2 == dh && ct == t && (cb == b || cb == 1)
        }
        _ => false,
    }
}

/// `y = rope(x, cos, sign * sin)`: `sign` -1 is the inverse rotation (the backward).
struct Rope {
    sign: f64,
}

impl Kernel<3> for Rope {
    const NAME: &'static str = "fused-rope";

    fn run<T: Real>(&self, [(x, l), (c, lc), (s, _)]: Args<T, 3>) -> Out<T> {
        let (&[b, nh, t, dh], &[cb, _, h]) = (l.shape().dims(), lc.shape().dims()) else {
            bail!(
                "{}: expected x (B, H, T, Dh) and tables (B, T, Dh / 2)",
                self.op_name()
            );
        };
        if h * 2 != dh || (cb != b && cb != 1) {
            bail!(
                "{}: tables {:?} do not fit x {:?}",
                self.op_name(),
                lc.shape(),
                l.shape()
            );
        }
        let sign = T::from_f64(self.sign);
        let mut y = vec![T::zero(); x.len()];
        for_rows(&mut y, dh, |r, o| {
            let (bi, ti) = (r / (nh * t), r % t);
            let off = ((if cb == 1 { 0 } else { bi }) * t + ti) * h;
            let (cr, sr) = (&c[off..off + h], &s[off..off + h]);
            let xr = &x[r * dh..(r + 1) * dh];
            let (x1, x2) = xr.split_at(h);
            let (o1, o2) = o.split_at_mut(h);
            for i in 0..h {
                let si = sign * sr[i];
                o1[i] = x1[i] * cr[i] - x2[i] * si;
                o2[i] = x2[i] * cr[i] + x1[i] * si;
            }
        });
        Ok((y, l.shape().clone()))
    }
}

impl CustomOp3 for Rope {
    kernel_op!(3);

    fn bwd(
        &self,
        _x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let inverse = Rope { sign: -self.sign };
        let dx = grad.contiguous()?.apply_op3_no_bwd(cos, sin, &inverse)?;
        Ok((Some(dx), None, None))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::testutil::{assert_close, compare, finite_diff, inputs};
    use candle_core::{DType, Var};

    /// `(x shape, table batch)`: tables per sample, shared (batch 1), one token, one head.
    const CASES: &[(&[usize], usize)] = &[
        (&[2, 3, 5, 8], 2),
        (&[2, 2, 4, 6], 1),
        (&[1, 1, 1, 2], 1),
        (&[3, 1, 7, 16], 3),
    ];

    /// `[x, cos, sin]` with tables of angles `3 * randn`, as `rope_tables` makes them.
    fn case(i: usize, dt: DType) -> Result<Vec<Tensor>> {
        let (xs, cb) = CASES[i];
        let tab = [cb, xs[2], xs[3] / 2];
        let v = inputs(i as u64, &[xs, &tab], dt)?;
        let ang = (&v[1] * 3.0)?;
        Ok(vec![v[0].clone(), ang.cos()?, ang.sin()?])
    }

    fn fused(t: &[Tensor]) -> Result<Tensor> {
        rope(&t[0], &t[1], &t[2])
    }

    /// [`compare`] over `x` alone: the tables are constants (no gradient by design).
    #[test]
    fn matches_composite() -> Result<()> {
        for i in 0..CASES.len() {
            let v = case(i, DType::F32)?;
            let (c, s) = (v[1].clone(), v[2].clone());
            compare(&v[..1], &|t| rope(&t[0], &c, &s), &|t| {
                rope_composite(&t[0], &c, &s)
            })?;
            assert_close(&fused(&v)?, &reference(&v)?, 1e-5)?;
        }
        Ok(())
    }

    /// Rotation pair by pair, element by element, in f64.
    fn reference(v: &[Tensor]) -> Result<Tensor> {
        let x = v[0].to_dtype(DType::F64)?;
        let dims = x.dims().to_vec();
        let (b, nh, t, dh) = (dims[0], dims[1], dims[2], dims[3]);
        let h = dh / 2;
        let xs = x.flatten_all()?.to_vec1::<f64>()?;
        let c = v[1].to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
        let s = v[2].to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
        let cb = v[1].dim(0)?;
        let mut y = vec![0f64; xs.len()];
        for bi in 0..b {
            for hi in 0..nh {
                for ti in 0..t {
                    let r = ((bi * nh + hi) * t + ti) * dh;
                    let o = ((if cb == 1 { 0 } else { bi }) * t + ti) * h;
                    for i in 0..h {
                        let (a, bb) = (xs[r + i], xs[r + h + i]);
                        y[r + i] = a * c[o + i] - bb * s[o + i];
                        y[r + h + i] = bb * c[o + i] + a * s[o + i];
                    }
                }
            }
        }
        Tensor::from_vec(y, dims, x.device())?.to_dtype(v[0].dtype())
    }

    #[test]
    fn finite_differences_f64() -> Result<()> {
        for i in 0..CASES.len() {
            let v = case(i, DType::F64)?;
            let (c, s) = (v[1].clone(), v[2].clone());
            finite_diff(&v[..1], &|t| rope(&t[0], &c, &s))?;
        }
        Ok(())
    }

    #[test]
    fn tables_get_no_gradient_and_misfits_fall_back() -> Result<()> {
        let v = case(0, DType::F32)?;
        let c = Var::from_tensor(&v[1])?;
        let g = rope(&v[0], c.as_tensor(), &v[2])?.sum_all()?.backward()?;
        assert!(g.get(c.as_tensor()).is_none());
        // An odd head dim is not fusable: the composite reports the shape error.
        let x = inputs(5, &[&[1, 1, 2, 3]], DType::F32)?.remove(0);
        let t = inputs(6, &[&[1, 2, 1]], DType::F32)?.remove(0);
        assert!(rope(&x, &t, &t).is_err());
        Ok(())
    }
}
