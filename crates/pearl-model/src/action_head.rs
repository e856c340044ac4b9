//! Action head (Sec. 3.3, App. A): an AdaLN-conditioned query transformer. H learnable
//! per-horizon queries read the final plan `z_K` through cross-attention, conditioned (AdaLN) on
//! the pooled plan, and a zero-initialised projection maps each query to `action_dim` values,
//! so the whole chunk is decoded in parallel.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};
use pearl_nn::linear::Linear;
use pearl_nn::norm::LayerNorm;
use serde::{Deserialize, Serialize};

use crate::blocks::{AdaLnBlock, BlockDims};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActionHeadConfig {
    /// Chunk length H (Table 9: 8).
    pub horizon: usize,
    /// Action dimension (LIBERO 7; Meta-World 4; set from the dataset when training).
    pub action_dim: usize,
    pub layers: usize,
    pub heads: usize,
    pub mlp_ratio: usize,
}

#[derive(Clone, Debug)]
pub struct ActionHead {
    queries: Tensor,
    layers: Vec<AdaLnBlock>,
    norm: LayerNorm,
    out: Linear,
}

impl ActionHead {
    /// `dim`: the refinement bottleneck width (the head's width).
    pub fn new(
        cfg: &ActionHeadConfig,
        dim: usize,
        mod_init_std: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        let dims = BlockDims {
            dim,
            memory_dim: dim,
            cond_dim: dim,
            heads: cfg.heads,
            mlp_ratio: cfg.mlp_ratio,
        };
        let layers = (0..cfg.layers)
            .map(|i| AdaLnBlock::new(dims, mod_init_std.max(0.02), vb.pp("layers").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            queries: vb.get_with_hints(
                (cfg.horizon, dim),
                "queries",
                Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            )?,
            layers,
            norm: LayerNorm::new(dim, 1e-6, vb.pp("norm"))?,
            out: Linear::zeros(dim, cfg.action_dim, true, vb.pp("out_proj"))?,
        })
    }

    /// `z_final`: (B, 8, D) -> action chunk (B, H, action_dim) in normalised units.
    pub fn forward_t(&self, z_final: &Tensor, train: bool) -> Result<Tensor> {
        let b = z_final.dim(0)?;
        let (h, d) = self.queries.dims2()?;
        let cond = z_final.mean(D::Minus2)?;
        let mut x = self
            .queries
            .unsqueeze(0)?
            .broadcast_as((b, h, d))?
            .contiguous()?;
        for layer in &self.layers {
            x = layer.forward_t(&x, z_final, &cond, train)?;
        }
        self.out.forward(&self.norm.forward_t(&x, train)?)
    }
}
