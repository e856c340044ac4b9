//! Fused AdaLN modulation `x * (1 + scale) + shift` (DiT).
//!
//! `x` is (B, T, D), `shift` / `scale` are (B, D) and broadcast over the T tokens without
//! being materialised. Exists because the composite (`unsqueeze`, `+ 1`, `broadcast_mul`,
//! `broadcast_add`) makes two full-size temporaries per call and its backward several more
//! (broadcast binary ops were the largest item of the CPU training profile).

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::{for_batches, for_rows, slice, storage, supported, unpack, unsupported, Real};

/// `x * (1 + scale) + shift`; fused on the CPU for f32/f64 when `x` is (B, T, D) and
/// `shift`, `scale` are (B, D); the composite expression otherwise.
pub fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Result<Tensor> {
    if supported(&[x, shift, scale]) && x.rank() == 3 && x.elem_count() > 0 {
        let (b, _, d) = x.dims3()?;
        if shift.dims() == [b, d] && scale.dims() == [b, d] {
            return x
                .contiguous()?
                .apply_op3(&shift.contiguous()?, &scale.contiguous()?, Modulate);
        }
    }
    modulate_composite(x, shift, scale)
}

/// The differentiable composite expression.
pub fn modulate_composite(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Result<Tensor> {
    let scale = (scale.unsqueeze(1)? + 1.0)?;
    x.broadcast_mul(&scale)?.broadcast_add(&shift.unsqueeze(1)?)
}

fn dims(op: &str, l: &Layout, lb: &Layout) -> Result<(usize, usize, usize)> {
    match (l.shape().dims(), lb.shape().dims()) {
        ([b, t, d], [b2, d2]) if b == b2 && d == d2 => Ok((*b, *t, *d)),
        (a, c) => candle_core::bail!("{op}: expected (B, T, D) and (B, D), got {a:?}, {c:?}"),
    }
}

fn fwd<T: Real>(x: &[T], shift: &[T], scale: &[T], t: usize, d: usize) -> Vec<T> {
    let mut out = vec![T::zero(); x.len()];
    for_rows(&mut out, d, |r, o| {
        let bo = (r / t) * d;
        let xr = &x[r * d..(r + 1) * d];
        for j in 0..d {
            o[j] = xr[j] * (T::one() + scale[bo + j]) + shift[bo + j];
        }
    });
    out
}

/// Packed `[dx (B*T*D), dshift (B*D), dscale (B*D)]`.
fn bwd<T: Real>(x: &[T], scale: &[T], g: &[T], b: usize, t: usize, d: usize) -> Vec<T> {
    let (n, bd) = (x.len(), b * d);
    let mut out = vec![T::zero(); n + 2 * bd];
    let (dx, tail) = out.split_at_mut(n);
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
    for bi in 0..b {
        let a = &accs[bi * 2 * d..(bi + 1) * 2 * d];
        tail[bi * d..(bi + 1) * d].copy_from_slice(&a[..d]);
        tail[bd + bi * d..bd + (bi + 1) * d].copy_from_slice(&a[d..]);
    }
    out
}

struct Modulate;

impl CustomOp3 for Modulate {
    fn name(&self) -> &'static str {
        "fused-modulate"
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
            let name = Modulate.name();
            let (_, t, d) = dims(name, l1, l2)?;
            dims(name, l1, l3)?;
            let x = slice::<T>(s1, l1, name)?;
            let shift = slice::<T>(s2, l2, name)?;
            let scale = slice::<T>(s3, l3, name)?;
            Ok(fwd(x, shift, scale, t, d))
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
        x: &Tensor,
        shift: &Tensor,
        scale: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let packed = x.apply_op3_no_bwd(scale, &grad.contiguous()?, &ModulateBwd)?;
        let g = unpack(&packed, &[x.shape(), shift.shape(), scale.shape()])?;
        Ok((Some(g[0].clone()), Some(g[1].clone()), Some(g[2].clone())))
    }
}

/// `(x, scale, dy) -> [dx, dshift, dscale]` packed.
struct ModulateBwd;

impl CustomOp3 for ModulateBwd {
    fn name(&self) -> &'static str {
        "fused-modulate-bwd"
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
            let name = ModulateBwd.name();
            let (b, t, d) = dims(name, l1, l2)?;
            if l3.shape() != l1.shape() {
                candle_core::bail!("{name}: gradient shape mismatch");
            }
            let x = slice::<T>(s1, l1, name)?;
            let scale = slice::<T>(s2, l2, name)?;
            let g = slice::<T>(s3, l3, name)?;
            Ok(bwd(x, scale, g, b, t, d))
        }
        let n = l1.shape().elem_count() + 2 * l2.shape().elem_count();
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
            let sh = randn(10 + i, &[b, d], DType::F32)?;
            let sc = randn(20 + i, &[b, d], DType::F32)?;
            compare(
                &[x, sh, sc],
                &|v| modulate(&v[0], &v[1], &v[2]),
                &|v| modulate_composite(&v[0], &v[1], &v[2]),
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
            let sh = randn(10 + i, &[b, d], DType::F64)?;
            let sc = randn(20 + i, &[b, d], DType::F64)?;
            finite_diff(&[x, sh, sc], &|v| modulate(&v[0], &v[1], &v[2]))?;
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
        assert!(crate::fused::testutil::max_rel(&a, &c)? < 1e-6);
        Ok(())
    }
}
