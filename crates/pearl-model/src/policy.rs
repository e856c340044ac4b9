//! `PearlPolicy`: observation -> action chunk, reading top to bottom like Figure 2 of the paper.

use std::sync::Arc;

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;
use pearl_backbone::prismatic::{ExtraTokens, PrismaticBackbone};
use pearl_nn::rng::Rng;
use pearl_world_model::{CodecConfig, LatentWorldModel, RolloutNoise, Uwm};

use crate::action_head::ActionHead;
use crate::config::PearlConfig;
use crate::meta_query::{MetaQueries, MetaQuerySplit};
use crate::proprio::ProprioEncoder;
use crate::refine::composer::WorldQueryComposer;
use crate::refine::future_control::{FutureControl, KnownFuture};
use crate::refine::future_encoder::FutureEncoder;
use crate::refine::future_readout::FutureReadout;
use crate::refine::refine_net::RefineNet;
use crate::refine::rollout::{RefineTrace, RefinementLoop};
use crate::refine::schedule::RefineSchedule;

/// One batch of observations, already preprocessed.
#[derive(Clone, Debug)]
pub struct PolicyInput {
    /// (B, cameras, 3, S, S) in [0, 1].
    pub images: Tensor,
    /// (B, P, state_dim), normalised, oldest first.
    pub proprio: Tensor,
    /// (B, L) prompt token ids without BOS, right-padded.
    pub text_ids: Tensor,
    /// Real prompt length of each row (empty: all L).
    pub text_len: Vec<usize>,
    /// The recorded future frames (B, V, F, 3, S, S) in [0, 1], known in training and
    /// validation batches only; read under `FutureControl::Real` alone.
    pub future: Option<Tensor>,
}

/// Options of one forward.
#[derive(Clone, Copy, Debug)]
pub struct ForwardOptions {
    /// Refinement rounds K (0 decodes z_0 directly).
    pub k: usize,
    /// Differentiable ops (training) instead of fused kernels (inference).
    pub train: bool,
    /// Add the initial plan noise (App. A). On in training and, as in the paper, at inference.
    pub plan_noise: bool,
}

impl ForwardOptions {
    /// K rounds with the initial plan noise, as in training and, per the paper, at inference.
    pub fn noisy(k: usize, train: bool) -> Self {
        Self {
            k,
            train,
            plan_noise: true,
        }
    }
}

/// Action chunk and the full refinement trace.
#[derive(Clone, Debug)]
pub struct PolicyOutput {
    /// (B, H, action_dim), normalised units.
    pub actions: Tensor,
    pub trace: RefineTrace,
}

pub type SharedWorldModel = Arc<dyn LatentWorldModel + Send + Sync>;

pub struct PearlPolicy {
    cfg: PearlConfig,
    backbone: PrismaticBackbone,
    proprio: ProprioEncoder,
    meta_queries: MetaQueries,
    split: MetaQuerySplit,
    refine: RefinementLoop,
    action_head: ActionHead,
    world_model: SharedWorldModel,
}

/// Build the frozen world model of a config at `vb` (its UWM root).
pub fn build_world_model(cfg: &PearlConfig, vb: VarBuilder) -> anyhow::Result<SharedWorldModel> {
    Ok(match &cfg.world_model.codec {
        CodecConfig::Small(_) => Arc::new(Uwm::small(&cfg.world_model, vb)?),
        CodecConfig::SdxlKl { .. } => Arc::new(Uwm::sdxl(&cfg.world_model, vb)?),
    })
}

impl PearlPolicy {
    /// Build every module with weight names rooted at `vb` (the world model under `world_model.`).
    pub fn new(cfg: &PearlConfig, vb: VarBuilder) -> anyhow::Result<Self> {
        let world_model = build_world_model(cfg, vb.pp("world_model"))?;
        Self::with_world_model(cfg, vb, world_model)
    }

