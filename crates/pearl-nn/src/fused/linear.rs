//! Fused linear layer `y = x W^T (+ b)` with its backward.
//!
//! The composite (`matmul` + `broadcast_add`) zero-fills the GEMM's output before overwriting it,
//! writes the product, then reads it again for the bias in a second full-size temporary; its
//! backward reduces the bias gradient through further temporaries and computes the weight
//! gradient even for frozen weights. Here the output buffer starts as the bias rows (or
//! uninitialised) and one GEMM accumulates into it; the backward computes only the gradients
//! of the inputs autograd tracks (a frozen `W` costs no weight-gradient GEMM), each in one pass.

use candle_core::{bail, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use super::kernel::{fused2, fused3, kernel_op, Args, Kernel, Out};
use super::{supported, Real};

/// `x @ w^T + b` for `x` of any rank (`(..., d_in)`), `w` (d_out, d_in), `b` (d_out).
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let mut ts = vec![x, w];
    ts.extend(b);
    let din = x.dims().last().copied().unwrap_or(0);
    let fits = supported("linear", &ts)
        && x.rank() >= 1
        && x.elem_count() > 0
        && din > 0
        && w.dims().len() == 2
        && w.dim(1)? == din
        && b.is_none_or(|b| b.dims() == [w.dim(0).unwrap_or(0)]);
    if !fits {
        return linear_composite(x, w, b);
    }
    let rows = x.elem_count() / din;
    let x2 = x.reshape((rows, din))?;
    let y = match b {
        Some(b) => fused3(Some(Linear), (&x2, w, b), || unreachable!())?,
        None => fused2(Some(Linear), (&x2, w), || unreachable!())?,
    };
    let mut out = x.dims().to_vec();
    if let Some(l) = out.last_mut() {
        *l = w.dim(0)?;
    }
    y.reshape(out)
}

/// The differentiable composite expression of [`linear`].
pub fn linear_composite(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let y = crate::linear::frozen_matmul_t(x, w)?;
    match b {
        Some(b) => y.broadcast_add(b),
        None => Ok(y),
    }
}

/// Threads for one GEMM of `m x n x k`: rayon's pool for large products, else one (the
/// per-call overhead of splitting exceeds the work). The split is over output blocks, so the
/// values do not depend on the thread count.
fn parallelism(m: usize, n: usize, k: usize) -> gemm::Parallelism {
    let threads = rayon::current_num_threads();
    if threads > 1 && m * n * k >= 1 << 18 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    }
}

/// `dst (m x n) = [dst +] scale * op(a) op(b)` for row-major operands: `op(a)` is `a` (m x k)
/// or, with `at`, the transpose of a stored (k x m); `op(b)` is `b` (k x n) or, with `bt`, the
/// transpose of a stored (n x k). `accumulate` adds to `dst`, else `dst` is only written. The one
/// call into the `gemm` crate (candle's CPU matmul) of the fused kernels; attention uses it per
/// head with `Parallelism::None`.
///
/// # Safety
/// `dst` must point to `m * n` writable values, initialised when `accumulate`.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_into<T: Real>(
    dst: *mut T,
    (m, n, k): (usize, usize, usize),
    (a, at): (&[T], bool),
    (b, bt): (&[T], bool),
    accumulate: bool,
    scale: T,
    par: gemm::Parallelism,
) {
    assert!(a.len() >= m * k && b.len() >= k * n && k > 0);
    super::flops::count_gemm(m, n, k);
    // A product split over threads stays with the `gemm` crate, the direct path is serial.
    // SAFETY: as this function's contract, with the extents just asserted.
    if matches!(par, gemm::Parallelism::None)
        && unsafe {
            super::small_gemm::try_gemm(dst, (m, n, k), (a, at), (b, bt), accumulate, scale)
        }
    {
        return;
    }
    let (a_cs, a_rs) = if at { (m as isize, 1) } else { (1, k as isize) };
    let (b_cs, b_rs) = if bt { (k as isize, 1) } else { (1, n as isize) };
    // SAFETY: the assert keeps every operand index inside its slice under these strides; the
    // caller guarantees `dst`. With `read_dst` false the GEMM writes every value of `dst`
    // without reading it (its `alpha` is then ignored).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            a_cs,
            a_rs,
            b.as_ptr(),
            b_cs,
            b_rs,
            T::one(),
            scale,
            false,
            false,
            false,
            par,
        );
    }
}

