//! Stage `pearl train-wm`: UWM-style action-free training (paper Sec. 4.1: post-training with
//! t_a -> T on action-free video; UWM fixes the action timestep at T-1 for video-only data):
//! epsilon-prediction MSE on the next-observation latents, conditioned on the 2-frame x 2-view
//! observation encoder, with independent per-sample timesteps. For `small` from scratch over a
//! frozen small VAE; for the paper preset, post-training of converted UWM weights.

use std::path::{Path, PathBuf};

use candle_core::{DType, Tensor};
use pearl_data::BatchTensors;
use pearl_model::PearlConfig;
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use pearl_world_model::{LatentWorldModel, SmallVae, Uwm};

use super::runner::{checkpoint_dir, save_weights_and_config, Optimisation, Stage, StepLoss};
use super::vae::{VAE_FILE, VAE_PREFIX};

pub const WORLD_MODEL_FILE: &str = "world_model.safetensors";

pub struct WorldModelStage {
    store: ParamStore,
    uwm: Uwm<SmallVae>,
    cfg: PearlConfig,
}

/// `RUN_DIR/checkpoint/<file>` of an earlier stage's run.
pub fn stage_file(run_dir: &Path, file: &str) -> anyhow::Result<PathBuf> {
    let p = checkpoint_dir(run_dir).join(file);
    if !p.exists() {
        anyhow::bail!(
            "{} not found: is {} a finished run of the right stage?",
            p.display(),
            run_dir.display()
        );
    }
    Ok(p)
}

/// The frozen small-preset world model of a finished `train-wm` run, with its config.
pub fn load_world_model(
    run_dir: &Path,
    dev: &candle_core::Device,
) -> anyhow::Result<(PearlConfig, Uwm<SmallVae>)> {
    let cfg = pearl_model::checkpoint::read_config(&checkpoint_dir(run_dir))?;
    let store = ParamStore::all_frozen(0);
    store.load_safetensors(&stage_file(run_dir, WORLD_MODEL_FILE)?, "", dev)?;
    let uwm = Uwm::small(
        &cfg.world_model,
        store.vb(DType::F32, dev).pp("world_model"),
    )?;
    store.require_loaded(
        |n| n.starts_with("world_model."),
        &run_dir.display().to_string(),
    )?;
    Ok((cfg, uwm))
}

/// Where `pearl train-wm` starts.
#[derive(Clone, Copy, Debug)]
pub enum WmStart<'a> {
    /// A `train-vae` run: its VAE frozen, the condition encoder and DiT from the seed.
    Vae(&'a Path),
    /// A finished `train-wm` run, post-trained (paper Sec. 4.1: UWM is post-trained on
    /// action-free video): every weight and the whole world-model config loaded from it, the
    /// VAE still frozen, a fresh optimiser and LR schedule from step 0.
    WorldModel(&'a Path),
}

impl WorldModelStage {
    /// `start`: the VAE run to build on, or the world model to post-train.
    pub fn new(
        cfg: &PearlConfig,
        start: WmStart<'_>,
        seed: u64,
        dev: &candle_core::Device,
    ) -> anyhow::Result<Self> {
        let store = ParamStore::new(seed, |n| {
            n.starts_with("world_model.") && !n.starts_with(VAE_PREFIX)
        });
        let mut cfg = cfg.clone();
        let (source, must_load) = match start {
            WmStart::Vae(run) => {
                store.load_safetensors(&stage_file(run, VAE_FILE)?, "", dev)?;
                // The codec (widths, calibrated latent scale) is the VAE run's, whatever the
                // preset says.
                cfg.world_model.codec = pearl_model::checkpoint::read_config(&checkpoint_dir(run))?
                    .world_model
                    .codec;
                (run, VAE_PREFIX)
            }
            WmStart::WorldModel(run) => {
                store.load_safetensors(&stage_file(run, WORLD_MODEL_FILE)?, "", dev)?;
                let w = pearl_model::checkpoint::read_config(&checkpoint_dir(run))?.world_model;
                if w.action_dim != cfg.world_model.action_dim {
                    anyhow::bail!(
                        "{}: its world model was trained for {}-dimensional actions, the dataset \
                         has {}",
                        run.display(),
                        w.action_dim,
                        cfg.world_model.action_dim
                    );
                }
                cfg.world_model = w;
                cfg.validate()?;
                (run, "world_model.")
            }
        };
        let uwm = Uwm::small(
            &cfg.world_model,
            store.vb(DType::F32, dev).pp("world_model"),
        )?;
        store.require_loaded(|n| n.starts_with(must_load), &source.display().to_string())?;
        Ok(Self { store, uwm, cfg })
    }

    pub fn world_model(&self) -> &Uwm<SmallVae> {
        &self.uwm
    }

    fn video_loss(&self, b: &BatchTensors, rng: &mut Rng, train: bool) -> anyhow::Result<Tensor> {
        let cond = self.uwm.encode_condition(&b.teacher, train)?;
        let target = self.uwm.encode_frames(&b.future)?.detach();
        let (t_obs, obs_noise, action_noise) = self.uwm.draw_video_noise(cond.dim(0)?, rng)?;
        Ok(self
            .uwm
            .loss_video_only(&cond, &target, &t_obs, &obs_noise, &action_noise, train)?)
    }
}

impl Stage for WorldModelStage {
    fn name(&self) -> &'static str {
        "train-wm"
    }
    fn store(&self) -> &ParamStore {
        &self.store
    }
    fn weights_file(&self) -> &'static str {
        WORLD_MODEL_FILE
    }
    fn loss(&self, b: &BatchTensors, _step: u64, rng: &mut Rng) -> anyhow::Result<StepLoss> {
        Ok(StepLoss::new(self.video_loss(b, rng, true)?, vec![]))
    }
    fn val_loss(&self, b: &BatchTensors, rng: &mut Rng) -> anyhow::Result<f64> {
        Ok(self.video_loss(b, rng, false)?.to_scalar::<f32>()? as f64)
    }
    fn save(&self, dir: &Path, _step: u64) -> anyhow::Result<()> {
        let mut all = self.store.trainable_tensors();
        all.extend(self.store.frozen());
        save_weights_and_config(dir, WORLD_MODEL_FILE, &all, &self.cfg)
    }
}

