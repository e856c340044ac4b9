//! A process-wide count of the floating-point operations of the fused kernels' matrix products
//! (`2 m n k` per `m x n x k` product), for `pearl bench`'s GFLOP per query: at equal arithmetic
//! efficiency two settings' latencies stand in the ratio of their FLOPs.
//!
//! Every GEMM of `pearl_nn::fused` (linear layers, attention's per-head products) goes through
//! `linear::gemm_into`, which counts here; products candle evaluates itself (its `matmul`: the
//! composite expressions, the convolutions' im2col products) are not counted. One relaxed
//! atomic add per product.

use std::sync::atomic::{AtomicU64, Ordering};

static GEMM_FLOPS: AtomicU64 = AtomicU64::new(0);

/// Add the `2 m n k` operations of one `m x n x k` product.
#[inline]
pub(crate) fn count_gemm(m: usize, n: usize, k: usize) {
    GEMM_FLOPS.fetch_add(2 * (m * n * k) as u64, Ordering::Relaxed);
}

/// Operations counted so far in this process (all threads). Take differences around the work
/// to measure, with nothing else computing meanwhile.
pub fn gemm_flops() -> u64 {
    GEMM_FLOPS.load(Ordering::Relaxed)
}
