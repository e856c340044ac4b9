//! [`Policy`]: a checkpoint's model between its pre- and post-processor.

use std::path::Path;

use candle_core::{DType, Device};
use pearl_data::tokenize::{build_word_level, openvla_prompt};
use pearl_data::{BoundsQ99, PromptTokenizer};
use pearl_model::checkpoint::TOKENIZER_FILE;
use pearl_model::params::trainable_sft;
use pearl_model::{ForwardOptions, PearlConfig, PearlPolicy};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use pearl_serve::{ImageU8, PolicyInput, PolicyRunner, ServerMetadata};

use crate::checkpoint::{Checkpoint, PromptIds};
use crate::processor::{Postprocessor, Preprocessor};

/// Instructions the vocabulary of [`Policy::random_init`] is built from.
const RANDOM_INIT_INSTRUCTIONS: [&str; 2] = [
    "pick up the object and place it in the basket",
    "push the puck to the goal",
];

/// PearlVLA ready to act: preprocessing, the forward with `K` refinement rounds and a fixed
/// seed (the same observation gives the same chunk), un-normalisation.
pub struct Policy {
    model: PearlPolicy,
    cfg: PearlConfig,
    pre: Preprocessor,
    post: Postprocessor,
    k: usize,
    seed: u64,
}

/// What a server reports for a policy of `cfg` run with `k` rounds.
pub fn server_metadata(cfg: &PearlConfig, k: usize) -> ServerMetadata {
    let camera_name = |key: &str| key.rsplit(['.', '/']).next().unwrap_or(key).to_string();
    ServerMetadata {
        action_horizon: cfg.action_head.horizon,
        action_dim: cfg.action_head.action_dim,
        k,
        state_dim: cfg.proprio.state_dim,
        history: cfg.proprio.history,
        image_size: cfg.image_size,
        cameras: cfg.cameras.iter().map(|c| camera_name(c)).collect(),
        model: format!("pearlvla-{}", cfg.preset),
    }
}

impl Policy {
    /// Loads a checkpoint directory (or a run directory holding `checkpoint/`): weights,
    /// `tokenizer.json`, `dataset_statistics.json`. `K` is the checkpoint's, the seed 0.
    pub fn from_checkpoint(dir: impl AsRef<Path>, device: &Device) -> anyhow::Result<Self> {
        let ckpt = Checkpoint::open(dir)?;
        let model = ckpt.load_model(device)?;
        Ok(Self::from_parts(
            model,
            ckpt.config,
            ckpt.tokenizer,
            ckpt.proprio_norm,
            ckpt.action_norm,
            device,
        ))
    }

    /// Freshly initialised weights (seeded by `seed`, also the acting seed) for `cfg`, with a
    /// small word-level vocabulary (the config's vocabulary is resized to it) and identity
    /// normalisation: for protocol tests and benchmarks.
    pub fn random_init(cfg: PearlConfig, seed: u64, device: &Device) -> anyhow::Result<Self> {
        let dir = tempfile::tempdir()?;
        let tok_path = dir.path().join(TOKENIZER_FILE);
        let words = RANDOM_INIT_INSTRUCTIONS.map(String::from);
        build_word_level(&words, &openvla_prompt("{instruction}"), &tok_path)?;
        let tokenizer = PromptTokenizer::word_level(&tok_path)?;
        let mut cfg = cfg.with_vocab(tokenizer.vocab_size());
        cfg.backbone.llm.bos_token_id = PromptIds::of(&tokenizer, &cfg).bos;
        let store = ParamStore::new(seed, trainable_sft);
        let model = PearlPolicy::new(&cfg, store.vb(DType::F32, device))?;
        let (pd, ad) = (cfg.proprio.state_dim, cfg.action_head.action_dim);
        let id = |d: usize| BoundsQ99::new(vec![-1.0; d], vec![1.0; d], vec![true; d]);
        let (pn, an) = (id(pd)?, id(ad)?);
        Ok(Self::from_parts(model, cfg, tokenizer, pn, an, device).with_seed(seed))
    }

    fn from_parts(
        model: PearlPolicy,
        cfg: PearlConfig,
        tokenizer: PromptTokenizer,
        proprio_norm: BoundsQ99,
        action_norm: BoundsQ99,
        device: &Device,
    ) -> Self {
        let ids = PromptIds::of(&tokenizer, &cfg);
        Self {
            pre: Preprocessor::new(&cfg, tokenizer, proprio_norm, ids, device),
            post: Postprocessor::new(action_norm),
            k: cfg.refine.k,
            seed: 0,
            model,
            cfg,
        }
    }

