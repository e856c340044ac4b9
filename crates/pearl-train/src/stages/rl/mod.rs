//! Stage `pearl rl` (paper Sec. 3.5, App. B): CRG-PRL on a supervised checkpoint.
//!
//! One optimizer step = one rollout buffer (Table 7: one PPO epoch per buffer):
//! [`collect::base_path`] -> [`collect::branch_round`] for every round -> group-relative
//! advantages -> PPO-clipped loss on the stored `(x^base_k, a^(i)_k, r^(i)_k, mu_old)` with the
//! KL / edit / BC guardrails. Only RefineNet and FutureEncoder are `Var`s; the checkpoint holds
//! every policy weight, so `pearl serve` / `pearl eval` load it like a supervised one, and
//! inference is the deterministic mean (the supervised code path).

pub mod collect;
pub mod run;
pub mod write_back;

pub use run::{
    check_same_artifacts, optimisation, score, RlOverrides, RlRun, ScoreOptions, ScoreReport,
};

use std::path::{Path, PathBuf};

use candle_core::{DType, Tensor};
use pearl_data::{BatchTensors, PromptTokenizer};
use pearl_model::checkpoint::{self, Manifest, STATS_FILE, TOKENIZER_FILE};
use pearl_model::params::trainable_rl;
use pearl_model::refine::future_encoder::FutureEncoder;
use pearl_model::refine::refine_net::RefineNet;
use pearl_model::refine::rollout::RefinementLoop;
use pearl_model::{ForwardOptions, PearlConfig, PearlPolicy, PolicyInput};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use pearl_rl::objective::n_z_of;
use pearl_rl::{
    edit_penalty, edit_rms_diag, group_advantages, kl_guardrail, log_ratio, ppo_clip_loss, sigmas,
    total_loss, wm_calls_per_sample, RewardScorer, RlConfig, WriteBackScale,
};

use super::runner::{GroupSpec, Stage, StepLoss};
use super::sft::prompt_rows;
use crate::losses::action_mse;
use collect::{base_path, branch_round, means_at, BranchSettings, CountingWorldModel};

/// `RlConfig` as stored with the run and its checkpoints.
pub const RL_CONFIG_FILE: &str = "rl_config.json";

/// The policy input of a collated batch.
pub fn prompt_input(b: &BatchTensors, bos_id: u32, pad_id: u32) -> anyhow::Result<PolicyInput> {
    Ok(PolicyInput::from_prompt_rows(
        b.images.clone(),
        b.proprio.clone(),
        &prompt_rows(b)?,
        bos_id,
        pad_id,
    )?)
}

/// The prompt ids of a checkpoint: the runtime's rule ([`pearl_runtime::PromptIds::of`]) on
/// its `tokenizer.json`; the config's ids when the checkpoint holds no tokenizer.
fn checkpoint_prompt_ids(dir: &Path, cfg: &PearlConfig) -> anyhow::Result<(u32, u32)> {
    let llm = &cfg.backbone.llm;
    let path = dir.join(TOKENIZER_FILE);
    if !path.exists() {
        return Ok((llm.bos_token_id, llm.pad_token_id));
    }
    let ids = pearl_runtime::PromptIds::of(&PromptTokenizer::for_preset(&path, &cfg.preset)?, cfg);
    Ok((ids.bos, ids.pad))
}

/// The optimizer groups of Table 7: RefineNet at `lr_refine`, FutureEncoder at `lr_future`.
pub fn param_groups(rl: &RlConfig) -> Vec<GroupSpec> {
    vec![
        GroupSpec {
            name: "refine_net".into(),
            prefix: "refine_net.".into(),
            lr: rl.lr_refine,
        },
        GroupSpec {
            name: "future_encoder".into(),
            prefix: "future_encoder.".into(),
            lr: rl.lr_future,
        },
    ]
}

pub struct RlStage {
    store: ParamStore,
    policy: PearlPolicy,
    /// The frozen SFT RefineNet + FutureEncoder (`mu_SFT` of the KL / edit guardrails).
    reference: RefinementLoop,
    cfg: PearlConfig,
    rl: RlConfig,
    scale: WriteBackScale,
    c: Vec<f64>,
    sigma: Vec<f64>,
    w: Vec<f64>,
    scorer: Box<dyn RewardScorer>,
    /// Instruction of each task index of the dataset.
    tasks: Vec<String>,
    manifest: Manifest,
    sft_dir: PathBuf,
    bos_id: u32,
    pad_id: u32,
}

