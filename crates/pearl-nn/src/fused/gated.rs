//! Fused AdaLN gating: `gate * y` and the gated residual `x + gate * y`.
//!
//! `x`, `y` are (B, T, D) and `gate` is (B, D), broadcast over the T tokens without being
//! materialised. Exists because the composite (`unsqueeze` + `broadcast_mul` [+ add]) makes a
//! full-size temporary per op, and its backward reduces the broadcast gate gradient through
//! further temporaries; here forward and backward are one pass each.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use super::{for_batches, for_rows, slice, storage, supported, unpack, unsupported, Real};

fn fusable(ts: &[&Tensor], y: &Tensor, gate: &Tensor) -> Result<bool> {
    if !(supported(ts) && y.rank() == 3 && y.elem_count() > 0) {
        return Ok(false);
    }
    let (b, _, d) = y.dims3()?;
    Ok(gate.dims() == [b, d])
}

/// `gate * y` with `gate` (B, D) broadcast over the tokens of `y` (B, T, D).
pub fn gate_mul(y: &Tensor, gate: &Tensor) -> Result<Tensor> {
    if fusable(&[y, gate], y, gate)? {
        y.contiguous()?.apply_op2(&gate.contiguous()?, GateMul)
    } else {
        gate_mul_composite(y, gate)
    }
}

/// The differentiable composite expression of [`gate_mul`].
pub fn gate_mul_composite(y: &Tensor, gate: &Tensor) -> Result<Tensor> {
    y.broadcast_mul(&gate.unsqueeze(1)?)
}

/// `x + gate * y` with `gate` (B, D) broadcast over the tokens of `x`, `y` (B, T, D).
pub fn gated_residual(x: &Tensor, y: &Tensor, gate: &Tensor) -> Result<Tensor> {
    if fusable(&[x, y, gate], y, gate)? && x.dims() == y.dims() {
        x.contiguous()?
            .apply_op3(&y.contiguous()?, &gate.contiguous()?, GatedResidual)
    } else {
        gated_residual_composite(x, y, gate)
    }
}

/// The differentiable composite expression of [`gated_residual`].
pub fn gated_residual_composite(x: &Tensor, y: &Tensor, gate: &Tensor) -> Result<Tensor> {
    x + gate_mul_composite(y, gate)?
}

fn dims(op: &str, l: &Layout, lg: &Layout) -> Result<(usize, usize, usize)> {
    match (l.shape().dims(), lg.shape().dims()) {
        ([b, t, d], [b2, d2]) if b == b2 && d == d2 => Ok((*b, *t, *d)),
        (a, c) => candle_core::bail!("{op}: expected (B, T, D) and (B, D), got {a:?}, {c:?}"),
    }
}

/// `res + y * gate[b]` (`res` optional).
fn fwd<T: Real>(res: Option<&[T]>, y: &[T], gate: &[T], t: usize, d: usize) -> Vec<T> {
    let mut out = vec![T::zero(); y.len()];
    for_rows(&mut out, d, |r, o| {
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
    });
    out
}

/// Packed `[dy (B*T*D), dgate (B*D)]`.
fn bwd<T: Real>(y: &[T], gate: &[T], g: &[T], b: usize, t: usize, d: usize) -> Vec<T> {
    let n = y.len();
    let mut out = vec![T::zero(); n + b * d];
    let (dy, tail) = out.split_at_mut(n);
    let accs = for_batches(dy, b, t * d, d, |bi, o, acc| {
        let gt = &gate[bi * d..(bi + 1) * d];
        for ti in 0..t {
            let off = (bi * t + ti) * d;
            for j in 0..d {
                let gv = g[off + j];
                o[ti * d + j] = gv * gt[j];
                acc[j] += gv * y[off + j];
            }
        }
    });
    tail.copy_from_slice(&accs);
    out
}

fn packed_grads(y: &Tensor, gate: &Tensor, grad: &Tensor) -> Result<(Tensor, Tensor)> {
    let packed = y.apply_op3_no_bwd(gate, &grad.contiguous()?, &GateBwd)?;
    let g = unpack(&packed, &[y.shape(), gate.shape()])?;
    Ok((g[0].clone(), g[1].clone()))
}

struct GateMul;

impl CustomOp2 for GateMul {
    fn name(&self) -> &'static str {
        "fused-gate-mul"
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
            let name = GateMul.name();
            let (_, t, d) = dims(name, l1, l2)?;
            Ok(fwd(
                None,
                slice::<T>(s1, l1, name)?,
                slice::<T>(s2, l2, name)?,
                t,
                d,
            ))
        }
        match s1 {
            CpuStorage::F32(_) => Ok(storage(run::<f32>(s1, l1, s2, l2)?, l1.shape().clone())),
            CpuStorage::F64(_) => Ok(storage(run::<f64>(s1, l1, s2, l2)?, l1.shape().clone())),
            _ => unsupported(self.name(), s1),
        }
    }

    fn bwd(
        &self,
        y: &Tensor,
        gate: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dy, dgate) = packed_grads(y, gate, grad)?;
        Ok((Some(dy), Some(dgate)))
    }
}

