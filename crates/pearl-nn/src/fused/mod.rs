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
mod fastmath;
pub mod flops;
pub mod gated;
pub mod gelu;
mod kernel;
pub mod layer_norm;
pub mod linear;
pub mod modulate;
pub mod rms_norm;
pub mod rope;
pub mod silu;
mod small_gemm;
pub mod softmax;

pub use attention::{attention, attention_composite, attention_fused_only};
pub use gated::{gate_mul, gate_mul_composite, gated_residual, gated_residual_composite};
pub use gelu::{gelu_erf, gelu_tanh};
pub use layer_norm::{layer_norm, layer_norm_composite, layer_norm_no_affine};
pub use linear::{linear, linear_composite};
pub use modulate::{modulate, modulate_composite};
pub use rms_norm::{rms_norm, rms_norm_composite};
pub use rope::{rope, rope_composite};
pub use silu::{silu, swiglu, swiglu_composite};
pub use softmax::{softmax_last_dim, softmax_last_dim_composite};

#[cfg(test)]
pub(crate) mod testutil;

use candle_core::{bail, CpuStorage, DType, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

/// Element types the fused kernels are compiled for (f32 and f64).
pub(crate) trait Real: WithDType {
    fn sqrt(self) -> Self;
    fn exp(self) -> Self;
    fn tanh(self) -> Self;
    /// The standard library's `tanh` (glibc's `tanhf` for f32).
    fn tanh_std(self) -> Self;
    fn erf(self) -> Self;
    fn maxf(self, other: Self) -> Self;
}

macro_rules! impl_real {
    ($t:ident, $erf:path, $exp:path, $tanh:path) => {
        impl Real for $t {
            #[inline(always)]
            fn sqrt(self) -> Self {
                $t::sqrt(self)
            }
            #[inline(always)]
            fn exp(self) -> Self {
                $exp(self)
            }
            #[inline(always)]
            fn tanh(self) -> Self {
                $tanh(self)
            }
            #[inline(always)]
            fn tanh_std(self) -> Self {
                $t::tanh(self)
            }
            #[inline(always)]
            fn erf(self) -> Self {
                $erf(self)
            }
            #[inline(always)]
            fn maxf(self, other: Self) -> Self {
                $t::max(self, other)
            }
        }
    };
}
// f32 uses the vectorisable erf / exp / tanh of `fastmath`; f64 (what the finite-difference
// checks run in) the exact library functions.
impl_real!(
    f32,
    fastmath::erf_f32,
    fastmath::exp_f32,
    fastmath::tanh_f32
);
impl_real!(f64, candle_core::cpu::erf::erf_f64, f64::exp, f64::tanh);

/// The fused ops, by the names `PEARL_FUSED` takes. Two are switches rather than ops, so that a
/// list from before them (as a study config pins) keeps its numerics: `tanh` (the tanh GELU's
/// `tanh` in f32 is `fastmath`'s with it, glibc's `tanhf` without) and `infer_attention` (the
/// fused attention kernel also at inference, where it is otherwise used only in training).
pub const OPS: [&str; 13] = [
    "attention",
    "gelu",
    "layer_norm",
    "rms_norm",
    "softmax",
    "modulate",
    "gated",
    "linear",
    "small_gemm",
    "silu",
    "tanh",
    "rope",
    "infer_attention",
];

/// The ops fused when `PEARL_FUSED` is unset: all of them. Against the composite expressions
/// (`PEARL_FUSED=0`) they make the SFT step 0.80x (batch 8) / 0.68x (batch 32) and the queries
/// 0.74x-0.92x, except the K = 4 batch-1 query (1.07x, within noise) (docs/results.md,
/// "Against PyTorch eager, before and after"); `small_gemm` on top makes the SFT step 0.94x-0.96x
/// and leaves the queries within noise ("A direct GEMM for few rows"); `silu`, `tanh`, `rope` and
/// `infer_attention` make the queries 0.75x-0.96x and leave the SFT step within noise ("SiLU /
/// SwiGLU, a fast tanh, RoPE with a backward, the fused attention at inference").
pub const DEFAULT_OPS: [&str; 13] = OPS;

/// Which ops of [`OPS`] run fused, from `PEARL_FUSED`: unset means [`DEFAULT_OPS`]; `1` / `all`
/// every op; `0` / `off` / `none` none (every wrapper evaluates its composite expression, the
/// exact pre-fusion numerics); else a comma-separated list of op names. Unknown names are
/// ignored with a warning. Read once per process; child processes inherit it, so a study keeps
/// one arithmetic across its arms.
pub fn enabled(op: &str) -> bool {
    static OPS_ON: std::sync::OnceLock<Vec<String>> = std::sync::OnceLock::new();
    OPS_ON
        .get_or_init(|| parse_ops(std::env::var("PEARL_FUSED").ok().as_deref()))
        .iter()
        .any(|o| o == op)
}

fn parse_ops(var: Option<&str>) -> Vec<String> {
    let list: Vec<&str> = match var.map(str::trim) {
        None | Some("") => DEFAULT_OPS.to_vec(),
        Some("1" | "all" | "on" | "true") => OPS.to_vec(),
        Some("0" | "off" | "none" | "false") => vec![],
        Some(names) => names
            .split(',')
            .map(str::trim)
            .filter(|n| {
                let known = OPS.contains(n);
                if !known && !n.is_empty() {
                    tracing::warn!("PEARL_FUSED: unknown op `{n}` (known: {})", OPS.join(", "));
                }
                known
            })
            .collect(),
    };
    list.into_iter().map(str::to_string).collect()
}

/// True when `op` is [`enabled`], every tensor lives on the CPU and all share one dtype, f32 or
/// f64.
pub(crate) fn supported(op: &str, ts: &[&Tensor]) -> bool {
    let Some(first) = ts.first() else {
        return false;
    };
    if !enabled(op) {
        return false;
    }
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

/// True when an input of `len` elements is worth splitting across rayon's pool: it is large
/// and the pool has more than one thread. With one thread, a parallel iterator still hands the
/// work to the pool's worker and puts the caller to sleep (a context switch per op), so it
/// runs on the calling thread instead; the results are the same either way.
fn parallel(len: usize) -> bool {
    len >= PAR_MIN && rayon::current_num_threads() > 1
}
/// Row-block size (in elements) for reductions across rows: fixed so that results do not
/// depend on the number of threads.
const BLOCK_ELEMS: usize = 1 << 13;

/// Calls `f(row, out_row)` for every row of width `d` of `out`, in parallel for large inputs.
pub(crate) fn for_rows<T: Send>(out: &mut [T], d: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    if d == 0 {
        return;
    }
    if !parallel(out.len()) {
        out.chunks_mut(d).enumerate().for_each(|(r, o)| f(r, o));
    } else {
        out.par_chunks_mut(d)
            .with_min_len((4096 / d).max(1))
            .enumerate()
            .for_each(|(r, o)| f(r, o));
    }
}

/// A new buffer of `len` values filled row by row by [`for_rows`].
pub(crate) fn rows<T: Real>(len: usize, d: usize, f: impl Fn(usize, &mut [T]) + Sync) -> Vec<T> {
    let mut out = vec![T::zero(); len];
    for_rows(&mut out, d, f);
    out
}

/// Elementwise work is split into rows of this many values for the row-parallel driver.
const CHUNK: usize = 1024;

/// `f(x[i])` for every value. Zipped slices (no indexing, so no bounds checks) let the loop
/// vectorise when `f` is plain arithmetic.
pub(crate) fn map<T: Real>(x: &[T], f: impl Fn(T) -> T + Sync) -> Vec<T> {
    rows(x.len(), CHUNK, |r, o| {
        let xs = &x[r * CHUNK..r * CHUNK + o.len()];
        for (o, &v) in o.iter_mut().zip(xs) {
            *o = f(v);
        }
    })
}

/// `f(x[i], y[i])` for every value, like [`map`].
pub(crate) fn map2<T: Real>(x: &[T], y: &[T], f: impl Fn(T, T) -> T + Sync) -> Vec<T> {
    rows(x.len(), CHUNK, |r, o| {
        let span = r * CHUNK..r * CHUNK + o.len();
        for ((o, &v), &w) in o.iter_mut().zip(&x[span.clone()]).zip(&y[span]) {
            *o = f(v, w);
        }
    })
}

/// A packed gradient buffer `[head (n values) | tail]`: `f` fills the head and returns the
/// tail (`extra` values, e.g. reduced parameter gradients).
pub(crate) fn packed<T: Real>(
    n: usize,
    extra: usize,
    f: impl FnOnce(&mut [T]) -> Vec<T>,
) -> Vec<T> {
    let mut out = Vec::with_capacity(n + extra);
    out.resize(n, T::zero());
    let tail = f(&mut out);
    out.extend(tail);
    out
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
    let partials: Vec<Vec<T>> = if !parallel(out.len()) {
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
    if !parallel(out.len()) {
        out.chunks_mut(td)
            .zip(accs.chunks_mut(acc_len))
            .enumerate()
            .for_each(|(bi, (o, a))| f(bi, o, a));
    } else {
        out.par_chunks_mut(td)
            .zip(accs.par_chunks_mut(acc_len))
            .enumerate()
            .for_each(|(bi, (o, a))| f(bi, o, a));
    }
    accs
}

#[cfg(test)]
mod switch_tests {
    use super::{parse_ops, DEFAULT_OPS, OPS};

    #[test]
    fn pearl_fused_selects_ops() {
        assert_eq!(parse_ops(None), DEFAULT_OPS.map(String::from).to_vec());
        assert_eq!(parse_ops(Some("1")), OPS.map(String::from).to_vec());
        assert!(parse_ops(Some("0")).is_empty());
        assert!(parse_ops(Some("off")).is_empty());
        assert_eq!(
            parse_ops(Some("layer_norm, gelu,nonsense")),
            vec!["layer_norm".to_string(), "gelu".to_string()]
        );
    }
}
