//! Plumbing shared by every fused op: the f32 / f64 dispatch of `cpu_fwd` (storage and layout
//! extraction, contiguity checks), applying an op to contiguous inputs, the packed-gradient
//! backward, and the shape checks several kernels share.

use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor,
};

use super::{slice, storage, supported, unsupported, Real};

/// The inputs of a [`Kernel`]: contiguous slices (in op order) with their layouts.
pub(crate) type Args<'a, T, const N: usize> = [(&'a [T], &'a Layout); N];
/// The output of a [`Kernel`]: values and shape.
pub(crate) type Out<T> = Result<(Vec<T>, Shape)>;

/// The typed CPU body of a fused op with `N` inputs.
pub(crate) trait Kernel<const N: usize> {
    /// The op's name (in errors and as the `CustomOp` name).
    const NAME: &'static str;
    fn op_name(&self) -> &'static str {
        Self::NAME
    }
    fn run<T: Real>(&self, args: Args<T, N>) -> Out<T>;
}

/// `cpu_fwd` of a [`Kernel`]: picks f32 or f64 from the first input's storage.
pub(crate) fn dispatch<const N: usize, K: Kernel<N>>(
    k: &K,
    args: [(&CpuStorage, &Layout); N],
) -> Result<(CpuStorage, Shape)> {
    fn typed<const N: usize, T: Real, K: Kernel<N>>(
        k: &K,
        args: [(&CpuStorage, &Layout); N],
    ) -> Result<(CpuStorage, Shape)> {
        let xs = args
            .iter()
            .map(|&(s, l)| Ok((slice::<T>(s, l, k.op_name())?, l)))
            .collect::<Result<Vec<_>>>()?;
        let xs: Args<T, N> = match xs.try_into() {
            Ok(xs) => xs,
            Err(_) => unreachable!("one slice per input"),
        };
        let (v, shape) = k.run(xs)?;
        Ok(storage(v, shape))
    }
    match args[0].0 {
        CpuStorage::F32(_) => typed::<N, f32, K>(k, args),
        CpuStorage::F64(_) => typed::<N, f64, K>(k, args),
        s => unsupported(k.op_name(), s),
    }
}

/// `name` and `cpu_fwd` of a `CustomOp{1,2,3}` implemented by a [`Kernel`]; use inside the
/// `impl` block, with the op's arity.
macro_rules! kernel_op {
    (1) => {
        $crate::fused::kernel::kernel_op!(@ 1; s1 l1);
    };
    (2) => {
        $crate::fused::kernel::kernel_op!(@ 2; s1 l1, s2 l2);
    };
    (3) => {
        $crate::fused::kernel::kernel_op!(@ 3; s1 l1, s2 l2, s3 l3);
    };
    (@ $n:literal; $($s:ident $l:ident),+) => {
        fn name(&self) -> &'static str {
            $crate::fused::kernel::Kernel::<$n>::op_name(self)
        }

        fn cpu_fwd(
            &self,
            $($s: &candle_core::CpuStorage, $l: &candle_core::Layout),+
        ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
            $crate::fused::kernel::dispatch::<$n, Self>(self, [$(($s, $l)),+])
        }
    };
}
pub(crate) use kernel_op;

/// The fused `op` (when there is one) applied to the contiguous `x`, else `fallback()`.
pub(crate) fn fused1(
    op: Option<impl CustomOp1 + Send + Sync + 'static>,
    x: &Tensor,
    fallback: impl FnOnce() -> Result<Tensor>,
) -> Result<Tensor> {
    match op {
        Some(op) => x.contiguous()?.apply_op1(op),
        None => fallback(),
    }
}

/// Two-input [`fused1`].
pub(crate) fn fused2(
    op: Option<impl CustomOp2 + Send + Sync + 'static>,
    (x, y): (&Tensor, &Tensor),
    fallback: impl FnOnce() -> Result<Tensor>,
) -> Result<Tensor> {
    match op {
        Some(op) => x.contiguous()?.apply_op2(&y.contiguous()?, op),
        None => fallback(),
    }
}

