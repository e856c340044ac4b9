//! `x @ W^T` for a frozen `W` whose backward computes only the input gradient.
//!
//! candle's matmul backward always computes both operand gradients, also for a plain (frozen)
//! weight tensor, so a frozen world model inside SFT pays a weight-gradient matmul per linear
//! layer that nobody reads. This custom op (CPU, f32/f64) records `dL/dx = dL/dy @ W` only;
//! elsewhere the ordinary matmul is used.

use candle_core::{
    CpuStorage, CustomOp1, DType, Device, Layout, Module, Result, Shape, Storage, Tensor,
};
use pearl_nn::linear::{matmul_t, Linear};

struct FrozenMatmulT {
    w: Tensor, // (out, in), not a Var
}

fn cpu_tensor(s: &CpuStorage, l: &Layout) -> Result<Tensor> {
    let (start, end) = l
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg("frozen-matmul: non-contiguous input".into()))?;
    match s {
        CpuStorage::F32(v) => Tensor::from_slice(&v[start..end], l.shape(), &Device::Cpu),
        CpuStorage::F64(v) => Tensor::from_slice(&v[start..end], l.shape(), &Device::Cpu),
        _ => candle_core::bail!("frozen-matmul: unsupported dtype"),
    }
}

impl CustomOp1 for FrozenMatmulT {
    fn name(&self) -> &'static str {
        "frozen-matmul-t"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let y = cpu_tensor(s, l)?.matmul(&self.w.t()?)?;
        let (st, yl) = y.storage_and_layout();
        let (start, end) = yl.contiguous_offsets().ok_or_else(|| {
            candle_core::Error::Msg("frozen-matmul: non-contiguous output".into())
        })?;
        let out = match &*st {
            Storage::Cpu(CpuStorage::F32(v)) => CpuStorage::F32(v[start..end].to_vec()),
            Storage::Cpu(CpuStorage::F64(v)) => CpuStorage::F64(v[start..end].to_vec()),
            _ => candle_core::bail!("frozen-matmul: unexpected output storage"),
        };
        Ok((out, y.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.matmul(&self.w)?))
    }
}

/// `x @ w^T` (any rank, flattened to 2-D) with the input-only backward when it applies:
/// CPU, f32/f64, `w` not a `Var`, `x` tracked by autograd. Otherwise `pearl_nn`'s `matmul_t`.
pub fn frozen_matmul_t(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let fits = matches!(x.device(), Device::Cpu)
        && matches!(x.dtype(), DType::F32 | DType::F64)
        && x.dtype() == w.dtype()
        && !w.is_variable()
        && !w.track_op()
        && x.track_op();
    if !fits {
        return matmul_t(x, w);
    }
    let dims = x.dims();
    let d_in = *dims.last().unwrap_or(&1);
    let rows = x.elem_count() / d_in.max(1);
    let y = x
        .reshape((rows, d_in))?
        .contiguous()?
        .apply_op1(FrozenMatmulT { w: w.clone() })?;
    let mut out = dims.to_vec();
    if let Some(l) = out.last_mut() {
        *l = w.dim(0)?;
    }
    y.reshape(out)
}

/// A `pearl_nn::linear::Linear` (no LoRA) evaluated with [`frozen_matmul_t`].
#[derive(Clone, Debug)]
pub struct FrozenAwareLinear(pub Linear);

impl Module for FrozenAwareLinear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = frozen_matmul_t(x, self.0.weight())?;
        match self.0.bias() {
            Some(b) => y.broadcast_add(b),
            None => Ok(y),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;
    use pearl_nn::rng::Rng;

    #[test]
    fn same_value_and_input_gradient_as_matmul() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(0);
        let w = rng.randn((5, 4), DType::F64, &dev)?;
        let x = Var::from_tensor(&rng.randn((2, 3, 4), DType::F64, &dev)?)?;
        let r = rng.randn((2, 3, 5), DType::F64, &dev)?;
        let a = frozen_matmul_t(x.as_tensor(), &w)?;
        let b = matmul_t(x.as_tensor(), &w)?;
        assert!((&a - &b)?.abs()?.max_all()?.to_scalar::<f64>()? < 1e-12);
        let ga = a.mul(&r)?.sum_all()?.backward()?;
        let gb = b.mul(&r)?.sum_all()?.backward()?;
        let d = (ga.get(x.as_tensor()).unwrap() - gb.get(x.as_tensor()).unwrap())?;
        assert!(d.abs()?.max_all()?.to_scalar::<f64>()? < 1e-12);
        assert!(
            ga.get(&w).is_none(),
            "no gradient computed for the frozen weight"
        );
        Ok(())
    }
}
