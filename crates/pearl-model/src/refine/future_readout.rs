//! Future readout: an auxiliary head, not in the paper (docs/training.md, "The future readout").
//! A linear map from the pooled future summary `s_k` to the H-step action chunk, trained on the
//! imagined future `o_k` through a stop-gradient. It teaches the FutureEncoder to read what the
//! imagined future says about the chunk, which a linear probe of the world model's latents
//! finds there and the FutureEncoder trained from the action loss alone does not extract. The
//! stop-gradient keeps it from opening a channel that carries the plan through the world model
//! to the readout: its loss reaches the FutureEncoder and the readout, nothing upstream of
//! `o_k`. The policy builds it only when `TrainingConfig::lambda_future_readout > 0`; acting
//! never calls it.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use pearl_nn::linear::Linear;

/// Weight-name prefix of the readout (inside the FutureEncoder's namespace).
pub const READOUT_PREFIX: &str = "future_encoder.readout.";

/// Whether a weight belongs to the readout head.
pub fn is_readout(name: &str) -> bool {
    name.starts_with(READOUT_PREFIX)
}

#[derive(Clone, Debug)]
pub struct FutureReadout {
    proj: Linear,
    horizon: usize,
    action_dim: usize,
}

impl FutureReadout {
    /// `dim`: the summary width D; the chunk is `horizon x action_dim`.
    pub fn new(dim: usize, horizon: usize, action_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            proj: Linear::new(dim, horizon * action_dim, true, vb.pp("proj"))?,
            horizon,
            action_dim,
        })
    }

    /// Pooled summary (B, D) -> chunk read from the future (B, H, action_dim), normalised units.
    pub fn forward(&self, pooled: &Tensor) -> Result<Tensor> {
        let b = pooled.dim(0)?;
        self.proj
            .forward(pooled)?
            .reshape((b, self.horizon, self.action_dim))
    }
}
