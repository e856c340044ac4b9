//! Fused scaled-dot-product attention: `softmax(Q K^T * scale + mask) V`, all heads in one op.
//!
//! `q`: (B, H, Tq, Dh), `k`: (B, H, Tk, Dh), `v`: (B, H, Tk, Dv); the additive `mask` is
//! broadcastable to (B, H, Tq, Tk) and is treated as a constant (no gradient). Exists because
//! the composite (scale, two matmuls with transposed copies, broadcast mask add, composite
//! softmax) materialises several (B, H, Tq, Tk) temporaries and its backward more; here the
//! attention matrix lives only per (batch, head) in scratch and the backward recomputes it
//! (flash-attention style) instead of storing it.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor, D};

use super::softmax::softmax_row;
use super::{for_rows, slice, storage, supported, unpack, unsupported, Real};

/// Attention with an optional additive mask; fused on the CPU for f32/f64, composite
/// otherwise (also when the mask itself requires a gradient).
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    scale: f64,
) -> Result<Tensor> {
    if let Some(op) = plan(q, k, v, mask, scale)? {
        return q
            .contiguous()?
            .apply_op3(&k.contiguous()?, &v.contiguous()?, op);
    }
    attention_composite(q, k, v, mask, scale)
}

/// The differentiable composite expression.
pub fn attention_composite(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    scale: f64,
) -> Result<Tensor> {
    let q = (q.contiguous()? * scale)?;
    let mut att = q.matmul(&k.contiguous()?.transpose(2, 3)?.contiguous()?)?;
    if let Some(m) = mask {
        att = att.broadcast_add(&m.to_dtype(att.dtype())?)?;
    }
    candle_nn::ops::softmax(&att, D::Minus1)?.matmul(&v.contiguous()?)
}

/// The fused op for these inputs, or `None` where the composite must be used.
fn plan(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    scale: f64,
) -> Result<Option<Attention>> {
    if !supported(&[q, k, v]) || q.rank() != 4 || k.rank() != 4 || v.rank() != 4 {
        return Ok(None);
    }
    let (b, h, tq, dh) = q.dims4()?;
    let (kb, kh, tk, kd) = k.dims4()?;
    let (vb, vh, vt, _) = v.dims4()?;
    if (kb, kh, kd) != (b, h, dh) || (vb, vh, vt) != (b, h, tk) || tk == 0 {
        return Ok(None);
    }
    let mask = match mask {
        None => None,
        Some(m) => {
            if m.track_op() || m.rank() > 4 || !m.device().is_cpu() {
                return Ok(None);
            }
            let mut dims = vec![1; 4 - m.rank()];
            dims.extend_from_slice(m.dims());
            let target = [b, h, tq, tk];
            if dims.iter().zip(target).any(|(&md, t)| md != 1 && md != t) {
                return Ok(None);
            }
            let t = m
                .to_dtype(q.dtype())?
                .reshape(dims.as_slice())?
                .contiguous()?;
            let mut strides = [0usize; 4];
            let mut s = 1;
            for i in (0..4).rev() {
                strides[i] = if dims[i] == 1 { 0 } else { s };
                s *= dims[i];
            }
            Some(Mask { t, strides })
        }
    };
    Ok(Some(Attention { scale, mask }))
}

#[derive(Clone)]
struct Mask {
    /// Contiguous, rank 4 (size-1 dims broadcast).
    t: Tensor,
    /// Element strides per (B, H, Tq, Tk) index; 0 on broadcast dims.
    strides: [usize; 4],
}

struct Attention {
    scale: f64,
    mask: Option<Mask>,
}

#[derive(Clone, Copy)]
struct Dims {
    b: usize,
    h: usize,
    tq: usize,
    tk: usize,
    dh: usize,
    dv: usize,
}

fn dims(op: &str, lq: &Layout, lk: &Layout, lv: &Layout) -> Result<Dims> {
    match (lq.shape().dims(), lk.shape().dims(), lv.shape().dims()) {
        (&[b, h, tq, dh], &[kb, kh, tk, kd], &[vb, vh, vt, dv])
            if (kb, kh, kd) == (b, h, dh) && (vb, vh, vt) == (b, h, tk) =>
        {
            Ok(Dims {
                b,
                h,
                tq,
                tk,
                dh,
                dv,
            })
        }
        (a, c, e) => candle_core::bail!("{op}: bad q/k/v shapes {a:?} {c:?} {e:?}"),
    }
}