/// Write `RUN_DIR/imagination.png`: per held-out sample, the real future frames (2 views x 2
/// frames) next to the frames the world model imagines from the same observation window.
pub fn imagination_sheet(
    stage: &WorldModelStage,
    data: &super::data::DataSetup,
    args: &super::StageArgs,
) -> anyhow::Result<PathBuf> {
    let mut batches = data.val_batches(args, 4)?;
    if batches.is_empty() {
        let b = data.builder(pearl_data::ImageMode::Eval)?;
        let rows: Vec<usize> = data
            .train_rows
            .iter()
            .step_by((data.train_rows.len() / 4).max(1))
            .take(4)
            .copied()
            .collect();
        batches.push(pearl_data::loader::build_batch(&b, 0, &rows, args.seed)?);
    }
    let b = batches[0].to_tensors(&args.device)?;
    let uwm = stage.world_model();
    let cond = uwm.encode_condition(&b.teacher, false)?;
    let noise = uwm.rollout_noise(cond.dim(0)?, &mut Rng::new(args.seed))?;
    let imagined = uwm.decode_frames(&uwm.imagine(&cond, &noise, false)?)?;
    let path = args.out.join("imagination.png");
    crate::imagery::save_pair_sheet(&b.future, &imagined, &path)?;
    Ok(path)
}

/// `pearl train-wm`: the world model from `start` (over the frozen VAE of a `train-vae` run, or
/// post-training a finished world model), on `args`' datasets (the world-model section replaced
/// by the `UwmConfig` JSON at `world_model_config`, if any, when starting from a VAE); returns
/// the path of [`imagination_sheet`].
pub fn train(
    args: &super::StageArgs,
    start: WmStart<'_>,
    world_model_config: Option<&Path>,
) -> anyhow::Result<PathBuf> {
    if let (WmStart::WorldModel(run), Some(c)) = (start, world_model_config) {
        anyhow::bail!(
            "--world-model-config {} cannot reshape the world model post-trained from {}: its \
             config is the one it was trained with",
            c.display(),
            run.display()
        );
    }
    let data = super::data::setup_with_world_model(args, world_model_config)?;
    let stage = WorldModelStage::new(&data.cfg, start, args.seed, &args.device)?;
    super::runner::run(
        &stage,
        &data,
        args,
        Optimisation::supervised(args, &data.cfg),
    )?;
    imagination_sheet(&stage, &data, args)
}
