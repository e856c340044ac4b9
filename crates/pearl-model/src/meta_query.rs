//! The 12 learnable meta-query tokens appended to the backbone sequence and the split of their
//! final-layer states (paper Sec. 3.2, Eq. (1)): `z_meta = [z_vis, z~_0]`, both projected into
//! the refinement bottleneck.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use pearl_nn::linear::Linear;
use pearl_nn::norm::LayerNorm;
use serde::{Deserialize, Serialize};

/// Table 9: 12 meta-query tokens, split into 4 visual and 8 plan tokens.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetaQueryConfig {
    pub num_visual: usize,
    pub num_plan: usize,
}

impl Default for MetaQueryConfig {
    fn default() -> Self {
        Self {
            num_visual: 4,
            num_plan: 8,
        }
    }
}

impl MetaQueryConfig {
    pub fn total(&self) -> usize {
        self.num_visual + self.num_plan
    }
}

/// Learnable meta-query embeddings `meta_queries.tokens` of shape (12, hidden).
#[derive(Clone, Debug)]
pub struct MetaQueries {
    tokens: Tensor,
}

impl MetaQueries {
    pub fn new(cfg: &MetaQueryConfig, hidden: usize, vb: VarBuilder) -> Result<Self> {
        let tokens = vb.get_with_hints(
            (cfg.total(), hidden),
            "tokens",
            Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        Ok(Self { tokens })
    }

    /// (B, 12, hidden) embeddings to append after the text.
    pub fn expand(&self, batch: usize) -> Result<Tensor> {
        let (n, h) = self.tokens.dims2()?;
        self.tokens
            .unsqueeze(0)?
            .broadcast_as((batch, n, h))?
            .contiguous()
    }
}

/// Meta-query split (Eq. (1)) into the refinement bottleneck: `LayerNorm -> Linear(hidden, D)`
/// shared by all 12 tokens, then `z_vis` = the first `num_visual`, `z~_0` = the rest.
/// The paper does not say where the 4096 -> 768 projection lives; we count it separately as
/// `meta_query_bottleneck` (docs/architecture.md).
#[derive(Clone, Debug)]
pub struct MetaQuerySplit {
    norm: LayerNorm,
    proj: Linear,
    num_visual: usize,
}

impl MetaQuerySplit {
    pub fn new(cfg: &MetaQueryConfig, hidden: usize, dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm: LayerNorm::new(hidden, 1e-5, vb.pp("norm"))?,
            proj: Linear::new(hidden, dim, true, vb.pp("proj"))?,
            num_visual: cfg.num_visual,
        })
    }

    /// `h_meta`: (B, 12, hidden) final-layer states -> (`z_vis` (B, 4, D), `z~_0` (B, 8, D)).
    pub fn split(&self, h_meta: &Tensor, train: bool) -> Result<(Tensor, Tensor)> {
        let z = self.proj.forward(&self.norm.forward_t(h_meta, train)?)?;
        let n = z.dim(1)?;
        Ok((
            z.narrow(1, 0, self.num_visual)?,
            z.narrow(1, self.num_visual, n - self.num_visual)?,
        ))
    }
}
