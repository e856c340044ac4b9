//! Batches, the seeded epoch-free sampler, the validation split and the multi-threaded
//! prefetching loader.
//!
//! Determinism: the rows of step `s` are positions `s*B .. (s+1)*B` of an endless stream made of
//! successive seeded permutations of the training rows (pass `p` is shuffled by
//! `Rng::derive(seed, "pass/p")`); sample `i` of step `s` is augmented by
//! `Rng::derive(seed, "aug/s/i")`. A batch is therefore a function of `(seed, step)` alone,
//! whatever the number of worker threads, and a run resumes exactly from `start_step`.

use crate::sample::{Sample, SampleBuffers, SampleBuilder, SampleSpec};
use crate::tokenize::pad_batch;
use anyhow::{anyhow, bail, Result};
use candle_core::{Device, Tensor};
use pearl_nn::rng::Rng;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

/// A collated batch: flat buffers plus the sizes that shape them.
#[derive(Clone, Debug, PartialEq)]
pub struct Batch {
    pub step: u64,
    pub batch_size: usize,
    pub n_cams: usize,
    pub image_size: usize,
    pub history: usize,
    pub state_dim: usize,
    pub horizon: usize,
    pub action_dim: usize,
    pub views: usize,
    pub teacher_frames: usize,
    pub future_frames: usize,
    pub token_len: usize,
    /// The samples' buffers, one after another.
    pub buffers: SampleBuffers,
    pub tokens: Vec<u32>,
    pub token_lens: Vec<u32>,
    pub episodes: Vec<u32>,
    pub frames: Vec<u32>,
    pub tasks: Vec<u32>,
}

/// The batch as candle tensors.
#[derive(Clone, Debug)]
pub struct BatchTensors {
    /// (B, n_cams, 3, S, S)
    pub images: Tensor,
    /// (B, P, state_dim), normalised
    pub proprio: Tensor,
    /// (B, H, action_dim), normalised
    pub actions: Tensor,
    /// (B, views * teacher_frames, 3, S, S)
    pub teacher: Tensor,
    /// (B, views, future_frames, 3, S, S)
    pub future: Tensor,
    /// (B, L) u32, padded with the pad id
    pub tokens: Tensor,
    /// (B,) u32: number of real tokens per row
    pub token_lens: Tensor,
    /// (B,) u32 each
    pub episodes: Tensor,
    pub frames: Tensor,
    pub tasks: Tensor,
}

impl Batch {
    pub fn collate(
        step: u64,
        samples: &[Sample],
        spec: &SampleSpec,
        state_dim: usize,
        action_dim: usize,
        pad_id: u32,
    ) -> Result<Batch> {
        if samples.is_empty() {
            bail!("cannot collate an empty batch");
        }
        let seqs: Vec<Vec<u32>> = samples.iter().map(|s| s.tokens.clone()).collect();
        let (tokens, token_lens, token_len) = pad_batch(&seqs, pad_id, None);
        Ok(Batch {
            step,
            batch_size: samples.len(),
            n_cams: spec.cameras.len(),
            image_size: spec.image_size,
            history: spec.history,
            state_dim,
            horizon: spec.horizon,
            action_dim,
            views: spec.views(),
            teacher_frames: spec.teacher_frames,
            future_frames: spec.future_frames,
            token_len,
            buffers: SampleBuffers::concat(samples.iter().map(|s| &s.buffers)),
            tokens,
            token_lens,
            episodes: samples.iter().map(|s| s.episode as u32).collect(),
            frames: samples.iter().map(|s| s.frame as u32).collect(),
            tasks: samples.iter().map(|s| s.task as u32).collect(),
        })
    }

