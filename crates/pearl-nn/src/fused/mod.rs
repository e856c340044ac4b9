//! Fused CPU kernels with hand-written backward passes.
//!
//! candle's own fused kernels (`candle_nn::ops::{softmax_last_dim, layer_norm, rms_norm}`)
//! record no backward, so the training paths used to be built from composite (differentiable)
//! candle expressions: many broadcast binary ops and temporaries per call. The ops here are
//! `candle_core::CustomOp{1,2,3}`s that compute the same function in one pass over contiguous
//! rows (rayon-parallel over rows for large inputs) *and* implement `bwd`, whose gradient
//! tensors are produced by further single-pass custom kernels.
//!
//! Every public wrapper takes the fused path only for CPU tensors of dtype f32 or f64 (f64 is
//! what the finite-difference checks use); for any other device or dtype it evaluates the
//! original composite expression (also exported, as `*_composite`), so CUDA / bf16 keep
//! working unchanged. Second-order gradients are not supported (the backward kernels record
//! no backward themselves).

// The kernels index several parallel slices with one row offset.
#![allow(clippy::needless_range_loop)]

pub mod attention;
pub mod gated;
pub mod gelu;
pub mod layer_norm;
pub mod modulate;
pub mod rms_norm;
pub mod softmax;

pub use attention::{attention, attention_composite};
pub use gated::{gate_mul, gate_mul_composite, gated_residual, gated_residual_composite};
pub use gelu::{gelu_erf, gelu_tanh};
pub use layer_norm::{layer_norm, layer_norm_composite, layer_norm_no_affine};
pub use modulate::{modulate, modulate_composite};
pub use rms_norm::{rms_norm, rms_norm_composite};
pub use softmax::{softmax_last_dim, softmax_last_dim_composite};

use candle_core::{bail, CpuStorage, DType, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

/// Element types the fused kernels are compiled for (f32 and f64).
pub(crate) trait Real: WithDType {
    fn sqrt(self) -> Self;
    fn exp(self) -> Self;
    fn tanh(self) -> Self;
    fn erf(self) -> Self;
    fn maxf(self, other: Self) -> Self;
}

impl Real for f32 {
    #[inline(always)]
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
    #[inline(always)]
    fn exp(self) -> Self {
        f32::exp(self)
    }
    #[inline(always)]
    fn tanh(self) -> Self {
        f32::tanh(self)
    }
    #[inline(always)]
    fn erf(self) -> Self {
        candle_core::cpu::erf::erf_f32(self)
    }
    #[inline(always)]
    fn maxf(self, other: Self) -> Self {
        f32::max(self, other)
    }
}

impl Real for f64 {
    #[inline(always)]
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    #[inline(always)]
    fn exp(self) -> Self {
        f64::exp(self)
    }
    #[inline(always)]
    fn tanh(self) -> Self {
        f64::tanh(self)
    }
    #[inline(always)]
    fn erf(self) -> Self {
        candle_core::cpu::erf::erf_f64(self)
    }
    #[inline(always)]
    fn maxf(self, other: Self) -> Self {
        f64::max(self, other)
    }
}

/// True when every tensor lives on the CPU and all share one dtype, f32 or f64.
pub(crate) fn supported(ts: &[&Tensor]) -> bool {
    let Some(first) = ts.first() else {
        return false;
    };
    let dt = first.dtype();
    matches!(dt, DType::F32 | DType::F64)
        && ts.iter().all(|t| t.device().is_cpu() && t.dtype() == dt)
}

/// The contiguous slice of `s` described by `l` (errors on strided layouts or a dtype mismatch).
pub(crate) fn slice<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s.as_slice::<T>()?[a..b]),
        None => bail!("{op}: inputs must be contiguous"),
    }
}

pub(crate) fn unsupported<R>(op: &str, s: &CpuStorage) -> Result<R> {
    use candle_core::backend::BackendStorage;
    bail!(
        "{op}: fused CPU kernel supports f32/f64 only, got {:?}",
        s.dtype()
    )
}

/// Inputs below this many elements run single-threaded.
const PAR_MIN: usize = 1 << 14;
/// Row-block size (in elements) for reductions across rows: fixed so that results do not
/// depend on the number of threads.
const BLOCK_ELEMS: usize = 1 << 13;

/// Calls `f(row, out_row)` for every row of width `d` of `out`, in parallel for large inputs.
pub(crate) fn for_rows<T: Send>(out: &mut [T], d: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    if d == 0 {
        return;
    }
    if out.len() < PAR_MIN {
        out.chunks_mut(d).enumerate().for_each(|(r, o)| f(r, o));
    } else {
        out.par_chunks_mut(d)
            .with_min_len((4096 / d).max(1))
            .enumerate()
            .for_each(|(r, o)| f(r, o));
    }
}

/// Like [`for_rows`], with an accumulator of `acc_len` values shared by all rows (e.g. weight
/// gradients). Partial sums over fixed row blocks are added in order: deterministic.
pub(crate) fn for_rows_acc<T: Real>(
    out: &mut [T],
    d: usize,
    acc_len: usize,
    f: impl Fn(usize, &mut [T], &mut [T]) + Sync,
) -> Vec<T> {
    let mut total = vec![T::zero(); acc_len];
    if d == 0 || out.is_empty() {
        return total;
    }
    let block = (BLOCK_ELEMS / d).max(1);
    let run = |(bi, chunk): (usize, &mut [T])| {
        let mut acc = vec![T::zero(); acc_len];
        for (k, row) in chunk.chunks_mut(d).enumerate() {
            f(bi * block + k, row, &mut acc);
        }
        acc
    };
    let partials: Vec<Vec<T>> = if out.len() < PAR_MIN {
        out.chunks_mut(block * d).enumerate().map(run).collect()
    } else {
        out.par_chunks_mut(block * d).enumerate().map(run).collect()
    };
    for p in partials {
        for (t, v) in total.iter_mut().zip(p) {
            *t += v;
        }
    }
    total
}

