//! The OpenVLA-7B (Prismatic) backbone of PearlVLA (paper Sec. 3.2, App. A): DINOv2-with-registers
//! and SigLIP towers read at their second-to-last block, the fused GELU projector and a LLaMA
//! decoder over `[BOS][vision][proprio][text][meta_query]` under a prefix-LM mask, with LoRA on
//! every linear layer. Weight names follow OpenVLA's checkpoint; [`hf`] maps Hugging Face
//! `transformers` names onto them (parity fixtures).

pub mod config;
pub mod hf;
pub mod interp;
pub mod llama;
pub mod mask;
pub mod prismatic;
pub mod vit;

pub use config::{
    LlamaConfig, LoraConfig, ParamCounts, PrismaticConfig, ProjectorConfig, VitConfig,
};
pub use llama::Llama;
pub use mask::PrefixLayout;
pub use prismatic::{ExtraTokens, PrismaticBackbone, Projector};
pub use vit::{preprocess, VisionTower};
