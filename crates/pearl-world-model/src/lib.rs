//! PearlVLA's frozen latent world model: UWM (WEIRDLabUW/unified-world-model) used
//! action-free (paper Sec. 3.3, App. A, App. B.3, Sec. 4.1). See `docs/world_model.md`.

pub mod config;
pub mod ddim;
pub mod dit;
pub mod frozen;
pub mod meta;
pub mod patch;
pub mod resnet;
pub mod schedule;
pub mod uwm;
pub mod vae;

pub use config::{CodecConfig, ObsEncoderConfig, SmallVaeConfig, UwmConfig};
pub use ddim::{Ddim, DdimConfig, PredictionType};
pub use meta::ShapeRecorder;
pub use patch::{patchify, unpatchify};
pub use schedule::{squaredcos_cap_v2_alphas_cumprod, squaredcos_cap_v2_betas};
pub use uwm::{ImagineOverride, LatentWorldModel, RolloutNoise, Uwm};
pub use vae::{LatentCodec, SdxlVae, SmallVae, VaeLoss};
