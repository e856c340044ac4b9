//! The refinement loop (paper Sec. 3.2-3.3, App. A):
//! `z_k -> q_k -> o_k -> s_k -> delta_k -> z_{k+1}` for K rounds.
//!
//! - [`schedule`]: squared-cosine schedule, plan noise `z_0` and write-back weights `w_k`.
//! - [`composer`]: world query `q_k = q_anchor + beta_k P_plan(z_k)`.
//! - world model call `o_k = WM_frozen(q_k; eps_o)`: `pearl_world_model`.
//! - [`future_encoder`]: `s_k = FutureEncoder(o_k)`.
//! - [`refine_net`]: `delta_k = RefineNet(z_k, s_k, e_k)`.
//! - [`future_readout`]: an auxiliary chunk readout from `s_k` (not in the paper; training only).
//! - [`rollout`]: the loop itself and its per-round trace.

pub mod composer;
pub mod diagnostics;
pub mod future_control;
pub mod future_encoder;
pub mod future_readout;
pub mod refine_net;
pub mod rollout;
pub mod schedule;

use serde::{Deserialize, Serialize};

pub use future_control::FutureControl;

/// Latent-refinement hyper-parameters (Table 9, "Latent refinement").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RefineConfig {
    /// Refinement bottleneck width D (768).
    pub dim: usize,
    /// Default number of rounds K (4); the forward takes K at run time (0..=timesteps.len()).
    pub k: usize,
    /// Length of the refinement noise schedule (1000, squared cosine).
    pub schedule_steps: usize,
    /// t* of the initial plan noise (50).
    pub plan_noise_t: usize,
    /// Residual timesteps t_k (100, 80, 60, 40): w_k = sqrt(1 - abar_{t_k}).
    pub timesteps: Vec<usize>,
    /// Initial value of every composer coefficient beta_k (0.1).
    pub beta_init: f64,
    /// Slots of the world-query projectors: the condition is `slots x (cond_dim / slots)`.
    pub query_slots: usize,
    pub heads: usize,
    pub mlp_ratio: usize,
    /// RefineNet depth (4 layers shared across rounds).
    pub refine_layers: usize,
    /// FutureEncoder depth and number of summary tokens.
    pub future_layers: usize,
    pub future_summary_tokens: usize,
    /// Std of AdaLN modulation weights at init ("initialised close to zero").
    pub modulation_init_std: f64,
    /// Stop gradients at the world model output (the paper lets them flow into q_k).
    pub detach_world_model: bool,
    /// What RefineNet cross-attends to (Sec. 3.3: the future summary s_k). Configs written
    /// before this field existed used `[s_k, z_vis]`, so that is what a missing field reads as.
    #[serde(default = "RefineMemory::legacy")]
    pub memory: RefineMemory,
    /// What the FutureEncoder reads: the imagined future (the method) or an ablation control.
    #[serde(default)]
    pub future_control: FutureControl,
    /// RefineNet's output projection starts at exactly zero (`delta_k = 0` at step 0, as DiT's
    /// final layer), beside the near-zero gates and modulation App. A names. `false` gives it
    /// PyTorch's default init (an ablation: `--refine-out-init default`).
    #[serde(default = "zero_out_proj_default")]
    pub zero_out_proj: bool,
    /// The rounds read the trunk's `z_vis` and `z_k` through a stop-gradient, so the action loss
    /// reaches the trunk only along the identity path of `z_K = z_0 + sum_k w_k delta_k` and the
    /// rounds' own modules train on their edit alone. An ablation control (not in the paper):
    /// does the gradient through the rounds cost the shared trunk? Off by default.
    #[serde(default)]
    pub detach_trunk: bool,
    /// Every forward rolls the world model out from one fixed noise template, the same for every
    /// row, step and query, so the imagined future is a deterministic function of the world
    /// query. An ablation control (not in the paper, which draws a template per forward and keeps
    /// it across the rounds, App. A): at the small scale another template moves the imagined
    /// future about as much as another plan does, and RefineNet learns to ignore it. Off by
    /// default.
    #[serde(default)]
    pub fixed_rollout_template: bool,
    /// The FutureEncoder's patch `[pf, ph, pw]` over the future latent `o_k`; `None` (the
    /// default) reads the world model's own DiT patch tokens, as App. A describes. A finer patch
    /// gives more, smaller tokens: an ablation of the future's resolution (at the small scale a
    /// DiT token covers 16 x 16 px of a 64 px view).
    #[serde(default)]
    pub future_patch: Option<[usize; 3]>,
}

fn zero_out_proj_default() -> bool {
    true
}

/// RefineNet's cross-attention memory.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RefineMemory {
    /// The future summary tokens s_k only (paper Sec. 3.3, App. A: "gated cross-attention to
    /// the future summary"): the residual can only see the scene through the imagined future.
    Future,
    /// `[s_k, z_vis]`: the read-only grounding tokens too (an ablation; lets the residual
    /// bypass the future).
    FutureAndVisual,
}

impl RefineMemory {
    pub const NAMES: [&'static str; 2] = ["future", "future_and_visual"];

    fn legacy() -> Self {
        RefineMemory::FutureAndVisual
    }

    pub fn parse(name: &str) -> anyhow::Result<Self> {
        match name {
            "future" => Ok(Self::Future),
            "future_and_visual" => Ok(Self::FutureAndVisual),
            other => anyhow::bail!(
                "unknown RefineNet memory `{other}` (known: {})",
                Self::NAMES.join(", ")
            ),
        }
    }
}

impl RefineConfig {
    pub fn paper() -> Self {
        Self {
            dim: 768,
            k: 4,
            schedule_steps: 1000,
            plan_noise_t: 50,
            timesteps: vec![100, 80, 60, 40],
            beta_init: 0.1,
            query_slots: 4,
            heads: 12,
            mlp_ratio: 4,
            refine_layers: 4,
            future_layers: 2,
            future_summary_tokens: 8,
            modulation_init_std: 1e-3,
            detach_world_model: false,
            memory: RefineMemory::Future,
            future_control: FutureControl::Imagined,
            zero_out_proj: true,
            detach_trunk: false,
            fixed_rollout_template: false,
            future_patch: None,
        }
    }

    /// Same schedule and depths as the paper; width 128 so a CPU step stays near a second.
    pub fn small() -> Self {
        Self {
            dim: 128,
            heads: 4,
            future_summary_tokens: 4,
            ..Self::paper()
        }
    }
}
