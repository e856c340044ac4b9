//! The optimisation loop shared by every stage: AdamW with warm-up + cosine schedule and
//! global-norm clipping, JSON-lines metrics, validation, atomic checkpoints and exact resume.
//!
//! Resume is exact because nothing depends on hidden state: a step's batch is a function of
//! (seed, step) (the loader seeks), a step's noise comes from `Rng::derive(seed, "step/n")`, and
//! the checkpoint holds the weights, AdamW's moments and the step.
//!
//! A checkpoint is written into `.checkpoint.tmp` (every file and directory `fsync`ed, the
//! SHA-256 of the weights and optimizer files recorded in `trainer_state.json`, written last),
//! the previous one moved to `.checkpoint.old`, then the new one renamed into `checkpoint/`.
//! Resume verifies those hashes and that every tensor is finite; when `checkpoint/` is missing
//! or incomplete (no `trainer_state.json`), it takes a complete, verified `.checkpoint.tmp`,
//! else `.checkpoint.old`, with a warning.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::Tensor;
use pearl_data::BatchTensors;
use pearl_nn::optim::{clip_grad_norm, AdamW, AdamWConfig, LrSchedule, ParamGroup};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use serde::{Deserialize, Serialize};

use super::data::DataSetup;
use super::StageArgs;
use crate::metrics::MetricsWriter;
use crate::progress::TrainProgress;

pub const CHECKPOINT_DIR: &str = "checkpoint";
const OPTIMIZER_FILE: &str = "optimizer.safetensors";
pub const TRAINER_STATE_FILE: &str = "trainer_state.json";

/// What one step of a stage computes: the loss to minimise and what to log beside it.
pub struct StepLoss {
    pub loss: Tensor,
    /// Named scalar terms (`metrics.jsonl` numbers).
    pub terms: Vec<(String, f64)>,
    /// Named lists, e.g. one value per refinement round (`metrics.jsonl` arrays).
    pub lists: Vec<(String, Vec<f64>)>,
}

impl StepLoss {
    pub fn new(loss: Tensor, terms: Vec<(String, f64)>) -> Self {
        Self {
            loss,
            terms,
            lists: vec![],
        }
    }
}

/// A training stage: its loss, validation loss and how it saves itself. `B` is what one
/// optimizer step consumes: a collated [`BatchTensors`] for the stages on a LeRobot loader
/// ([`run`]), anything else for stages with their own batches ([`run_batches`], e.g. the reward
/// scorer's labelled sequences).
pub trait Stage<B = BatchTensors> {
    fn name(&self) -> &'static str;
    fn store(&self) -> &ParamStore;
    /// File (inside a checkpoint directory) holding the trainable weights.
    fn weights_file(&self) -> &'static str;
    /// Loss to minimise at optimizer step `step` (0-based) and named terms to log.
    fn loss(&self, batch: &B, step: u64, rng: &mut Rng) -> anyhow::Result<StepLoss>;
    /// Validation loss of one held-out batch (no gradient needed); `val_loss` logs the mean.
    fn val_loss(&self, batch: &B, rng: &mut Rng) -> anyhow::Result<f64>;
    /// Extra named diagnostics on the validation batches (all of them, in order), logged with
    /// `val_loss` (e.g. the SFT stage's plan sensitivity on the first one).
    fn val_diagnostics(
        &self,
        _batches: &[B],
        _rng: &mut Rng,
    ) -> anyhow::Result<Vec<(String, f64)>> {
        Ok(vec![])
    }
    /// Write weights and artifacts into the fresh directory `dir`.
    fn save(&self, dir: &Path, step: u64) -> anyhow::Result<()>;
}

/// Bookkeeping stored next to the weights.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainerState {
    pub stage: String,
    pub step: u64,
    pub total_steps: u64,
    pub seed: u64,
    /// How randomness is drawn; there is no stream position to restore.
    pub rng: String,
    pub batch_size: usize,
    /// SHA-256 (hex) of the checkpoint's weights and optimizer files, by file name (empty in
    /// checkpoints written before hashes were recorded: nothing is verified).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub hashes: BTreeMap<String, String>,
}

