//! Stage `pearl train` (paper Sec. 3.4): the supervised objective
//! `omega(n) 25 MSE(a_hat, a*) + 0.1 L_dct + 1 mean_k MSE(q_k, q*_wm)` with the VLM base, the
//! world model and the VAE frozen and gradients flowing through the frozen world model into q_k.

use std::path::{Path, PathBuf};

use candle_core::{DType, Tensor};
use pearl_data::BatchTensors;
use pearl_model::checkpoint::{self, FrozenSources, Manifest, STATS_FILE, TOKENIZER_FILE};
use pearl_model::params::{sft_rule, sft_trainable};
use pearl_model::policy::build_world_model;
use pearl_model::refine::diagnostics::{round_magnitudes, PlanSensitivity, RoundMagnitudes};
use pearl_model::refine::future_readout::is_readout;
use pearl_model::refine::{FutureControl, RefineMemory};
use pearl_model::{ForwardOptions, PearlConfig, PearlPolicy, PolicyInput};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;

use super::runner::{checkpoint_dir, Optimisation, Stage, StepLoss};
use super::world_model::{stage_file, WORLD_MODEL_FILE};
use super::StageArgs;
use crate::losses::{future_readout_loss, sft_objective, LossWeights};

/// What `pearl train` sets beside the run: the frozen world model and config overrides.
#[derive(Clone, Debug)]
pub struct SftOptions {
    /// The `train-wm` run whose world model stays frozen (its config's world-model section
    /// replaces the preset's).
    pub world_model: Option<PathBuf>,
    /// Without `world_model`, train against a freshly initialised one (tests, smoke runs).
    pub allow_untrained_wm: bool,
    /// Refinement rounds K.
    pub k: Option<usize>,
    /// Steps of the action-MSE warm-up omega(n).
    pub mse_warmup: Option<usize>,
    /// `Some(true)`: every backbone weight trains; `Some(false)`: LoRA over a frozen base.
    pub train_backbone: Option<bool>,
    /// Compute precision, `F32` or `BF16`.
    pub dtype: DType,
    /// Action-chunk length H (the data's chunks and the head's queries follow it).
    pub horizon: Option<usize>,
    /// What RefineNet cross-attends to (ablation: `[s_k, z_vis]`).
    pub memory: Option<RefineMemory>,
    /// The future the FutureEncoder reads (ablation: shuffled or zeros).
    pub future_control: Option<FutureControl>,
    /// RefineNet's output projection starts at zero (default) or at PyTorch's default init.
    pub zero_out_proj: Option<bool>,
    /// The rounds read the trunk through a stop-gradient (`RefineConfig::detach_trunk`).
    pub detach_trunk: Option<bool>,
    /// One fixed rollout template (`RefineConfig::fixed_rollout_template`).
    pub fixed_rollout_template: Option<bool>,
    /// The FutureEncoder's patch (`RefineConfig::future_patch`).
    pub future_patch: Option<[usize; 3]>,
    /// Weight of the teacher-alignment loss (paper Tables 9 / 10: 1 on LIBERO, 8 on RoboCasa;
    /// 0 turns it off, an ablation).
    pub lambda_align: Option<f64>,
    /// Weight of the auxiliary future readout (`TrainingConfig::lambda_future_readout`).
    pub lambda_future_readout: Option<f64>,
    /// Patch size of both vision towers (their token grid follows it).
    pub vision_patch: Option<usize>,
    /// Proprio states per query P (the data's history window and the encoder's input follow it).
    pub proprio_history: Option<usize>,
    /// Update only the refinement loop's modules (`TrainingConfig::refinement_only`).
    pub refinement_only: Option<bool>,
    /// A finished `pearl train` run whose policy weights and architecture this run starts from
    /// (fresh optimiser and schedule): the paper's SFT starts from a trained VLA (OpenVLA-7B),
    /// and the small preset has none, so a K = 0 run stands in for it (docs/training.md).
    pub init: Option<PathBuf>,
}

impl Default for SftOptions {
    fn default() -> Self {
        Self {
            world_model: None,
            allow_untrained_wm: false,
            k: None,
            mse_warmup: None,
            train_backbone: None,
            dtype: DType::F32,
            horizon: None,
            memory: None,
            future_control: None,
            zero_out_proj: None,
            detach_trunk: None,
            fixed_rollout_template: None,
            future_patch: None,
            lambda_align: None,
            lambda_future_readout: None,
            vision_patch: None,
            proprio_history: None,
            refinement_only: None,
            init: None,
        }
    }
}

