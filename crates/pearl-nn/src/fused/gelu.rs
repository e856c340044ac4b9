//! Fused GELU, exact (erf) and tanh-approximated, with a one-pass backward.
//!
//! Exact: `0.5 * x * (1 + erf(x / sqrt 2))` (candle `gelu_erf`, PyTorch `nn.GELU()`).
//! Tanh: `0.5 * x * (1 + tanh(sqrt(2/pi) * (x + 0.044715 x^3)))` (candle `gelu`,
//! `gelu_pytorch_tanh`). candle's forward is already one kernel, but its recorded backward
//! is a chain of ~8 elementwise ops (each a full-size temporary; erf alone is ~4% of a
//! training profile); here the derivative is one pass.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

use super::{for_rows, slice, storage, supported, unsupported, Real};

/// Exact (erf) GELU; fused on the CPU for f32/f64, candle's `gelu_erf` otherwise.
pub fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    if supported(&[x]) {
        x.contiguous()?.apply_op1(Gelu { kind: Kind::Erf })
    } else {
        x.gelu_erf()
    }
}

/// tanh-approximated GELU; fused on the CPU for f32/f64, candle's `gelu` otherwise.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    if supported(&[x]) {
        x.contiguous()?.apply_op1(Gelu { kind: Kind::Tanh })
    } else {
        x.gelu()
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Erf,
    Tanh,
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
        Kind::Tanh => {
            let u = T::from_f64(SQRT_TWO_OVER_PI) * v * (T::one() + T::from_f64(COEF) * v * v);
            half * v * (T::one() + u.tanh())
        }
    }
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
        Kind::Tanh => {
            let c = T::from_f64(SQRT_TWO_OVER_PI);
            let a = T::from_f64(COEF);
            let t = (c * v * (T::one() + a * v * v)).tanh();
            let du = c * (T::one() + T::from_f64(3.0) * a * v * v);
            half * (T::one() + t) + half * v * (T::one() - t * t) * du
        }
    }
}

/// Elementwise work is split into rows of this many values for the row-parallel driver.
const CHUNK: usize = 1024;

fn map<T: Real>(x: &[T], f: impl Fn(usize, T) -> T + Sync) -> Vec<T> {
    let mut out = vec![T::zero(); x.len()];
    for_rows(&mut out, CHUNK, |r, o| {
        let base = r * CHUNK;
        for (k, o) in o.iter_mut().enumerate() {
            *o = f(base + k, x[base + k]);
        }
    });
    out
}

struct Gelu {
    kind: Kind,
}

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        match self.kind {
            Kind::Erf => "fused-gelu-erf",
            Kind::Tanh => "fused-gelu-tanh",
        }
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(op: &Gelu, s: &CpuStorage, l: &Layout) -> Result<Vec<T>> {
            let x = slice::<T>(s, l, op.name())?;
            Ok(map(x, |_, v| value(op.kind, v)))
        }
        match s {
            CpuStorage::F32(_) => Ok(storage(run::<f32>(self, s, l)?, l.shape().clone())),
            CpuStorage::F64(_) => Ok(storage(run::<f64>(self, s, l)?, l.shape().clone())),
            _ => unsupported(self.name(), s),
        }
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let dx = x.apply_op2_no_bwd(&grad.contiguous()?, &GeluBwd { kind: self.kind })?;
        Ok(Some(dx))
    }
}

/// `(x, dy) -> dy * gelu'(x)`.
struct GeluBwd {
    kind: Kind,
}

impl CustomOp2 for GeluBwd {
    fn name(&self) -> &'static str {
        "fused-gelu-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        fn run<T: Real>(
            op: &GeluBwd,
            s1: &CpuStorage,
            l1: &Layout,
            s2: &CpuStorage,
            l2: &Layout,
        ) -> Result<Vec<T>> {
            let x = slice::<T>(s1, l1, op.name())?;
            let g = slice::<T>(s2, l2, op.name())?;
            if x.len() != g.len() {
                candle_core::bail!("{}: gradient size mismatch", op.name());
            }
            Ok(map(x, |i, v| g[i] * derivative(op.kind, v)))
        }
        match s1 {
            CpuStorage::F32(_) => Ok(storage(
                run::<f32>(self, s1, l1, s2, l2)?,
                l1.shape().clone(),
            )),
            CpuStorage::F64(_) => Ok(storage(
                run::<f64>(self, s1, l1, s2, l2)?,
                l1.shape().clone(),
            )),
            _ => unsupported(self.name(), s1),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fused::testutil::{compare, finite_diff, randn};
    use candle_core::DType;

    const SHAPES: &[&[usize]] = &[&[2, 3, 16], &[1, 1, 7], &[5], &[3, 700]];

    #[test]
    fn matches_candle() -> Result<()> {
        for (i, s) in SHAPES.iter().enumerate() {
            let x = (randn(i as u64, s, DType::F32)? * 3.0)?;
            compare(
                std::slice::from_ref(&x),
                &|t| gelu_erf(&t[0]),
                &|t| t[0].gelu_erf(),
                1e-5,
                1e-4,
            )?;
            compare(&[x], &|t| gelu_tanh(&t[0]), &|t| t[0].gelu(), 1e-5, 1e-4)?;
        }
        Ok(())
    }

    #[test]
    fn finite_differences_f64() -> Result<()> {
        for (i, s) in SHAPES.iter().enumerate() {
            let x = (randn(i as u64, s, DType::F64)? * 3.0)?;
            finite_diff(std::slice::from_ref(&x), &|t| gelu_erf(&t[0]))?;
            finite_diff(&[x], &|t| gelu_tanh(&t[0]))?;
        }
        Ok(())
    }
}