    pub fn to_tensors(&self, dev: &Device) -> candle_core::Result<BatchTensors> {
        let (b, s, x) = (self.batch_size, self.image_size, &self.buffers);
        Ok(BatchTensors {
            images: Tensor::from_slice(&x.images, (b, self.n_cams, 3, s, s), dev)?,
            proprio: Tensor::from_slice(&x.proprio, (b, self.history, self.state_dim), dev)?,
            actions: Tensor::from_slice(&x.actions, (b, self.horizon, self.action_dim), dev)?,
            teacher: Tensor::from_slice(
                &x.teacher,
                (b, self.views * self.teacher_frames, 3, s, s),
                dev,
            )?,
            future: Tensor::from_slice(
                &x.future,
                (b, self.views, self.future_frames, 3, s, s),
                dev,
            )?,
            tokens: Tensor::from_slice(&self.tokens, (b, self.token_len), dev)?,
            token_lens: Tensor::from_slice(&self.token_lens, b, dev)?,
            episodes: Tensor::from_slice(&self.episodes, b, dev)?,
            frames: Tensor::from_slice(&self.frames, b, dev)?,
            tasks: Tensor::from_slice(&self.tasks, b, dev)?,
        })
    }
}

/// Split episode positions `0..n` into (train, validation): `round(n * val_fraction)` episodes
/// (at least 1 when `val_fraction > 0` and `n > 1`) chosen by a seeded shuffle; both sorted.
pub fn split_episodes(n: usize, val_fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let mut ids: Vec<usize> = (0..n).collect();
    let mut k = (n as f64 * val_fraction.clamp(0.0, 1.0)).round() as usize;
    if val_fraction > 0.0 && n > 1 {
        k = k.clamp(1, n - 1);
    }
    Rng::derive(seed, "val_split").shuffle(&mut ids);
    let mut val = ids[..k].to_vec();
    let mut train = ids[k..].to_vec();
    val.sort_unstable();
    train.sort_unstable();
    (train, val)
}

/// Part `index` of `of` (1-based) of a list of training episodes (`--train-part 1/2`): every
/// `of`-th episode starting at the `index`-th, so a recording made task by task stays balanced
/// across tasks. Two runs on parts 1/2 and 2/2 of one split see disjoint episodes under the same
/// statistics and validation set, e.g. a trunk trained on one half and the refinement rounds on
/// the trunk's held-out errors on the other.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EpisodePart {
    pub index: usize,
    pub of: usize,
}

impl EpisodePart {
    /// `I/N` with `1 <= I <= N`.
    pub fn parse(s: &str) -> std::result::Result<Self, String> {
        let bad = || format!("`{s}`: expected I/N with 1 <= I <= N, e.g. 1/2");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, of) = (
            i.trim().parse::<usize>().map_err(|_| bad())?,
            n.trim().parse::<usize>().map_err(|_| bad())?,
        );
        if index == 0 || index > of {
            return Err(bad());
        }
        Ok(Self { index, of })
    }

    /// The episodes of this part, in their order.
    pub fn select(&self, episodes: &[usize]) -> Vec<usize> {
        episodes
            .iter()
            .copied()
            .skip(self.index - 1)
            .step_by(self.of)
            .collect()
    }
}

impl std::fmt::Display for EpisodePart {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.of)
    }
}

/// Global rows of the given episode positions.
pub fn rows_of_episodes(ds: &crate::LeRobotDataset, episode_positions: &[usize]) -> Vec<usize> {
    episode_positions
        .iter()
        .filter_map(|&p| ds.episodes().get(p))
        .flat_map(|e| e.from..e.to)
        .collect()
}

/// Endless stream of rows: successive seeded permutations (see the module docs).
#[derive(Clone, Debug)]
pub struct InfiniteSampler {
    rows: Vec<usize>,
    seed: u64,
    pass: u64,
    pos: usize,
    perm: Vec<usize>,
}

impl InfiniteSampler {
    pub fn new(rows: Vec<usize>, seed: u64) -> Result<Self> {
        if rows.is_empty() {
            bail!("the sampler has no rows to draw from");
        }
        let mut s = Self {
            rows,
            seed,
            pass: 0,
            pos: 0,
            perm: Vec::new(),
        };
        s.shuffle();
        Ok(s)
    }