/// A parameter group with its own peak learning rate: every trainable weight whose name starts
/// with `prefix` (e.g. CRG-PRL's `refine_net.` at 1e-5 and `future_encoder.` at 5e-6).
#[derive(Clone, Debug)]
pub struct GroupSpec {
    pub name: String,
    pub prefix: String,
    pub lr: f64,
}

pub struct Optimisation {
    pub adamw: AdamWConfig,
    /// The schedule's peak is `adamw.lr`; with `groups`, its factor scales each group's rate.
    pub schedule: LrSchedule,
    pub grad_clip: f64,
    pub batch_size: usize,
    /// Empty: one group at the schedule's rate.
    pub groups: Vec<GroupSpec>,
}

impl Optimisation {
    /// The supervised stages' optimisation (`train-vae`, `train-wm`, `train`): AdamW at the
    /// config's peak rate and weight decay (or `args.lr`), linear warm-up (`args.warmup` or the
    /// config's) then cosine to 0 at `args.steps`, the config's clipping and batch size (or
    /// `args.batch_size`).
    pub fn supervised(args: &StageArgs, cfg: &pearl_model::PearlConfig) -> Self {
        let t = &cfg.training;
        let lr = args.lr.unwrap_or(t.lr);
        let warmup = args.warmup.unwrap_or(t.warmup_steps as u64);
        Self {
            adamw: AdamWConfig {
                lr,
                weight_decay: t.weight_decay,
                ..AdamWConfig::default()
            },
            schedule: LrSchedule::new(lr, warmup.min(args.steps), args.steps),
            grad_clip: t.grad_clip,
            batch_size: args.batch_size.unwrap_or(t.batch_size),
            groups: vec![],
        }
    }

    /// The optimizer over `vars`, split into `groups` when there are any (every trainable
    /// weight must fall into exactly one group).
    fn optimizer(&self, vars: Vec<(String, candle_core::Var)>) -> anyhow::Result<AdamW> {
        if self.groups.is_empty() {
            return Ok(AdamW::new(vars, self.adamw.clone())?);
        }
        let mut groups: Vec<ParamGroup> = self
            .groups
            .iter()
            .map(|g| ParamGroup::new(g.name.clone(), vec![]).with_lr(g.lr))
            .collect();
        for (name, var) in vars {
            let i = self
                .groups
                .iter()
                .position(|g| name.starts_with(&g.prefix))
                .ok_or_else(|| anyhow::anyhow!("trainable `{name}` is in no optimizer group"))?;
            groups[i].params.push((name, var));
        }
        Ok(AdamW::with_groups(groups, self.adamw.clone())?)
    }

    /// Set the rates of optimizer step `step`; returns what to log.
    fn apply_schedule(&self, opt: &mut AdamW, step: u64) -> Vec<(String, f64)> {
        if self.groups.is_empty() {
            let lr = self.schedule.lr(step);
            opt.set_lr(lr);
            return vec![("lr".into(), lr)];
        }
        opt.set_lr_scale(self.schedule.factor(step));
        opt.group_lrs()
            .into_iter()
            .map(|(g, lr)| (format!("lr/{g}"), lr))
            .collect()
    }
}

/// Write `tensors` as `dir/weights_file` and `cfg` as `dir/config.json`: the checkpoint of a
/// stage whose artifacts are its weights and the config (`train-vae`, `train-wm`).
pub fn save_weights_and_config(
    dir: &Path,
    weights_file: &str,
    tensors: &std::collections::HashMap<String, Tensor>,
    cfg: &pearl_model::PearlConfig,
) -> anyhow::Result<()> {
    candle_core::safetensors::save(tensors, dir.join(weights_file))?;
    std::fs::write(
        dir.join(pearl_model::checkpoint::CONFIG_FILE),
        cfg.to_json()?,
    )?;
    Ok(())
}

/// Where a run keeps its latest checkpoint.
pub fn checkpoint_dir(run_dir: &Path) -> PathBuf {
    run_dir.join(CHECKPOINT_DIR)
}

fn step_rng(seed: u64, step: u64) -> Rng {
    Rng::derive(seed, &format!("step/{step}"))
}

/// Where an interrupted save leaves its new checkpoint.
fn tmp_dir(run_dir: &Path) -> PathBuf {
    run_dir.join(format!(".{CHECKPOINT_DIR}.tmp"))
}

