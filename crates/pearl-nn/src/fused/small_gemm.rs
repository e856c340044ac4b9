//! Direct f32 matrix products for few rows, without packing.
//!
//! The `gemm` crate packs its operands into panels before its micro-kernel runs. For the many
//! products of the small preset with only a handful of rows (RefineNet's query slots, the
//! action head's H queries, the proprio history, at batch 1), the packing and dispatch cost as
//! much as the arithmetic (`docs/bench_profile_small.md`: `imp_fastcall` beside the
//! micro-kernel). Here `op(a)` is read in place and `b` streamed once per block of rows, with
//! AVX2 + FMA register tiles. Each output is a fixed-order sum, so the values do not depend on
//! the thread count; they differ from the `gemm` crate's in the last bits (another summation
//! order).

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::Real;

/// Most rows `op(a)` may have for the direct path: from 24 rows on the `gemm` crate's packed
/// kernel is faster on the small preset's shapes (`examples/linear_bench.rs`, docs/results.md).
pub(crate) const MAX_ROWS: usize = 16;

/// `dst (m x n) = [dst +] scale * a op(b)` for row-major `a` (m x k) and `op(b)` = `b` (k x n)
/// or, with `bt`, the transpose of a stored (n x k), where `PEARL_FUSED` enables `small_gemm`
/// and [`direct`] applies. Returns false (and writes nothing) otherwise.
///
/// # Safety
/// As [`direct`].
pub(crate) unsafe fn try_gemm<T: Real>(
    dst: *mut T,
    dims: (usize, usize, usize),
    a: (&[T], bool),
    b: (&[T], bool),
    accumulate: bool,
    scale: T,
) -> bool {
    // SAFETY: the caller's contract is `direct`'s.
    super::enabled("small_gemm") && unsafe { direct(dst, dims, a, b, accumulate, scale) }
}

/// The direct product of [`try_gemm`]; false (nothing written) for what it does not cover:
/// not f32, a transposed `a`, more than [`MAX_ROWS`] rows, or a CPU without AVX2 / FMA.
///
/// # Safety
/// `dst` must point to `m * n` writable values, initialised when `accumulate`; `a` and `b` hold
/// at least `m * k` and `k * n` values.
unsafe fn direct<T: Real>(
    dst: *mut T,
    (m, n, k): (usize, usize, usize),
    (a, at): (&[T], bool),
    (b, bt): (&[T], bool),
    accumulate: bool,
    scale: T,
) -> bool {
    if T::DTYPE != candle_core::DType::F32 || at || m > MAX_ROWS {
        return false;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")) {
            return false;
        }
        debug_assert!(a.len() >= m * k && b.len() >= k * n);
        // SAFETY: T is f32 (checked above); the caller guarantees the extents.
        unsafe {
            let dst = dst as *mut f32;
            let a = a.as_ptr() as *const f32;
            let b = b.as_ptr() as *const f32;
            let scale = scale.to_f64() as f32;
            let out = Out {
                dst,
                n,
                accumulate,
                scale,
            };
            if bt {
                nt(out, (m, n, k), a, b);
            } else {
                nn(out, (m, n, k), a, b);
            }
        }
        true
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (dst, n, k, a, b, bt, accumulate, scale);
        false
    }
}

/// Where and how results are stored.
#[derive(Clone, Copy)]
struct Out {
    dst: *mut f32,
    n: usize,
    accumulate: bool,
    scale: f32,
}

impl Out {
    #[inline(always)]
    unsafe fn store(&self, i: usize, j: usize, v: f32) {
        // SAFETY: the caller keeps (i, j) inside the m x n output.
        unsafe {
            let p = self.dst.add(i * self.n + j);
            *p = if self.accumulate {
                *p + self.scale * v
            } else {
                self.scale * v
            };
        }
    }
}

/// Sum of the eight lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn hsum(v: __m256) -> f32 {
    let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
    _mm_cvtss_f32(s)
}