/// Three-input [`fused1`].
pub(crate) fn fused3(
    op: Option<impl CustomOp3 + Send + Sync + 'static>,
    (x, y, z): (&Tensor, &Tensor, &Tensor),
    fallback: impl FnOnce() -> Result<Tensor>,
) -> Result<Tensor> {
    match op {
        Some(op) => x
            .contiguous()?
            .apply_op3(&y.contiguous()?, &z.contiguous()?, op),
        None => fallback(),
    }
}

/// `op(x, contiguous grad)`: the single gradient of a one-input op.
pub(crate) fn grad1(x: &Tensor, grad: &Tensor, op: &impl CustomOp2) -> Result<Option<Tensor>> {
    Ok(Some(x.apply_op2_no_bwd(&grad.contiguous()?, op)?))
}

/// `op(a, b, contiguous grad)`: a packed gradient buffer, split into the given shapes.
pub(crate) fn packed_grads<const N: usize>(
    (a, b): (&Tensor, &Tensor),
    grad: &Tensor,
    op: &impl CustomOp3,
    shapes: [&Shape; N],
) -> Result<[Tensor; N]> {
    unpack(&a.apply_op3_no_bwd(b, &grad.contiguous()?, op)?, shapes)
}

/// Splits a flat packed gradient buffer into tensors of the given shapes.
pub(crate) fn unpack<const N: usize>(packed: &Tensor, shapes: [&Shape; N]) -> Result<[Tensor; N]> {
    let mut off = 0;
    let mut out = Vec::with_capacity(N);
    for s in shapes {
        let n = s.elem_count();
        out.push(packed.narrow(0, off, n)?.reshape(s)?);
        off += n;
    }
    match out.try_into() {
        Ok(out) => Ok(out),
        Err(_) => unreachable!("one tensor per shape"),
    }
}

/// Every gradient present.
pub(crate) fn all3([a, b, c]: [Tensor; 3]) -> (Option<Tensor>, Option<Tensor>, Option<Tensor>) {
    (Some(a), Some(b), Some(c))
}

/// Size of the last dimension (errors on rank 0).
pub(crate) fn last_dim(op: &str, l: &Layout) -> Result<usize> {
    match l.shape().dims().last() {
        Some(&d) => Ok(d),
        None => bail!("{op}: input must have at least one dim"),
    }
}

/// Errors unless the gradient has as many values as the input.
pub(crate) fn same_len<T>(op: &str, x: &[T], g: &[T]) -> Result<()> {
    if x.len() != g.len() {
        bail!("{op}: gradient size mismatch");
    }
    Ok(())
}

/// Errors unless `a` and `b` have one shape.
pub(crate) fn same_shape(op: &str, a: &Layout, b: &Layout, what: &str) -> Result<()> {
    if a.shape() != b.shape() {
        bail!("{op}: {what}");
    }
    Ok(())
}

/// `(B, T, D)` of a (B, T, D) input `l` and a (B, D) per-batch vector `lb`.
pub(crate) fn btd(op: &str, l: &Layout, lb: &Layout) -> Result<(usize, usize, usize)> {
    match (l.shape().dims(), lb.shape().dims()) {
        ([b, t, d], [b2, d2]) if b == b2 && d == d2 => Ok((*b, *t, *d)),
        (a, c) => bail!("{op}: expected (B, T, D) and (B, D), got {a:?}, {c:?}"),
    }
}

/// [`btd`] of the inputs of a backward kernel, whose gradient `lg` has the shape of `l`.
pub(crate) fn btd_grad(
    op: &str,
    l: &Layout,
    lb: &Layout,
    lg: &Layout,
) -> Result<(usize, usize, usize)> {
    let dims = btd(op, l, lb)?;
    same_shape(op, lg, l, "gradient shape mismatch")?;
    Ok(dims)
}

/// True when `ts` are [`supported`] for `op`, `x` is a non-empty (B, T, D) and every
/// `per_batch` is (B, D).
pub(crate) fn btd_fusable(
    op: &str,
    ts: &[&Tensor],
    x: &Tensor,
    per_batch: &[&Tensor],
) -> Result<bool> {
    if !(supported(op, ts) && x.rank() == 3 && x.elem_count() > 0) {
        return Ok(false);
    }
    let (b, _, d) = x.dims3()?;
    Ok(per_batch.iter().all(|p| p.dims() == [b, d]))
}