/// Where a save keeps the previous checkpoint until the new one is in place.
fn old_dir(run_dir: &Path) -> PathBuf {
    run_dir.join(format!(".{CHECKPOINT_DIR}.old"))
}

/// `fsync` every file and directory under `dir` (and `dir` itself).
fn sync_tree(dir: &Path) -> anyhow::Result<()> {
    for e in std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))? {
        let p = e?.path();
        let ft = std::fs::symlink_metadata(&p)?.file_type();
        if ft.is_dir() {
            sync_tree(&p)?;
        } else if ft.is_file() {
            std::fs::File::open(&p)
                .and_then(|f| f.sync_all())
                .with_context(|| format!("cannot sync {}", p.display()))?;
        }
    }
    pearl_nn::io::sync_dir(dir)
}

/// Save into `run_dir/checkpoint` atomically: write a sibling temp dir, then swap it in.
fn save_checkpoint<B>(
    stage: &dyn Stage<B>,
    opt: &AdamW,
    state: &TrainerState,
    run_dir: &Path,
) -> anyhow::Result<()> {
    let tmp = tmp_dir(run_dir);
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    std::fs::create_dir_all(&tmp)?;
    stage.save(&tmp, state.step)?;
    pearl_nn::io::save_tensors_atomic(&tmp.join(OPTIMIZER_FILE), &opt.state()?)?;
    if tmp.join(pearl_model::checkpoint::MANIFEST_FILE).is_file() {
        pearl_model::checkpoint::record_hash(&tmp, OPTIMIZER_FILE)?;
    }
    let mut state = state.clone();
    state.hashes = BTreeMap::new();
    for f in [stage.weights_file(), OPTIMIZER_FILE] {
        state
            .hashes
            .insert(f.into(), pearl_nn::io::sha256_file(&tmp.join(f))?);
    }
    // Written last: its presence marks the directory complete.
    pearl_nn::io::write_json_atomic(&tmp.join(TRAINER_STATE_FILE), &state)?;
    sync_tree(&tmp)?;
    let dst = checkpoint_dir(run_dir);
    let old = old_dir(run_dir);
    if dst.exists() {
        if old.exists() {
            std::fs::remove_dir_all(&old)?;
        }
        std::fs::rename(&dst, &old)?;
        pearl_nn::io::sync_dir(run_dir)?;
    }
    std::fs::rename(&tmp, &dst)?;
    pearl_nn::io::sync_dir(run_dir)?;
    if old.exists() {
        std::fs::remove_dir_all(&old)?;
    }
    Ok(())
}

fn read_trainer_state(dir: &Path) -> anyhow::Result<TrainerState> {
    let st_path = dir.join(TRAINER_STATE_FILE);
    serde_json::from_str(
        &std::fs::read_to_string(&st_path)
            .with_context(|| format!("cannot resume: {} is missing", st_path.display()))?,
    )
    .with_context(|| format!("invalid {}", st_path.display()))
}

/// Verify the hashes `st` (and the directory's `pearl.json`, where there is one) records.
fn verify_checkpoint(dir: &Path, st: &TrainerState) -> anyhow::Result<()> {
    for (f, h) in &st.hashes {
        if Path::new(f).components().count() != 1 {
            anyhow::bail!(
                "{}: invalid file name `{f}`",
                dir.join(TRAINER_STATE_FILE).display()
            );
        }
        pearl_nn::io::verify_hash(&dir.join(f), h)?;
    }
    let m = dir.join(pearl_model::checkpoint::MANIFEST_FILE);
    if m.is_file() {
        let manifest = pearl_model::checkpoint::read_manifest(dir)?;
        pearl_model::checkpoint::verify_hashes(dir, &manifest)?;
    }
    Ok(())
}