    /// Build around an already loaded (frozen) world model.
    pub fn with_world_model(
        cfg: &PearlConfig,
        vb: VarBuilder,
        world_model: SharedWorldModel,
    ) -> anyhow::Result<Self> {
        cfg.validate()?;
        let hidden = cfg.backbone.llm.hidden_size;
        let r = &cfg.refine;
        let wm = &cfg.world_model;
        let patch = r.future_patch.unwrap_or(wm.patch);
        let (patch_dim, patch_tokens) = wm.patch_layout(patch)?;
        let refine = RefinementLoop {
            schedule: RefineSchedule::new(r)?,
            composer: WorldQueryComposer::new(r, wm.cond_dim(), vb.clone())?,
            future_encoder: FutureEncoder::new(
                r,
                patch_dim,
                patch_tokens,
                vb.pp("future_encoder"),
            )?,
            refine_net: RefineNet::new(r, vb.pp("refine_net"))?,
            patch,
            detach_world_model: r.detach_world_model,
            detach_trunk: r.detach_trunk,
            future_control: r.future_control,
            future_bank: Default::default(),
            future_readout: (cfg.training.lambda_future_readout > 0.0)
                .then(|| {
                    FutureReadout::new(
                        r.dim,
                        cfg.action_head.horizon,
                        cfg.action_head.action_dim,
                        vb.pp("future_encoder").pp("readout"),
                    )
                })
                .transpose()?,
            write_back_scale: 1.0,
        };
        Ok(Self {
            cfg: cfg.clone(),
            backbone: PrismaticBackbone::new(&cfg.backbone, vb.clone())?,
            proprio: ProprioEncoder::new(&cfg.proprio, hidden, vb.pp("proprio_encoder"))?,
            meta_queries: MetaQueries::new(&cfg.meta_queries, hidden, vb.pp("meta_queries"))?,
            split: MetaQuerySplit::new(
                &cfg.meta_queries,
                hidden,
                r.dim,
                vb.pp("meta_query_bottleneck"),
            )?,
            refine,
            action_head: ActionHead::new(
                &cfg.action_head,
                r.dim,
                r.modulation_init_std,
                vb.pp("action_head"),
            )?,
            world_model,
        })
    }

    pub fn config(&self) -> &PearlConfig {
        &self.cfg
    }
    /// Read `control` instead of the configured future from now on (an inference-time
    /// ablation: a policy trained on imagined futures, evaluated on another's or on zeros).
    pub fn set_future_control(&mut self, control: FutureControl) {
        self.cfg.refine.future_control = control;
        self.refine.future_control = control;
        self.refine.future_bank = Default::default();
    }
    pub fn world_model(&self) -> &SharedWorldModel {
        &self.world_model
    }
    pub fn refinement(&self) -> &RefinementLoop {
        &self.refine
    }
    pub fn action_head(&self) -> &ActionHead {
        &self.action_head
    }

    pub fn backbone(&self) -> &PrismaticBackbone {
        &self.backbone
    }
    pub fn proprio_encoder(&self) -> &ProprioEncoder {
        &self.proprio
    }
    pub fn meta_queries(&self) -> &MetaQueries {
        &self.meta_queries
    }

    /// Backbone pass (Sec. 3.2): `[BOS][vision][proprio][text][meta_query]` under the prefix-LM
    /// mask, then the meta-query split (Eq. (1)) into `(z_vis, z~_0)`.
    pub fn encode(&self, input: &PolicyInput, train: bool) -> Result<(Tensor, Tensor)> {
        let b = input.images.dim(0)?;
        let extra = ExtraTokens {
            proprio: self.proprio.forward_t(&input.proprio, train)?,
            meta_queries: self.meta_queries.expand(b)?,
        };
        let h_meta = self.backbone.forward_t(
            &input.images,
            &input.text_ids,
            &input.text_len,
            &extra,
            train,
        )?;
        self.split.split(&h_meta, train)
    }

    /// The full policy forward. `rng` draws the plan noise eps and the world model's rollout
    /// template eps_o, so a fixed seed gives fixed actions.
    pub fn forward(
        &self,
        input: &PolicyInput,
        opts: ForwardOptions,
        rng: &mut Rng,
    ) -> Result<PolicyOutput> {
        self.forward_with(&self.refine, input, opts, rng)
    }

    /// [`Self::forward`] with the FutureEncoder reading `control` instead of the configured
    /// future, the same draws from `rng`: what the future is worth to this checkpoint
    /// (`pearl wm-eval --policy`).
    pub fn forward_under(
        &self,
        control: FutureControl,
        input: &PolicyInput,
        opts: ForwardOptions,
        rng: &mut Rng,
    ) -> Result<PolicyOutput> {
        self.forward_under_scaled(control, 1.0, input, opts, rng)
    }

