//! AdaLN modulation (DiT): `x * (1 + scale) + shift`, gated residuals, and the
//! `SiLU -> Linear(cond, n * dim)` producer of the modulation vectors.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::linear::Linear;

/// `x * (1 + scale) + shift`, with `shift`/`scale` of shape (B, D) broadcast over tokens.
/// Fused CPU kernel for f32/f64 ([`crate::fused::modulate`]), composite otherwise.
pub fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Result<Tensor> {
    crate::fused::modulate(x, shift, scale)
}

/// `gate * y` with `gate` of shape (B, D) broadcast over tokens.
/// Fused CPU kernel for f32/f64 ([`crate::fused::gate_mul`]), composite otherwise.
pub fn gated(y: &Tensor, gate: &Tensor) -> Result<Tensor> {
    crate::fused::gate_mul(y, gate)
}

/// Gated residual `x + gate * y` (same broadcast as [`gated`]) in one fused op.
pub fn gated_residual(x: &Tensor, y: &Tensor, gate: &Tensor) -> Result<Tensor> {
    crate::fused::gated_residual(x, y, gate)
}

/// `adaLN_modulation = Sequential(SiLU, Linear(cond_dim, chunks * dim))`; weight names
/// `adaLN_modulation.1.{weight,bias}` as in DiT / UWM. `init_std == 0` gives adaLN-zero.
#[derive(Clone, Debug)]
pub struct AdaLnModulation {
    linear: Linear,
    chunks: usize,
}

impl AdaLnModulation {
    pub fn new(
        cond_dim: usize,
        dim: usize,
        chunks: usize,
        init_std: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        let vb = vb.pp("adaLN_modulation").pp("1");
        let linear = if init_std == 0.0 {
            Linear::zeros(cond_dim, chunks * dim, true, vb)?
        } else {
            Linear::normal(cond_dim, chunks * dim, true, init_std, vb)?
        };
        Ok(Self { linear, chunks })
    }

    /// `cond`: (B, cond_dim) -> `chunks` tensors of shape (B, dim).
    pub fn forward(&self, cond: &Tensor) -> Result<Vec<Tensor>> {
        self.linear
            .forward(&crate::fused::silu(cond)?)?
            .chunk(self.chunks, 1)
    }

    pub fn params(cond_dim: usize, dim: usize, chunks: usize) -> usize {
        cond_dim * chunks * dim + chunks * dim
    }
}