/// A new `m x n` buffer holding `op(a) op(b)`, written by the GEMM without zero-filling first.
fn gemm_new<T: Real>(dims: (usize, usize, usize), a: &[T], at: bool, b: &[T], bt: bool) -> Vec<T> {
    let len = dims.0 * dims.1;
    let mut out: Vec<T> = Vec::with_capacity(len);
    // SAFETY: `out` has capacity for the `m * n` values the GEMM writes (k > 0, asserted in
    // `gemm_into`), which are then all initialised.
    unsafe {
        let par = parallelism(dims.0, dims.1, dims.2);
        gemm_into(
            out.as_mut_ptr(),
            dims,
            (a, at),
            (b, bt),
            false,
            T::one(),
            par,
        );
        out.set_len(len);
    }
    out
}

/// `(rows, d_in)` of `x` and `d_out` of `w`, checked.
fn dims(op: &str, lx: &Layout, lw: &Layout) -> Result<(usize, usize, usize)> {
    match (lx.shape().dims(), lw.shape().dims()) {
        ([r, i], [o, i2]) if i == i2 && *i > 0 => Ok((*r, *i, *o)),
        (a, b) => bail!("{op}: expected x (rows, d_in) and w (d_out, d_in), got {a:?}, {b:?}"),
    }
}

/// The forward's name (one for both arities, so it is not ambiguous between them).
const LINEAR: &str = "fused-linear";

/// `x @ w^T (+ b)`: the forward.
struct Linear;

impl Kernel<2> for Linear {
    const NAME: &'static str = LINEAR;

    fn run<T: Real>(&self, [(x, lx), (w, lw)]: Args<T, 2>) -> Out<T> {
        let (r, i, o) = dims(LINEAR, lx, lw)?;
        Ok((gemm_new((r, o, i), x, false, w, true), (r, o).into()))
    }
}

impl Kernel<3> for Linear {
    const NAME: &'static str = LINEAR;

    fn run<T: Real>(&self, [(x, lx), (w, lw), (b, lb)]: Args<T, 3>) -> Out<T> {
        let (r, i, o) = dims(LINEAR, lx, lw)?;
        if lb.shape().dims() != [o] {
            bail!("{LINEAR}: bias must be ({o}), got {:?}", lb.shape());
        }
        let mut out: Vec<T> = Vec::with_capacity(r * o);
        for _ in 0..r {
            out.extend_from_slice(b);
        }
        // SAFETY: `out` holds `r * o` initialised values.
        let par = parallelism(r, o, i);
        unsafe {
            gemm_into(
                out.as_mut_ptr(),
                (r, o, i),
                (x, false),
                (w, true),
                true,
                T::one(),
                par,
            )
        };
        Ok((out, (r, o).into()))
    }
}

/// `(dx, dw)` of the inputs autograd tracks.
fn grads(x: &Tensor, w: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
    let grad = grad.contiguous()?;
    let dx = match x.track_op() {
        true => Some(grad.apply_op2_no_bwd(w, &InputGrad)?),
        false => None,
    };
    let dw = match w.track_op() {
        true => Some(grad.apply_op2_no_bwd(x, &WeightGrad)?),
        false => None,
    };
    Ok((dx, dw))
}

impl CustomOp2 for Linear {
    kernel_op!(2);

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        grads(x, w, grad)
    }
}

impl CustomOp3 for Linear {
    kernel_op!(3);

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw) = grads(x, w, grad)?;
        let db = match b.track_op() {
            true => Some(grad.contiguous()?.apply_op1_no_bwd(&BiasGrad)?),
            false => None,
        };
        Ok((dx, dw, db))
    }
}

/// `dx = dy @ w`: (rows, d_out) x (d_out, d_in).
struct InputGrad;

impl Kernel<2> for InputGrad {
    const NAME: &'static str = "fused-linear-dx";

    fn run<T: Real>(&self, [(g, lg), (w, lw)]: Args<T, 2>) -> Out<T> {
        let op = self.op_name();
        let (r, o, i) = match (lg.shape().dims(), lw.shape().dims()) {
            ([r, o], [o2, i]) if o == o2 && *o > 0 => (*r, *o, *i),
            (a, b) => bail!("{op}: gradient {a:?} does not fit weight {b:?}"),
        };
        Ok((gemm_new((r, i, o), g, false, w, false), (r, i).into()))
    }
}

impl CustomOp2 for InputGrad {
    kernel_op!(2);
}

/// `dw = dy^T @ x`: (d_out, rows) x (rows, d_in).
struct WeightGrad;