/// Runs `f(mask_slice)` with the mask's CPU data (empty when there is no mask).
fn with_mask<T: Real, R>(mask: &Option<Mask>, op: &str, f: impl FnOnce(&[T]) -> R) -> Result<R> {
    match mask {
        None => Ok(f(&[])),
        Some(m) => {
            let (s, l) = m.t.storage_and_layout();
            match &*s {
                Storage::Cpu(cs) => Ok(f(slice::<T>(cs, l, op)?)),
                _ => candle_core::bail!("{op}: mask must be on the CPU"),
            }
        }
    }
}

/// Attention probabilities of query row `i` of head `bh` into `p` (length Tk).
#[allow(clippy::too_many_arguments)]
#[inline]
fn probs<T: Real>(
    qi: &[T],
    kb: &[T],
    mask: &[T],
    ms: Option<[usize; 4]>,
    (bi, hi, i): (usize, usize, usize),
    dm: Dims,
    scale: T,
    s: &mut [T],
    p: &mut [T],
) {
    for j in 0..dm.tk {
        let kj = &kb[j * dm.dh..(j + 1) * dm.dh];
        let mut dot = T::zero();
        for e in 0..dm.dh {
            dot += qi[e] * kj[e];
        }
        let mut v = dot * scale;
        if let Some(st) = ms {
            v += mask[bi * st[0] + hi * st[1] + i * st[2] + j * st[3]];
        }
        s[j] = v;
    }
    softmax_row(s, p);
}

fn fwd<T: Real>(
    q: &[T],
    k: &[T],
    v: &[T],
    mask: &[T],
    ms: Option<[usize; 4]>,
    dm: Dims,
    scale: f64,
) -> Vec<T> {
    let scale = T::from_f64(scale);
    let row = dm.tq * dm.dv;
    let mut out = vec![T::zero(); dm.b * dm.h * row];
    for_rows(&mut out, row, |bh, o| {
        let (bi, hi) = (bh / dm.h, bh % dm.h);
        let qb = &q[bh * dm.tq * dm.dh..(bh + 1) * dm.tq * dm.dh];
        let kb = &k[bh * dm.tk * dm.dh..(bh + 1) * dm.tk * dm.dh];
        let vb = &v[bh * dm.tk * dm.dv..(bh + 1) * dm.tk * dm.dv];
        let mut s = vec![T::zero(); dm.tk];
        let mut p = vec![T::zero(); dm.tk];
        for i in 0..dm.tq {
            let qi = &qb[i * dm.dh..(i + 1) * dm.dh];
            probs(qi, kb, mask, ms, (bi, hi, i), dm, scale, &mut s, &mut p);
            let oi = &mut o[i * dm.dv..(i + 1) * dm.dv];
            for j in 0..dm.tk {
                let vj = &vb[j * dm.dv..(j + 1) * dm.dv];
                for e in 0..dm.dv {
                    oi[e] += p[j] * vj[e];
                }
            }
        }
    });
    out
}

