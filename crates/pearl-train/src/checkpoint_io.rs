//! Atomic checkpoint I/O lives in `pearl_nn::io` (shared with the model crate's checkpoints).

pub use pearl_nn::io::*;
