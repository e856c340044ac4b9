//! Stage `pearl train-reward`: the CPU-default reward scorer of CRG-PRL (`pearl_rl::learned`),
//! trained on a dataset's demonstrations with Robometer-style negatives (other tasks' frames
//! under this task's instruction, reversed and shuffled order). With a world model every
//! episode also gets an imagined twin: at each kept frame the frozen world model imagines the
//! next observation from the real 2-frame x 2-view window, and the decoded frame takes the real
//! frame's place (what the scorer sees in CRG-PRL). Episodes are split into train / held-out;
//! the held-out progress MSE and success BCE are logged for real and imagined sequences, beside
//! the MSE of the best constant progress predictor on the same sequences.
//!
//! It runs on the shared loop ([`super::runner::run_batches`]): checkpoints, exact resume and
//! `metrics.jsonl` as every stage. A step's sequences are drawn with
//! `Rng::derive(seed, "step/<n>")`, so a resumed run sees the same batches. The finished
//! scorer is written into the run directory ([`SCORER_FILE`], [`SCORER_CONFIG_FILE`]), where
//! `LearnedScorer::load` (`pearl rl --scorer learned:RUN_DIR`) reads it.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use pearl_data::LeRobotDataset;
use pearl_nn::optim::{AdamWConfig, LrSchedule};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use pearl_rl::learned::recipe::{sample_batch, Episode, RecipeConfig};
use pearl_rl::learned::{
    constant_progress_mse, LabelledSequence, LearnedScorer, LearnedScorerConfig, ScorerBatch,
    SCORER_CONFIG_FILE, SCORER_FILE,
};
use pearl_rl::reward::FrameRgb;
use pearl_world_model::LatentWorldModel;

use super::runner::{Optimisation, Stage, StepLoss};
use super::{RunSettings, StageArgs};

/// Sequences drawn once (fixed seed) from the held-out episodes of each source.
pub const VAL_SEQUENCES: usize = 64;

/// What `pearl train-reward` sets beside the run.
#[derive(Clone, Debug)]
pub struct RewardOptions {
    /// LeRobot v3 dataset directory.
    pub dataset: PathBuf,
    pub batch_size: usize,
    /// Constant AdamW learning rate.
    pub lr: f64,
    /// Camera feature the scorer reads.
    pub camera: String,
    /// Keep every n-th frame of each episode.
    pub frame_stride: usize,
    /// A `pearl train-wm` run: also train on frames this world model imagines.
    pub world_model: Option<PathBuf>,
    /// Fraction of episodes held out for validation.
    pub val_fraction: f64,
    pub scorer: LearnedScorerConfig,
}

impl RewardOptions {
    /// `pearl train-reward`'s defaults on `dataset`.
    pub fn new(dataset: PathBuf) -> Self {
        Self {
            dataset,
            batch_size: 16,
            lr: 1e-3,
            camera: "observation.images.image".into(),
            frame_stride: 2,
            world_model: None,
            val_fraction: 0.1,
            scorer: LearnedScorerConfig::small(),
        }
    }
}

/// The scorer being trained, its training episodes and held-out sequences.
pub struct RewardStage {
    store: ParamStore,
    scorer: LearnedScorer,
    /// Training episodes: real ones, then their imagined twins.
    episodes: Vec<Episode>,
    recipe: RecipeConfig,
    /// `(source, held-out sequences, their constant-predictor progress MSE)`, the sources
    /// `real` and (with a world model) `wm`.
    val_sets: Vec<(String, Vec<LabelledSequence>, f64)>,
}

/// Every episode of `ds` as frames of `camera`, every `stride`-th kept.
pub fn episodes(ds: &LeRobotDataset, camera: &str, stride: usize) -> anyhow::Result<Vec<Episode>> {
    let mut out = vec![];
    for ep in ds.episodes() {
        let mut frames = vec![];
        for row in (ep.from..ep.to).step_by(stride.max(1)) {
            let img = ds.image(camera, row)?;
            frames.push(FrameRgb {
                width: img.width() as usize,
                height: img.height() as usize,
                data: img.into_raw(),
            });
        }
        if frames.is_empty() {
            continue;
        }
        out.push(Episode {
            task: ds.task(ep.from).to_string(),
            frames,
        });
    }
    Ok(out)
}