/// `pearl train`: supervised PearlVLA training on `args.dataset` against a frozen world model.
pub fn train(args: &StageArgs, o: &SftOptions) -> anyhow::Result<()> {
    if !args.extra_datasets.is_empty() {
        anyhow::bail!(
            "`pearl train` takes one --dataset (the policy's demonstrations); several are for train-vae / train-wm"
        );
    }
    let mut data = super::data::setup(args, &args.out)?;
    let init = o
        .init
        .as_deref()
        .map(|run| init_source(run, o, &args.out))
        .transpose()?;
    let mut cfg = match &init {
        Some(InitSource { cfg: c, .. }) => {
            // The architecture (and the horizon / history the data must follow) is the run's.
            data.spec.horizon = c.action_head.horizon;
            data.spec.history = c.proprio.history;
            let mut c = c.clone();
            // A diagnostic of the run it came from, not part of the architecture: asked for
            // again or not at all.
            c.training.refinement_only = false;
            c
        }
        None => data.cfg.clone(),
    };
    if let Some(k) = o.k {
        cfg.refine.k = k;
    }
    if let Some(h) = o.horizon {
        if h == 0 {
            anyhow::bail!("--horizon must be at least 1");
        }
        cfg.action_head.horizon = h;
        data.spec.horizon = h;
    }
    if let Some(p) = o.proprio_history {
        if p == 0 {
            anyhow::bail!("--proprio-history must be at least 1");
        }
        cfg.proprio.history = p;
        data.spec.history = p;
    }
    if let Some(m) = o.memory {
        cfg.refine.memory = m;
    }
    if let Some(c) = o.future_control {
        cfg.refine.future_control = c;
    }
    if let Some(z) = o.zero_out_proj {
        cfg.refine.zero_out_proj = z;
    }
    if let Some(d) = o.detach_trunk {
        cfg.refine.detach_trunk = d;
    }
    if let Some(f) = o.fixed_rollout_template {
        cfg.refine.fixed_rollout_template = f;
    }
    if let Some(p) = o.future_patch {
        cfg.refine.future_patch = Some(p);
    }
    if let Some(l) = o.lambda_align {
        if !(l.is_finite() && l >= 0.0) {
            anyhow::bail!("--lambda-align {l}: use a finite weight >= 0");
        }
        cfg.training.lambda_align = l;
    }
    if let Some(l) = o.lambda_future_readout {
        if !(l.is_finite() && l >= 0.0) {
            anyhow::bail!("--lambda-future-readout {l}: use a finite weight >= 0");
        }
        cfg.training.lambda_future_readout = l;
    }
    if let Some(p) = o.vision_patch {
        set_vision_patch(&mut cfg, p)?;
    }
    if let Some(w) = o.mse_warmup {
        cfg.training.mse_warmup_steps = w;
    }
    if let Some(t) = o.train_backbone {
        cfg.training.train_backbone = t;
    }
    if let Some(r) = o.refinement_only {
        cfg.training.refinement_only = r;
    }
    let wm = match (&o.world_model, o.allow_untrained_wm) {
        (Some(run), _) => {
            // The frozen world model is the one that run trained, with its config (codec
            // scale, sizes): the preset's world-model section does not apply.
            cfg.world_model = checkpoint::read_config(&checkpoint_dir(run))?.world_model;
            Some(stage_file(run, WORLD_MODEL_FILE)?)
        }
        (None, true) => None,
        (None, false) => anyhow::bail!(
            "`pearl train` needs a trained world model (--world-model RUN_DIR from `pearl train-wm`); pass --allow-untrained-wm to train against a freshly initialised one"
        ),
    };
    if let (Some(run), Some(i)) = (&o.init, &init) {
        tracing::info!(
            "starting from {} ({}): K = {} (was {}), a fresh optimiser and schedule",
            run.display(),
            i.weights.display(),
            cfg.refine.k,
            i.cfg.refine.k
        );
    }
    let stage = SftStage::new(
        &cfg,
        wm,
        init.as_ref().map(|i| (i.weights.clone(), i.init_seed)),
        args.seed,
        &args.out,
        data.bos_id,
        data.pad_id,
        o.dtype,
        &args.device,
    )?;
    super::runner::run(&stage, &data, args, Optimisation::supervised(args, &cfg))
}

/// What `--init RUN` starts from.
struct InitSource {
    /// Its `model.safetensors`.
    weights: PathBuf,
    cfg: PearlConfig,
    /// The seed its weights outside `model.safetensors` were drawn from (a frozen LoRA base).
    init_seed: u64,
}

