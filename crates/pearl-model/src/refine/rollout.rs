//! The K-round refinement loop (Sec. 3.3): `z_k -> q_k -> o_k -> s_k -> delta_k -> z_{k+1}`,
//! with the per-round trace that the losses and CRG-PRL read.

use candle_core::{Result, Tensor};
use pearl_world_model::patch::patchify;
use pearl_world_model::{LatentWorldModel, RolloutNoise};

use super::composer::WorldQueryComposer;
use super::future_control::{FutureBank, FutureControl};
use super::future_encoder::{FutureEncoder, FutureSummary};
use super::future_readout::FutureReadout;
use super::refine_net::RefineNet;
use super::schedule::RefineSchedule;

/// Everything computed in one round k.
#[derive(Clone, Debug)]
pub struct RoundTrace {
    pub k: usize,
    /// `z_k` (B, 8, D), the plan the round starts from.
    pub z: Tensor,
    /// `q_k` (B, cond_dim).
    pub q: Tensor,
    /// `o_k` (B, V, C, F, h, w), the imagined future latent.
    pub o: Tensor,
    /// `s_k`.
    pub s: FutureSummary,
    /// `delta_k` (B, 8, D).
    pub delta: Tensor,
}

/// The whole refinement of one forward.
#[derive(Clone, Debug)]
pub struct RefineTrace {
    pub z_vis: Tensor,
    pub z_tilde0: Tensor,
    pub q_anchor: Tensor,
    pub rounds: Vec<RoundTrace>,
    /// `z_K` (== `z_0` when K = 0).
    pub z_final: Tensor,
}

impl RefineTrace {
    /// The world queries `q_0 .. q_{K-1}` (teacher alignment averages over them).
    pub fn queries(&self) -> Vec<Tensor> {
        self.rounds.iter().map(|r| r.q.clone()).collect()
    }
}

/// The trainable parts of the loop plus the schedule; the world model is passed in (frozen).
#[derive(Clone, Debug)]
pub struct RefinementLoop {
    pub schedule: RefineSchedule,
    pub composer: WorldQueryComposer,
    pub future_encoder: FutureEncoder,
    pub refine_net: RefineNet,
    pub patch: [usize; 3],
    pub detach_world_model: bool,
    /// [`super::RefineConfig::detach_trunk`].
    pub detach_trunk: bool,
    /// What the FutureEncoder reads (the imagined future, or an ablation control).
    pub future_control: FutureControl,
    /// Recent inference-time futures, for `FutureControl::Shuffled` at batch 1.
    pub future_bank: FutureBank,
    /// The auxiliary chunk readout from `s_k` (`TrainingConfig::lambda_future_readout > 0`).
    pub future_readout: Option<FutureReadout>,
    /// Factor on every write-back `w_k delta_k`: 1, the paper's schedule, everywhere but in
    /// the `pearl wm-eval --policy` diagnostic of what a larger (or no) edit would do.
    pub write_back_scale: f64,
}

impl RefinementLoop {
    /// `o_k = WM_frozen(q_k; eps_o)` (Sec. 3.2, Eq. (3)); gradients flow back into `q_k` unless
    /// `detach_world_model` is set.
    pub fn imagine(
        &self,
        wm: &dyn LatentWorldModel,
        q_k: &Tensor,
        noise: &RolloutNoise,
        train: bool,
    ) -> Result<Tensor> {
        // The frozen world model may run in another precision than the policy (f32 under a
        // bf16 policy): hand its output back in the query's dtype.
        let o = wm.imagine(q_k, noise, train)?.to_dtype(q_k.dtype())?;
        if self.detach_world_model {
            Ok(o.detach())
        } else {
            Ok(o)
        }
    }

    /// The future round k's FutureEncoder reads under `future_control`: `o_k` itself, another
    /// sample's (shuffled), zeros (the world model is not called), or `wm`'s answer when it is
    /// the real future's `KnownFuture` (`Real`).
    pub fn controlled_future(
        &self,
        wm: &dyn LatentWorldModel,
        q_k: &Tensor,
        noise: &RolloutNoise,
        k: usize,
        train: bool,
    ) -> Result<Tensor> {
        match self.future_control {
            // Under `Real` the policy hands the loop a `KnownFuture` world model, whose answer
            // is the recorded future.
            FutureControl::Imagined | FutureControl::Real => self.imagine(wm, q_k, noise, train),
            FutureControl::Shuffled => {
                let o = self.imagine(wm, q_k, noise, train)?;
                self.future_bank.shuffled(&o, k, train)
            }
            FutureControl::Zeros => {
                let mut shape = vec![q_k.dim(0)?];
                shape.extend(wm.latent_shape());
                Tensor::zeros(shape, q_k.dtype(), q_k.device())
            }
        }
    }

