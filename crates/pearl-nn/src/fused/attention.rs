//! Fused scaled-dot-product attention: `softmax(Q K^T * scale + mask) V`, all heads in one op.
//!
//! `q`: (B, H, Tq, Dh), `k`: (B, H, Tk, Dh), `v`: (B, H, Tk, Dv); the additive `mask` is
//! broadcastable to (B, H, Tq, Tk) and is treated as a constant (no gradient). Exists because
//! the composite (scale, two matmuls with transposed copies, broadcast mask add, composite
//! softmax) materialises several (B, H, Tq, Tk) temporaries and its backward more; here the
//! attention matrix lives only per (batch, head) in scratch and the backward recomputes it
//! (flash-attention style) instead of storing it. The products are GEMMs per head (the `gemm`
//! crate, which candle's CPU matmul also uses); only mask, softmax and its backward are loops.

use candle_core::{CustomOp3, Layout, Result, Storage, Tensor, D};

use super::kernel::{all3, fused3, kernel_op, unpack, Args, Kernel, Out};
use super::softmax::softmax_row;
use super::{rows, slice, supported, Real};

/// Attention with an optional additive mask; fused on the CPU for f32/f64, composite
/// otherwise (also when the mask itself requires a gradient).
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    scale: f64,
) -> Result<Tensor> {
    fused3(plan(q, k, v, mask, scale)?, (q, k, v), || {
        attention_composite(q, k, v, mask, scale)
    })
}

/// The fused kernel's [`attention`] where it applies to these inputs, else `None` (the caller
/// picks its own fallback).
pub fn attention_fused_only(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    scale: f64,
) -> Result<Option<Tensor>> {
    match plan(q, k, v, mask, scale)? {
        Some(op) => fused3(Some(op), (q, k, v), || unreachable!("op given")).map(Some),
        None => Ok(None),
    }
}

/// The differentiable composite expression.
pub fn attention_composite(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    scale: f64,
) -> Result<Tensor> {
    let att = attention_scores(q, k, mask, scale)?;
    candle_nn::ops::softmax(&att, D::Minus1)?.matmul(&v.contiguous()?)
}

/// The masked scores `Q K^T * scale + mask` (B, H, Tq, Tk) from candle ops: what the composite
/// and candle's inference path (`crate::attention`) take the softmax of.
pub fn attention_scores(
    q: &Tensor,
    k: &Tensor,
    mask: Option<&Tensor>,
    scale: f64,
) -> Result<Tensor> {
    let q = (q.contiguous()? * scale)?;
    let att = q.matmul(&k.contiguous()?.transpose(2, 3)?.contiguous()?)?;
    match mask {
        Some(m) => att.broadcast_add(&m.to_dtype(att.dtype())?),
        None => Ok(att),
    }
}

