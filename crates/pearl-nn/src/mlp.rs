//! Two-layer MLP `fc1 -> act -> fc2` (timm / UWM names).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::activation::Activation;
use crate::linear::{Linear, LoraConfig};

#[derive(Clone, Debug)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
    act: Activation,
}

impl Mlp {
    pub fn new(
        dim: usize,
        hidden: usize,
        out: usize,
        act: Activation,
        vb: VarBuilder,
    ) -> Result<Self> {
        Self::with_lora(dim, hidden, out, act, None, vb)
    }

    pub fn with_lora(
        dim: usize,
        hidden: usize,
        out: usize,
        act: Activation,
        lora: Option<LoraConfig>,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            fc1: Linear::with_lora(dim, hidden, true, lora, vb.pp("fc1"))?,
            fc2: Linear::with_lora(hidden, out, true, lora, vb.pp("fc2"))?,
            act,
        })
    }

    pub fn params(dim: usize, hidden: usize, out: usize) -> usize {
        dim * hidden + hidden + hidden * out + out
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.act.apply(&self.fc1.forward(x)?)?)
    }
}
