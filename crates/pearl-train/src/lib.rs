//! Training utilities for Pearl: the SFT objective (paper Sec. 3.4), metrics logging and plots,
//! a progress bar and atomic checkpoint I/O; the training stages ([`stages`]); the evaluations
//! ([`wm_eval`], [`eval`] in a simulator) and the latency benchmark ([`bench`]). The optimizer and learning-rate schedule live in
//! `pearl_nn::optim` (re-exported here).

pub mod bench;
pub mod checkpoint_io;
pub mod eval;
pub mod imagery;
pub mod losses;
pub mod metrics;
pub mod plot;
pub mod probe;
pub mod progress;
pub mod stages;
pub mod study;
pub mod wm_eval;
pub mod wm_latents;

pub use pearl_nn::optim::{
    clip_coef, clip_grad_norm, grad_norm, AdamW, AdamWConfig, LrSchedule, ParamGroup,
};
