//! LayerNorm / RMSNorm: differentiable composite path for training, fused kernels for inference.

use candle_core::{Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

/// LayerNorm over the last dimension; weight names `weight`, `bias`.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Option<Tensor>,
    bias: Option<Tensor>,
    eps: f64,
}

impl LayerNorm {
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: Some(vb.get_with_hints(dim, "weight", Init::Const(1.0))?),
            bias: Some(vb.get_with_hints(dim, "bias", Init::Const(0.0))?),
            eps,
        })
    }

    /// LayerNorm without learnable affine (AdaLN blocks: `elementwise_affine=False`).
    pub fn no_affine(eps: f64) -> Self {
        Self {
            weight: None,
            bias: None,
            eps,
        }
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train {
            if let (Some(w), Some(b)) = (&self.weight, &self.bias) {
                if x.is_contiguous() {
                    return candle_nn::ops::layer_norm(x, w, b, self.eps as f32);
                }
            }
        }
        let x32 = upcast(x)?;
        let mean = x32.mean_keepdim(D::Minus1)?;
        let xc = x32.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let mut y = xc
            .broadcast_div(&(var + self.eps)?.sqrt()?)?
            .to_dtype(x.dtype())?;
        if let Some(w) = &self.weight {
            y = y.broadcast_mul(w)?;
        }
        if let Some(b) = &self.bias {
            y = y.broadcast_add(b)?;
        }
        Ok(y)
    }
}

/// RMSNorm (LLaMA); weight name `weight`.
#[derive(Clone, Debug)]
pub struct RmsNorm {
    weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?,
            eps,
        })
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train && x.is_contiguous() {
            return candle_nn::ops::rms_norm(x, &self.weight, self.eps as f32);
        }
        let x32 = upcast(x)?;
        let ms = x32.sqr()?.mean_keepdim(D::Minus1)?;
        let y = x32
            .broadcast_div(&(ms + self.eps)?.sqrt()?)?
            .to_dtype(x.dtype())?;
        y.broadcast_mul(&self.weight)
    }
}

/// Half-precision inputs are normalised in f32; f32/f64 stay as they are.
fn upcast(x: &Tensor) -> Result<Tensor> {
    match x.dtype() {
        candle_core::DType::BF16 | candle_core::DType::F16 => x.to_dtype(candle_core::DType::F32),
        _ => Ok(x.clone()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::ParamStore;
    use candle_core::{DType, Device};

    #[test]
    fn fused_and_differentiable_paths_agree() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let s = ParamStore::all_frozen(0);
        let vb = s.vb(DType::F32, &dev);
        let x = crate::rng::Rng::new(1).randn((2, 3, 16), DType::F32, &dev)?;
        let ln = LayerNorm::new(16, 1e-5, vb.pp("ln"))?;
        let rms = RmsNorm::new(16, 1e-6, vb.pp("rms"))?;
        for (a, b) in [
            (ln.forward_t(&x, true)?, ln.forward_t(&x, false)?),
            (rms.forward_t(&x, true)?, rms.forward_t(&x, false)?),
        ] {
            let d = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(d < 1e-5, "{d}");
        }
        Ok(())
    }
}
