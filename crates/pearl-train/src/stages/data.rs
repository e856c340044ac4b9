//! Data set-up shared by the stages: dataset, normalisers, tokenizer, episode split, loaders.

use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use pearl_data::augment::AugmentConfig;
use pearl_data::loader::{rows_of_episodes, split_episodes, Loader, LoaderConfig};
use pearl_data::sample::{ImageMode, SampleBuilder, SampleSpec};
use pearl_data::stats::BoundsQ99;
use pearl_data::tokenize::{build_word_level, openvla_prompt, PromptTokenizer};
use pearl_data::LeRobotDataset;
use pearl_model::checkpoint::{STATS_FILE, TOKENIZER_FILE};
use pearl_model::PearlConfig;

use super::StageArgs;

pub struct DataSetup {
    /// The first dataset: it defines the normalisers, statistics and (openvla-7b) tokenizer.
    pub ds: Arc<LeRobotDataset>,
    /// `StageArgs::extra_datasets`, opened; their rows follow `ds`'s in `train_rows` / `val_rows`.
    pub extra: Vec<Arc<LeRobotDataset>>,
    pub spec: SampleSpec,
    pub proprio_norm: BoundsQ99,
    pub action_norm: BoundsQ99,
    pub tokenizer: Arc<PromptTokenizer>,
    pub train_rows: Vec<usize>,
    pub val_rows: Vec<usize>,
    /// The preset with action/state dims, vocabulary and BOS id taken from the data.
    pub cfg: PearlConfig,
    /// The tokenizer's BOS id (dropped from prompts: the backbone inserts BOS itself).
    pub bos_id: u32,
    pub pad_id: u32,
}

/// Open the dataset, size the config to it, build (small preset) or load the tokenizer, and
/// write `dataset_statistics.json` + `tokenizer.json` into `artifacts_dir`.
pub fn setup(args: &StageArgs, artifacts_dir: &Path) -> anyhow::Result<DataSetup> {
    let open = |p: &Path| -> anyhow::Result<Arc<LeRobotDataset>> {
        Ok(Arc::new(LeRobotDataset::open(p).with_context(|| {
            format!("opening dataset {}", p.display())
        })?))
    };
    let ds = open(&args.dataset)?;
    let extra = args
        .extra_datasets
        .iter()
        .map(|p| open(p))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let base = PearlConfig::preset(&args.preset)?;
    let spec = SampleSpec {
        image_size: base.image_size,
        cameras: base.cameras.clone(),
        history: base.proprio.history,
        horizon: base.action_head.horizon,
        teacher_frames: base.world_model.num_frames,
        future_frames: base.world_model.num_frames,
        ..SampleSpec::default()
    };
    let (proprio_norm, action_norm) = pearl_data::normalizers(&ds, &spec, None)?;
    std::fs::create_dir_all(artifacts_dir)?;
    let stats =
        pearl_data::oft_statistics_json(&ds, "pearl", &spec.action_key, &spec.state_key, None)?;
    std::fs::write(
        artifacts_dir.join(STATS_FILE),
        serde_json::to_string_pretty(&stats)?,
    )?;
    let tok_path = artifacts_dir.join(TOKENIZER_FILE);
    let tokenizer = if base.preset == "small" {
        let tasks: Vec<String> = std::iter::once(&ds)
            .chain(&extra)
            .flat_map(|d| d.tasks().iter().cloned())
            .collect();
        build_word_level(&tasks, &openvla_prompt("{instruction}"), &tok_path)?;
        PromptTokenizer::for_preset(&tok_path, &base.preset)?
    } else {
        let src = args.dataset.join(TOKENIZER_FILE);
        let t = PromptTokenizer::for_preset(&src, &base.preset).with_context(|| {
            format!(
                "the openvla-7b preset needs LLaMA-2's tokenizer.json at {}",
                src.display()
            )
        })?;
        std::fs::copy(&src, &tok_path)?;
        t
    };
    let mut cfg = base.with_dims(action_norm.dim(), proprio_norm.dim());
    if let Some(a) = args.augment {
        cfg.training.augment = a;
    }
    if cfg.preset == "small" {
        cfg = cfg.with_vocab(tokenizer.vocab_size());
    }
    // Written into the config (so into every checkpoint); the runtime and the RL stage derive
    // it back from the checkpoint's tokenizer with the same function.
    let bos_id = tokenizer.bos_id_or(cfg.backbone.llm.bos_token_id);
    cfg.backbone.llm.bos_token_id = bos_id;
    let pad_id = tokenizer.pad_id();
    let (mut train_rows, mut val_rows, mut offset) = (vec![], vec![], 0);
    let mut split = SplitRecord {
        train_part: args.train_part.map(|p| p.to_string()),
        train_episodes: 0,
        val_episodes: 0,
    };
    for d in std::iter::once(&ds).chain(&extra) {
        let (mut train_eps, val_eps) =
            split_episodes(d.num_episodes(), args.val_fraction, args.seed);
        if let Some(part) = args.train_part {
            train_eps = part.select(&train_eps);
        }
        split.train_episodes += train_eps.len();
        split.val_episodes += val_eps.len();
        train_rows.extend(
            rows_of_episodes(d, &train_eps)
                .into_iter()
                .map(|r| r + offset),
        );
        val_rows.extend(
            rows_of_episodes(d, &val_eps)
                .into_iter()
                .map(|r| r + offset),
        );
        offset += d.num_frames();
    }
    if let Some(part) = args.train_part {
        if train_rows.is_empty() {
            anyhow::bail!(
                "--train-part {part} leaves no training episode ({} in all)",
                split.train_episodes
            );
        }
    }
    split.check_and_write(args, artifacts_dir)?;
    Ok(DataSetup {
        ds,
        extra,
        spec,
        proprio_norm,
        action_norm,
        tokenizer: Arc::new(tokenizer),
        train_rows,
        val_rows,
        cfg,
        bos_id,
        pad_id,
    })
}