struct GatedResidual;

impl CustomOp3 for GatedResidual {
    fn name(&self) -> &'static str {
        "fused-gated-residual"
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
            (s1, l1): (&CpuStorage, &Layout),
            (s2, l2): (&CpuStorage, &Layout),
            (s3, l3): (&CpuStorage, &Layout),
        ) -> Result<Vec<T>> {
            let name = GatedResidual.name();
            let (_, t, d) = dims(name, l2, l3)?;
            if l1.shape() != l2.shape() {
                candle_core::bail!("{name}: residual and branch shapes differ");
            }
            let x = slice::<T>(s1, l1, name)?;
            Ok(fwd(
                Some(x),
                slice::<T>(s2, l2, name)?,
                slice::<T>(s3, l3, name)?,
                t,
                d,
            ))
        }
        let args = ((s1, l1), (s2, l2), (s3, l3));
        match s1 {
            CpuStorage::F32(_) => Ok(storage(
                run::<f32>(args.0, args.1, args.2)?,
                l1.shape().clone(),
            )),
            CpuStorage::F64(_) => Ok(storage(
                run::<f64>(args.0, args.1, args.2)?,
                l1.shape().clone(),
            )),
            _ => unsupported(self.name(), s1),
        }
    }

    fn bwd(
        &self,
        _x: &Tensor,
        y: &Tensor,
        gate: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dy, dgate) = packed_grads(y, gate, grad)?;
        Ok((Some(grad.clone()), Some(dy), Some(dgate)))
    }
}

/// `(y, gate, dout) -> [dy, dgate]` packed.
struct GateBwd;

impl CustomOp3 for GateBwd {
    fn name(&self) -> &'static str {
        "fused-gate-bwd"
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
            (s1, l1): (&CpuStorage, &Layout),
            (s2, l2): (&CpuStorage, &Layout),
            (s3, l3): (&CpuStorage, &Layout),
        ) -> Result<Vec<T>> {
            let name = GateBwd.name();
            let (b, t, d) = dims(name, l1, l2)?;
            if l3.shape() != l1.shape() {
                candle_core::bail!("{name}: gradient shape mismatch");
            }
            let y = slice::<T>(s1, l1, name)?;
            let gate = slice::<T>(s2, l2, name)?;
            let g = slice::<T>(s3, l3, name)?;
            Ok(bwd(y, gate, g, b, t, d))
        }
        let n = l1.shape().elem_count() + l2.shape().elem_count();
        let args = ((s1, l1), (s2, l2), (s3, l3));
        match s1 {
            CpuStorage::F32(_) => Ok(storage(run::<f32>(args.0, args.1, args.2)?, n)),
            CpuStorage::F64(_) => Ok(storage(run::<f64>(args.0, args.1, args.2)?, n)),
            _ => unsupported(self.name(), s1),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::testutil::{compare, finite_diff, randn};
    use candle_core::DType;

    const SHAPES: &[(usize, usize, usize)] = &[(2, 3, 16), (1, 1, 7), (3, 5, 13), (1, 9, 1)];

    #[test]
    fn matches_composite() -> Result<()> {
        for (i, &(b, t, d)) in SHAPES.iter().enumerate() {
            let i = i as u64;
            let x = randn(i, &[b, t, d], DType::F32)?;
            let y = randn(10 + i, &[b, t, d], DType::F32)?;
            let g = randn(20 + i, &[b, d], DType::F32)?;
            compare(
                &[y.clone(), g.clone()],
                &|v| gate_mul(&v[0], &v[1]),
                &|v| gate_mul_composite(&v[0], &v[1]),
                1e-5,
                1e-4,
            )?;
            compare(
                &[x, y, g],
                &|v| gated_residual(&v[0], &v[1], &v[2]),
                &|v| gated_residual_composite(&v[0], &v[1], &v[2]),
                1e-5,
                1e-4,
            )?;
        }
        Ok(())
    }

    #[test]
    fn finite_differences_f64() -> Result<()> {
        for (i, &(b, t, d)) in SHAPES.iter().enumerate() {
            let i = i as u64;
            let x = randn(i, &[b, t, d], DType::F64)?;
            let y = randn(10 + i, &[b, t, d], DType::F64)?;
            let g = randn(20 + i, &[b, d], DType::F64)?;
            finite_diff(&[y.clone(), g.clone()], &|v| gate_mul(&v[0], &v[1]))?;
            finite_diff(&[x, y, g], &|v| gated_residual(&v[0], &v[1], &v[2]))?;
        }
        Ok(())
    }
}
