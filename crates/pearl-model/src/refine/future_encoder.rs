//! FutureEncoder (Sec. 3.3, App. A): a transformer over the world model's latent patch tokens of
//! the imagined future `o_k`, producing summary tokens and a pooled summary: `s_k`.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};
use pearl_nn::linear::Linear;
use pearl_nn::norm::LayerNorm;
use pearl_nn::transformer::EncoderBlock;

/// `s_k`: summary tokens (B, S, D) and their mean (B, D).
#[derive(Clone, Debug)]
pub struct FutureSummary {
    pub tokens: Tensor,
    pub pooled: Tensor,
}

#[derive(Clone, Debug)]
pub struct FutureEncoder {
    input: Linear,
    pos: Tensor,
    summary: Tensor,
    blocks: Vec<EncoderBlock>,
    norm: LayerNorm,
}

impl FutureEncoder {
    /// `patch_dim`/`num_patches`: the world model's latent patch layout.
    pub fn new(
        cfg: &super::RefineConfig,
        patch_dim: usize,
        num_patches: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let blocks = (0..cfg.future_layers)
            .map(|i| EncoderBlock::new(cfg.dim, cfg.heads, cfg.mlp_ratio, vb.pp("blocks").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let std = Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        };
        Ok(Self {
            input: Linear::new(patch_dim, cfg.dim, true, vb.pp("input_proj"))?,
            pos: vb.get_with_hints((num_patches, cfg.dim), "pos_embed", std)?,
            summary: vb.get_with_hints(
                (cfg.future_summary_tokens, cfg.dim),
                "summary_tokens",
                std,
            )?,
            blocks,
            norm: LayerNorm::new(cfg.dim, 1e-5, vb.pp("norm"))?,
        })
    }

    /// `patches`: (B, N, patch_dim) latent patch tokens of `o_k` -> `s_k`.
    pub fn forward_t(&self, patches: &Tensor, train: bool) -> Result<FutureSummary> {
        let b = patches.dim(0)?;
        let (s, d) = self.summary.dims2()?;
        let x = self.input.forward(patches)?.broadcast_add(&self.pos)?;
        let sum = self.summary.unsqueeze(0)?.broadcast_as((b, s, d))?;
        let mut h = Tensor::cat(&[&sum, &x], 1)?;
        for blk in &self.blocks {
            h = blk.forward_t(&h, None, train)?;
        }
        let tokens = self
            .norm
            .forward_t(&h.narrow(1, 0, s)?.contiguous()?, train)?;
        let pooled = tokens.mean(D::Minus2)?;
        Ok(FutureSummary { tokens, pooled })
    }
}