/// The imagined twin of every episode of `dataset` (see the module docs), in episode order;
/// the data set-up writes its statistics under `artifacts`.
pub fn imagined_episodes(
    wm_run: &Path,
    dataset: &Path,
    frame_stride: usize,
    seed: u64,
    artifacts: &Path,
    dev: &Device,
) -> anyhow::Result<Vec<Episode>> {
    let (cfg, uwm) = super::world_model::load_world_model(wm_run, dev)?;
    let sa = StageArgs::new(
        &cfg.preset,
        dataset.to_path_buf(),
        1,
        artifacts.to_path_buf(),
    );
    let data = super::data::setup(&sa, artifacts)?;
    let builder = data.builder(pearl_data::ImageMode::Eval)?;
    let n_eps = data.ds.episodes().len();
    let mut bar = crate::progress::TrainProgress::new(n_eps as u64, 0);
    let mut out = Vec::with_capacity(n_eps);
    for (e, ep) in data.ds.episodes().iter().enumerate() {
        let rows: Vec<usize> = (ep.from..ep.to).step_by(frame_stride.max(1)).collect();
        let mut frames = Vec::with_capacity(rows.len());
        for (c, chunk) in rows.chunks(32).enumerate() {
            let b = pearl_data::loader::build_batch(&builder, 0, chunk, seed)?.to_tensors(dev)?;
            let cond = uwm.encode_condition(&b.teacher, false)?;
            let mut rng = Rng::derive(seed, &format!("wm_frames/{e}/{c}"));
            let noise = uwm.rollout_noise(chunk.len(), &mut rng)?;
            let imagined = uwm.decode_frames(&uwm.imagine(&cond, &noise, false)?)?;
            frames.extend(crate::imagery::frames_rgb(&imagined, 0, 0)?);
        }
        out.push(Episode {
            task: data.ds.task(ep.from).to_string(),
            frames,
        });
        bar.update(e as u64 + 1, 0.0, 1);
    }
    bar.finish();
    Ok(out)
}

impl RewardStage {
    /// A fresh scorer (seeded by `seed`) on the episodes `real` and their imagined twins
    /// `imagined` (empty without a world model, else one per real episode, same order):
    /// episodes are split into train / held-out by `split_episodes(real.len(), val_fraction,
    /// seed)`, the held-out sequences drawn once.
    pub fn new(
        real: &[Episode],
        imagined: &[Episode],
        o: &RewardOptions,
        seed: u64,
        dev: &Device,
    ) -> anyhow::Result<Self> {
        if !imagined.is_empty() && imagined.len() != real.len() {
            anyhow::bail!(
                "{} imagined episodes for {} real ones",
                imagined.len(),
                real.len()
            );
        }
        let (train_ids, val_ids) =
            pearl_data::loader::split_episodes(real.len(), o.val_fraction, seed);
        let pick = |pool: &[Episode], ids: &[usize]| -> Vec<Episode> {
            ids.iter().filter_map(|&i| pool.get(i).cloned()).collect()
        };
        let mut episodes = pick(real, &train_ids);
        episodes.extend(pick(imagined, &train_ids));
        if episodes.is_empty() {
            anyhow::bail!("no training episodes for the reward scorer");
        }
        let recipe = RecipeConfig::default();
        let mut val_sets = vec![];
        for (name, pool) in [("real", real), ("wm", imagined)] {
            let v = pick(pool, &val_ids);
            if !v.is_empty() {
                let seqs = sample_batch(&v, VAL_SEQUENCES, &recipe, &mut Rng::derive(seed, "val"))?;
                let c = constant_progress_mse(&seqs);
                val_sets.push((name.to_string(), seqs, c));
            }
        }
        let store = ParamStore::all_trainable(seed);
        let scorer = LearnedScorer::new(o.scorer.clone(), store.vb(DType::F32, dev).pp("scorer"))?;
        Ok(Self {
            store,
            scorer,
            episodes,
            recipe,
            val_sets,
        })
    }

    pub fn scorer(&self) -> &LearnedScorer {
        &self.scorer
    }

    /// The labelled batch of optimizer step `step`: `batch_size` sequences drawn with
    /// `Rng::derive(seed, "step/<step>")`.
    pub fn train_batch(
        &self,
        step: u64,
        batch_size: usize,
        seed: u64,
    ) -> anyhow::Result<ScorerBatch> {
        let mut rng = Rng::derive(seed, &format!("step/{step}"));
        let seqs = sample_batch(&self.episodes, batch_size, &self.recipe, &mut rng)?;
        self.scorer.batch(&seqs)
    }