/// The checkpoint directory of `run_dir` to resume from: `checkpoint/` when it is complete
/// (holds `trainer_state.json`); else the new half of an interrupted save (`.checkpoint.tmp`)
/// when it is complete and verifies; else the previous checkpoint (`.checkpoint.old`).
pub fn resume_dir(run_dir: &Path) -> anyhow::Result<PathBuf> {
    let dir = checkpoint_dir(run_dir);
    if dir.join(TRAINER_STATE_FILE).is_file() {
        return Ok(dir);
    }
    let tmp = tmp_dir(run_dir);
    if tmp.join(TRAINER_STATE_FILE).is_file() {
        match read_trainer_state(&tmp).and_then(|st| verify_checkpoint(&tmp, &st)) {
            Ok(()) => {
                tracing::warn!(
                    "{} is missing or incomplete (an interrupted save): resuming from {}",
                    dir.display(),
                    tmp.display()
                );
                return Ok(tmp);
            }
            Err(e) => tracing::warn!("{} is unusable: {e:#}", tmp.display()),
        }
    }
    let old = old_dir(run_dir);
    if old.join(TRAINER_STATE_FILE).is_file() {
        tracing::warn!(
            "{} is missing or incomplete (an interrupted save): resuming from the previous checkpoint {}",
            dir.display(),
            old.display()
        );
        return Ok(old);
    }
    Ok(dir)
}

/// Load weights and optimizer state from `run_dir/checkpoint` (or what an interrupted save
/// left, [`resume_dir`]); returns the step to continue at.
fn resume<B>(stage: &dyn Stage<B>, opt: &mut AdamW, run_dir: &Path) -> anyhow::Result<u64> {
    let dir = resume_dir(run_dir)?;
    let st = read_trainer_state(&dir)?;
    verify_checkpoint(&dir, &st)?;
    if st.stage != stage.name() {
        anyhow::bail!(
            "cannot resume a `{}` run as `{}` ({})",
            st.stage,
            stage.name(),
            dir.display()
        );
    }
    let w = dir.join(stage.weights_file());
    pearl_nn::io::require_regular_file(&w)?;
    let tensors = candle_core::safetensors::load(&w, &candle_core::Device::Cpu)
        .with_context(|| format!("cannot read {}", w.display()))?;
    pearl_nn::io::check_finite(&w, &tensors)?;
    for (name, _) in stage.store().vars() {
        let t = tensors
            .get(&name)
            .ok_or_else(|| anyhow::anyhow!("missing tensor `{name}` in {}", w.display()))?;
        stage.store().set_var(&name, t)?;
    }
    let o = dir.join(OPTIMIZER_FILE);
    pearl_nn::io::require_regular_file(&o)?;
    let ot = candle_core::safetensors::load(&o, &candle_core::Device::Cpu)
        .with_context(|| format!("cannot read {}", o.display()))?;
    pearl_nn::io::check_finite(&o, &ot)?;
    opt.load_state(&ot)?;
    Ok(st.step)
}

/// A resumed run keeps the image preprocessing it started with: a flag (or the preset's default)
/// that would change `training.augment` under it is refused. Checkpoints written before the field
/// existed do not record it and are not checked.
fn check_resumed_augmentation(run_dir: &Path, augment: bool) -> anyhow::Result<()> {
    let p = resume_dir(run_dir)?.join(pearl_model::checkpoint::CONFIG_FILE);
    let Ok(text) = std::fs::read_to_string(&p) else {
        return Ok(());
    };
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("cannot parse {}", p.display()))?;
    match v["training"]["augment"].as_bool() {
        Some(was) if was != augment => {
            let (then, flag) = if was {
                ("with OFT's augmentation", "--augment")
            } else {
                ("on the evaluation preprocessing", "--no-augment")
            };
            anyhow::bail!(
                "cannot resume {}: it trained {then}; pass {flag} to continue it",
                run_dir.display()
            )
        }
        _ => Ok(()),
    }
}

/// Train `stage` for `args.steps` optimizer steps on the loader of `setup` (continuing a
/// checkpoint with `--resume`).
pub fn run(
    stage: &dyn Stage,
    setup: &DataSetup,
    args: &StageArgs,
    o: Optimisation,
) -> anyhow::Result<()> {
    let val: Vec<BatchTensors> = setup
        .val_batches(args, o.batch_size)?
        .iter()
        .map(|b| b.to_tensors(&args.device))
        .collect::<candle_core::Result<_>>()?;
    if let Some(r) = &args.resume {
        check_resumed_augmentation(r, setup.cfg.training.augment)?;
    }
    let batch_size = o.batch_size;
    run_batches(stage, args, o, &val, |start| {
        let dev = args.device.clone();
        Ok(setup
            .train_loader(args, batch_size, start)?
            .map(move |b| Ok(b?.to_tensors(&dev)?)))
    })
}

