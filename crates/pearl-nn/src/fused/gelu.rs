//! Fused GELU, exact (erf) and tanh-approximated, with a one-pass backward.
//!
//! Exact: `0.5 * x * (1 + erf(x / sqrt 2))` (candle `gelu_erf`, PyTorch `nn.GELU()`).
//! Tanh: `0.5 * x * (1 + tanh(sqrt(2/pi) * (x + 0.044715 x^3)))` (candle `gelu`,
//! `gelu_pytorch_tanh`). candle's forward is already one kernel, but its recorded backward
//! is a chain of ~8 elementwise ops (each a full-size temporary; erf alone is ~4% of a
//! training profile); here the derivative is one pass.

use candle_core::{CustomOp1, CustomOp2, Result, Tensor};

use super::kernel::{fused1, grad1, kernel_op, same_len, Args, Kernel, Out};
use super::{map, map2, supported, Real};

/// Exact (erf) GELU; fused on the CPU for f32/f64, candle's `gelu_erf` otherwise.
pub fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    fused1(
        supported("gelu", &[x]).then_some(Gelu { kind: Kind::Erf }),
        x,
        || x.gelu_erf(),
    )
}

/// tanh-approximated GELU; fused on the CPU for f32/f64, candle's `gelu` otherwise. Its `tanh`
/// is the fast f32 one when the op `tanh` is enabled, else the standard library's.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    let kind = if super::enabled("tanh") {
        Kind::Tanh
    } else {
        Kind::TanhStd
    };
    fused1(supported("gelu", &[x]).then_some(Gelu { kind }), x, || {
        x.gelu()
    })
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Erf,
    /// With [`Real::tanh`] (fast in f32).
    Tanh,
    /// With [`Real::tanh_std`]: the numerics before the fast `tanh`.
    TanhStd,
}

const SQRT_TWO_OVER_PI: f64 = 0.797_884_560_802_865_4;
const INV_SQRT_TWO_PI: f64 = 0.398_942_280_401_432_7;
const COEF: f64 = 0.044715;

#[inline(always)]
fn value<T: Real>(kind: Kind, v: T) -> T {
    let half = T::from_f64(0.5);
    match kind {
        Kind::Erf => {
            ((T::from_f64(std::f64::consts::FRAC_1_SQRT_2) * v).erf() + T::one()) * half * v
        }
        Kind::Tanh => half * v * (T::one() + tanh_arg(v).tanh()),
        Kind::TanhStd => half * v * (T::one() + tanh_arg(v).tanh_std()),
    }
}

/// `sqrt(2/pi) (x + 0.044715 x^3)`, the tanh GELU's argument.
#[inline(always)]
fn tanh_arg<T: Real>(v: T) -> T {
    T::from_f64(SQRT_TWO_OVER_PI) * v * (T::one() + T::from_f64(COEF) * v * v)
}

#[inline(always)]
fn derivative<T: Real>(kind: Kind, v: T) -> T {
    let half = T::from_f64(0.5);
    match kind {
        Kind::Erf => {
            let cdf = half * (T::one() + (T::from_f64(std::f64::consts::FRAC_1_SQRT_2) * v).erf());
            let pdf = T::from_f64(INV_SQRT_TWO_PI) * (T::from_f64(-0.5) * v * v).exp();
            cdf + v * pdf
        }
        Kind::Tanh => tanh_derivative(v, tanh_arg(v).tanh()),
        Kind::TanhStd => tanh_derivative(v, tanh_arg(v).tanh_std()),
    }
}

/// The tanh GELU's derivative given `t = tanh(tanh_arg(v))`.
#[inline(always)]
fn tanh_derivative<T: Real>(v: T, t: T) -> T {
    let half = T::from_f64(0.5);
    let du = T::from_f64(SQRT_TWO_OVER_PI) * (T::one() + T::from_f64(3.0 * COEF) * v * v);
    half * (T::one() + t) + half * v * (T::one() - t * t) * du
}

struct Gelu {
    kind: Kind,
}

impl Kernel<1> for Gelu {
    /// The erf variant's; [`Kernel::op_name`] tells the two apart.
    const NAME: &'static str = "fused-gelu-erf";

    fn op_name(&self) -> &'static str {
        match self.kind {
            Kind::Erf => "fused-gelu-erf",
            Kind::Tanh | Kind::TanhStd => "fused-gelu-tanh",
        }
    }

    fn run<T: Real>(&self, [(x, l)]: Args<T, 1>) -> Out<T> {
        let y = match self.kind {
            Kind::Erf => map(x, |v| value(Kind::Erf, v)),
            Kind::Tanh => map(x, |v| value(Kind::Tanh, v)),
            Kind::TanhStd => map(x, |v| value(Kind::TanhStd, v)),
        };
        Ok((y, l.shape().clone()))
    }
}

impl CustomOp1 for Gelu {
    kernel_op!(1);

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        grad1(x, grad, &GeluBwd { kind: self.kind })
    }
}

/// `(x, dy) -> dy * gelu'(x)`.
struct GeluBwd {
    kind: Kind,
}

impl Kernel<2> for GeluBwd {
    const NAME: &'static str = "fused-gelu-bwd";

    fn run<T: Real>(&self, [(x, l), (g, _)]: Args<T, 2>) -> Out<T> {
        same_len(self.op_name(), x, g)?;
        let dx = match self.kind {
            Kind::Erf => map2(x, g, |v, gv| gv * derivative(Kind::Erf, v)),
            Kind::Tanh => map2(x, g, |v, gv| gv * derivative(Kind::Tanh, v)),
            Kind::TanhStd => map2(x, g, |v, gv| gv * derivative(Kind::TanhStd, v)),
        };
        Ok((dx, l.shape().clone()))
    }
}

impl CustomOp2 for GeluBwd {
    kernel_op!(2);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::testutil::{compare, finite_diff, randn};
    use candle_core::DType;

    const SHAPES: &[&[usize]] = &[&[2, 3, 16], &[1, 1, 7], &[5], &[3, 700]];

    /// `3 * randn` (seed `i`) of shape `i`.
    fn cases(dt: DType) -> Result<Vec<[Tensor; 1]>> {
        let x = |(i, s): (usize, &&[usize])| Ok([(randn(i as u64, s, dt)? * 3.0)?]);
        SHAPES.iter().enumerate().map(x).collect()
    }

    #[test]
    fn matches_candle() -> Result<()> {
        for x in cases(DType::F32)? {
            compare(&x, &|t| gelu_erf(&t[0]), &|t| t[0].gelu_erf())?;
            compare(&x, &|t| gelu_tanh(&t[0]), &|t| t[0].gelu())?;
            let std_tanh = |t: &[Tensor]| {
                t[0].apply_op1(Gelu {
                    kind: Kind::TanhStd,
                })
            };
            compare(&x, &std_tanh, &|t| t[0].gelu())?;
        }
        Ok(())
    }

    #[test]
    fn finite_differences_f64() -> Result<()> {
        for x in cases(DType::F64)? {
            finite_diff(&x, &|t| gelu_erf(&t[0]))?;
            finite_diff(&x, &|t| gelu_tanh(&t[0]))?;
        }
        Ok(())
    }
}
