//! Fused AdaLN gating: `gate * y` and the gated residual `x + gate * y`.
//!
//! `x`, `y` are (B, T, D) and `gate` is (B, D), broadcast over the T tokens without being
//! materialised. Exists because the composite (`unsqueeze` + `broadcast_mul` [+ add]) makes a
//! full-size temporary per op, and its backward reduces the broadcast gate gradient through
//! further temporaries; here forward and backward are one pass each.

use candle_core::{CustomOp2, CustomOp3, Result, Tensor};

use super::kernel::{
    btd, btd_fusable, btd_grad, fused2, fused3, kernel_op, packed_grads, same_shape, Args, Kernel,
    Out,
};
use super::{for_batches, packed, rows, Real};

/// `gate * y` with `gate` (B, D) broadcast over the tokens of `y` (B, T, D).
pub fn gate_mul(y: &Tensor, gate: &Tensor) -> Result<Tensor> {
    fused2(
        btd_fusable("gated", &[y, gate], y, &[gate])?.then_some(GateMul),
        (y, gate),
        || gate_mul_composite(y, gate),
    )
}

/// The differentiable composite expression of [`gate_mul`].
pub fn gate_mul_composite(y: &Tensor, gate: &Tensor) -> Result<Tensor> {
    y.broadcast_mul(&gate.unsqueeze(1)?)
}

/// `x + gate * y` with `gate` (B, D) broadcast over the tokens of `x`, `y` (B, T, D).
pub fn gated_residual(x: &Tensor, y: &Tensor, gate: &Tensor) -> Result<Tensor> {
    fused3(
        (btd_fusable("gated", &[x, y, gate], y, &[gate])? && x.dims() == y.dims())
            .then_some(GatedResidual),
        (x, y, gate),
        || gated_residual_composite(x, y, gate),
    )
}

/// The differentiable composite expression of [`gated_residual`].
pub fn gated_residual_composite(x: &Tensor, y: &Tensor, gate: &Tensor) -> Result<Tensor> {
    x + gate_mul_composite(y, gate)?
}

/// `res + y * gate[b]` (`res` optional).
fn fwd<T: Real>(res: Option<&[T]>, y: &[T], gate: &[T], t: usize, d: usize) -> Vec<T> {
    rows(y.len(), d, |r, o| {
        let go = (r / t) * d;
        let yr = &y[r * d..(r + 1) * d];
        match res {
            Some(x) => {
                let xr = &x[r * d..(r + 1) * d];
                for j in 0..d {
                    o[j] = xr[j] + yr[j] * gate[go + j];
                }
            }
            None => {
                for j in 0..d {
                    o[j] = yr[j] * gate[go + j];
                }
            }
        }
    })
}

/// Packed `[dy (B*T*D), dgate (B*D)]`.
fn bwd<T: Real>(y: &[T], gate: &[T], g: &[T], b: usize, t: usize, d: usize) -> Vec<T> {
    packed(y.len(), b * d, |dy| {
        for_batches(dy, b, t * d, d, |bi, o, acc| {
            let gt = &gate[bi * d..(bi + 1) * d];
            for ti in 0..t {
                let off = (bi * t + ti) * d;
                for j in 0..d {
                    let gv = g[off + j];
                    o[ti * d + j] = gv * gt[j];
                    acc[j] += gv * y[off + j];
                }
            }
        })
    })
}

/// `(dy, dgate)`.
fn grads(y: &Tensor, gate: &Tensor, grad: &Tensor) -> Result<[Tensor; 2]> {
    packed_grads((y, gate), grad, &GateBwd, [y.shape(), gate.shape()])
}

struct GateMul;

impl Kernel<2> for GateMul {
    const NAME: &'static str = "fused-gate-mul";

    fn run<T: Real>(&self, [(y, l), (gate, lg)]: Args<T, 2>) -> Out<T> {
        let (_, t, d) = btd(self.op_name(), l, lg)?;
        Ok((fwd(None, y, gate, t, d), l.shape().clone()))
    }
}

impl CustomOp2 for GateMul {
    kernel_op!(2);

    fn bwd(
        &self,
        y: &Tensor,
        gate: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let [dy, dgate] = grads(y, gate, grad)?;
        Ok((Some(dy), Some(dgate)))
    }
}

struct GatedResidual;

impl Kernel<3> for GatedResidual {
    const NAME: &'static str = "fused-gated-residual";

    fn run<T: Real>(&self, [(x, l), (y, ly), (gate, lg)]: Args<T, 3>) -> Out<T> {
        let name = self.op_name();
        let (_, t, d) = btd(name, ly, lg)?;
        same_shape(name, l, ly, "residual and branch shapes differ")?;
        Ok((fwd(Some(x), y, gate, t, d), l.shape().clone()))
    }
}

impl CustomOp3 for GatedResidual {
    kernel_op!(3);

    fn bwd(
        &self,
        _x: &Tensor,
        y: &Tensor,
        gate: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let [dy, dgate] = grads(y, gate, grad)?;
        Ok((Some(grad.clone()), Some(dy), Some(dgate)))
    }
}

/// `(y, gate, dout) -> [dy, dgate]` packed.
struct GateBwd;

impl Kernel<3> for GateBwd {
    const NAME: &'static str = "fused-gate-bwd";

    fn run<T: Real>(&self, [(y, l), (gate, lg), (g, l3)]: Args<T, 3>) -> Out<T> {
        let (b, t, d) = btd_grad(self.op_name(), l, lg, l3)?;
        let n = l.shape().elem_count() + lg.shape().elem_count();
        Ok((bwd(y, gate, g, b, t, d), n.into()))
    }
}

impl CustomOp3 for GateBwd {
    kernel_op!(3);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::testutil::{btd_cases, compare, finite_diff};
    use candle_core::DType;

    /// `[x (B, T, D), y (B, T, D), gate (B, D)]` (seeds `i`, `10 + i`, `20 + i`) per shape.
    fn cases(dt: DType) -> Result<Vec<Vec<Tensor>>> {
        btd_cases(dt, &[true, true, false])
    }

    fn mul(v: &[Tensor]) -> Result<Tensor> {
        gate_mul(&v[0], &v[1])
    }

    fn residual(v: &[Tensor]) -> Result<Tensor> {
        gated_residual(&v[0], &v[1], &v[2])
    }

    #[test]
    fn matches_composite() -> Result<()> {
        for v in cases(DType::F32)? {
            compare(&v[1..], &mul, &|v| gate_mul_composite(&v[0], &v[1]))?;
            compare(&v, &residual, &|v| {
                gated_residual_composite(&v[0], &v[1], &v[2])
            })?;
        }
        Ok(())
    }

    #[test]
    fn finite_differences_f64() -> Result<()> {
        for v in cases(DType::F64)? {
            finite_diff(&v[1..], &mul)?;
            finite_diff(&v, &residual)?;
        }
        Ok(())
    }
}