/// `a (m x k) b^T` with `b` stored (n x k): every output is a dot product of two contiguous
/// rows, in tiles of R rows of `a` by C rows of `b`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn nt(out: Out, (m, n, k): (usize, usize, usize), a: *const f32, b: *const f32) {
    let mut i = 0;
    while i < m {
        let r = (m - i).min(2);
        let mut j = 0;
        while j < n {
            let c = (n - j).min(4);
            // SAFETY: the tile stays inside the operands.
            unsafe {
                match (r, c) {
                    (2, 4) => nt_tile::<2, 4>(out, (i, j, k), a, b),
                    (2, 3) => nt_tile::<2, 3>(out, (i, j, k), a, b),
                    (2, 2) => nt_tile::<2, 2>(out, (i, j, k), a, b),
                    (2, _) => nt_tile::<2, 1>(out, (i, j, k), a, b),
                    (_, 4) => nt_tile::<1, 4>(out, (i, j, k), a, b),
                    (_, 3) => nt_tile::<1, 3>(out, (i, j, k), a, b),
                    (_, 2) => nt_tile::<1, 2>(out, (i, j, k), a, b),
                    _ => nt_tile::<1, 1>(out, (i, j, k), a, b),
                }
            }
            j += c;
        }
        i += r;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn nt_tile<const R: usize, const C: usize>(
    out: Out,
    (i, j, k): (usize, usize, usize),
    a: *const f32,
    b: *const f32,
) {
    let mut acc = [[_mm256_setzero_ps(); C]; R];
    let mut p = 0;
    // SAFETY: rows i..i+R of a and j..j+C of b exist, each k long.
    unsafe {
        while p + 8 <= k {
            let mut bv = [_mm256_setzero_ps(); C];
            for (c, v) in bv.iter_mut().enumerate() {
                *v = _mm256_loadu_ps(b.add((j + c) * k + p));
            }
            for (r, row) in acc.iter_mut().enumerate() {
                let av = _mm256_loadu_ps(a.add((i + r) * k + p));
                for (s, v) in row.iter_mut().zip(&bv) {
                    *s = _mm256_fmadd_ps(av, *v, *s);
                }
            }
            p += 8;
        }
        for (r, row) in acc.iter().enumerate() {
            for (c, s) in row.iter().enumerate() {
                let mut v = hsum(*s);
                for q in p..k {
                    v += *a.add((i + r) * k + q) * *b.add((j + c) * k + q);
                }
                out.store(i + r, j + c, v);
            }
        }
    }
}

/// `a (m x k) b` with `b` stored (k x n): R rows of `a` broadcast against 16 columns of `b`
/// per step of the inner dimension.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn nn(out: Out, (m, n, k): (usize, usize, usize), a: *const f32, b: *const f32) {
    let mut i = 0;
    while i < m {
        let r = (m - i).min(4);
        // SAFETY: the tiles stay inside the operands.
        unsafe {
            match r {
                4 => nn_rows::<4>(out, (i, n, k), a, b),
                3 => nn_rows::<3>(out, (i, n, k), a, b),
                2 => nn_rows::<2>(out, (i, n, k), a, b),
                _ => nn_rows::<1>(out, (i, n, k), a, b),
            }
        }
        i += r;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn nn_rows<const R: usize>(
    out: Out,
    (i, n, k): (usize, usize, usize),
    a: *const f32,
    b: *const f32,
) {
    let mut j = 0;
    // SAFETY: rows i..i+R of a (k long) and columns j..j+16 of b's k rows exist.
    unsafe {
        while j + 16 <= n {
            let mut acc = [[_mm256_setzero_ps(); 2]; R];
            for p in 0..k {
                let b0 = _mm256_loadu_ps(b.add(p * n + j));
                let b1 = _mm256_loadu_ps(b.add(p * n + j + 8));
                for (r, row) in acc.iter_mut().enumerate() {
                    let av = _mm256_set1_ps(*a.add((i + r) * k + p));
                    row[0] = _mm256_fmadd_ps(av, b0, row[0]);
                    row[1] = _mm256_fmadd_ps(av, b1, row[1]);
                }
            }
            for (r, row) in acc.iter().enumerate() {
                let mut v = [0f32; 16];
                _mm256_storeu_ps(v.as_mut_ptr(), row[0]);
                _mm256_storeu_ps(v.as_mut_ptr().add(8), row[1]);
                for (c, x) in v.iter().enumerate() {
                    out.store(i + r, j + c, *x);
                }
            }
            j += 16;
        }
        if j < n {
            let w = n - j;
            let mut acc = [[0f32; 16]; R];
            for p in 0..k {
                let bp = b.add(p * n + j);
                for (r, row) in acc.iter_mut().enumerate() {
                    let av = *a.add((i + r) * k + p);
                    for c in 0..w {
                        row[c] += av * *bp.add(c);
                    }
                }
            }
            for (r, row) in acc.iter().enumerate() {
                for c in 0..w {
                    out.store(i + r, j + c, row[c]);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reference product in f64.
    fn naive(m: usize, n: usize, k: usize, a: &[f32], b: &[f32], bt: bool) -> Vec<f64> {
        let mut out = vec![0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                out[i * n + j] = (0..k)
                    .map(|p| {
                        let bv = if bt { b[j * k + p] } else { b[p * n + j] };
                        a[i * k + p] as f64 * bv as f64
                    })
                    .sum();
            }
        }
        out
    }

    fn values(len: usize, seed: u32) -> Vec<f32> {
        (0..len)
            .map(|i| {
                ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) % 1000) as f32 / 500.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn matches_the_reference_on_every_tile_edge() {
        if !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")) {
            return;
        }
        for &(m, n, k) in &[
            (1, 1, 1),
            (1, 5, 7),
            (2, 4, 8),
            (3, 17, 9),
            (5, 33, 64),
            (16, 70, 130),
            (7, 16, 3),
        ] {
            for bt in [false, true] {
                for accumulate in [false, true] {
                    let a = values(m * k, 1);
                    let b = values(k * n, 2);
                    let mut dst = values(m * n, 3);
                    let before = dst.clone();
                    let done = unsafe {
                        direct(
                            dst.as_mut_ptr(),
                            (m, n, k),
                            (&a, false),
                            (&b, bt),
                            accumulate,
                            0.5f32,
                        )
                    };
                    assert!(done);
                    let want = naive(m, n, k, &a, &b, bt);
                    for (idx, (g, w)) in dst.iter().zip(&want).enumerate() {
                        let w = 0.5 * w + if accumulate { before[idx] as f64 } else { 0.0 };
                        assert!(
                            (*g as f64 - w).abs() <= 1e-5 * (1.0 + w.abs()),
                            "({m}, {n}, {k}) bt {bt} acc {accumulate} at {idx}: {g} vs {w}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn declines_what_it_does_not_cover() {
        let a = vec![0f64; 4];
        let mut dst = vec![0f64; 4];
        assert!(!unsafe {
            direct(
                dst.as_mut_ptr(),
                (2, 2, 2),
                (&a, false),
                (&a, false),
                false,
                1.0,
            )
        });
        let a = vec![0f32; (MAX_ROWS + 1) * 2];
        let b = vec![0f32; 4];
        let mut dst = vec![0f32; (MAX_ROWS + 1) * 2];
        assert!(!unsafe {
            direct(
                dst.as_mut_ptr(),
                (MAX_ROWS + 1, 2, 2),
                (&a, false),
                (&b, false),
                false,
                1.0,
            )
        });
        assert!(!unsafe {
            direct(
                dst.as_mut_ptr(),
                (2, 2, 2),
                (&b, true),
                (&b, false),
                false,
                1.0,
            )
        });
    }
}