/// `--init RUN`, after checking that this run can start from it: no option that reshapes the
/// policy, no pretrained backbone files, and the same dataset statistics and tokenizer (the
/// weights are fitted to their normalisation and token ids).
fn init_source(run: &Path, o: &SftOptions, artifacts: &Path) -> anyhow::Result<InitSource> {
    let dir = checkpoint::resolve_dir(run);
    let cfg = checkpoint::read_config(&dir)?;
    let manifest = checkpoint::read_manifest(&dir)?;
    if !manifest.frozen.backbone.is_empty() {
        anyhow::bail!(
            "--init {}: starting from a checkpoint with pretrained backbone files is not supported",
            run.display()
        );
    }
    let reshaping = [
        ("--horizon", o.horizon.is_some()),
        ("--proprio-history", o.proprio_history.is_some()),
        ("--vision-patch", o.vision_patch.is_some()),
        ("--future-patch", o.future_patch.is_some()),
        ("--backbone", o.train_backbone.is_some()),
    ];
    if let Some((flag, _)) = reshaping.iter().find(|(_, set)| *set) {
        anyhow::bail!(
            "{flag} cannot be combined with --init {}: the run starts from that checkpoint's architecture",
            run.display()
        );
    }
    for f in [STATS_FILE, TOKENIZER_FILE] {
        let (theirs, ours) = (dir.join(f), artifacts.join(f));
        let read = |p: &Path| {
            std::fs::read(p).map_err(|e| anyhow::anyhow!("cannot read {}: {e}", p.display()))
        };
        if read(&theirs)? != read(&ours)? {
            anyhow::bail!(
                "--init {}: its {f} differs from this dataset's: it was trained on other data",
                run.display()
            );
        }
    }
    Ok(InitSource {
        weights: dir.join(checkpoint::WEIGHTS_FILE),
        cfg,
        init_seed: manifest.frozen.init_seed,
    })
}

/// Both towers' patch size (their `(image_size / patch)^2` token grids must stay equal).
fn set_vision_patch(cfg: &mut PearlConfig, patch: usize) -> anyhow::Result<()> {
    for v in [
        &mut cfg.backbone.featurizer,
        &mut cfg.backbone.fused_featurizer,
    ] {
        if patch == 0 || !v.image_size.is_multiple_of(patch) {
            anyhow::bail!(
                "--vision-patch {patch} must divide the vision towers' image size {}",
                v.image_size
            );
        }
        v.patch = patch;
    }
    cfg.validate()
}

pub struct SftStage {
    store: ParamStore,
    policy: PearlPolicy,
    cfg: PearlConfig,
    weights: LossWeights,
    frozen: FrozenSources,
    artifacts: PathBuf,
    bos_id: u32,
    pad_id: u32,
    /// Compute precision (f32, or bf16 with f32 master weights in AdamW and an f32 loss).
    dtype: DType,
}

/// Loss weights of a config (Table 9).
pub fn loss_weights(cfg: &PearlConfig) -> LossWeights {
    let t = &cfg.training;
    LossWeights {
        lambda_mse: t.lambda_mse,
        lambda_dct: t.lambda_dct,
        lambda_align: t.lambda_align,
        t_warm: t.mse_warmup_steps as u64,
        dct_freq_split: t.dct_freq_split,
        ..LossWeights::libero()
    }
}

/// The policy input of a training batch (images, proprio, prompts without BOS) in `dtype`,
/// with the batch's recorded future frames (read by `FutureControl::Real` alone).
pub fn policy_input(
    b: &BatchTensors,
    dtype: DType,
    bos_id: u32,
    pad_id: u32,
) -> anyhow::Result<PolicyInput> {
    let input = PolicyInput::from_prompt_rows(
        b.images.to_dtype(dtype)?,
        b.proprio.to_dtype(dtype)?,
        &prompt_rows(b)?,
        bos_id,
        pad_id,
    )?;
    Ok(PolicyInput {
        future: Some(b.future.clone()),
        ..input
    })
}

/// Rows of prompt ids of a collated batch.
pub fn prompt_rows(b: &BatchTensors) -> candle_core::Result<Vec<Vec<u32>>> {
    let ids = b.tokens.to_vec2::<u32>()?;
    let lens = b.token_lens.to_vec1::<u32>()?;
    Ok(ids
        .into_iter()
        .zip(lens)
        .map(|(r, n)| r[..n as usize].to_vec())
        .collect())
}

