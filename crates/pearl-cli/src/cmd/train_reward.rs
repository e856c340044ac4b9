//! `pearl train-reward`: the CPU-default reward scorer of CRG-PRL (`pearl_rl::learned`), trained
//! on a dataset's demonstrations with Robometer-style negatives (other tasks' frames under this
//! task's instruction, reversed and shuffled order). With `--world-model RUN_DIR` every episode
//! also gets an imagined twin: at each kept frame the frozen world model imagines the next
//! observation from the real 2-frame x 2-view window, and the decoded frame takes the real
//! frame's place (what the scorer sees in CRG-PRL). Episodes are split into train / held-out;
//! the held-out progress MSE and success BCE are logged for real and imagined sequences.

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
use pearl_world_model::LatentWorldModel;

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
    /// A `pearl train-wm` run: also train on frames this world model imagines.
    #[arg(long)]
    pub world_model: Option<PathBuf>,
    /// Fraction of episodes held out for the validation check.
    #[arg(long, default_value_t = 0.1)]
    pub val_fraction: f64,
    #[arg(long, default_value_t = 100)]
    pub val_every: u64,
}

/// Sequences drawn once (fixed seed) from held-out episodes.
const VAL_SEQUENCES: usize = 64;

/// The imagined twin of every episode (see the module docs), in episode order.
fn imagined_episodes(
    a: &TrainRewardArgs,
    wm_run: &std::path::Path,
    dev: &Device,
) -> anyhow::Result<Vec<Episode>> {
    let (cfg, uwm) = pearl_train::stages::world_model::load_world_model(wm_run, dev)?;
    let sa = pearl_train::stages::StageArgs::new(&cfg.preset, a.dataset.clone(), 1, a.out.clone());
    let data = pearl_train::stages::data::setup(&sa, &a.out.join("wm_frames"))?;
    let builder = data.builder(pearl_data::ImageMode::Eval)?;
    let n_eps = data.ds.episodes().len();
    let mut bar = pearl_train::progress::TrainProgress::new(n_eps as u64, 0);
    let mut out = Vec::with_capacity(n_eps);
    for (e, ep) in data.ds.episodes().iter().enumerate() {
        let rows: Vec<usize> = (ep.from..ep.to).step_by(a.frame_stride.max(1)).collect();
        let mut frames = Vec::with_capacity(rows.len());
        for (c, chunk) in rows.chunks(32).enumerate() {
            let b = pearl_data::loader::build_batch(&builder, 0, chunk, a.seed)?.to_tensors(dev)?;
            let cond = uwm.encode_condition(&b.teacher, false)?;
            let mut rng = Rng::derive(a.seed, &format!("wm_frames/{e}/{c}"));
            let noise = uwm.rollout_noise(chunk.len(), &mut rng)?;
            let imagined = uwm.decode_frames(&uwm.imagine(&cond, &noise, false)?)?;
            frames.extend(pearl_train::imagery::frames_rgb(&imagined, 0, 0)?);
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

/// Held-out progress MSE and success BCE of `scorer` on `seqs`.
fn held_out(
    scorer: &LearnedScorer,
    seqs: &[pearl_rl::learned::LabelledSequence],
) -> anyhow::Result<(f64, f64)> {
    let l = scorer.batch_loss(&scorer.batch(seqs)?)?;
    Ok((l.progress_mse as f64, l.success_bce as f64))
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
    let real = episodes(&ds, &a.camera, a.frame_stride)?;
    std::fs::create_dir_all(&a.out)?;
    let imagined = match &a.world_model {
        Some(run) => {
            eprintln!("imagining a twin of each episode with {}", run.display());
            imagined_episodes(&a, run, &Device::Cpu)?
        }
        None => vec![],
    };
    let (train_ids, val_ids) =
        pearl_data::loader::split_episodes(real.len(), a.val_fraction, a.seed);
    let pick = |pool: &[Episode], ids: &[usize]| -> Vec<Episode> {
        ids.iter().filter_map(|&i| pool.get(i).cloned()).collect()
    };
    let mut eps = pick(&real, &train_ids);
    eps.extend(pick(&imagined, &train_ids));
    let recipe = RecipeConfig::default();
    let mut val_sets = vec![];
    for (name, pool) in [("real", &real), ("wm", &imagined)] {
        let v = pick(pool, &val_ids);
        if !v.is_empty() {
            let seqs = sample_batch(&v, VAL_SEQUENCES, &recipe, &mut Rng::derive(a.seed, "val"))?;
            val_sets.push((name, seqs));
        }
    }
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
    let mut metrics = MetricsWriter::create(&a.out)?;
    let mut bar = TrainProgress::new(a.steps, 0);
    for step in 0..a.steps {
        let mut rng = Rng::derive(a.seed, &format!("step/{step}"));
        let seqs = sample_batch(&eps, a.batch_size, &recipe, &mut rng)?;
        let l = scorer.train_step(&mut opt, &scorer.batch(&seqs)?)?;
        let total = l.total.to_scalar::<f32>()? as f64;
        bar.update(step + 1, total, a.batch_size);
        let done = step + 1;
        if done % 10 == 0 || done == a.steps {
            let mut row = vec![
                ("loss".to_string(), total),
                ("progress_mse".into(), l.progress_mse as f64),
                ("success_bce".into(), l.success_bce as f64),
            ];
            if done % a.val_every.max(1) == 0 || done == a.steps {
                for (name, seqs) in &val_sets {
                    let (p, s) = held_out(&scorer, seqs)?;
                    row.push((format!("val/{name}_progress_mse"), p));
                    row.push((
                        format!("val/{name}_progress_const_mse"),
                        pearl_rl::learned::constant_progress_mse(seqs),
                    ));
                    row.push((format!("val/{name}_success_bce"), s));
                }
            }
            let refs: Vec<(&str, f64)> = row.iter().map(|(k, v)| (k.as_str(), *v)).collect();
            metrics.log(done, &refs)?;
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