/// Packed `[dq, dk, dv]`.
#[allow(clippy::too_many_arguments)]
fn bwd<T: Real>(
    q: &[T],
    k: &[T],
    v: &[T],
    g: &[T],
    mask: &[T],
    ms: Option<[usize; 4]>,
    dm: Dims,
    scale: f64,
) -> Vec<T> {
    let scale = T::from_f64(scale);
    let (nq, nk, nv) = (dm.tq * dm.dh, dm.tk * dm.dh, dm.tk * dm.dv);
    let row = nq + nk + nv;
    let bh_n = dm.b * dm.h;
    let mut tmp = vec![T::zero(); bh_n * row];
    for_rows(&mut tmp, row, |bh, o| {
        let (bi, hi) = (bh / dm.h, bh % dm.h);
        let qb = &q[bh * nq..(bh + 1) * nq];
        let kb = &k[bh * nk..(bh + 1) * nk];
        let vb = &v[bh * nv..(bh + 1) * nv];
        let gb = &g[bh * dm.tq * dm.dv..(bh + 1) * dm.tq * dm.dv];
        let (dq, rest) = o.split_at_mut(nq);
        let (dk, dvv) = rest.split_at_mut(nk);
        let mut s = vec![T::zero(); dm.tk];
        let mut p = vec![T::zero(); dm.tk];
        let mut ds = vec![T::zero(); dm.tk];
        for i in 0..dm.tq {
            let qi = &qb[i * dm.dh..(i + 1) * dm.dh];
            let gi = &gb[i * dm.dv..(i + 1) * dm.dv];
            probs(qi, kb, mask, ms, (bi, hi, i), dm, scale, &mut s, &mut p);
            // dP_ij = g_i . v_j ; D_i = sum_j P_ij dP_ij
            let mut di = T::zero();
            for j in 0..dm.tk {
                let vj = &vb[j * dm.dv..(j + 1) * dm.dv];
                let mut dp = T::zero();
                for e in 0..dm.dv {
                    dp += gi[e] * vj[e];
                }
                ds[j] = dp;
                di += p[j] * dp;
            }
            let dqi = &mut dq[i * dm.dh..(i + 1) * dm.dh];
            for j in 0..dm.tk {
                let dsj = p[j] * (ds[j] - di) * scale;
                let kj = &kb[j * dm.dh..(j + 1) * dm.dh];
                let dkj = &mut dk[j * dm.dh..(j + 1) * dm.dh];
                for e in 0..dm.dh {
                    dqi[e] += dsj * kj[e];
                    dkj[e] += dsj * qi[e];
                }
                let dvj = &mut dvv[j * dm.dv..(j + 1) * dm.dv];
                for e in 0..dm.dv {
                    dvj[e] += p[j] * gi[e];
                }
            }
        }
    });
    let mut out = vec![T::zero(); bh_n * row];
    for bh in 0..bh_n {
        let src = &tmp[bh * row..(bh + 1) * row];
        out[bh * nq..(bh + 1) * nq].copy_from_slice(&src[..nq]);
        let ko = bh_n * nq;
        out[ko + bh * nk..ko + (bh + 1) * nk].copy_from_slice(&src[nq..nq + nk]);
        let vo = bh_n * (nq + nk);
        out[vo + bh * nv..vo + (bh + 1) * nv].copy_from_slice(&src[nq + nk..]);
    }
    out
}

impl CustomOp3 for Attention {
    fn name(&self) -> &'static str {
        "fused-attention"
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
            op: &Attention,
            (s1, l1): (&CpuStorage, &Layout),
            (s2, l2): (&CpuStorage, &Layout),
            (s3, l3): (&CpuStorage, &Layout),
        ) -> Result<(Vec<T>, Dims)> {
            let name = op.name();
            let dm = dims(name, l1, l2, l3)?;
            let (q, k, v) = (
                slice::<T>(s1, l1, name)?,
                slice::<T>(s2, l2, name)?,
                slice::<T>(s3, l3, name)?,
            );
            let ms = op.mask.as_ref().map(|m| m.strides);
            let out = with_mask(&op.mask, name, |m: &[T]| fwd(q, k, v, m, ms, dm, op.scale))?;
            Ok((out, dm))
        }
        let args = ((s1, l1), (s2, l2), (s3, l3));
        let shape = |d: Dims| Shape::from((d.b, d.h, d.tq, d.dv));
        match s1 {
            CpuStorage::F32(_) => {
                let (o, d) = run::<f32>(self, args.0, args.1, args.2)?;
                Ok(storage(o, shape(d)))
            }
            CpuStorage::F64(_) => {
                let (o, d) = run::<f64>(self, args.0, args.1, args.2)?;
                Ok(storage(o, shape(d)))
            }
            _ => unsupported(self.name(), s1),
        }
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let op = AttentionBwd {
            scale: self.scale,
            mask: self.mask.clone(),
            grad: grad.contiguous()?,
        };
        let packed = q.apply_op3_no_bwd(k, v, &op)?;
        let g = unpack(&packed, &[q.shape(), k.shape(), v.shape()])?;
        Ok((Some(g[0].clone()), Some(g[1].clone()), Some(g[2].clone())))
    }
}

/// `(q, k, v)` plus the output gradient -> packed `[dq, dk, dv]`.
struct AttentionBwd {
    scale: f64,
    mask: Option<Mask>,
    grad: Tensor,
}