/// The SFT policy's RefineNet and FutureEncoder, frozen, in a copy of its refinement loop.
fn frozen_reference(
    policy: &PearlPolicy,
    cfg: &PearlConfig,
    sft_dir: &Path,
    dev: &candle_core::Device,
) -> anyhow::Result<RefinementLoop> {
    let store = ParamStore::all_frozen(0);
    store.load_safetensors(&sft_dir.join(checkpoint::WEIGHTS_FILE), "", dev)?;
    let vb = store.vb(DType::F32, dev);
    let wm = &cfg.world_model;
    let mut reference = policy.refinement().clone();
    reference.future_encoder = FutureEncoder::new(
        &cfg.refine,
        wm.patch_dim(),
        wm.num_patch_tokens(),
        vb.pp("future_encoder"),
    )?;
    reference.refine_net = RefineNet::new(&cfg.refine, vb.pp("refine_net"))?;
    store.require_loaded(trainable_rl, &sft_dir.display().to_string())?;
    Ok(reference)
}

impl RlStage {
    /// Load the supervised checkpoint `sft_dir` (a run directory or its `checkpoint/`) with
    /// RefineNet and FutureEncoder trainable; `tasks[i]` is the instruction of task index `i`.
    pub fn load(
        sft_dir: &Path,
        rl: RlConfig,
        scorer: Box<dyn RewardScorer>,
        tasks: Vec<String>,
        dev: &candle_core::Device,
    ) -> anyhow::Result<Self> {
        rl.validate()?;
        let sft_dir = checkpoint::resolve_dir(sft_dir);
        let loaded = checkpoint::load(&sft_dir, None, trainable_rl, DType::F32, dev)?;
        let cfg = loaded.cfg.clone();
        if cfg.refine.k == 0 {
            anyhow::bail!("CRG-PRL needs K >= 1 refinement rounds (the checkpoint has K = 0)");
        }
        let reference = frozen_reference(&loaded.policy, &cfg, &sft_dir, dev)?;
        let w = loaded.policy.refinement().schedule.write_backs()[..cfg.refine.k].to_vec();
        let (bos_id, pad_id) = checkpoint_prompt_ids(&sft_dir, &cfg)?;
        Ok(Self {
            store: loaded.store,
            policy: loaded.policy,
            reference,
            scale: WriteBackScale::from_config(cfg.refine.k, &rl)?,
            c: vec![],
            sigma: vec![],
            w,
            cfg,
            rl,
            scorer,
            tasks,
            manifest: loaded.manifest,
            sft_dir,
            bos_id,
            pad_id,
        })
    }

    /// Override the prompt ids [`Self::load`] derived from the checkpoint (they must be the
    /// ones the SFT run used).
    pub fn with_prompt_ids(mut self, bos_id: u32, pad_id: u32) -> Self {
        self.bos_id = bos_id;
        self.pad_id = pad_id;
        self
    }

    /// Fix `c_k` (and so `sigma_k`) from an estimate made on frozen SFT rollouts.
    pub fn set_write_back_scale(&mut self, scale: WriteBackScale) -> anyhow::Result<()> {
        let c = scale.finish()?;
        if c.len() != self.cfg.refine.k {
            anyhow::bail!(
                "write-back scale has {} rounds, the checkpoint K = {}",
                c.len(),
                self.cfg.refine.k
            );
        }
        let w: Vec<f32> = self.w.iter().map(|&x| x as f32).collect();
        self.sigma = sigmas(&self.rl, &c, &w)?;
        self.c = c.iter().map(|&x| x as f64).collect();
        self.scale = scale;
        Ok(())
    }

