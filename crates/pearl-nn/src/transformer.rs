//! Pre-LN transformer encoder block (`norm1 -> attn -> norm2 -> mlp`), used by the proprio
//! encoder and FutureEncoder.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::activation::Activation;
use crate::attention::MultiHeadAttention;
use crate::mlp::Mlp;
use crate::norm::LayerNorm;

#[derive(Clone, Debug)]
pub struct EncoderBlock {
    norm1: LayerNorm,
    attn: MultiHeadAttention,
    norm2: LayerNorm,
    mlp: Mlp,
}

impl EncoderBlock {
    pub fn new(dim: usize, heads: usize, mlp_ratio: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm1: LayerNorm::new(dim, 1e-5, vb.pp("norm1"))?,
            attn: MultiHeadAttention::new(dim, dim, dim, heads, vb.pp("attn"))?,
            norm2: LayerNorm::new(dim, 1e-5, vb.pp("norm2"))?,
            mlp: Mlp::new(dim, dim * mlp_ratio, dim, Activation::Gelu, vb.pp("mlp"))?,
        })
    }

    pub fn forward_t(&self, x: &Tensor, mask: Option<&Tensor>, train: bool) -> Result<Tensor> {
        let h = self.norm1.forward_t(x, train)?;
        let x = (x + self.attn.forward_t(&h, None, mask, train)?)?;
        let h = self.norm2.forward_t(&x, train)?;
        &x + self.mlp.forward(&h)?
    }

    pub fn params(dim: usize, mlp_ratio: usize) -> usize {
        4 * dim + MultiHeadAttention::params(dim, dim, dim) + Mlp::params(dim, dim * mlp_ratio, dim)
    }
}
