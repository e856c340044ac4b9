//! Fused AdaLN modulation `x * (1 + scale) + shift` (DiT).
//!
//! `x` is (B, T, D), `shift` / `scale` are (B, D) and broadcast over the T tokens without
//! being materialised. Exists because the composite (`unsqueeze`, `+ 1`, `broadcast_mul`,
//! `broadcast_add`) makes two full-size temporaries per call and its backward several more
//! (broadcast binary ops were the largest item of the CPU training profile).

use candle_core::{CustomOp3, Result, Tensor};

use super::kernel::{
    all3, btd, btd_fusable, btd_grad, fused3, kernel_op, packed_grads, Args, Kernel, Out,
};
use super::{for_batches, packed, rows, Real};

/// `x * (1 + scale) + shift`; fused on the CPU for f32/f64 when `x` is (B, T, D) and
/// `shift`, `scale` are (B, D); the composite expression otherwise.
pub fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Result<Tensor> {
    fused3(
        btd_fusable("modulate", &[x, shift, scale], x, &[shift, scale])?.then_some(Modulate),
        (x, shift, scale),
        || modulate_composite(x, shift, scale),
    )
}

/// The differentiable composite expression.
pub fn modulate_composite(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Result<Tensor> {
    let scale = (scale.unsqueeze(1)? + 1.0)?;
    x.broadcast_mul(&scale)?.broadcast_add(&shift.unsqueeze(1)?)
}

fn fwd<T: Real>(x: &[T], shift: &[T], scale: &[T], t: usize, d: usize) -> Vec<T> {
    rows(x.len(), d, |r, o| {
        let bo = (r / t) * d;
        let xr = &x[r * d..(r + 1) * d];
        for j in 0..d {
            o[j] = xr[j] * (T::one() + scale[bo + j]) + shift[bo + j];
        }
    })
}

/// Packed `[dx (B*T*D), dshift (B*D), dscale (B*D)]`.
fn bwd<T: Real>(x: &[T], scale: &[T], g: &[T], b: usize, t: usize, d: usize) -> Vec<T> {
    let bd = b * d;
    packed(x.len(), 2 * bd, |dx| {
        let accs = for_batches(dx, b, t * d, 2 * d, |bi, o, acc| {
            let sc = &scale[bi * d..(bi + 1) * d];
            for ti in 0..t {
                let off = (bi * t + ti) * d;
                for j in 0..d {
                    let gv = g[off + j];
                    o[ti * d + j] = gv * (T::one() + sc[j]);
                    acc[j] += gv;
                    acc[d + j] += gv * x[off + j];
                }
            }
        });
        let mut tail = vec![T::zero(); 2 * bd];
        for bi in 0..b {
            let a = &accs[bi * 2 * d..(bi + 1) * 2 * d];
            tail[bi * d..(bi + 1) * d].copy_from_slice(&a[..d]);
            tail[bd + bi * d..bd + (bi + 1) * d].copy_from_slice(&a[d..]);
        }
        tail
    })
}

struct Modulate;

impl Kernel<3> for Modulate {
    const NAME: &'static str = "fused-modulate";

    fn run<T: Real>(&self, [(x, l), (shift, l2), (scale, l3)]: Args<T, 3>) -> Out<T> {
        let (_, t, d) = btd(self.op_name(), l, l2)?;
        btd(self.op_name(), l, l3)?;
        Ok((fwd(x, shift, scale, t, d), l.shape().clone()))
    }
}

impl CustomOp3 for Modulate {
    kernel_op!(3);

    fn bwd(
        &self,
        x: &Tensor,
        shift: &Tensor,
        scale: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let shapes = [x.shape(), shift.shape(), scale.shape()];
        Ok(all3(packed_grads((x, scale), grad, &ModulateBwd, shapes)?))
    }
}

/// `(x, scale, dy) -> [dx, dshift, dscale]` packed.
struct ModulateBwd;

impl Kernel<3> for ModulateBwd {
    const NAME: &'static str = "fused-modulate-bwd";

    fn run<T: Real>(&self, [(x, l), (scale, l2), (g, l3)]: Args<T, 3>) -> Out<T> {
        let (b, t, d) = btd_grad(self.op_name(), l, l2, l3)?;
        let n = l.shape().elem_count() + 2 * l2.shape().elem_count();
        Ok((bwd(x, scale, g, b, t, d), n.into()))
    }
}

impl CustomOp3 for ModulateBwd {
    kernel_op!(3);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::testutil::{assert_close, btd_cases, compare, finite_diff, randn};
    use candle_core::DType;

    /// `[x (B, T, D), shift (B, D), scale (B, D)]` (seeds `i`, `10 + i`, `20 + i`) per shape.
    fn cases(dt: DType) -> Result<Vec<Vec<Tensor>>> {
        btd_cases(dt, &[true, false, false])
    }

    fn fused(v: &[Tensor]) -> Result<Tensor> {
        modulate(&v[0], &v[1], &v[2])
    }

    #[test]
    fn matches_composite() -> Result<()> {
        for v in cases(DType::F32)? {
            compare(&v, &fused, &|v| modulate_composite(&v[0], &v[1], &v[2]))?;
        }
        Ok(())
    }

    #[test]
    fn finite_differences_f64() -> Result<()> {
        for v in cases(DType::F64)? {
            finite_diff(&v, &fused)?;
        }
        Ok(())
    }

    #[test]
    fn chunked_modulation_vectors() -> Result<()> {
        // Callers pass `chunk`s of one (B, n * D) tensor: non-contiguous views.
        let m = randn(3, &[2, 3 * 8], DType::F32)?.chunk(3, 1)?;
        let x = randn(4, &[2, 5, 8], DType::F32)?;
        let a = modulate(&x, &m[0], &m[1])?;
        let c = modulate_composite(&x, &m[0], &m[1])?;
        assert_close(&a, &c, 1e-6)
    }
}