/// Which episodes a run trains and validates on (`data_split.json` in the run directory). A
/// resumed run must see the same part of the data: its batches are a function of the step and
/// of the training rows.
#[derive(serde::Serialize, serde::Deserialize, PartialEq, Debug)]
struct SplitRecord {
    /// `--train-part`, as `I/N`; `None`: every training episode.
    train_part: Option<String>,
    train_episodes: usize,
    val_episodes: usize,
}

const SPLIT_FILE: &str = "data_split.json";

impl SplitRecord {
    /// Refuse a `--resume` whose run recorded another split (runs written before this record
    /// existed are not checked), then write this one.
    fn check_and_write(&self, args: &StageArgs, artifacts_dir: &Path) -> anyhow::Result<()> {
        if let Some(run) = &args.resume {
            let p = run.join(SPLIT_FILE);
            if let Ok(text) = std::fs::read_to_string(&p) {
                let was: SplitRecord = serde_json::from_str(&text)
                    .with_context(|| format!("cannot parse {}", p.display()))?;
                if was != *self {
                    let part = |r: &SplitRecord| r.train_part.clone().unwrap_or("all".into());
                    anyhow::bail!(
                        "cannot resume {}: it trained on {} training episodes (--train-part {}), this run would train on {} (--train-part {}); pass the run's --train-part and --seed",
                        run.display(),
                        was.train_episodes,
                        part(&was),
                        self.train_episodes,
                        part(self)
                    );
                }
            }
        }
        std::fs::write(
            artifacts_dir.join(SPLIT_FILE),
            serde_json::to_string_pretty(self)?,
        )?;
        Ok(())
    }
}

/// [`setup`] into the run directory, then the `--world-model-config` override if given (the
/// world-model stages' data).
pub fn setup_with_world_model(
    args: &StageArgs,
    world_model_config: Option<&Path>,
) -> anyhow::Result<DataSetup> {
    let mut data = setup(args, &args.out)?;
    if let Some(p) = world_model_config {
        data.override_world_model(p)?;
    }
    Ok(data)
}

impl DataSetup {
    /// Replace the world-model section of the config with the whole `UwmConfig` in the JSON
    /// file `path` (`--world-model-config`), keeping the data's action width.
    pub fn override_world_model(&mut self, path: &Path) -> anyhow::Result<()> {
        let s = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let mut w = pearl_world_model::UwmConfig::from_json(&s)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        w.action_dim = self.cfg.world_model.action_dim;
        self.cfg.world_model = w;
        self.cfg.validate()?;
        Ok(())
    }

    pub fn builder(&self, mode: ImageMode) -> anyhow::Result<SampleBuilder> {
        SampleBuilder::new(
            self.ds.clone(),
            self.spec.clone(),
            self.proprio_norm.clone(),
            self.action_norm.clone(),
            Some(self.tokenizer.clone()),
            mode,
        )?
        .with_extra_datasets(&self.extra)
    }

    /// The training loader positioned at `start_step` (batches are a function of the step, so a
    /// resumed run sees the same data).
    pub fn train_loader(
        &self,
        args: &StageArgs,
        batch: usize,
        start_step: u64,
    ) -> anyhow::Result<Loader> {
        let cfg = LoaderConfig {
            batch_size: batch,
            workers: args.workers,
            prefetch: 4,
            seed: args.seed,
            steps: Some(args.steps.saturating_sub(start_step)),
            start_step,
        };
        Loader::new(
            self.builder(if self.cfg.training.augment {
                ImageMode::Train(AugmentConfig::default())
            } else {
                ImageMode::Eval
            })?,
            self.train_rows.clone(),
            cfg,
        )
    }

    /// A fixed set of validation batches (evaluation preprocessing).
    pub fn val_batches(
        &self,
        args: &StageArgs,
        batch: usize,
    ) -> anyhow::Result<Vec<pearl_data::loader::Batch>> {
        if self.val_rows.is_empty() || args.val_batches == 0 {
            return Ok(vec![]);
        }
        let b = self.builder(ImageMode::Eval)?;
        let mut out = vec![];
        for i in 0..args.val_batches {
            let rows: Vec<usize> = (0..batch)
                .map(|j| self.val_rows[(i * batch + j * 7919) % self.val_rows.len()])
                .collect();
            out.push(pearl_data::loader::build_batch(
                &b,
                i as u64,
                &rows,
                args.seed ^ 0x5eed,
            )?);
        }
        Ok(out)
    }
}
