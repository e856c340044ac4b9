//! `Linear` with an optional LoRA adapter (Hu et al.; OFT: rank 16, alpha = min(rank, 16),
//! dropout 0, Gaussian A, zero B). Base weights are frozen; `merge` folds the adapter in for
//! inference.

use candle_core::{
    CpuStorage, CustomOp1, DType, Device, Layout, Module, Result, Shape, Storage, Tensor,
};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

/// LoRA hyper-parameters (paper Table 9: rank 16, dropout 0).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoraConfig {
    pub rank: usize,
    pub alpha: f64,
}

impl LoraConfig {
    /// OFT's choice: alpha = min(rank, 16).
    pub fn oft(rank: usize) -> Self {
        Self {
            rank,
            alpha: rank.min(16) as f64,
        }
    }
    pub fn scale(&self) -> f64 {
        self.alpha / self.rank as f64
    }
    /// Scalars a LoRA adapter adds to a `d_in -> d_out` linear layer.
    pub fn params(&self, d_in: usize, d_out: usize) -> usize {
        self.rank * (d_in + d_out)
    }
}

#[derive(Clone, Debug)]
struct Lora {
    a: Tensor, // (rank, d_in)
    b: Tensor, // (d_out, rank)
    scale: f64,
}

/// `y = x W^T + b (+ scale * x A^T B^T)`; weight names `weight`, `bias`, `lora_A.weight`,
/// `lora_B.weight` (PEFT's names without the adapter label).
#[derive(Clone, Debug)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
    lora: Option<Lora>,
}

impl Linear {
    pub fn from_weights(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self {
            weight,
            bias,
            lora: None,
        }
    }

    /// A plain linear layer with PyTorch's default init.
    pub fn new(d_in: usize, d_out: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        Self::with_lora(d_in, d_out, bias, None, vb)
    }

    /// Linear layer whose output is exactly zero at init (zero weight and bias).
    pub fn zeros(d_in: usize, d_out: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        Self::init(d_in, d_out, bias, Init::Const(0.0), vb)
    }

    /// Linear layer with `N(0, std^2)` weights and zero bias (small or zero-ish init).
    pub fn normal(d_in: usize, d_out: usize, bias: bool, std: f64, vb: VarBuilder) -> Result<Self> {
        Self::init(
            d_in,
            d_out,
            bias,
            Init::Randn {
                mean: 0.0,
                stdev: std,
            },
            vb,
        )
    }

    fn init(d_in: usize, d_out: usize, bias: bool, init: Init, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints((d_out, d_in), "weight", init)?;
        let bias = if bias {
            Some(vb.get_with_hints(d_out, "bias", Init::Const(0.0))?)
        } else {
            None
        };
        Ok(Self {
            weight,
            bias,
            lora: None,
        })
    }