    /// Estimate `c_k` on `batches` with the (still supervised) policy.
    pub fn estimate_write_back_scale<'a>(
        &self,
        batches: impl IntoIterator<Item = &'a BatchTensors>,
        seed: u64,
    ) -> anyhow::Result<WriteBackScale> {
        write_back::estimate_write_back_scale(
            &self.policy,
            batches,
            &self.rl,
            seed,
            self.bos_id,
            self.pad_id,
        )
    }

    pub fn policy(&self) -> &PearlPolicy {
        &self.policy
    }
    pub fn config(&self) -> &PearlConfig {
        &self.cfg
    }
    pub fn rl_config(&self) -> &RlConfig {
        &self.rl
    }
    /// `sigma_k` per round (empty before [`Self::set_write_back_scale`]).
    pub fn sigmas(&self) -> &[f64] {
        &self.sigma
    }
    pub fn write_back_scale(&self) -> &WriteBackScale {
        &self.scale
    }

    fn instructions(&self, b: &BatchTensors) -> anyhow::Result<Vec<String>> {
        b.tasks
            .to_vec1::<u32>()?
            .into_iter()
            .map(|t| {
                self.tasks.get(t as usize).cloned().ok_or_else(|| {
                    anyhow::anyhow!("task index {t} has no instruction in the dataset")
                })
            })
            .collect()
    }

    /// One CRG-PRL rollout buffer and its loss (App. B.2-B.6).
    pub fn step_loss(&self, b: &BatchTensors, rng: &mut Rng) -> anyhow::Result<StepLoss> {
        if self.sigma.is_empty() {
            anyhow::bail!("RlStage: set the write-back scale c_k before training");
        }
        let rl = &self.rl;
        let k_rounds = self.cfg.refine.k;
        let input = prompt_input(b, self.bos_id, self.pad_id)?;
        let instructions = self.instructions(b)?;
        let batch = b.images.dim(0)?;
        let dev = b.images.device();
        let wm = CountingWorldModel::new(self.policy.world_model().as_ref());
        let noise = self.policy.rollout_noise(batch, rng, DType::F32)?;
        let base = base_path(&self.policy, &input, &wm, &noise, rng)?;
        let settings = BranchSettings {
            rl,
            sigma: &self.sigma,
            view: 0,
            scorer: self.scorer.as_ref(),
            instructions: &instructions,
        };
        let branches = (0..k_rounds)
            .map(|k| branch_round(&self.policy, &wm, &base, &noise, k, &settings, rng))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let mu_sft = means_at(&self.reference, &base)?;

        // Recompute mu_theta at the stored base states with gradients (RefineNet +
        // FutureEncoder), then the per-round ratio and the group-relative advantages.
        let refine = self.policy.refinement();
        let (mut mu_new, mut ratios, mut advs, mut masks) = (vec![], vec![], vec![], vec![]);
        let (mut score, mut group_std, mut edit_rms) = (vec![], vec![], vec![]);
        let mut skipped = 0usize;
        let mut reward_sum = 0.0f64;
        for (k, (st, br)) in base.states.iter().zip(&branches).enumerate() {
            let s = refine.summarize(&st.o, true)?;
            let mu = refine.residual(&base.z_vis, &st.z, &s, k, true)?;
            ratios.push(log_ratio(&br.actions, &mu, &st.mu, self.sigma[k])?);
            let ga = group_advantages(&br.rewards, rl.m, rl.eps_adv, rl.min_group_std)?;
            let (a, m) = ga.to_tensors(dev)?;
            advs.push(a);
            masks.push(m);
            skipped += ga.skipped;
            let groups = ga.groups() as f64;
            score.push(ga.group_mean.iter().map(|&x| x as f64).sum::<f64>() / groups);
            group_std.push(ga.group_std.iter().map(|&x| x as f64).sum::<f64>() / groups);
            reward_sum += br.rewards.iter().map(|&r| r as f64).sum::<f64>();
            let (u, u_sft) = ((&st.mu * self.w[k])?, (&mu_sft[k] * self.w[k])?);
            edit_rms.push(edit_rms_diag(&u, &u_sft, self.c[k])? as f64);
            mu_new.push(mu);
        }
        let (crg, clip_frac) = ppo_clip_loss(
            &Tensor::cat(&ratios, 0)?,
            &Tensor::cat(&advs, 0)?,
            &Tensor::cat(&masks, 0)?,
            rl.eps_clip,
        )?;
        let n_z = n_z_of(&mu_new[0])?;
        let kl = kl_guardrail(&mu_new, &mu_sft, &self.sigma, n_z)?;
        let edit = edit_penalty(&mu_new, &mu_sft, &self.w, &self.c, n_z)?;
        // BC anchor through the frozen action head on z^base_K = z_0 + sum_k w_k mu_theta(x_k)
        // (states held at their stored values, as in the ratio).
        let mut z_final = base.z_0.clone();
        for (k, mu) in mu_new.iter().enumerate() {
            z_final = refine.schedule.write_back_update(&z_final, mu, k)?;
        }
        let actions = self.policy.action_head().forward_t(&z_final, true)?;
        let bc = action_mse(&actions, &b.actions)?;
        let loss = total_loss(&crg, &kl, &edit, &bc, rl)?;
        let scalar =
            |t: &Tensor| -> anyhow::Result<f64> { Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?) };
        let n_rewards = (k_rounds * batch * rl.m) as f64;
        let terms = vec![
            ("loss/crg".to_string(), scalar(&crg)?),
            ("kl".into(), scalar(&kl)?),
            ("edit".into(), scalar(&edit)?),
            ("bc".into(), scalar(&bc)?),
            ("clip_frac".into(), clip_frac as f64),
            ("skipped_groups".into(), skipped as f64),
            ("reward_mean".into(), reward_sum / n_rewards),
            (
                "wm_calls_per_sample".into(),
                wm.rows() as f64 / batch as f64,
            ),
            (
                "wm_calls_formula".into(),
                wm_calls_per_sample(k_rounds, rl.m, rl.h_judge) as f64,
            ),
        ];
        Ok(StepLoss {
            loss,
            terms,
            lists: vec![
                ("score".into(), score),
                ("group_std".into(), group_std),
                ("edit_rms".into(), edit_rms),
            ],
        })
    }

    /// The process reward of the deterministic policy's own final plan: the extra reward-only
    /// rollout of App. B.3 on `z^base_K` (`q = q_anchor + beta_{K-1} P_plan(z_K)`), its
    /// `H_judge`-frame AR extension and the scorer, per sample. No exploration (a single
    /// "branch" with sigma = 0 is exactly `z^base_K`). Used to ask whether RL raised the
    /// scorer's reward of the futures the policy imagines (`pearl rl-score`).
    pub fn final_reward(&self, b: &BatchTensors, rng: &mut Rng) -> anyhow::Result<Vec<f32>> {
        let k_rounds = self.cfg.refine.k;
        let input = prompt_input(b, self.bos_id, self.pad_id)?;
        let instructions = self.instructions(b)?;
        let wm = self.policy.world_model().as_ref();
        let noise = self
            .policy
            .rollout_noise(b.images.dim(0)?, rng, DType::F32)?;
        let base = base_path(&self.policy, &input, wm, &noise, rng)?;
        let single = RlConfig {
            m: 1,
            ..self.rl.clone()
        };
        let sigma = vec![0.0; k_rounds];
        let settings = BranchSettings {
            rl: &single,
            sigma: &sigma,
            view: 0,
            scorer: self.scorer.as_ref(),
            instructions: &instructions,
        };
        let last = branch_round(
            &self.policy,
            wm,
            &base,
            &noise,
            k_rounds - 1,
            &settings,
            rng,
        )?;
        Ok(last.rewards)
    }

    /// Write `rl_config.json` and `write_back_scale.json` into `dir`.
    pub fn save_settings(&self, dir: &Path) -> anyhow::Result<()> {
        std::fs::create_dir_all(dir)?;
        pearl_nn::io::write_json_atomic(&dir.join(RL_CONFIG_FILE), &self.rl)?;
        write_back::save(&self.scale, dir)
    }
}