/// Train `stage` for `args.steps` optimizer steps (continuing a checkpoint with `--resume`):
/// `train(start)` gives the batches of steps `start, start + 1, ..` in order (a function of
/// the seed and the step, so that resume is exact), `val` the fixed held-out batches.
pub fn run_batches<B, I>(
    stage: &dyn Stage<B>,
    args: &StageArgs,
    o: Optimisation,
    val: &[B],
    train: impl FnOnce(u64) -> anyhow::Result<I>,
) -> anyhow::Result<()>
where
    I: Iterator<Item = anyhow::Result<B>>,
{
    let run_dir = &args.out;
    std::fs::create_dir_all(run_dir)?;
    let vars = stage.store().vars();
    if vars.is_empty() {
        anyhow::bail!("stage `{}` has no trainable parameters", stage.name());
    }
    let var_list: Vec<candle_core::Var> = vars.iter().map(|(_, v)| v.clone()).collect();
    let mut opt = o.optimizer(vars)?;
    let start = match &args.resume {
        Some(from) => {
            let s = resume(stage, &mut opt, from)?;
            if from != run_dir {
                // Continue into a new directory: carry the metrics over.
                let m = from.join(crate::metrics::METRICS_FILE);
                if m.exists() {
                    std::fs::copy(&m, run_dir.join(crate::metrics::METRICS_FILE))?;
                }
            }
            s
        }
        None => 0,
    };
    if start >= args.steps {
        anyhow::bail!(
            "checkpoint is at step {start}, nothing to do for --steps {}",
            args.steps
        );
    }
    let mut metrics = if start > 0 {
        MetricsWriter::resume(run_dir, start)?
    } else {
        MetricsWriter::create(run_dir)?
    };
    let mut loader = train(start)?;
    let mut bar = TrainProgress::new(args.steps, start);
    let mut state = TrainerState {
        stage: stage.name().into(),
        step: start,
        total_steps: args.steps,
        seed: args.seed,
        rng: "per-step streams Rng::derive(seed, \"step/<n>\")".into(),
        batch_size: o.batch_size,
        hashes: BTreeMap::new(),
    };
    let t0 = std::time::Instant::now();
    let elapsed0 = metrics.resumed_elapsed_s();
    for step in start..args.steps {
        let batch = loader
            .next()
            .ok_or_else(|| anyhow::anyhow!("data loader ended early at step {step}"))??;
        let mut rng = step_rng(args.seed, step);
        let StepLoss { loss, terms, lists } = stage.loss(&batch, step, &mut rng)?;
        let loss_v = loss.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
        if !loss_v.is_finite() {
            anyhow::bail!("loss became {loss_v} at step {step}; stopping (last checkpoint kept)");
        }
        let mut grads = loss.backward()?;
        let gnorm = clip_grad_norm(&mut grads, &var_list, o.grad_clip)?;
        let lrs = o.apply_schedule(&mut opt, step);
        opt.step(&grads)?;
        bar.update(step + 1, loss_v, o.batch_size);
        let done = step + 1;
        state.step = done;
        if done % args.log_every == 0 || done == args.steps {
            let mut row: Vec<(String, f64)> = vec![("loss".into(), loss_v)];
            row.extend(lrs);
            row.push(("grad_norm".into(), gnorm));
            row.extend(terms);
            row.push(("samples_per_s".into(), bar.samples_per_sec()));
            row.push((
                crate::metrics::ELAPSED.into(),
                elapsed0 + t0.elapsed().as_secs_f64(),
            ));
            if !val.is_empty() && (done % args.val_every == 0 || done == args.steps) {
                let mut tot = 0.0;
                for (i, b) in val.iter().enumerate() {
                    tot += stage.val_loss(b, &mut step_rng(args.seed ^ 0xa11, i as u64))?;
                }
                row.push(("val_loss".into(), tot / val.len() as f64));
                row.extend(stage.val_diagnostics(val, &mut step_rng(args.seed ^ 0xd1a, 0))?);
            }
            let mut rec = crate::metrics::MetricRecord::new(done);
            rec.values.extend(row);
            rec.lists.extend(lists);
            metrics.write(&rec)?;
        }
        if done % args.ckpt_every == 0 || done == args.steps {
            save_checkpoint(stage, &opt, &state, run_dir)?;
        }
    }
    bar.finish();
    Ok(())
}