    /// [`Self::forward_under`] with every write-back `w_k delta_k` multiplied by `scale`: whether
    /// the direction of the rounds' edit helps the actions at another size (`pearl wm-eval
    /// --policy`; 0 runs the rounds and keeps `z_0`, 1 is the paper's write-back).
    pub fn forward_under_scaled(
        &self,
        control: FutureControl,
        scale: f64,
        input: &PolicyInput,
        opts: ForwardOptions,
        rng: &mut Rng,
    ) -> Result<PolicyOutput> {
        let lp = self.loop_variant(|lp| {
            lp.future_control = control;
            lp.write_back_scale = scale;
        });
        self.forward_with(&lp, input, opts, rng)
    }

    /// A copy of the refinement loop changed by `edit`, with an empty future bank.
    fn loop_variant(&self, edit: impl FnOnce(&mut RefinementLoop)) -> RefinementLoop {
        let mut lp = self.refine.clone();
        edit(&mut lp);
        lp.future_bank = Default::default();
        lp
    }

    fn forward_with(
        &self,
        lp: &RefinementLoop,
        input: &PolicyInput,
        opts: ForwardOptions,
        rng: &mut Rng,
    ) -> Result<PolicyOutput> {
        let (z_vis, z_tilde0) = self.encode(input, opts.train)?;
        let b = z_vis.dim(0)?;
        let z_0 = if opts.plan_noise {
            let eps = rng.randn(z_tilde0.shape(), z_tilde0.dtype(), z_tilde0.device())?;
            self.refine.schedule.init_plan(&z_tilde0, &eps)?
        } else {
            z_tilde0.clone()
        };
        let noise = if opts.k > 0 {
            Some(self.rollout_noise(b, rng, z_vis.dtype())?)
        } else {
            None
        };
        let known = self.known_future(input, opts.k, lp.future_control)?;
        let trace = lp.run(
            self.probed_world(&known),
            &z_vis,
            &z_tilde0,
            &z_0,
            opts.k,
            noise.as_ref(),
            opts.train,
        )?;
        let actions = self.action_head.forward_t(&trace.z_final, opts.train)?;
        Ok(PolicyOutput { actions, trace })
    }

    /// Plan sensitivity of round 0 (`refine::diagnostics`): per row, the imagined future with
    /// the next row's plan (anchor kept) against the one with the next row's anchor (plan kept),
    /// from `z_0` with its plan noise and one rollout template, as in the forward.
    pub fn plan_sensitivity(
        &self,
        input: &PolicyInput,
        rng: &mut Rng,
    ) -> Result<crate::refine::diagnostics::PlanSensitivity> {
        let (z_vis, _, z_0) = self.noisy_plan(input, rng)?;
        let b = z_vis.dim(0)?;
        let noise = self.rollout_noise(b, rng, z_vis.dtype())?;
        crate::refine::diagnostics::plan_sensitivity(
            &self.refine,
            self.world_model.as_ref(),
            &z_vis,
            &z_0,
            0,
            &crate::refine::diagnostics::cyclic_donors(b),
            &noise,
        )
    }

    /// Edit spread of `k` rounds (`refine::diagnostics`): the plan refined twice from the same
    /// `z_0` (with its plan noise) under two rollout templates, and once with a zero future, no
    /// gradient.
    pub fn edit_spread(
        &self,
        input: &PolicyInput,
        k: usize,
        rng: &mut Rng,
    ) -> Result<crate::refine::diagnostics::EditSpread> {
        let (z_vis, z_tilde0, z_0) = self.noisy_plan(input, rng)?;
        let b = z_vis.dim(0)?;
        let known = self.known_future(input, k, self.refine.future_control)?;
        let refine = |lp: &crate::refine::rollout::RefinementLoop, noise: &RolloutNoise| {
            lp.run(
                self.probed_world(&known),
                &z_vis,
                &z_tilde0,
                &z_0,
                k,
                Some(noise),
                false,
            )
        };
        let na = self.rollout_noise(b, rng, z_vis.dtype())?;
        let a = refine(&self.refine, &na)?;
        let c = refine(&self.refine, &self.rollout_noise(b, rng, z_vis.dtype())?)?;
        let mut blind = self.refine.clone();
        blind.future_control = crate::refine::FutureControl::Zeros;
        let z = refine(&blind, &na)?;
        crate::refine::diagnostics::edit_spread(&z_0, &a, &c, &z)
    }

