//! CRG-PRL rollouts (paper App. B.2-B.3): one deterministic base path per sample with the
//! current mean policy, `M` single-round branches at every base state, and the causal process
//! reward of each branch from an autoregressive world-model rollout scored by a frozen scorer.
//!
//! Everything here runs without gradients (the reward side and the rollout buffer are
//! constants of the PPO update) and on the inference kernels, i.e. the deployment code path.

use std::cell::Cell;

use candle_core::{Result as CResult, Tensor};
use pearl_model::refine::rollout::RefinementLoop;
use pearl_model::{PearlPolicy, PolicyInput};
use pearl_nn::rng::Rng;
use pearl_rl::reward::{process_rewards, reward_beta_index};
use pearl_rl::{branch_actions, branch_latents, repeat_branches, FrameRgb, RewardScorer, RlConfig};
use pearl_world_model::{ImagineOverride, LatentWorldModel, RolloutNoise};

use crate::imagery::frames_rgb;

/// A frozen world model that counts the rows it imagines (one row = one call for one sample),
/// so a run reports the measured `wm_calls_per_sample` next to App. B.2's formula.
pub struct CountingWorldModel<'a> {
    inner: &'a dyn LatentWorldModel,
    rows: Cell<usize>,
}

impl<'a> CountingWorldModel<'a> {
    pub fn new(inner: &'a dyn LatentWorldModel) -> Self {
        Self {
            inner,
            rows: Cell::new(0),
        }
    }
    /// Rows imagined so far.
    pub fn rows(&self) -> usize {
        self.rows.get()
    }
}

impl ImagineOverride for CountingWorldModel<'_> {
    fn inner(&self) -> &dyn LatentWorldModel {
        self.inner
    }
    fn imagine(&self, cond: &Tensor, noise: &RolloutNoise, train: bool) -> CResult<Tensor> {
        self.rows.set(self.rows.get() + cond.dim(0)?);
        self.inner.imagine(cond, noise, train)
    }
}

/// The inner-MDP state `x^base_k = (z_vis, z_k, o_k, k)` of one round (z_vis is shared) and the
/// mean the rollout policy took there, `mu_old(x^base_k)`.
#[derive(Clone, Debug)]
pub struct BaseState {
    /// `z^base_k` (B, 8, D).
    pub z: Tensor,
    /// `o_k` (B, V, C, F, h, w).
    pub o: Tensor,
    /// `mu_theta_old(x^base_k)` (B, 8, D).
    pub mu: Tensor,
}

/// The deterministic base path of App. B.2.
#[derive(Clone, Debug)]
pub struct BasePath {
    pub z_vis: Tensor,
    pub q_anchor: Tensor,
    /// `z_0` (plan noise included, App. A: it is the stochasticity CRG-PRL starts from).
    pub z_0: Tensor,
    pub states: Vec<BaseState>,
    /// `z^base_K`.
    pub z_final: Tensor,
}

/// Paper App. B.2 base path: `a^base_k = mu_theta(x^base_k)`, `z^base_{k+1} = z^base_k + w_k
/// a^base_k`, from the backbone's `(z_vis, z~_0)` with plan noise drawn from `rng`.
pub fn base_path(
    policy: &PearlPolicy,
    input: &PolicyInput,
    wm: &dyn LatentWorldModel,
    noise: &RolloutNoise,
    rng: &mut Rng,
) -> anyhow::Result<BasePath> {
    let refine = policy.refinement();
    let k_rounds = policy.config().refine.k;
    let (z_vis, z_tilde0) = policy.encode(input, false)?;
    let eps = rng.randn(z_tilde0.shape(), z_tilde0.dtype(), z_tilde0.device())?;
    let z_0 = refine.schedule.init_plan(&z_tilde0, &eps)?;
    let q_anchor = refine.composer.anchor(&z_vis, false)?;
    let mut z = z_0.clone();
    let mut states = Vec::with_capacity(k_rounds);
    for k in 0..k_rounds {
        let r = refine.round(wm, &z_vis, &q_anchor, &z, k, noise, false)?;
        let mu = r.delta.detach();
        z = refine.schedule.write_back_update(&z, &mu, k)?;
        states.push(BaseState {
            z: r.z.detach(),
            o: r.o.detach(),
            mu,
        });
    }
    Ok(BasePath {
        z_vis: z_vis.detach(),
        q_anchor: q_anchor.detach(),
        z_0: z_0.detach(),
        states,
        z_final: z.detach(),
    })
}