/// The fused op for these inputs, or `None` where the composite must be used.
fn plan(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    scale: f64,
) -> Result<Option<Attention>> {
    if !supported("attention", &[q, k, v]) || q.rank() != 4 || k.rank() != 4 || v.rank() != 4 {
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

#[derive(Clone)]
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

impl Dims {
    /// Values per (batch, head) of q, k and v.
    fn per_head(&self) -> (usize, usize, usize) {
        (self.tq * self.dh, self.tk * self.dh, self.tk * self.dv)
    }
}

/// The `bh`-th block of `n` values of `x`.
#[inline]
fn head<T>(x: &[T], bh: usize, n: usize) -> &[T] {
    &x[bh * n..(bh + 1) * n]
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

/// Runs `f` on the CPU data of the contiguous `t` (`what` names it in errors).
fn with_cpu<T: Real, R>(
    t: &Tensor,
    op: &str,
    what: &str,
    f: impl FnOnce(&[T]) -> Result<R>,
) -> Result<R> {
    let (s, l) = t.storage_and_layout();
    match &*s {
        Storage::Cpu(cs) => f(slice::<T>(cs, l, op)?),
        _ => candle_core::bail!("{op}: {what} must be on the CPU"),
    }
}

/// One attention problem: the inputs, the mask's values (empty without a mask) and strides.
struct Qkv<'a, T> {
    q: &'a [T],
    k: &'a [T],
    v: &'a [T],
    mask: &'a [T],
    ms: Option<[usize; 4]>,
    dm: Dims,
    scale: T,
}

impl Attention {
    /// Runs `f` on the problem of the kernel inputs `args` under this scale and mask.
    fn with_qkv<T: Real, R>(
        &self,
        op: &str,
        [(q, lq), (k, lk), (v, lv)]: Args<T, 3>,
        f: impl FnOnce(&Qkv<T>) -> Result<R>,
    ) -> Result<R> {
        let dm = dims(op, lq, lk, lv)?;
        let (ms, scale) = (
            self.mask.as_ref().map(|m| m.strides),
            T::from_f64(self.scale),
        );
        let run = |mask: &[T]| {
            f(&Qkv {
                q,
                k,
                v,
                mask,
                ms,
                dm,
                scale,
            })
        };
        match &self.mask {
            None => run(&[]),
            Some(m) => with_cpu(&m.t, op, "mask", run),
        }
    }
}

/// `dst (m x n) = alpha * op(a) op(b)` for row-major slices, where `op(a)` is `a` (m x k) or,
/// with `at`, the transpose of a stored (k x m); likewise `op(b)` is (k x n) or the transpose of a
/// stored (n x k). One single-threaded GEMM (the `gemm` crate candle's CPU matmul uses); the
/// callers parallelise over heads.
#[allow(clippy::too_many_arguments)]
fn gemm_rm<T: Real>(
    dst: &mut [T],
    (m, n, k): (usize, usize, usize),
    a: &[T],
    at: bool,
    b: &[T],
    bt: bool,
    alpha: T,
) {
    assert!(dst.len() >= m * n);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        dst[..m * n].fill(T::zero());
        return;
    }
    // SAFETY: `dst` holds at least the m x n values written.
    unsafe {
        super::linear::gemm_into(
            dst.as_mut_ptr(),
            (m, n, k),
            (a, at),
            (b, bt),
            false,
            alpha,
            gemm::Parallelism::None,
        )
    };
}

/// The attention probabilities `P = softmax(Q K^T * scale + mask)` (Tq x Tk) of head `bh`.
fn head_probs<T: Real>(pb: &Qkv<T>, bh: usize, qb: &[T], kb: &[T]) -> Vec<T> {
    let dm = pb.dm;
    let (bi, hi) = (bh / dm.h, bh % dm.h);
    let mut s = vec![T::zero(); dm.tq * dm.tk];
    gemm_rm(&mut s, (dm.tq, dm.tk, dm.dh), qb, false, kb, true, pb.scale);
    let mut p = vec![T::zero(); dm.tq * dm.tk];
    for i in 0..dm.tq {
        let si = &mut s[i * dm.tk..(i + 1) * dm.tk];
        if let Some(st) = pb.ms {
            let base = bi * st[0] + hi * st[1] + i * st[2];
            for (j, x) in si.iter_mut().enumerate() {
                *x += pb.mask[base + j * st[3]];
            }
        }
        softmax_row(si, &mut p[i * dm.tk..(i + 1) * dm.tk]);
    }
    p
}

fn fwd<T: Real>(pb: &Qkv<T>) -> Vec<T> {
    let (dm, q, k, v) = (pb.dm, pb.q, pb.k, pb.v);
    let (nq, nk, nv) = dm.per_head();
    let row = dm.tq * dm.dv;
    rows(dm.b * dm.h * row, row, |bh, o| {
        let (qb, kb, vb) = (head(q, bh, nq), head(k, bh, nk), head(v, bh, nv));
        let p = head_probs(pb, bh, qb, kb);
        gemm_rm(o, (dm.tq, dm.dv, dm.tk), &p, false, vb, false, T::one());
    })
}

/// Packed `[dq, dk, dv]` under the output gradient `g` (P recomputed per head):
/// dV = P^T G, dP = G V^T, dS = P * (dP - rowsum(P * dP)), dQ = scale dS K, dK = scale dS^T Q.
fn bwd<T: Real>(pb: &Qkv<T>, g: &[T]) -> Vec<T> {
    let (dm, q, k, v, scale) = (pb.dm, pb.q, pb.k, pb.v, pb.scale);
    let (nq, nk, nv) = dm.per_head();
    let row = nq + nk + nv;
    let bh_n = dm.b * dm.h;
    let tmp = rows(bh_n * row, row, |bh, o| {
        let (qb, kb, vb) = (head(q, bh, nq), head(k, bh, nk), head(v, bh, nv));
        let gb = head(g, bh, dm.tq * dm.dv);
        let (dq, rest) = o.split_at_mut(nq);
        let (dk, dvv) = rest.split_at_mut(nk);
        let p = head_probs(pb, bh, qb, kb);
        gemm_rm(dvv, (dm.tk, dm.dv, dm.tq), &p, true, gb, false, T::one());
        let mut ds = vec![T::zero(); dm.tq * dm.tk];
        gemm_rm(
            &mut ds,
            (dm.tq, dm.tk, dm.dv),
            gb,
            false,
            vb,
            true,
            T::one(),
        );
        for i in 0..dm.tq {
            let (pi, dsi) = (
                &p[i * dm.tk..(i + 1) * dm.tk],
                &mut ds[i * dm.tk..(i + 1) * dm.tk],
            );
            let mut di = T::zero();
            for j in 0..dm.tk {
                di += pi[j] * dsi[j];
            }
            for j in 0..dm.tk {
                dsi[j] = pi[j] * (dsi[j] - di);
            }
        }
        gemm_rm(dq, (dm.tq, dm.dh, dm.tk), &ds, false, kb, false, scale);
        gemm_rm(dk, (dm.tk, dm.dh, dm.tq), &ds, true, qb, false, scale);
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

impl Kernel<3> for Attention {
    const NAME: &'static str = "fused-attention";

    fn run<T: Real>(&self, args: Args<T, 3>) -> Out<T> {
        self.with_qkv(self.op_name(), args, |pb| {
            let dm = pb.dm;
            Ok((fwd(pb), (dm.b, dm.h, dm.tq, dm.dv).into()))
        })
    }
}

impl CustomOp3 for Attention {
    kernel_op!(3);

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let op = AttentionBwd {
            fwd: self.clone(),
            grad: grad.contiguous()?,
        };
        let packed = q.apply_op3_no_bwd(k, v, &op)?;
        Ok(all3(unpack(&packed, [q.shape(), k.shape(), v.shape()])?))
    }
}

/// `(q, k, v)` plus the output gradient -> packed `[dq, dk, dv]`.
struct AttentionBwd {
    fwd: Attention,
    grad: Tensor,
}

impl Kernel<3> for AttentionBwd {
    const NAME: &'static str = "fused-attention-bwd";

    fn run<T: Real>(&self, args: Args<T, 3>) -> Out<T> {
        let name = self.op_name();
        let n: usize = args.iter().map(|(_, l)| l.shape().elem_count()).sum();
        let out = self.fwd.with_qkv(name, args, |pb| {
            let dm = pb.dm;
            if self.grad.dims() != [dm.b, dm.h, dm.tq, dm.dv] {
                candle_core::bail!("{name}: gradient shape mismatch");
            }
            with_cpu(&self.grad, name, "gradient", |g| Ok(bwd(pb, g)))
        })?;
        Ok((out, n.into()))
    }
}

impl CustomOp3 for AttentionBwd {
    kernel_op!(3);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::testutil::{compare, finite_diff, inputs, randn};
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

    /// `[q, k, v]` (seeds `i`, `10 + i`, `20 + i`) and the masks of shape `i`.
    #[allow(clippy::type_complexity)]
    fn cases(dt: DType) -> Result<Vec<(Vec<Tensor>, Vec<Option<Tensor>>, f64)>> {
        let case =
            |(i, &(b, h, tq, tk, dh, dv)): (usize, &(usize, usize, usize, usize, usize, usize))| {
                let i = i as u64;
                let qkv = inputs(i, &[&[b, h, tq, dh], &[b, h, tk, dh], &[b, h, tk, dv]], dt)?;
                Ok((
                    qkv,
                    masks(30 + i, (b, h, tq, tk), dt)?,
                    1.0 / (dh as f64).sqrt(),
                ))
            };
        SHAPES.iter().enumerate().map(case).collect()
    }

    #[test]
    fn matches_composite() -> Result<()> {
        for (qkv, masks, scale) in cases(DType::F32)? {
            for m in masks {
                compare(
                    &qkv,
                    &|t| attention(&t[0], &t[1], &t[2], m.as_ref(), scale),
                    &|t| attention_composite(&t[0], &t[1], &t[2], m.as_ref(), scale),
                )?;
            }
        }
        Ok(())
    }

    #[test]
    fn finite_differences_f64() -> Result<()> {
        for (qkv, masks, _) in cases(DType::F64)? {
            for m in masks {
                finite_diff(&qkv, &|t| attention(&t[0], &t[1], &t[2], m.as_ref(), 0.7))?;
            }
        }
        Ok(())
    }
}