    /// The held-out batches, one per source (`real`, then `wm`).
    pub fn val_batches(&self) -> anyhow::Result<Vec<ScorerBatch>> {
        self.val_sets
            .iter()
            .map(|(_, seqs, _)| self.scorer.batch(seqs))
            .collect()
    }

    /// Constant AdamW rate `o.lr` (weight decay 0.01), no warm-up and no gradient clipping.
    pub fn optimisation(o: &RewardOptions, steps: u64) -> Optimisation {
        Optimisation {
            adamw: AdamWConfig {
                lr: o.lr,
                ..AdamWConfig::default()
            },
            schedule: LrSchedule::new(o.lr, 0, steps).with_min_lr(o.lr),
            grad_clip: f64::INFINITY,
            batch_size: o.batch_size,
            groups: vec![],
        }
    }

    /// Write the scorer's weights and config into `dir`.
    pub fn save_scorer(&self, dir: &Path) -> anyhow::Result<()> {
        std::fs::create_dir_all(dir)?;
        pearl_nn::io::save_tensors_atomic(&dir.join(SCORER_FILE), &self.store.trainable_tensors())?;
        pearl_nn::io::write_json_atomic(&dir.join(SCORER_CONFIG_FILE), self.scorer.config())
    }
}

impl Stage<ScorerBatch> for RewardStage {
    fn name(&self) -> &'static str {
        "train-reward"
    }
    fn store(&self) -> &ParamStore {
        &self.store
    }
    fn weights_file(&self) -> &'static str {
        SCORER_FILE
    }
    fn loss(&self, b: &ScorerBatch, _step: u64, _rng: &mut Rng) -> anyhow::Result<StepLoss> {
        let l = self.scorer.batch_loss(b)?;
        Ok(StepLoss::new(
            l.total,
            vec![
                ("progress_mse".into(), l.progress_mse as f64),
                ("success_bce".into(), l.success_bce as f64),
            ],
        ))
    }
    fn val_loss(&self, b: &ScorerBatch, _rng: &mut Rng) -> anyhow::Result<f64> {
        Ok(self.scorer.batch_loss(b)?.total.to_scalar::<f32>()? as f64)
    }
    /// `val/{source}_progress_mse`, `val/{source}_progress_const_mse` and
    /// `val/{source}_success_bce` of each held-out source.
    fn val_diagnostics(
        &self,
        batches: &[ScorerBatch],
        _rng: &mut Rng,
    ) -> anyhow::Result<Vec<(String, f64)>> {
        let mut out = vec![];
        for ((name, _, const_mse), b) in self.val_sets.iter().zip(batches) {
            let l = self.scorer.batch_loss(b)?;
            out.push((format!("val/{name}_progress_mse"), l.progress_mse as f64));
            out.push((format!("val/{name}_progress_const_mse"), *const_mse));
            out.push((format!("val/{name}_success_bce"), l.success_bce as f64));
        }
        Ok(out)
    }
    fn save(&self, dir: &Path, _step: u64) -> anyhow::Result<()> {
        self.save_scorer(dir)
    }
}

/// `pearl train-reward`: train (or, with `run.resume`, continue) the learned scorer and write
/// it into `run.out`; returns the path of its weights.
pub fn train(run: &RunSettings, o: &RewardOptions) -> anyhow::Result<PathBuf> {
    let args = StageArgs::from_run("small", std::slice::from_ref(&o.dataset), run)?;
    let dev = &args.device;
    let ds = LeRobotDataset::open(&o.dataset)?;
    let real = episodes(&ds, &o.camera, o.frame_stride)?;
    std::fs::create_dir_all(&args.out)?;
    let imagined = match &o.world_model {
        Some(wm) => imagined_episodes(
            wm,
            &o.dataset,
            o.frame_stride,
            args.seed,
            &args.out.join("wm_frames"),
            dev,
        )?,
        None => vec![],
    };
    let stage = RewardStage::new(&real, &imagined, o, args.seed, dev)?;
    let val = stage.val_batches()?;
    let (st, bs, seed, steps) = (&stage, o.batch_size, args.seed, args.steps);
    super::runner::run_batches(
        st,
        &args,
        RewardStage::optimisation(o, steps),
        &val,
        |start| Ok((start..steps).map(move |step| st.train_batch(step, bs, seed))),
    )?;
    stage.save_scorer(&args.out)?;
    Ok(args.out.join(SCORER_FILE))
}