impl Stage for RlStage {
    fn name(&self) -> &'static str {
        "rl"
    }
    fn store(&self) -> &ParamStore {
        &self.store
    }
    fn weights_file(&self) -> &'static str {
        checkpoint::WEIGHTS_FILE
    }
    fn loss(&self, b: &BatchTensors, _step: u64, rng: &mut Rng) -> anyhow::Result<StepLoss> {
        self.step_loss(b, rng)
    }
    /// Held-out action MSE of the deterministic mean policy (the deployed path): RL should not
    /// move it far from the supervised value.
    fn val_loss(&self, b: &BatchTensors, rng: &mut Rng) -> anyhow::Result<f64> {
        let out = self.policy.forward(
            &prompt_input(b, self.bos_id, self.pad_id)?,
            ForwardOptions::noisy(self.cfg.refine.k, false),
            rng,
        )?;
        Ok(action_mse(&out.actions, &b.actions)?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()?)
    }
    fn save(&self, dir: &Path, step: u64) -> anyhow::Result<()> {
        checkpoint::save_weights(
            dir,
            &self.cfg,
            &checkpoint::policy_weights(&self.store, &self.cfg),
            &Manifest::new(step as usize, self.manifest.frozen.clone()),
        )?;
        for f in [STATS_FILE, TOKENIZER_FILE] {
            let src = self.sft_dir.join(f);
            if src.exists() {
                std::fs::copy(&src, dir.join(f))?;
            }
        }
        self.save_settings(dir)?;
        // The runner fsyncs the directory and renames it into place; the manifest hashes
        // every file a resume or a load reads, so a damaged one is refused by name.
        write_back::record_checkpoint_hashes(dir)
    }
}
