//! PearlVLA: the policy of paper Sec. 3 and App. A, in the order data flows through it:
//! observation -> [`proprio`] + backbone (`pearl_backbone`) -> [`meta_query`] split ->
//! [`refine`] loop (composer, world model (`pearl_world_model`), FutureEncoder, RefineNet,
//! schedule) -> [`action_head`]; [`policy`] ties them together, [`config`] holds the presets.

pub mod action_head;
pub mod blocks;
pub mod checkpoint;
pub mod config;
pub mod meta_query;
pub mod params;
pub mod policy;
pub mod proprio;
pub mod refine;

pub use config::PearlConfig;
pub use policy::{ForwardOptions, PearlPolicy, PolicyInput, PolicyOutput};
pub mod info;
pub mod synthetic;