    /// Run `k` refinement rounds (at most the config's residual timesteps).
    pub fn with_k(mut self, k: usize) -> anyhow::Result<Self> {
        let n = self.cfg.refine.timesteps.len();
        anyhow::ensure!(
            k <= n,
            "K = {k} exceeds the {n} residual timesteps of this checkpoint"
        );
        self.k = k;
        Ok(self)
    }

    /// Read `control` instead of the checkpoint's future (`pearl eval --future-control`: how much
    /// a policy relies on what it imagines, without retraining).
    pub fn with_future_control(mut self, control: pearl_model::refine::FutureControl) -> Self {
        self.model.set_future_control(control);
        self.cfg.refine.future_control = control;
        self
    }

    /// Seed of the plan noise and rollout template of every call.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }

    pub fn k(&self) -> usize {
        self.k
    }
    pub fn seed(&self) -> u64 {
        self.seed
    }
    pub fn config(&self) -> &PearlConfig {
        &self.cfg
    }
    /// The model itself (e.g. for per-stage timing).
    pub fn model(&self) -> &PearlPolicy {
        &self.model
    }
    pub fn preprocessor(&self) -> &Preprocessor {
        &self.pre
    }
    pub fn postprocessor(&self) -> &Postprocessor {
        &self.post
    }
    pub fn prompt_ids(&self) -> PromptIds {
        self.pre.prompt_ids()
    }

    /// Shapes, `K` and camera names, as the server reports them.
    pub fn metadata(&self) -> ServerMetadata {
        server_metadata(&self.cfg, self.k)
    }

    /// The first step of an episode: one frame per camera (any size, in
    /// [`ServerMetadata::cameras`] order), the current state repeated over the whole history
    /// window (as training pads the start of an episode), and the instruction.
    pub fn observation(
        &self,
        images: Vec<ImageU8>,
        state: Vec<f32>,
        prompt: impl Into<String>,
    ) -> PolicyInput {
        PolicyInput {
            images,
            history: vec![state.clone(); self.cfg.proprio.history],
            state,
            prompt: prompt.into(),
        }
    }

    /// The action chunk (`action_horizon x action_dim`, robot units) for one observation.
    pub fn act(&self, obs: &PolicyInput) -> anyhow::Result<Vec<Vec<f32>>> {
        let mut out = self.act_batch(std::slice::from_ref(obs))?;
        Ok(out.remove(0))
    }

    /// One batched forward: a chunk per observation, in order.
    pub fn act_batch(&self, batch: &[PolicyInput]) -> anyhow::Result<Vec<Vec<Vec<f32>>>> {
        let input = self.pre.process(batch)?;
        let mut rng = Rng::new(self.seed);
        let out = self.model.forward(
            &input,
            ForwardOptions {
                k: self.k,
                train: false,
                plan_noise: true,
            },
            &mut rng,
        )?;
        self.post.process(&out.actions)
    }
}

impl PolicyRunner for Policy {
    fn metadata(&self) -> ServerMetadata {
        Policy::metadata(self)
    }

    fn infer_batch(&self, batch: &[PolicyInput]) -> anyhow::Result<Vec<Vec<Vec<f32>>>> {
        self.act_batch(batch)
    }

    /// The prompt's token ids as the preprocessor builds them (template and BOS included).
    fn prompt_tokens(&self, prompt: &str) -> anyhow::Result<usize> {
        Ok(self.pre.tokenizer().encode(prompt)?.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prompt_tokens_counts_the_tokenizer_ids() {
        let cfg = PearlConfig::preset("small").unwrap();
        let p = Policy::random_init(cfg, 0, &Device::Cpu).unwrap();
        let short = "push the puck to the goal";
        let ids = p.preprocessor().tokenizer().encode(short).unwrap();
        assert_eq!(PolicyRunner::prompt_tokens(&p, short).unwrap(), ids.len());
        // Out-of-vocabulary words are a token each: a 4 KB prompt is far over the default cap.
        let long = ["zzz"; 1000].join(" ");
        assert!(PolicyRunner::prompt_tokens(&p, &long).unwrap() > 1000);
    }
}
