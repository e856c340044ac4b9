//! Multi-head attention with an additive mask; self- and cross-attention.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::linear::{Linear, LoraConfig};

/// Scaled dot-product attention on `(B, H, Tq, Dh)` / `(B, H, Tk, Dh)` tensors.
/// `mask` is additive and broadcastable to `(B, H, Tq, Tk)` (0 = attend, `-inf`/large negative = not).
pub fn scaled_dot_product(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    train: bool,
) -> Result<Tensor> {
    let dh = q.dim(D::Minus1)?;
    let scale = 1.0 / (dh as f64).sqrt();
    if train {
        // Differentiable: fused CPU kernel (f32/f64) or the composite expression.
        return crate::fused::attention(q, k, v, mask, scale);
    }
    if crate::fused::enabled("infer_attention") {
        // At inference the fused kernel also saves the transposed-K copy, the broadcast mask
        // sum and candle's scalar-`exp` softmax; where it does not apply, candle's path below.
        if let Some(y) = crate::fused::attention_fused_only(q, k, v, mask, scale)? {
            return Ok(y);
        }
    }
    inference_attention(q, k, v, mask, scale)
}

/// Inference attention with candle's fused softmax (no backward).
fn inference_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    scale: f64,
) -> Result<Tensor> {
    let att = crate::fused::attention::attention_scores(q, k, mask, scale)?;
    candle_nn::ops::softmax_last_dim(&att)?.matmul(&v.contiguous()?)
}

/// `(B, T, H*Dh) -> (B, H, T, Dh)`.
pub fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, t, d) = x.dims3()?;
    x.reshape((b, t, heads, d / heads))?.transpose(1, 2)
}

/// `(B, H, T, Dh) -> (B, T, H*Dh)`.
pub fn merge_heads(x: &Tensor) -> Result<Tensor> {
    let (b, h, t, dh) = x.dims4()?;
    x.transpose(1, 2)?.contiguous()?.reshape((b, t, h * dh))
}

/// Multi-head attention with separate `q_proj`, `k_proj`, `v_proj`, `o_proj` (weight names).
/// Used for Pearl's own modules (proprio encoder, FutureEncoder, RefineNet, action head).
#[derive(Clone, Debug)]
pub struct MultiHeadAttention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    heads: usize,
}

impl MultiHeadAttention {
    /// `dim`: query width; `kv_dim`: memory width (== dim for self-attention); `out_dim`: output.
    pub fn new(
        dim: usize,
        kv_dim: usize,
        out_dim: usize,
        heads: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        Self::with_lora(dim, kv_dim, out_dim, heads, None, vb)
    }

    pub fn with_lora(
        dim: usize,
        kv_dim: usize,
        out_dim: usize,
        heads: usize,
        lora: Option<LoraConfig>,
        vb: VarBuilder,
    ) -> Result<Self> {
        if !dim.is_multiple_of(heads) {
            candle_core::bail!("attention width {dim} is not divisible by {heads} heads");
        }
        Ok(Self {
            q: Linear::with_lora(dim, dim, true, lora, vb.pp("q_proj"))?,
            k: Linear::with_lora(kv_dim, dim, true, lora, vb.pp("k_proj"))?,
            v: Linear::with_lora(kv_dim, dim, true, lora, vb.pp("v_proj"))?,
            o: Linear::with_lora(dim, out_dim, true, lora, vb.pp("o_proj"))?,
            heads,
        })
    }

    /// `x`: (B, Tq, dim); `memory`: (B, Tk, kv_dim) or `None` for self-attention.
    pub fn forward_t(
        &self,
        x: &Tensor,
        memory: Option<&Tensor>,
        mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let mem = memory.unwrap_or(x);
        let q = split_heads(&self.q.forward(x)?, self.heads)?;
        let k = split_heads(&self.k.forward(mem)?, self.heads)?;
        let v = split_heads(&self.v.forward(mem)?, self.heads)?;
        let y = scaled_dot_product(&q, &k, &v, mask, train)?;
        self.o.forward(&merge_heads(&y)?)
    }

    /// Parameter count of this layout (for `pearl info` without allocating).
    pub fn params(dim: usize, kv_dim: usize, out_dim: usize) -> usize {
        (dim * dim + dim) + 2 * (kv_dim * dim + dim) + (dim * out_dim + out_dim)
    }
}

/// Additive mask value for "may not attend" (finite so fully masked rows stay finite).
pub const MASK_NEG: f32 = -1e9;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use candle_core::{DType, Device};

    #[test]
    fn masked_keys_get_no_weight_and_paths_agree() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(0);
        let q = rng.randn((1, 2, 3, 4), DType::F32, &dev)?;
        let k = rng.randn((1, 2, 5, 4), DType::F32, &dev)?;
        let v = rng.randn((1, 2, 5, 4), DType::F32, &dev)?;
        // Mask the last key: output must equal attention over the first four keys only.
        let mask = Tensor::from_vec(vec![0f32, 0., 0., 0., MASK_NEG], (1, 1, 1, 5), &dev)?;
        let a = scaled_dot_product(&q, &k, &v, Some(&mask), true)?;
        let b = scaled_dot_product(&q, &k.narrow(2, 0, 4)?, &v.narrow(2, 0, 4)?, None, false)?;
        let d = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(d < 1e-5, "{d}");
        // The fused kernel at inference agrees with candle's softmax path.
        let fused = crate::fused::attention(&q, &k, &v, Some(&mask), 0.5)?;
        let candle = inference_attention(&q, &k, &v, Some(&mask), 0.5)?;
        let d = (fused - candle)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(d < 1e-5, "{d}");
        Ok(())
    }
}