/// Result storage of a kernel.
pub(crate) fn storage<T: WithDType>(v: Vec<T>, shape: impl Into<Shape>) -> (CpuStorage, Shape) {
    (T::to_cpu_storage_owned(v), shape.into())
}

/// Splits a flat packed gradient buffer into tensors of the given shapes.
pub(crate) fn unpack(packed: &Tensor, shapes: &[&Shape]) -> Result<Vec<Tensor>> {
    let mut off = 0;
    let mut out = Vec::with_capacity(shapes.len());
    for s in shapes {
        let n = s.elem_count();
        out.push(packed.narrow(0, off, n)?.reshape(*s)?);
        off += n;
    }
    Ok(out)
}

/// Half-precision inputs are normalised in f32; f32/f64 stay as they are.
pub(crate) fn upcast(x: &Tensor) -> Result<Tensor> {
    match x.dtype() {
        DType::BF16 | DType::F16 => x.to_dtype(DType::F32),
        _ => Ok(x.clone()),
    }
}

/// Per-batch driver for (B, T, D) kernels whose backward reduces over T: calls
/// `f(b, out_b, acc_b)` with `out_b` the `td = T * D` values of batch `b` and `acc_b` its
/// `acc_len` accumulators; returns the (B, acc_len) accumulators. Parallel over the batch.
pub(crate) fn for_batches<T: Real>(
    out: &mut [T],
    b: usize,
    td: usize,
    acc_len: usize,
    f: impl Fn(usize, &mut [T], &mut [T]) + Sync,
) -> Vec<T> {
    let mut accs = vec![T::zero(); b * acc_len];
    if td == 0 || acc_len == 0 || b == 0 {
        return accs;
    }
    let min_len = if out.len() < PAR_MIN { b } else { 1 };
    out.par_chunks_mut(td)
        .zip(accs.par_chunks_mut(acc_len))
        .enumerate()
        .with_min_len(min_len)
        .for_each(|(bi, (o, a))| f(bi, o, a));
    accs
}

/// Shared test helpers: random inputs, weighted-sum losses, comparisons.
#[cfg(test)]
pub(crate) mod testutil {
    use crate::rng::Rng;
    use candle_core::{DType, Device, Result, Tensor, Var};

    pub fn randn(seed: u64, shape: &[usize], dtype: DType) -> Result<Tensor> {
        Rng::new(seed).randn(shape, dtype, &Device::Cpu)
    }

    /// max |a - b| / max(max |a|, max |b|, 1e-6): error relative to the tensors' scale.
    pub fn max_rel(a: &Tensor, b: &Tensor) -> Result<f64> {
        assert_eq!(a.dims(), b.dims());
        let a = a.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
        let b = b.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
        let scale = a
            .iter()
            .chain(b.iter())
            .fold(1e-6f64, |m, v| m.max(v.abs()));
        let diff = a
            .iter()
            .zip(&b)
            .fold(0f64, |m, (x, y)| m.max((x - y).abs()));
        Ok(diff / scale)
    }

    /// Compares forward values and the gradients of every input of `fused` and `composite`
    /// (both applied to the same `Var`s) under the loss `sum(out * r)` with random `r`.
    pub fn compare(
        inputs: &[Tensor],
        fused: &dyn Fn(&[Tensor]) -> Result<Tensor>,
        composite: &dyn Fn(&[Tensor]) -> Result<Tensor>,
        fwd_tol: f64,
        grad_tol: f64,
    ) -> Result<()> {
        let vars: Vec<Var> = inputs.iter().map(Var::from_tensor).collect::<Result<_>>()?;
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let yf = fused(&ts)?;
        let yc = composite(&ts)?;
        let e = max_rel(&yf, &yc)?;
        assert!(e < fwd_tol, "forward mismatch {e}");
        let r = randn(99, yf.dims(), yf.dtype())?;
        let gf = (&yf * &r)?.sum_all()?.backward()?;
        let gc = (&yc * &r)?.sum_all()?.backward()?;
        for (i, t) in ts.iter().enumerate() {
            let a = gf.get(t).expect("fused: missing gradient");
            let b = gc.get(t).expect("composite: missing gradient");
            let e = max_rel(a, b)?;
            assert!(
                e < grad_tol,
                "gradient of input {i} {:?} mismatch {e}",
                t.dims()
            );
        }
        Ok(())
    }

    /// Central-difference check in f64 of every input of `f` under `sum(f(x) * r)`.
    pub fn finite_diff(inputs: &[Tensor], f: &dyn Fn(&[Tensor]) -> Result<Tensor>) -> Result<()> {
        let vars: Vec<Var> = inputs
            .iter()
            .map(|t| Var::from_tensor(&t.to_dtype(DType::F64)?))
            .collect::<Result<_>>()?;
        let ts = || -> Vec<Tensor> { vars.iter().map(|v| v.as_tensor().clone()).collect() };
        let r = randn(77, f(&ts())?.dims(), DType::F64)?;
        let loss = || -> Result<Tensor> { (f(&ts())? * &r)?.sum_all() };
        for (i, v) in vars.iter().enumerate() {
            let c = crate::gradcheck::check_var(&format!("input{i}"), v, 12, 1e-5, &loss)?;
            assert!(c.max_rel_err < 1e-5, "input {i}: {c:?}");
        }
        Ok(())
    }
}