/// The residual means of another refinement operator (e.g. the frozen SFT reference) at the
/// stored base states: `mu(x^base_k)` for every round, inference kernels, no gradient.
pub fn means_at(refine: &RefinementLoop, base: &BasePath) -> anyhow::Result<Vec<Tensor>> {
    base.states
        .iter()
        .enumerate()
        .map(|(k, st)| {
            let s = refine.summarize(&st.o, false)?;
            Ok(refine.residual(&base.z_vis, &st.z, &s, k, false)?.detach())
        })
        .collect()
}

/// The branches of one round and their rewards.
#[derive(Clone, Debug)]
pub struct BranchRound {
    /// `a^(i)_k` (B * M, 8, D), b-major.
    pub actions: Tensor,
    /// `r^(i)_k`, same order.
    pub rewards: Vec<f32>,
    /// The scored frames of each branch (H_judge each), kept for inspection sheets.
    pub frames: Vec<Vec<FrameRgb>>,
}

/// What a branch round needs besides the model and the base path.
pub struct BranchSettings<'a> {
    pub rl: &'a RlConfig,
    /// `sigma_k` per round.
    pub sigma: &'a [f64],
    /// World-model view whose frames the scorer reads.
    pub view: usize,
    pub scorer: &'a dyn RewardScorer,
    /// Instruction of each sample of the batch.
    pub instructions: &'a [String],
}

/// Paper App. B.2-B.3 for round `k`: `M` branches `a^(i) = mu + sigma_k eps^(i)` at
/// `x^base_k`, branch latents `z^(i)_{k+1} = z^base_k + w_k a^(i)`, the post-edit reward query
/// `q_anchor + beta_{idx} P_plan(z^(i)_{k+1})` (idx = k+1, or K-1 for the last round), the
/// seed rollout plus `H_judge - 1` autoregressive rollouts in one batched world-model call each
/// (the first decoded frame of each call is kept), and `r = p^prog_H + lambda_succ p^succ_H`.
/// The base path is not touched: branch tensors are new.
pub fn branch_round(
    policy: &PearlPolicy,
    wm: &dyn LatentWorldModel,
    base: &BasePath,
    noise: &RolloutNoise,
    k: usize,
    s: &BranchSettings,
    rng: &mut Rng,
) -> anyhow::Result<BranchRound> {
    let refine = policy.refinement();
    let rounds = base.states.len();
    let m = s.rl.m;
    let st = &base.states[k];
    let b = st.z.dim(0)?;
    let instructions = s.instructions;
    if instructions.len() != b {
        anyhow::bail!("{} instructions for a batch of {b}", instructions.len());
    }
    let (a, _) = branch_actions(&st.mu, s.sigma[k], m, rng)?;
    let z_next = branch_latents(&st.z, &a, refine.schedule.write_back(k))?;
    let q_anchor = repeat_branches(&base.q_anchor, m)?;
    let q = refine
        .composer
        .query(&q_anchor, &z_next, reward_beta_index(k, rounds)?, false)?;
    // Every branch of sample b shares b's rollout template (App. B.2: same-state groups).
    let rows: Vec<u32> = (0..b * m).map(|r| (r / m) as u32).collect();
    let noise = noise.select(&rows)?;
    let mut frames: Vec<Vec<FrameRgb>> = vec![Vec::with_capacity(s.rl.h_judge); b * m];
    // Each call's frames are decoded once: kept for the scorer and re-encoded as the next
    // call's condition.
    let mut images = wm.decode_frames(&wm.imagine(&q, &noise, false)?)?;
    for h in 0..s.rl.h_judge {
        if h > 0 {
            let cond = wm.condition_from_frames(&images)?;
            images = wm.decode_frames(&wm.imagine(&cond, &noise, false)?)?;
        }
        for (seq, f) in frames.iter_mut().zip(frames_rgb(&images, s.view, 0)?) {
            seq.push(f);
        }
    }
    let instr: Vec<String> = (0..b * m).map(|r| instructions[r / m].clone()).collect();
    let scores = s.scorer.score(&frames, &instr)?;
    let rewards = process_rewards(&scores, s.rl.h_judge, s.rl.lambda_succ)?;
    Ok(BranchRound {
        actions: a,
        rewards,
        frames,
    })
}