impl SftStage {
    /// `world_model`: the `world_model.safetensors` to freeze (None only with
    /// `--allow-untrained-wm`); `init`: (a `model.safetensors` of this architecture, the seed its
    /// checkpoint drew the rest from) to load every policy weight from instead of drawing it
    /// from `seed` (`--init`); `artifacts`: where `dataset_statistics.json` and `tokenizer.json`
    /// were written; `dtype`: the compute precision (`F32`, or `BF16`: weights, activations and
    /// gradients in bf16, AdamW's master weights and moments and the loss in f32).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        cfg: &PearlConfig,
        world_model: Option<PathBuf>,
        init: Option<(PathBuf, u64)>,
        seed: u64,
        artifacts: &Path,
        bos_id: u32,
        pad_id: u32,
        dtype: DType,
        dev: &candle_core::Device,
    ) -> anyhow::Result<Self> {
        if !matches!(dtype, DType::F32 | DType::BF16) {
            anyhow::bail!("training precision must be f32 or bf16, got {dtype:?}");
        }
        // Under `init`, what its file lacks (a frozen LoRA base) is drawn as its checkpoint drew it.
        let seed = init.as_ref().map_or(seed, |(_, s)| *s);
        let store = ParamStore::new(seed, sft_trainable(cfg));
        if let Some(wm) = &world_model {
            store.load_safetensors(wm, "", dev)?;
        }
        if let Some((w, _)) = &init {
            store.load_safetensors(w, "", dev)?;
        }
        // The frozen world model stays in f32 (its DDIM rollout and convolutions; candle's CPU
        // conv has no bf16 matmul); the policy runs in `dtype`.
        let wm = build_world_model(cfg, store.vb(DType::F32, dev).pp("world_model"))?;
        let policy = PearlPolicy::with_world_model(cfg, store.vb(dtype, dev), wm)?;
        if world_model.is_some() {
            store.require_loaded(
                |n| n.starts_with("world_model."),
                "the world-model checkpoint",
            )?;
        }
        if let Some((w, _)) = &init {
            // A future readout is a training head the run it starts from need not have had.
            let rule = sft_rule(cfg);
            store.require_loaded(|n| rule(n) && !is_readout(n), &w.display().to_string())?;
        }
        let frozen = FrozenSources {
            backbone: vec![],
            world_model: world_model.map(|p| std::fs::canonicalize(&p).unwrap_or(p)),
            init_seed: seed,
        };
        Ok(Self {
            store,
            policy,
            cfg: cfg.clone(),
            weights: loss_weights(cfg),
            frozen,
            artifacts: artifacts.to_path_buf(),
            bos_id,
            pad_id,
            dtype,
        })
    }

    pub fn policy(&self) -> &PearlPolicy {
        &self.policy
    }

    /// Plan sensitivity of round 0 on batch `b` (each row's donor is the next row).
    pub fn plan_sensitivity(
        &self,
        b: &BatchTensors,
        rng: &mut Rng,
    ) -> anyhow::Result<PlanSensitivity> {
        Ok(self.policy.plan_sensitivity(&self.input(b)?, rng)?)
    }

    /// Eq. (L_SFT), plus `lambda_future_readout` times the future-readout term where the policy
    /// has a readout (its raw value is the third element).
    fn objective(
        &self,
        b: &BatchTensors,
        step: u64,
        rng: &mut Rng,
        train: bool,
    ) -> anyhow::Result<(crate::losses::SftLoss, RoundMagnitudes, Option<Tensor>)> {
        let input = self.input(b)?;
        let out =
            self.policy
                .forward(&input, ForwardOptions::noisy(self.cfg.refine.k, train), rng)?;
        let q_star = self
            .policy
            .teacher_condition(&b.teacher)?
            .to_dtype(DType::F32)?;
        // The loss is computed in f32 whatever the compute precision.
        let f32 = |t: &Tensor| t.to_dtype(DType::F32);
        let queries = out
            .trace
            .queries()
            .iter()
            .map(f32)
            .collect::<candle_core::Result<Vec<_>>>()?;
        let mut loss = sft_objective(
            step,
            &f32(&out.actions)?,
            &b.actions,
            &queries,
            &q_star,
            &self.weights,
        )?;
        let refine = self.policy.refinement();
        let readout = match &refine.future_readout {
            Some(_) if !out.trace.rounds.is_empty() => {
                let reads = refine.read_futures(&out.trace, train)?;
                let r = future_readout_loss(&reads, &b.actions)?;
                let lambda = self.cfg.training.lambda_future_readout;
                loss.total = (&loss.total + r.affine(lambda, 0.0)?)?;
                Some(r)
            }
            _ => None,
        };
        Ok((loss, round_magnitudes(refine, &out.trace)?, readout))
    }

    /// Held-out error of the future readout on batch `b` (its own chunk), and against the next
    /// row's chunk: how much of the chunk the readout finds in each row's own imagined future,
    /// against a chunk of the same data that the future does not show.
    fn readout_errors(&self, b: &BatchTensors, rng: &mut Rng) -> anyhow::Result<(f64, f64)> {
        let out = self.policy.forward(
            &self.input(b)?,
            ForwardOptions::noisy(self.cfg.refine.k, false),
            rng,
        )?;
        let reads = self.policy.refinement().read_futures(&out.trace, false)?;
        let rows = b.actions.dim(0)?;
        let next = Tensor::cat(
            &[
                &b.actions.narrow(0, 1, rows - 1)?,
                &b.actions.narrow(0, 0, 1)?,
            ],
            0,
        )?;
        let f = |t: Tensor| t.to_dtype(DType::F64)?.to_scalar::<f64>();
        Ok((
            f(future_readout_loss(&reads, &b.actions)?)?,
            f(future_readout_loss(&reads, &next)?)?,
        ))
    }

    fn input(&self, b: &BatchTensors) -> anyhow::Result<PolicyInput> {
        policy_input(b, self.dtype, self.bos_id, self.pad_id)
    }
}

