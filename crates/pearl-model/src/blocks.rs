//! The AdaLN transformer block shared by RefineNet and the action head (App. A): AdaLN
//! self-attention, gated cross-attention to a memory, gated MLP; nine modulation vectors
//! (shift, scale, gate for each of the three sub-layers) from a conditioning vector.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use pearl_nn::activation::Activation;
use pearl_nn::adaln::{gated_residual, modulate, AdaLnModulation};
use pearl_nn::attention::MultiHeadAttention;
use pearl_nn::mlp::Mlp;
use pearl_nn::norm::LayerNorm;

/// Width, heads and MLP ratio of an [`AdaLnBlock`] stack.
#[derive(Clone, Copy, Debug)]
pub struct BlockDims {
    pub dim: usize,
    pub memory_dim: usize,
    pub cond_dim: usize,
    pub heads: usize,
    pub mlp_ratio: usize,
}

#[derive(Clone, Debug)]
pub struct AdaLnBlock {
    modulation: AdaLnModulation,
    self_attn: MultiHeadAttention,
    cross_attn: MultiHeadAttention,
    mlp: Mlp,
    norm: LayerNorm,
}

impl AdaLnBlock {
    /// `mod_init_std`: std of the modulation weights; near zero makes every gate, shift and
    /// scale start near zero, so the block starts near the identity (App. A).
    pub fn new(d: BlockDims, mod_init_std: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            modulation: AdaLnModulation::new(d.cond_dim, d.dim, 9, mod_init_std, vb.clone())?,
            self_attn: MultiHeadAttention::new(d.dim, d.dim, d.dim, d.heads, vb.pp("self_attn"))?,
            cross_attn: MultiHeadAttention::new(
                d.dim,
                d.memory_dim,
                d.dim,
                d.heads,
                vb.pp("cross_attn"),
            )?,
            mlp: Mlp::new(
                d.dim,
                d.dim * d.mlp_ratio,
                d.dim,
                Activation::Gelu,
                vb.pp("mlp"),
            )?,
            norm: LayerNorm::no_affine(1e-6),
        })
    }

    /// `x`: (B, T, dim); `memory`: (B, M, memory_dim); `cond`: (B, cond_dim).
    pub fn forward_t(
        &self,
        x: &Tensor,
        memory: &Tensor,
        cond: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let m = self.modulation.forward(cond)?;
        let h = modulate(&self.norm.forward_t(x, train)?, &m[0], &m[1])?;
        let x = gated_residual(x, &self.self_attn.forward_t(&h, None, None, train)?, &m[2])?;
        let h = modulate(&self.norm.forward_t(&x, train)?, &m[3], &m[4])?;
        let x = gated_residual(
            &x,
            &self.cross_attn.forward_t(&h, Some(memory), None, train)?,
            &m[5],
        )?;
        let h = modulate(&self.norm.forward_t(&x, train)?, &m[6], &m[7])?;
        gated_residual(&x, &self.mlp.forward(&h)?, &m[8])
    }
}
