//! Activations by name, as configs spell them.

use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// Exact (erf) GELU: DINOv2, UWM, PyTorch `nn.GELU()`.
    #[default]
    Gelu,
    /// tanh-approximated GELU: SigLIP (`gelu_pytorch_tanh`).
    GeluTanh,
    Silu,
    Relu,
}

impl Activation {
    /// All variants record a backward pass. GELUs use the fused CPU kernels of
    /// [`crate::fused::gelu`] for f32/f64 (candle's ops otherwise).
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Activation::Gelu => crate::fused::gelu_erf(x),
            Activation::GeluTanh => crate::fused::gelu_tanh(x),
            Activation::Silu => crate::fused::silu(x),
            Activation::Relu => x.relu(),
        }
    }
}
