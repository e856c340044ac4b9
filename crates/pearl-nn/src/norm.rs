//! LayerNorm / RMSNorm. Training: differentiable fused CPU kernels ([`crate::fused`], f32/f64)
//! with the composite expression as fallback; inference: candle's fused kernels.

use candle_core::{Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::fused;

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
        // Differentiable: the fused CPU kernel (f32/f64) or the composite expression.
        match (&self.weight, &self.bias) {
            (None, None) => fused::layer_norm_no_affine(x, self.eps),
            (w, b) => fused::layer_norm(x, w.as_ref(), b.as_ref(), self.eps),
        }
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
        // Differentiable: the fused CPU kernel (f32/f64) or the composite expression.
        fused::rms_norm(x, &self.weight, self.eps)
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