    /// `s_k = FutureEncoder(o_k)` over the world model's latent patch tokens.
    pub fn summarize(&self, o_k: &Tensor, train: bool) -> Result<FutureSummary> {
        self.future_encoder
            .forward_t(&patchify(o_k, self.patch)?, train)
    }

    /// The chunk the future readout reads from each round's imagined future `o_k`, through a
    /// stop-gradient at `o_k` (`super::future_readout`): one (B, H, action_dim) per round; empty
    /// without a readout or at K = 0.
    pub fn read_futures(&self, trace: &RefineTrace, train: bool) -> Result<Vec<Tensor>> {
        let Some(readout) = &self.future_readout else {
            return Ok(vec![]);
        };
        trace
            .rounds
            .iter()
            .map(|r| readout.forward(&self.summarize(&r.o.detach(), train)?.pooled))
            .collect()
    }

    /// The residual policy mean `mu(x_k) = RefineNet(z_k, s_k, e_k)` at state
    /// x_k = (z_vis, z_k, o_k, k) (App. B.1).
    pub fn residual(
        &self,
        z_vis: &Tensor,
        z_k: &Tensor,
        s_k: &FutureSummary,
        k: usize,
        train: bool,
    ) -> Result<Tensor> {
        self.refine_net
            .forward_t(z_k, s_k, z_vis, self.schedule.timestep(k), train)
    }

    /// One round k from `z_k`.
    #[allow(clippy::too_many_arguments)]
    pub fn round(
        &self,
        wm: &dyn LatentWorldModel,
        z_vis: &Tensor,
        q_anchor: &Tensor,
        z_k: &Tensor,
        k: usize,
        noise: &RolloutNoise,
        train: bool,
    ) -> Result<RoundTrace> {
        let q = self.composer.query(q_anchor, z_k, k, train)?;
        let o = self.controlled_future(wm, &q, noise, k, train)?;
        let s = self.summarize(&o, train)?;
        let delta = self.residual(z_vis, z_k, &s, k, train)?;
        Ok(RoundTrace {
            k,
            z: z_k.clone(),
            q,
            o,
            s,
            delta,
        })
    }

    /// Run K rounds from `z_0`. The same observation-noise template `noise` is used in every
    /// round, so the main input that changes across rounds is `q_k` (App. A).
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &self,
        wm: &dyn LatentWorldModel,
        z_vis: &Tensor,
        z_tilde0: &Tensor,
        z_0: &Tensor,
        k_rounds: usize,
        noise: Option<&RolloutNoise>,
        train: bool,
    ) -> Result<RefineTrace> {
        if k_rounds > self.schedule.max_rounds() {
            candle_core::bail!(
                "K = {k_rounds} rounds requested but the schedule has {} residual timesteps",
                self.schedule.max_rounds()
            );
        }
        let trunk = |t: &Tensor| {
            if self.detach_trunk {
                t.detach()
            } else {
                t.clone()
            }
        };
        let z_vis_in = trunk(z_vis);
        let q_anchor = self.composer.anchor(&z_vis_in, train)?;
        let mut z = z_0.clone();
        let mut rounds = Vec::with_capacity(k_rounds);
        for k in 0..k_rounds {
            let noise = noise.ok_or_else(|| {
                candle_core::Error::Msg("K > 0 needs a rollout-noise template".into())
            })?;
            let r = self.round(wm, &z_vis_in, &q_anchor, &trunk(&z), k, noise, train)?;
            z = if self.write_back_scale == 1.0 {
                self.schedule.write_back_update(&z, &r.delta, k)?
            } else {
                let scaled = (&r.delta * self.write_back_scale)?;
                self.schedule.write_back_update(&z, &scaled, k)?
            };
            rounds.push(r);
        }
        Ok(RefineTrace {
            z_vis: z_vis.clone(),
            z_tilde0: z_tilde0.clone(),
            q_anchor,
            rounds,
            z_final: z,
        })
    }
}