    fn shuffle(&mut self) {
        self.perm = (0..self.rows.len()).collect();
        Rng::derive(self.seed, &format!("pass/{}", self.pass)).shuffle(&mut self.perm);
    }

    /// Jump to stream position `n` (e.g. `step * batch_size`).
    pub fn seek(&mut self, n: u64) {
        let len = self.rows.len() as u64;
        let pass = n / len;
        if pass != self.pass || self.perm.is_empty() {
            self.pass = pass;
            self.shuffle();
        }
        self.pos = (n % len) as usize;
    }

    pub fn next_row(&mut self) -> usize {
        if self.pos >= self.rows.len() {
            self.pass += 1;
            self.pos = 0;
            self.shuffle();
        }
        let r = self.rows[self.perm[self.pos]];
        self.pos += 1;
        r
    }

    pub fn next_batch(&mut self, b: usize) -> Vec<usize> {
        (0..b).map(|_| self.next_row()).collect()
    }
}

/// Loader settings.
#[derive(Clone, Debug)]
pub struct LoaderConfig {
    pub batch_size: usize,
    pub workers: usize,
    /// Finished batches buffered ahead of the trainer.
    pub prefetch: usize,
    pub seed: u64,
    /// Batches to produce (None: endless).
    pub steps: Option<u64>,
    pub start_step: u64,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        Self {
            batch_size: 32,
            workers: 2,
            prefetch: 4,
            seed: 0,
            steps: None,
            start_step: 0,
        }
    }
}

/// Build the batch of `step` over `rows` (used by the workers; also handy for tests).
pub fn build_batch(builder: &SampleBuilder, step: u64, rows: &[usize], seed: u64) -> Result<Batch> {
    let mut samples = Vec::with_capacity(rows.len());
    for (i, &r) in rows.iter().enumerate() {
        let mut rng = Rng::derive(seed, &format!("aug/{step}/{i}"));
        samples.push(builder.build(r, &mut rng)?);
    }
    Batch::collate(
        step,
        &samples,
        builder.spec(),
        builder.state_dim(),
        builder.action_dim(),
        builder.pad_id(),
    )
}

type Job = (u64, Vec<usize>);
type Done = (u64, Result<Batch>);

/// Multi-threaded loader: a dispatcher thread issues `(step, rows)` jobs in order, `workers`
/// threads build batches, the iterator hands them out in step order.
pub struct Loader {
    results: Option<Receiver<Done>>,
    pending: BTreeMap<u64, Result<Batch>>,
    next_step: u64,
    end_step: Option<u64>,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
}

impl Loader {
    pub fn new(builder: SampleBuilder, rows: Vec<usize>, cfg: LoaderConfig) -> Result<Self> {
        if cfg.batch_size == 0 {
            bail!("batch_size must be > 0");
        }
        let mut sampler = InfiniteSampler::new(rows, cfg.seed)?;
        sampler.seek(cfg.start_step * cfg.batch_size as u64);
        let workers = cfg.workers.max(1);
        let (job_tx, job_rx) = sync_channel::<Job>(workers);
        let (res_tx, res_rx) = sync_channel::<Done>(cfg.prefetch.max(1));
        let stop = Arc::new(AtomicBool::new(false));
        let mut threads = Vec::new();
        let end = cfg.steps.map(|n| cfg.start_step + n);
        {
            let stop = stop.clone();
            let b = cfg.batch_size;
            let start = cfg.start_step;
            threads.push(std::thread::spawn(move || {
                let mut step = start;
                while !stop.load(Ordering::Relaxed) && end.is_none_or(|e| step < e) {
                    let rows = sampler.next_batch(b);
                    if job_tx.send((step, rows)).is_err() {
                        break;
                    }
                    step += 1;
                }
            }));
        }
        let job_rx = Arc::new(Mutex::new(job_rx));
        let builder = Arc::new(builder);
        for _ in 0..workers {
            let (job_rx, res_tx, stop, builder) = (
                job_rx.clone(),
                res_tx.clone(),
                stop.clone(),
                builder.clone(),
            );
            let seed = cfg.seed;
            threads.push(std::thread::spawn(move || loop {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                let job = match job_rx.lock() {
                    Ok(rx) => rx.recv(),
                    Err(_) => break,
                };
                let Ok((step, rows)) = job else { break };
                let out = build_batch(&builder, step, &rows, seed);
                if res_tx.send((step, out)).is_err() {
                    break;
                }
            }));
        }
        Ok(Self {
            results: Some(res_rx),
            pending: BTreeMap::new(),
            next_step: cfg.start_step,
            end_step: end,
            stop,
            threads,
        })
    }