    /// Linear layer, with a LoRA adapter when `lora` is given.
    pub fn with_lora(
        d_in: usize,
        d_out: usize,
        bias: bool,
        lora: Option<LoraConfig>,
        vb: VarBuilder,
    ) -> Result<Self> {
        let weight = vb.get_with_hints(
            (d_out, d_in),
            "weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        let bias = if bias {
            Some(uniform_bias(d_out, d_in, &vb)?)
        } else {
            None
        };
        let lora = match lora {
            Some(cfg) if cfg.rank > 0 => Some(Lora {
                a: vb.get_with_hints(
                    (cfg.rank, d_in),
                    "lora_A.weight",
                    Init::Randn {
                        mean: 0.0,
                        stdev: 1.0 / cfg.rank as f64,
                    },
                )?,
                b: vb.get_with_hints((d_out, cfg.rank), "lora_B.weight", Init::Const(0.0))?,
                scale: cfg.scale(),
            }),
            _ => None,
        };
        Ok(Self { weight, bias, lora })
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
    pub fn has_lora(&self) -> bool {
        self.lora.is_some()
    }

    /// Fold the adapter into the base weight (`W + scale * B A`) for inference.
    pub fn merge(&self) -> Result<Self> {
        let weight = match &self.lora {
            Some(l) => (&self.weight + (l.b.matmul(&l.a)? * l.scale)?)?,
            None => self.weight.clone(),
        };
        Ok(Self {
            weight,
            bias: self.bias.clone(),
            lora: None,
        })
    }
}

/// `x @ w^T` for inputs of any rank: the fused GEMM of [`crate::fused::linear`] where it
/// applies (`PEARL_FUSED`), else [`matmul_t_composite`].
pub fn matmul_t(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    crate::fused::linear(x, w, None)
}

/// `x @ w^T` for inputs of any rank (flattened to 2-D so the matmul is a single candle GEMM).
pub fn matmul_t_composite(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let dims = x.dims();
    let d_in = *dims.last().unwrap_or(&1);
    let rows = x.elem_count() / d_in.max(1);
    let y = x.reshape((rows, d_in))?.matmul(&w.t()?)?;
    let mut out = dims.to_vec();
    if let Some(l) = out.last_mut() {
        *l = w.dim(0)?;
    }
    y.reshape(out)
}

/// `x @ W^T` for a frozen `W` (not a `Var`) whose backward computes only the input gradient:
/// candle's matmul backward always computes both operand gradients, so every frozen linear layer
/// (backbone base weights, the world model) would pay a weight-gradient matmul nobody reads.
/// CPU, f32/f64 custom op; elsewhere the ordinary matmul.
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

/// PyTorch's default bias: `bias` of `n` values uniform in `+-1/sqrt(fan_in)`.
pub fn uniform_bias(n: usize, fan_in: usize, vb: &VarBuilder) -> Result<Tensor> {
    let bound = 1.0 / (fan_in as f64).sqrt();
    vb.get_with_hints(
        n,
        "bias",
        Init::Uniform {
            lo: -bound,
            up: bound,
        },
    )
}

/// `x @ w^T` (any rank, flattened to 2-D) with the input-only backward when it applies:
/// CPU, f32/f64, `w` not a `Var`, `x` tracked by autograd. Otherwise [`matmul_t_composite`].
/// The composite path of [`crate::fused::linear`] (the fused op skips frozen weight gradients
/// itself).
pub fn frozen_matmul_t(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let fits = matches!(x.device(), Device::Cpu)
        && matches!(x.dtype(), DType::F32 | DType::F64)
        && x.dtype() == w.dtype()
        && !w.is_variable()
        && !w.track_op()
        && x.track_op();
    if !fits {
        return matmul_t_composite(x, w);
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

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let Some(l) = &self.lora else {
            return crate::fused::linear(x, &self.weight, self.bias.as_ref());
        };
        let low = matmul_t(&matmul_t(x, &l.a)?, &l.b)?;
        let y = (crate::fused::linear(x, &self.weight, None)? + (low * l.scale)?)?;
        match &self.bias {
            Some(b) => y.broadcast_add(b),
            None => Ok(y),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::ParamStore;
    use candle_core::{DType, Device};

    #[test]
    fn lora_starts_as_identity_and_merge_matches() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let s = ParamStore::new(1, |n| n.contains("lora_"));
        let vb = s.vb(DType::F32, &dev);
        let cfg = LoraConfig::oft(4);
        let l = Linear::with_lora(6, 5, true, Some(cfg), vb.pp("fc"))?;
        let x = crate::rng::Rng::new(2).randn((3, 6), DType::F32, &dev)?;
        let base = Linear::from_weights(l.weight().clone(), l.bias().cloned());
        let d0 = (l.forward(&x)? - base.forward(&x)?)?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert_eq!(d0, 0.0, "B = 0 at init");
        s.set_var(
            "fc.lora_B.weight",
            &crate::rng::Rng::new(3).randn((5, 4), DType::F32, &dev)?,
        )?;
        let l = Linear::with_lora(6, 5, true, Some(cfg), vb.pp("fc"))?;
        let merged = l.merge()?;
        let d = (l.forward(&x)? - merged.forward(&x)?)?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert!(d < 1e-5, "merge drift {d}");
        assert_eq!(s.vars().len(), 2, "only the adapter trains");
        Ok(())
    }
}
