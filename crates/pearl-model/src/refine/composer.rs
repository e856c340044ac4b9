//! Plan-conditioned world query (paper Sec. 3.2, Eq. (2)):
//! `q_anchor = P_vis(z_vis)`, `q_k = q_anchor + beta_k P_plan(z_k)`, beta_k learnable (init 0.1).

use candle_core::{Result, Tensor};
use candle_nn::{Init, VarBuilder};
use pearl_nn::attention::MultiHeadAttention;
use pearl_nn::norm::LayerNorm;

/// Projector from bottleneck tokens to the world model's condition space: `S` learned slot
/// queries attend to the (normalised) tokens and each slot writes `cond_dim / S` values.
/// With S = 4 the slots line up with UWM's condition layout (2 views x 2 frames x 768).
#[derive(Clone, Debug)]
pub struct WorldQueryProjector {
    norm: LayerNorm,
    slots: Tensor,
    attn: MultiHeadAttention,
}

impl WorldQueryProjector {
    pub fn new(
        dim: usize,
        cond_dim: usize,
        slots: usize,
        heads: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        if !cond_dim.is_multiple_of(slots) {
            candle_core::bail!(
                "condition width {cond_dim} is not divisible into {slots} query slots"
            );
        }
        Ok(Self {
            norm: LayerNorm::new(dim, 1e-5, vb.pp("norm"))?,
            slots: vb.get_with_hints(
                (slots, dim),
                "slots",
                Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            )?,
            attn: MultiHeadAttention::new(dim, dim, cond_dim / slots, heads, vb.pp("attn"))?,
        })
    }

    /// `tokens`: (B, N, D) -> (B, cond_dim).
    pub fn forward_t(&self, tokens: &Tensor, train: bool) -> Result<Tensor> {
        let b = tokens.dim(0)?;
        let (s, d) = self.slots.dims2()?;
        let q = self
            .slots
            .unsqueeze(0)?
            .broadcast_as((b, s, d))?
            .contiguous()?;
        let kv = self.norm.forward_t(tokens, train)?;
        self.attn
            .forward_t(&q, Some(&kv), None, train)?
            .flatten_from(1)
    }
}

/// The world-query composer: `P_vis` (`visual_projector`), `P_plan` (`plan_projector`) and the
/// per-round coefficients `composer.beta` (one per refinement timestep).
#[derive(Clone, Debug)]
pub struct WorldQueryComposer {
    p_vis: WorldQueryProjector,
    p_plan: WorldQueryProjector,
    beta: Tensor,
}

impl WorldQueryComposer {
    pub fn new(cfg: &super::RefineConfig, cond_dim: usize, vb: VarBuilder) -> Result<Self> {
        let mk = |name: &str| {
            WorldQueryProjector::new(cfg.dim, cond_dim, cfg.query_slots, cfg.heads, vb.pp(name))
        };
        Ok(Self {
            p_vis: mk("visual_projector")?,
            p_plan: mk("plan_projector")?,
            beta: vb.pp("composer").get_with_hints(
                cfg.timesteps.len(),
                "beta",
                Init::Const(cfg.beta_init),
            )?,
        })
    }

    /// `q_anchor = P_vis(z_vis)`, computed once before the loop.
    pub fn anchor(&self, z_vis: &Tensor, train: bool) -> Result<Tensor> {
        self.p_vis.forward_t(z_vis, train)
    }

    /// `q_k = q_anchor + beta_k P_plan(z_k)`. `beta_index` is k, except for CRG-PRL's extra
    /// reward-only call after the last round, which reuses beta_{K-1} (App. B.3).
    pub fn query(
        &self,
        q_anchor: &Tensor,
        z_k: &Tensor,
        beta_index: usize,
        train: bool,
    ) -> Result<Tensor> {
        let beta = self.beta.narrow(0, beta_index, 1)?;
        q_anchor + self.p_plan.forward_t(z_k, train)?.broadcast_mul(&beta)?
    }

    pub fn beta(&self) -> &Tensor {
        &self.beta
    }
}