    /// The step of the next batch.
    pub fn next_step(&self) -> u64 {
        self.next_step
    }
}

impl Iterator for Loader {
    type Item = Result<Batch>;

    fn next(&mut self) -> Option<Result<Batch>> {
        if self.end_step.is_some_and(|e| self.next_step >= e) {
            return None;
        }
        loop {
            if let Some(b) = self.pending.remove(&self.next_step) {
                self.next_step += 1;
                return Some(b);
            }
            let rx = self.results.as_ref()?;
            match rx.recv() {
                Ok((step, b)) => {
                    self.pending.insert(step, b);
                }
                Err(_) => {
                    return Some(Err(anyhow!(
                        "loader workers stopped before step {}",
                        self.next_step
                    )))
                }
            }
        }
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Unblock the workers (their sends fail), which unblocks the dispatcher.
        self.results.take();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_parts_partition_the_training_episodes() {
        let eps: Vec<usize> = vec![0, 2, 3, 5, 8, 9, 11];
        let a = EpisodePart::parse("1/2").unwrap().select(&eps);
        let b = EpisodePart::parse(" 2 / 2 ").unwrap().select(&eps);
        assert_eq!(a, vec![0, 3, 8, 11]);
        assert_eq!(b, vec![2, 5, 9]);
        assert_eq!(EpisodePart::parse("1/1").unwrap().select(&eps), eps);
        assert_eq!(EpisodePart::parse("3/3").unwrap().to_string(), "3/3");
        for bad in ["0/2", "3/2", "1", "a/2", "1/0", ""] {
            assert!(EpisodePart::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn split_is_seeded_and_disjoint() {
        let (tr, va) = split_episodes(20, 0.1, 7);
        assert_eq!(va.len(), 2);
        assert_eq!(tr.len(), 18);
        assert!(va.iter().all(|v| !tr.contains(v)));
        assert_eq!(split_episodes(20, 0.1, 7), (tr.clone(), va.clone()));
        assert_ne!(split_episodes(20, 0.1, 8).1, va);
        assert_eq!(split_episodes(3, 0.01, 0).1.len(), 1);
        assert_eq!(split_episodes(5, 0.0, 0).1.len(), 0);
    }

    #[test]
    fn sampler_covers_each_pass_and_seeks() {
        let mut s = InfiniteSampler::new((10..17).collect(), 3).unwrap();
        let mut first: Vec<usize> = s.next_batch(7);
        first.sort_unstable();
        assert_eq!(first, (10..17).collect::<Vec<_>>());
        let stream: Vec<usize> = {
            let mut t = InfiniteSampler::new((10..17).collect(), 3).unwrap();
            t.next_batch(30)
        };
        let mut u = InfiniteSampler::new((10..17).collect(), 3).unwrap();
        u.seek(12);
        assert_eq!(u.next_batch(18), stream[12..30].to_vec());
        assert!(InfiniteSampler::new(vec![], 0).is_err());
    }
}
