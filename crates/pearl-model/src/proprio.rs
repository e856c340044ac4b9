//! Transformer proprio encoder (paper Sec. 3.2): the P-step proprioceptive history becomes P
//! tokens in the backbone's embedding space, inserted as `[proprio]` in the sequence.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use pearl_nn::linear::Linear;
use pearl_nn::norm::LayerNorm;
use pearl_nn::transformer::EncoderBlock;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProprioConfig {
    /// State dimension (LIBERO 8 per OFT's eef pos + axis-angle + gripper, for both presets;
    /// paper Table 9 says "7-D", see `PearlConfig::openvla_7b`; Meta-World 4). Set from the
    /// dataset when training.
    pub state_dim: usize,
    /// History length P (Table 9: 8 steps).
    pub history: usize,
    pub width: usize,
    pub layers: usize,
    pub heads: usize,
    pub mlp_ratio: usize,
}

#[derive(Clone, Debug)]
pub struct ProprioEncoder {
    input: Linear,
    pos: Tensor,
    blocks: Vec<EncoderBlock>,
    norm: LayerNorm,
    output: Linear,
    history: usize,
}

impl ProprioEncoder {
    pub fn new(cfg: &ProprioConfig, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        let blocks = (0..cfg.layers)
            .map(|i| EncoderBlock::new(cfg.width, cfg.heads, cfg.mlp_ratio, vb.pp("blocks").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            input: Linear::new(cfg.state_dim, cfg.width, true, vb.pp("input_proj"))?,
            pos: vb.get_with_hints(
                (cfg.history, cfg.width),
                "pos_embed",
                Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            )?,
            blocks,
            norm: LayerNorm::new(cfg.width, 1e-5, vb.pp("norm"))?,
            output: Linear::new(cfg.width, out_dim, true, vb.pp("output_proj"))?,
            history: cfg.history,
        })
    }

    /// `history`: (B, P, state_dim), normalised, oldest first -> (B, P, out_dim).
    pub fn forward_t(&self, history: &Tensor, train: bool) -> Result<Tensor> {
        let p = history.dim(1)?;
        if p != self.history {
            candle_core::bail!(
                "proprio history has {p} steps, the model expects {}",
                self.history
            );
        }
        let mut h = self.input.forward(history)?.broadcast_add(&self.pos)?;
        for b in &self.blocks {
            h = b.forward_t(&h, None, train)?;
        }
        self.output.forward(&self.norm.forward_t(&h, train)?)
    }
}
