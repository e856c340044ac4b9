//! Fused SiLU `x * sigmoid(x)` and the SwiGLU product `silu(gate) * up`, with one-pass backward.
//!
//! candle's `silu` is a unary map over glibc's scalar `expf` (`__expf_fma` + `unary_map`: 12 %
//! of a batch-8 query's profile, in LLaMA's MLP), and its recorded backward is a chain of
//! elementwise ops; the SwiGLU product adds a full-size temporary and a multiply on top. Here
//! `exp` is [`super::fastmath`]'s and each direction is one pass:
//! `silu'(x) = s (1 + x (1 - s))` with `s = sigmoid(x)`.

use candle_core::{CustomOp1, CustomOp2, CustomOp3, Result, Tensor};

use super::kernel::{fused1, fused2, grad1, kernel_op, packed_grads, same_len, Args, Kernel, Out};
use super::{map, map2, packed, supported, Real};

/// SiLU (swish) `x * sigmoid(x)`; fused on the CPU for f32/f64, candle's `silu` otherwise.
pub fn silu(x: &Tensor) -> Result<Tensor> {
    fused1(supported("silu", &[x]).then_some(Silu), x, || x.silu())
}

/// LLaMA's gated MLP product `silu(gate) * up` (same shapes); fused on the CPU for f32/f64,
/// [`swiglu_composite`] otherwise.
pub fn swiglu(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    fused2(
        (supported("silu", &[gate, up]) && gate.dims() == up.dims()).then_some(SwiGlu),
        (gate, up),
        || swiglu_composite(gate, up),
    )
}

/// The differentiable composite expression of [`swiglu`].
pub fn swiglu_composite(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    gate.silu()? * up
}

#[inline(always)]
fn sigmoid<T: Real>(v: T) -> T {
    T::one() / (T::one() + (T::zero() - v).exp())
}

#[inline(always)]
fn silu_value<T: Real>(v: T) -> T {
    v * sigmoid(v)
}

#[inline(always)]
fn silu_derivative<T: Real>(v: T) -> T {
    let s = sigmoid(v);
    s * (T::one() + v * (T::one() - s))
}

struct Silu;

impl Kernel<1> for Silu {
    const NAME: &'static str = "fused-silu";

    fn run<T: Real>(&self, [(x, l)]: Args<T, 1>) -> Out<T> {
        Ok((map(x, silu_value), l.shape().clone()))
    }
}

impl CustomOp1 for Silu {
    kernel_op!(1);

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        grad1(x, grad, &SiluBwd)
    }
}

/// `(x, dy) -> dy * silu'(x)`.
struct SiluBwd;

impl Kernel<2> for SiluBwd {
    const NAME: &'static str = "fused-silu-bwd";

    fn run<T: Real>(&self, [(x, l), (g, _)]: Args<T, 2>) -> Out<T> {
        same_len(self.op_name(), x, g)?;
        Ok((
            map2(x, g, |v, gv| gv * silu_derivative(v)),
            l.shape().clone(),
        ))
    }
}

impl CustomOp2 for SiluBwd {
    kernel_op!(2);
}

struct SwiGlu;

impl Kernel<2> for SwiGlu {
    const NAME: &'static str = "fused-swiglu";

    fn run<T: Real>(&self, [(g, l), (u, _)]: Args<T, 2>) -> Out<T> {
        same_len(self.op_name(), g, u)?;
        Ok((map2(g, u, |gv, uv| silu_value(gv) * uv), l.shape().clone()))
    }
}

impl CustomOp2 for SwiGlu {
    kernel_op!(2);

    fn bwd(
        &self,
        gate: &Tensor,
        up: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let [dg, du] = packed_grads((gate, up), grad, &SwiGluBwd, [gate.shape(), up.shape()])?;
        Ok((Some(dg), Some(du)))
    }
}

/// `(gate, up, dy) -> [dy * up * silu'(gate), dy * silu(gate)]` packed.
struct SwiGluBwd;

impl Kernel<3> for SwiGluBwd {
    const NAME: &'static str = "fused-swiglu-bwd";

    fn run<T: Real>(&self, [(g, _), (u, _), (dy, _)]: Args<T, 3>) -> Out<T> {
        same_len(self.op_name(), g, u)?;
        same_len(self.op_name(), g, dy)?;
        let n = g.len();
        let out = packed(n, n, |dg| {
            let mut du = vec![T::zero(); n];
            let ins = g.iter().zip(u).zip(dy);
            for ((dgi, dui), ((&gv, &uv), &d)) in dg.iter_mut().zip(du.iter_mut()).zip(ins) {
                let s = sigmoid(gv);
                *dgi = d * uv * s * (T::one() + gv * (T::one() - s));
                *dui = d * gv * s;
            }
            du
        });
        Ok((out, (2 * n).into()))
    }
}

impl CustomOp3 for SwiGluBwd {
    kernel_op!(3);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::testutil::{compare, finite_diff, inputs};
    use candle_core::DType;

    const SHAPES: &[&[usize]] = &[&[2, 3, 16], &[1, 1, 7], &[5], &[3, 700]];

    /// `[3 * x, y]` (seeds `i`, `10 + i`) of shape `i`: `x` reaches SiLU's saturated tails.
    fn cases(dt: DType) -> Result<Vec<Vec<Tensor>>> {
        let case = |(i, s): (usize, &&[usize])| {
            let mut v = inputs(i as u64, &[s, s], dt)?;
            v[0] = (&v[0] * 3.0)?;
            Ok(v)
        };
        SHAPES.iter().enumerate().map(case).collect()
    }

    #[test]
    fn matches_candle() -> Result<()> {
        for v in cases(DType::F32)? {
            compare(&v[..1], &|t| silu(&t[0]), &|t| t[0].silu())?;
            compare(&v, &|t| swiglu(&t[0], &t[1]), &|t| {
                swiglu_composite(&t[0], &t[1])
            })?;
        }
        Ok(())
    }

    #[test]
    fn finite_differences_f64() -> Result<()> {
        for v in cases(DType::F64)? {
            finite_diff(&v[..1], &|t| silu(&t[0]))?;
            finite_diff(&v, &|t| swiglu(&t[0], &t[1]))?;
        }
        Ok(())
    }

    #[test]
    fn saturates_without_nan() -> Result<()> {
        let x = Tensor::new(
            &[-200f32, -90.0, 0.0, 90.0, 200.0],
            &candle_core::Device::Cpu,
        )?;
        let y = silu(&x)?.to_vec1::<f32>()?;
        assert_eq!(&y[..3], &[0.0, 0.0, 0.0]);
        assert_eq!(&y[3..], &[90.0, 200.0]);
        Ok(())
    }
}
