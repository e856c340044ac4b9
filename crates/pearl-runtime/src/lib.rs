//! The PearlVLA policy runtime: a checkpoint directory in, action chunks out.
//!
//! Shaped like openpi's `policies` (a trained policy built from a checkpoint directory) and
//! LeRobot's pre/post-processor pair:
//!
//! * [`Checkpoint`]: a checkpoint's artifacts without the weights (config, `tokenizer.json`,
//!   `dataset_statistics.json`, the prompt ids).
//! * [`Preprocessor`]: camera frames -> the training pipeline's evaluation view (its resize,
//!   the 90 %-area centre crop), proprio history -> BOUNDS_Q99-normalised, prompt -> token ids.
//! * [`Postprocessor`]: normalised actions -> robot units.
//! * [`Policy`]: both around the model's forward, with a fixed `K` and seed; implements
//!   [`pearl_serve::PolicyRunner`], so `pearl_serve::serve(Arc::new(policy), ..)` serves it.
//! * [`smoke`]: chunks on generated observations (`pearl act`).
//!
//! ```no_run
//! use candle_core::Device;
//! use pearl_runtime::{ImageU8, Policy};
//!
//! # fn main() -> anyhow::Result<()> {
//! let policy = Policy::from_checkpoint("runs/sft", &Device::Cpu)?;
//! let meta = policy.metadata();
//! let frame = ImageU8::new(224, 224, vec![128; 224 * 224 * 3])?;
//! let obs = policy.observation(
//!     vec![frame; meta.cameras.len()],
//!     vec![0.0; meta.state_dim],
//!     "pick up the cube",
//! );
//! let chunk = policy.act(&obs)?; // action_horizon x action_dim, un-normalised
//! # Ok(()) }
//! ```

mod checkpoint;
mod policy;
mod processor;
pub mod smoke;

pub use checkpoint::{Checkpoint, PromptIds};
pub use pearl_model::PearlConfig;
pub use pearl_serve::{ImageU8, PolicyInput, ServerMetadata};
pub use policy::{server_metadata, Policy};
pub use processor::{Postprocessor, Preprocessor};
