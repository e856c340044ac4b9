//! RefineNet (Sec. 3.3, App. A): `delta_k = RefineNet(z_k, s_k, e_k)`. A 4-layer stack shared
//! across rounds over the 8 plan tokens; each layer: AdaLN self-attention, gated cross-attention
//! to the future summary, gated MLP. Modulation comes from the pooled summary plus the sinusoidal
//! round embedding `e_k`, never from `z_k`. Gates/modulation start near zero and the output
//! projection at zero, so the residual starts at zero (near-identity update).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use pearl_nn::embed::sinusoidal;
use pearl_nn::linear::Linear;
use pearl_nn::norm::LayerNorm;

use super::future_encoder::FutureSummary;
use super::RefineMemory;
use crate::blocks::{AdaLnBlock, BlockDims};

#[derive(Clone, Debug)]
pub struct RefineNet {
    layers: Vec<AdaLnBlock>,
    norm: LayerNorm,
    out: Linear,
    dim: usize,
    memory: RefineMemory,
}

impl RefineNet {
    pub fn new(cfg: &super::RefineConfig, vb: VarBuilder) -> Result<Self> {
        let dims = BlockDims {
            dim: cfg.dim,
            memory_dim: cfg.dim,
            cond_dim: cfg.dim,
            heads: cfg.heads,
            mlp_ratio: cfg.mlp_ratio,
        };
        let layers = (0..cfg.refine_layers)
            .map(|i| AdaLnBlock::new(dims, cfg.modulation_init_std, vb.pp("layers").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            layers,
            norm: LayerNorm::new(cfg.dim, 1e-6, vb.pp("norm"))?,
            out: if cfg.zero_out_proj {
                Linear::zeros(cfg.dim, cfg.dim, true, vb.pp("out_proj"))?
            } else {
                Linear::new(cfg.dim, cfg.dim, true, vb.pp("out_proj"))?
            },
            dim: cfg.dim,
            memory: cfg.memory,
        })
    }

    /// Sinusoidal round embedding `e_k` of the residual timestep t_k: (B, D).
    pub fn round_embedding(
        &self,
        t_k: usize,
        batch: usize,
        dev: &candle_core::Device,
    ) -> Result<Tensor> {
        sinusoidal(&vec![t_k as f32; batch], self.dim, 10000.0, dev)
    }

    /// `delta_k = RefineNet(z_k, s_k, e_k)` (Sec. 3.3, Eq. (5)). `z_k`: (B, 8, D); `s_k`: the
    /// future summary, the cross-attention memory; `z_vis`: (B, 4, D) read-only grounding
    /// tokens, appended to the memory only with `RefineMemory::FutureAndVisual` (ablation);
    /// `t_k`: the round's residual timestep.
    pub fn forward_t(
        &self,
        z_k: &Tensor,
        s_k: &FutureSummary,
        z_vis: &Tensor,
        t_k: usize,
        train: bool,
    ) -> Result<Tensor> {
        let b = z_k.dim(0)?;
        let e_k = self
            .round_embedding(t_k, b, z_k.device())?
            .to_dtype(z_k.dtype())?;
        let cond = (&s_k.pooled + e_k)?;
        let memory = match self.memory {
            RefineMemory::Future => s_k.tokens.clone(),
            RefineMemory::FutureAndVisual => Tensor::cat(&[&s_k.tokens, z_vis], 1)?,
        };
        let mut h = z_k.clone();
        for layer in &self.layers {
            h = layer.forward_t(&h, &memory, &cond, train)?;
        }
        self.out.forward(&self.norm.forward_t(&h, train)?)
    }
}