impl CustomOp3 for AttentionBwd {
    fn name(&self) -> &'static str {
        "fused-attention-bwd"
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
            op: &AttentionBwd,
            (s1, l1): (&CpuStorage, &Layout),
            (s2, l2): (&CpuStorage, &Layout),
            (s3, l3): (&CpuStorage, &Layout),
        ) -> Result<Vec<T>> {
            let name = op.name();
            let dm = dims(name, l1, l2, l3)?;
            let (q, k, v) = (
                slice::<T>(s1, l1, name)?,
                slice::<T>(s2, l2, name)?,
                slice::<T>(s3, l3, name)?,
            );
            if op.grad.dims() != [dm.b, dm.h, dm.tq, dm.dv] {
                candle_core::bail!("{name}: gradient shape mismatch");
            }
            let (gs, gl) = op.grad.storage_and_layout();
            let g = match &*gs {
                Storage::Cpu(cs) => slice::<T>(cs, gl, name)?,
                _ => candle_core::bail!("{name}: gradient must be on the CPU"),
            };
            let ms = op.mask.as_ref().map(|m| m.strides);
            with_mask(&op.mask, name, |m: &[T]| {
                bwd(q, k, v, g, m, ms, dm, op.scale)
            })
        }
        let n = l1.shape().elem_count() + l2.shape().elem_count() + l3.shape().elem_count();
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

    /// (B, H, Tq, Tk, Dh, Dv)
    const SHAPES: &[(usize, usize, usize, usize, usize, usize)] = &[
        (2, 2, 3, 5, 4, 4),
        (1, 1, 1, 1, 3, 3),
        (1, 3, 4, 7, 5, 6),
        (2, 1, 6, 2, 1, 9),
    ];

    fn masks(
        seed: u64,
        (b, h, tq, tk): (usize, usize, usize, usize),
        dtype: DType,
    ) -> Result<Vec<Option<Tensor>>> {
        let dev = candle_core::Device::Cpu;
        let neg = crate::attention::MASK_NEG as f64;
        // Key padding (B, 1, 1, Tk) with the last key masked, a causal-ish (Tq, Tk) mask
        // and a full random (B, H, Tq, Tk) additive bias.
        let pad: Vec<f64> = (0..b * tk)
            .map(|i| if tk > 1 && i % tk == tk - 1 { neg } else { 0.0 })
            .collect();
        let pad = Tensor::from_vec(pad, (b, 1, 1, tk), &dev)?.to_dtype(dtype)?;
        let causal: Vec<f64> = (0..tq * tk)
            .map(|i| if i % tk > i / tk { neg } else { 0.0 })
            .collect();
        let causal = Tensor::from_vec(causal, (tq, tk), &dev)?.to_dtype(dtype)?;
        let bias = randn(seed, &[b, h, tq, tk], dtype)?;
        Ok(vec![None, Some(pad), Some(causal), Some(bias)])
    }

    #[test]
    fn matches_composite() -> Result<()> {
        for (i, &(b, h, tq, tk, dh, dv)) in SHAPES.iter().enumerate() {
            let i = i as u64;
            let q = randn(i, &[b, h, tq, dh], DType::F32)?;
            let k = randn(10 + i, &[b, h, tk, dh], DType::F32)?;
            let v = randn(20 + i, &[b, h, tk, dv], DType::F32)?;
            let scale = 1.0 / (dh as f64).sqrt();
            for m in masks(30 + i, (b, h, tq, tk), DType::F32)? {
                compare(
                    &[q.clone(), k.clone(), v.clone()],
                    &|t| attention(&t[0], &t[1], &t[2], m.as_ref(), scale),
                    &|t| attention_composite(&t[0], &t[1], &t[2], m.as_ref(), scale),
                    1e-5,
                    1e-4,
                )?;
            }
        }
        Ok(())
    }

    #[test]
    fn finite_differences_f64() -> Result<()> {
        for (i, &(b, h, tq, tk, dh, dv)) in SHAPES.iter().enumerate() {
            let i = i as u64;
            let q = randn(i, &[b, h, tq, dh], DType::F64)?;
            let k = randn(10 + i, &[b, h, tk, dh], DType::F64)?;
            let v = randn(20 + i, &[b, h, tk, dv], DType::F64)?;
            for m in masks(30 + i, (b, h, tq, tk), DType::F64)? {
                finite_diff(&[q.clone(), k.clone(), v.clone()], &|t| {
                    attention(&t[0], &t[1], &t[2], m.as_ref(), 0.7)
                })?;
            }
        }
        Ok(())
    }
}
