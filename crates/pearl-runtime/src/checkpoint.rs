//! A checkpoint directory's artifacts: config, tokenizer, normalisation statistics, prompt ids.

use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::{DType, Device};
use pearl_data::stats::normalizers_from_oft_file;
use pearl_data::{BoundsQ99, PromptTokenizer};
use pearl_model::checkpoint::{self, STATS_FILE, TOKENIZER_FILE};
use pearl_model::{PearlConfig, PearlPolicy};

/// The token ids the prompts are built with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PromptIds {
    /// Dropped from the front of each tokenised prompt (the backbone inserts its own BOS).
    pub bos: u32,
    /// Right-padding of a batch's prompts.
    pub pad: u32,
}

impl PromptIds {
    /// The ids of `tokenizer` for a model of `cfg`: BOS by
    /// [`PromptTokenizer::bos_id_or`] (the one rule training used when it wrote `cfg`), pad the
    /// tokenizer's.
    pub fn of(tokenizer: &PromptTokenizer, cfg: &PearlConfig) -> Self {
        Self {
            bos: tokenizer.bos_id_or(cfg.backbone.llm.bos_token_id),
            pad: tokenizer.pad_id(),
        }
    }
}

/// Everything in a checkpoint directory except the weights.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    /// The checkpoint directory itself (`<run>/checkpoint` when a run directory was given).
    pub dir: PathBuf,
    pub config: PearlConfig,
    pub tokenizer: PromptTokenizer,
    pub proprio_norm: BoundsQ99,
    pub action_norm: BoundsQ99,
    pub prompt_ids: PromptIds,
}

impl Checkpoint {
    /// Reads `config.json`, `tokenizer.json` and `dataset_statistics.json` of a checkpoint
    /// directory or of a run directory holding `checkpoint/`, and checks they fit together.
    pub fn open(path: impl AsRef<Path>) -> anyhow::Result<Self> {
        let path = path.as_ref();
        anyhow::ensure!(
            path.is_dir(),
            "checkpoint {} is not a directory",
            path.display()
        );
        let dir = checkpoint::resolve_dir(path);
        let config = checkpoint::read_config(&dir).with_context(|| {
            format!(
                "{} is not a Pearl checkpoint (give a run directory or its checkpoint/)",
                path.display()
            )
        })?;
        config
            .validate()
            .with_context(|| format!("{}: invalid config", dir.display()))?;
        let tok_path = dir.join(TOKENIZER_FILE);
        let tokenizer = PromptTokenizer::for_preset(&tok_path, &config.preset)
            .with_context(|| format!("no usable {TOKENIZER_FILE} in {}", dir.display()))?;
        let (proprio_norm, action_norm) = normalizers_from_oft_file(&dir.join(STATS_FILE))?;
        let (sd, ad) = (config.proprio.state_dim, config.action_head.action_dim);
        anyhow::ensure!(
            proprio_norm.dim() == sd && action_norm.dim() == ad,
            "{}: statistics are for {}-D state / {}-D actions, the model has {sd} / {ad}",
            dir.join(STATS_FILE).display(),
            proprio_norm.dim(),
            action_norm.dim()
        );
        let prompt_ids = PromptIds::of(&tokenizer, &config);
        anyhow::ensure!(
            prompt_ids.bos == config.backbone.llm.bos_token_id,
            "{}: the tokenizer's BOS id {} differs from the config's bos_token_id {}",
            dir.display(),
            prompt_ids.bos,
            config.backbone.llm.bos_token_id
        );
        Ok(Self {
            dir,
            config,
            tokenizer,
            proprio_norm,
            action_norm,
            prompt_ids,
        })
    }

    /// `pearl info --checkpoint`'s description: [`pearl_model::info::info_json`] of the config
    /// with a `checkpoint` object (`dir`, `step`, `format`, `frozen` sources, `vocab_size`).
    pub fn info_json(&self) -> anyhow::Result<serde_json::Value> {
        let m = checkpoint::read_manifest(&self.dir)?;
        let mut info = pearl_model::info::info_json(&self.config)?;
        info["checkpoint"] = serde_json::json!({
            "dir": self.dir,
            "step": m.step,
            "format": m.format,
            "frozen": m.frozen,
            "vocab_size": self.tokenizer.vocab_size(),
        });
        Ok(info)
    }

    /// The policy weights (every tensor frozen), in f32 on `dev`.
    pub fn load_model(&self, dev: &Device) -> anyhow::Result<PearlPolicy> {
        let loaded = checkpoint::load(&self.dir, Some(&self.config), |_| false, DType::F32, dev)
            .with_context(|| format!("loading the weights of {}", self.dir.display()))?;
        Ok(loaded.policy)
    }
}