impl Stage for SftStage {
    fn name(&self) -> &'static str {
        "train"
    }
    fn store(&self) -> &ParamStore {
        &self.store
    }
    fn weights_file(&self) -> &'static str {
        checkpoint::WEIGHTS_FILE
    }
    fn loss(&self, b: &BatchTensors, step: u64, rng: &mut Rng) -> anyhow::Result<StepLoss> {
        let (l, m, readout) = self.objective(b, step, rng, true)?;
        let mut terms: Vec<(String, f64)> = l
            .scalars()?
            .into_iter()
            .filter(|(k, _)| *k != "total")
            .map(|(k, v)| (k.to_string(), v))
            .collect();
        terms.push(("omega".into(), l.omega));
        if let Some(r) = readout {
            terms.push((
                "future_readout".into(),
                r.to_dtype(DType::F64)?.to_scalar::<f64>()?,
            ));
        }
        let mut out = StepLoss::new(l.total, terms);
        out.lists = vec![
            ("beta".into(), m.beta),
            ("plan_to_anchor".into(), m.plan_to_anchor),
            ("writeback_rms".into(), m.writeback_rms),
        ];
        Ok(out)
    }
    fn val_loss(&self, b: &BatchTensors, rng: &mut Rng) -> anyhow::Result<f64> {
        // Validation reports the action MSE on held-out episodes (the quantity that matters).
        let (l, _, _) = self.objective(b, u64::MAX, rng, false)?;
        Ok(l.mse.to_dtype(DType::F64)?.to_scalar::<f64>()?)
    }
    /// `plan_sensitivity` of round 0 and the edit spread of the K rounds on the first held-out
    /// batch (K > 0 only): see `pearl_model::refine::diagnostics`.
    fn val_diagnostics(
        &self,
        batches: &[BatchTensors],
        rng: &mut Rng,
    ) -> anyhow::Result<Vec<(String, f64)>> {
        let Some(b) = batches.first() else {
            return Ok(vec![]);
        };
        if self.cfg.refine.k == 0 || b.images.dim(0)? < 2 {
            return Ok(vec![]);
        }
        let ps = self.plan_sensitivity(b, rng)?;
        let es = self
            .policy
            .edit_spread(&self.input(b)?, self.cfg.refine.k, rng)?;
        let mut readout = vec![];
        if self.policy.refinement().future_readout.is_some() {
            let (own, other) = self.readout_errors(b, rng)?;
            readout.push(("future_readout_mse".into(), own));
            readout.push(("future_readout_mismatched_mse".into(), other));
        }
        Ok(readout
            .into_iter()
            .chain(vec![
                ("plan_sensitivity".into(), ps.ratio),
                ("plan_swap_rms".into(), ps.plan_swap_rms),
                ("anchor_swap_rms".into(), ps.anchor_swap_rms),
                ("edit_rms".into(), es.edit_rms),
                ("edit_template_rms".into(), es.template_rms),
                ("edit_noise_ratio".into(), es.noise_ratio),
                ("future_template_rms".into(), es.future_template_rms),
                ("summary_template_rms".into(), es.summary_template_rms),
                ("edit_future_share".into(), es.future_share),
            ])
            .collect())
    }
    fn save(&self, dir: &Path, step: u64) -> anyhow::Result<()> {
        checkpoint::save(
            dir,
            &self.cfg,
            &self.store,
            &Manifest::new(step as usize, self.frozen.clone()),
        )?;
        for f in [STATS_FILE, TOKENIZER_FILE] {
            let src = self.artifacts.join(f);
            if src.exists() {
                std::fs::copy(&src, dir.join(f))?;
            }
        }
        Ok(())
    }
}
