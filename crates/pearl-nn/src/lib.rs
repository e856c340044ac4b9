//! Differentiable building blocks on candle shared by every Pearl crate.
//!
//! `forward_t(x, train)`: `train == true` selects ops that record a backward pass (candle's fused
//! softmax / norm / RoPE kernels record none); `train == false` may use the fused kernels.
//! The differentiable paths use [`fused`]: single-pass CPU custom ops (f32/f64) with
//! hand-written backward passes, falling back to composite candle expressions elsewhere.

pub mod activation;
pub mod adaln;
pub mod attention;
pub mod conv;
pub mod device;
pub mod embed;
pub mod fused;
pub mod gradcheck;
pub mod io;
pub mod linear;
pub mod mlp;
pub mod norm;
pub mod optim;
pub mod rng;
pub mod store;
pub mod transformer;

pub use candle_core::{DType, Device, Module, ModuleT, Result, Tensor, D};
pub use candle_nn::VarBuilder;