impl Kernel<2> for WeightGrad {
    const NAME: &'static str = "fused-linear-dw";

    fn run<T: Real>(&self, [(g, lg), (x, lx)]: Args<T, 2>) -> Out<T> {
        let op = self.op_name();
        let (r, o, i) = match (lg.shape().dims(), lx.shape().dims()) {
            ([r, o], [r2, i]) if r == r2 => (*r, *o, *i),
            (a, b) => bail!("{op}: gradient {a:?} does not fit input {b:?}"),
        };
        if r == 0 {
            return Ok((vec![T::zero(); o * i], (o, i).into()));
        }
        Ok((gemm_new((o, i, r), g, true, x, false), (o, i).into()))
    }
}

impl CustomOp2 for WeightGrad {
    kernel_op!(2);
}

/// `db = sum over rows of dy`, rows added in order (deterministic).
struct BiasGrad;

impl Kernel<1> for BiasGrad {
    const NAME: &'static str = "fused-linear-db";

    fn run<T: Real>(&self, [(g, lg)]: Args<T, 1>) -> Out<T> {
        let o = match lg.shape().dims() {
            [_, o] => *o,
            d => bail!(
                "{}: gradient must be (rows, d_out), got {d:?}",
                self.op_name()
            ),
        };
        let mut db = vec![T::zero(); o];
        for row in g.chunks(o.max(1)) {
            for (a, &v) in db.iter_mut().zip(row) {
                *a += v;
            }
        }
        Ok((db, Shape::from(o)))
    }
}

impl candle_core::CustomOp1 for BiasGrad {
    kernel_op!(1);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::testutil::{compare, finite_diff, inputs, max_rel, randn, FWD_TOL, GRAD_TOL};
    use candle_core::{DType, Var};

    /// (x dims, d_out): rank 2 and 3 inputs, one-row and one-feature edge cases.
    const SHAPES: &[(&[usize], usize)] = &[
        (&[5, 7], 3),
        (&[2, 4, 16], 9),
        (&[1, 1], 1),
        (&[3, 1, 6], 1),
        (&[70, 33], 40),
    ];

    fn cases(dt: DType) -> Result<Vec<Vec<Tensor>>> {
        SHAPES
            .iter()
            .enumerate()
            .map(|(s, &(xd, o))| {
                let i = *xd.last().unwrap();
                inputs(s as u64, &[xd, &[o, i], &[o]], dt)
            })
            .collect()
    }

    fn with_bias(v: &[Tensor]) -> Result<Tensor> {
        linear(&v[0], &v[1], Some(&v[2]))
    }

    fn no_bias(v: &[Tensor]) -> Result<Tensor> {
        linear(&v[0], &v[1], None)
    }

    #[test]
    fn matches_composite() -> Result<()> {
        for v in cases(DType::F32)? {
            compare(&v, &with_bias, &|v| {
                linear_composite(&v[0], &v[1], Some(&v[2]))
            })?;
            compare(&v[..2], &no_bias, &|v| linear_composite(&v[0], &v[1], None))?;
        }
        Ok(())
    }

    #[test]
    fn finite_differences_f64() -> Result<()> {
        for v in cases(DType::F64)? {
            finite_diff(&v, &with_bias)?;
            finite_diff(&v[..2], &no_bias)?;
        }
        Ok(())
    }

    /// A frozen weight (a plain tensor, as the backbone base and the world model hold) gets no
    /// gradient, and the input's gradient is the composite's.
    #[test]
    fn frozen_weight_gets_no_gradient() -> Result<()> {
        let x = Var::from_tensor(&randn(1, &[4, 3, 8], DType::F32)?)?;
        let w = randn(2, &[5, 8], DType::F32)?;
        let b = randn(3, &[5], DType::F32)?;
        let r = randn(4, &[4, 3, 5], DType::F32)?;
        let yf = linear(x.as_tensor(), &w, Some(&b))?;
        let yc = linear_composite(x.as_tensor(), &w, Some(&b))?;
        assert!(max_rel(&yf, &yc)? < FWD_TOL);
        let gf = (&yf * &r)?.sum_all()?.backward()?;
        let gc = (&yc * &r)?.sum_all()?.backward()?;
        assert!(gf.get(&w).is_none() && gf.get(&b).is_none());
        let (a, c) = (
            gf.get(x.as_tensor()).unwrap(),
            gc.get(x.as_tensor()).unwrap(),
        );
        assert!(max_rel(a, c)? < GRAD_TOL);
        Ok(())
    }
}