    /// Under `control` = `FutureControl::Real` with `k` > 0 rounds, the input's recorded future
    /// as a world model's answer; an error when the input has none (a simulator or a client
    /// never does).
    fn known_future(
        &self,
        input: &PolicyInput,
        k: usize,
        control: FutureControl,
    ) -> Result<Option<KnownFuture<'_>>> {
        if k == 0 || control != FutureControl::Real {
            return Ok(None);
        }
        let frames = input.future.as_ref().ok_or_else(|| {
            candle_core::Error::Msg(
                "future control `real` reads the recorded future frames, which only training \
                 and validation batches carry; this policy cannot act without them"
                    .into(),
            )
        })?;
        Ok(Some(KnownFuture::encode(
            self.world_model.as_ref(),
            &frames.to_dtype(DType::F32)?,
        )?))
    }

    /// The world model the refinement loop probes: the frozen one, or the known future.
    fn probed_world<'a>(&'a self, known: &'a Option<KnownFuture<'a>>) -> &'a dyn LatentWorldModel {
        match known {
            Some(k) => k,
            None => self.world_model.as_ref(),
        }
    }

    /// `(z_vis, z~_0, z_0)` of an inference forward: `z_0` carries the plan noise (App. A).
    fn noisy_plan(&self, input: &PolicyInput, rng: &mut Rng) -> Result<(Tensor, Tensor, Tensor)> {
        let (z_vis, z_tilde0) = self.encode(input, false)?;
        let eps = rng.randn(z_tilde0.shape(), z_tilde0.dtype(), z_tilde0.device())?;
        let z_0 = self.refine.schedule.init_plan(&z_tilde0, &eps)?;
        Ok((z_vis, z_tilde0, z_0))
    }

    /// A rollout-noise template for `batch` rows: drawn from `rng`, or with
    /// `RefineConfig::fixed_rollout_template` the one fixed template for every row (`rng` is not
    /// drawn from).
    pub fn rollout_noise(&self, batch: usize, rng: &mut Rng, dtype: DType) -> Result<RolloutNoise> {
        let noise = if self.cfg.refine.fixed_rollout_template {
            let mut fixed = Rng::derive(0, "fixed-rollout-template");
            self.world_model
                .rollout_noise(1, &mut fixed)?
                .repeat_rows(batch)?
        } else {
            self.world_model.rollout_noise(batch, rng)?
        };
        noise.to_dtype(dtype)
    }

    /// Teacher condition `q*_wm` (Sec. 3.4) from the frozen WM observation encoder on the
    /// 2-frame x 2-view window (B, V*F, 3, S, S); no gradient.
    pub fn teacher_condition(&self, window: &Tensor) -> Result<Tensor> {
        Ok(self.world_model.encode_condition(window, false)?.detach())
    }

    /// The device the policy's weights live on.
    pub fn device(&self) -> Device {
        self.refine.composer.beta().device().clone()
    }
}

impl PolicyInput {
    /// Build from per-row prompt ids as a tokenizer returns them: a leading `bos_id` is dropped
    /// (the backbone inserts its own `[BOS]` at position 0), rows are right-padded with `pad_id`.
    pub fn from_prompt_rows(
        images: Tensor,
        proprio: Tensor,
        rows: &[Vec<u32>],
        bos_id: u32,
        pad_id: u32,
    ) -> Result<Self> {
        let rows: Vec<&[u32]> = rows
            .iter()
            .map(|r| {
                if r.first() == Some(&bos_id) {
                    &r[1..]
                } else {
                    &r[..]
                }
            })
            .collect();
        let l = rows.iter().map(|r| r.len()).max().unwrap_or(0).max(1);
        let mut ids = Vec::with_capacity(rows.len() * l);
        for r in &rows {
            ids.extend_from_slice(r);
            ids.extend(std::iter::repeat_n(pad_id, l - r.len()));
        }
        let text_len = rows.iter().map(|r| r.len()).collect();
        let text_ids = Tensor::from_vec(ids, (rows.len(), l), images.device())?;
        Ok(Self {
            images,
            proprio,
            text_ids,
            text_len,
            future: None,
        })
    }
}
