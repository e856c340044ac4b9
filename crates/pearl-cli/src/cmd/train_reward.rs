//! `pearl train-reward`: the CPU-default reward scorer of CRG-PRL (`pearl_rl::learned`), trained
//! on a dataset's demonstrations with Robometer-style negatives (other tasks' frames under this
//! task's instruction, reversed and shuffled order). Real frames only so far: adding frames
//! decoded by the world model is still to do (docs/results.md).

use std::path::PathBuf;

use candle_core::{DType, Device};
use clap::Args;
use pearl_data::LeRobotDataset;
use pearl_nn::optim::{AdamW, AdamWConfig};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use pearl_rl::learned::recipe::{sample_batch, Episode, RecipeConfig};
use pearl_rl::learned::{LearnedScorer, LearnedScorerConfig};
use pearl_rl::reward::FrameRgb;
use pearl_train::metrics::MetricsWriter;
use pearl_train::progress::TrainProgress;

use pearl_rl::learned::{SCORER_CONFIG_FILE, SCORER_FILE};

#[derive(Args)]
pub struct TrainRewardArgs {
    /// LeRobot v3 dataset directory.
    #[arg(long)]
    pub dataset: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 300)]
    pub steps: u64,
    #[arg(long, default_value_t = 16)]
    pub batch_size: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Camera feature the scorer reads.
    #[arg(long, default_value = "observation.images.image")]
    pub camera: String,
    /// Keep every n-th frame of each episode.
    #[arg(long, default_value_t = 2)]
    pub frame_stride: usize,
}

fn episodes(ds: &LeRobotDataset, camera: &str, stride: usize) -> anyhow::Result<Vec<Episode>> {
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

pub fn run(a: TrainRewardArgs) -> anyhow::Result<()> {
    let ds = LeRobotDataset::open(&a.dataset)?;
    let eps = episodes(&ds, &a.camera, a.frame_stride)?;
    std::fs::create_dir_all(&a.out)?;
    let cfg = LearnedScorerConfig::small();
    let store = ParamStore::all_trainable(a.seed);
    let scorer = LearnedScorer::new(cfg.clone(), store.vb(DType::F32, &Device::Cpu).pp("scorer"))?;
    let mut opt = AdamW::new(
        store.vars(),
        AdamWConfig {
            lr: a.lr,
            ..AdamWConfig::default()
        },
    )?;
    let recipe = RecipeConfig::default();
    let mut metrics = MetricsWriter::create(&a.out)?;
    let mut bar = TrainProgress::new(a.steps, 0);
    for step in 0..a.steps {
        let mut rng = Rng::derive(a.seed, &format!("step/{step}"));
        let seqs = sample_batch(&eps, a.batch_size, &recipe, &mut rng)?;
        let l = scorer.train_step(&mut opt, &scorer.batch(&seqs)?)?;
        let total = l.total.to_scalar::<f32>()? as f64;
        bar.update(step + 1, total, a.batch_size);
        if (step + 1) % 10 == 0 || step + 1 == a.steps {
            metrics.log(
                step + 1,
                &[
                    ("loss", total),
                    ("progress_mse", l.progress_mse as f64),
                    ("success_bce", l.success_bce as f64),
                ],
            )?;
        }
    }
    bar.finish();
    pearl_nn::io::save_tensors_atomic(&a.out.join(SCORER_FILE), &store.trainable_tensors())?;
    pearl_nn::io::write_json_atomic(&a.out.join(SCORER_CONFIG_FILE), &cfg)?;
    for p in pearl_train::plot::plot_run(&a.out)? {
        eprintln!("plot: {}", p.display());
    }
    eprintln!("scorer: {}", a.out.join(SCORER_FILE).display());
    Ok(())
}
