//! Cross-client batching: one task collects requests for up to `batch_wait` after the first
//! one arrives (or until `max_batch`), runs one `infer_batch` on a blocking thread, and
//! answers each request. While a batch runs, new requests queue and form the next batch.
//!
//! A batch holds requests of one prompt-length bucket ([`prompt_bucket`]) only: the oldest
//! waiting request picks the bucket, requests of other buckets wait (in arrival order) for a
//! later batch. So a long prompt never pads the short ones of a batch to its length, and no
//! request is overtaken forever (the oldest one always goes next).

use std::collections::VecDeque;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;
use tokio::sync::{mpsc, oneshot};

use crate::error::ServeError;
use crate::types::{PolicyInput, PolicyRunner, ServerMetadata};

/// The answer to one request.
#[derive(Clone, Debug)]
pub struct JobOutput {
    /// `action_horizon x action_dim`.
    pub actions: Vec<Vec<f32>>,
    /// Wall time of the `infer_batch` call this request was part of.
    pub infer_ms: f64,
    /// Time between enqueueing and the start of that call.
    pub queue_ms: f64,
    /// Items in that call.
    pub batch_size: usize,
}

/// Prompts of up to this many tokens share the first bucket (every ordinary instruction).
pub const BUCKET_BASE_TOKENS: usize = 64;

/// The batching bucket of a prompt of `tokens` tokens: 0 up to [`BUCKET_BASE_TOKENS`], then one
/// bucket per doubling (65-128: 1, 129-256: 2, ...). Within a bucket a prompt is padded to at
/// most twice its length (or to `BUCKET_BASE_TOKENS`).
pub fn prompt_bucket(tokens: usize) -> u32 {
    let q = tokens.max(1).div_ceil(BUCKET_BASE_TOKENS);
    usize::BITS - (q - 1).leading_zeros()
}

struct Job {
    input: PolicyInput,
    bucket: u32,
    enqueued: Instant,
    reply: oneshot::Sender<Result<JobOutput, ServeError>>,
}

/// Server counters, served at `GET /stats`.
#[derive(Default)]
pub struct Stats {
    pub requests: AtomicU64,
    pub batches: AtomicU64,
    pub batched_items: AtomicU64,
    pub max_batch_size: AtomicU64,
    pub policy_errors: AtomicU64,
    pub bad_requests: AtomicU64,
    pub busy_rejections: AtomicU64,
    pub ws_connections: AtomicU64,
    pub ws_active: AtomicU64,
    pub http_connections: AtomicU64,
    /// `POST /act` requests being handled now.
    pub http_inflight: AtomicU64,
    pub infer_ms_total_micros: AtomicU64,
}

/// A snapshot of [`Stats`] (the JSON of `GET /stats`).
#[derive(Clone, Debug, Serialize, serde::Deserialize, PartialEq)]
pub struct StatsSnapshot {
    /// Requests handed to the batcher.
    pub requests: u64,
    /// `infer_batch` calls.
    pub batches: u64,
    /// Largest batch so far.
    pub max_batch_size: u64,
    /// Items per `infer_batch` call on average.
    pub mean_batch_size: f64,
    /// Mean wall time of one `infer_batch` call.
    pub mean_infer_ms: f64,
    /// Requests answered with a policy error (runner error, panic, wrong output shape).
    pub policy_errors: u64,
    /// Requests rejected as malformed.
    pub bad_requests: u64,
    /// Requests rejected because the queue was full.
    pub busy_rejections: u64,
    /// Websocket connections accepted so far, and open now.
    pub ws_connections: u64,
    pub ws_active: u64,
    /// TCP connections accepted so far.
    pub http_connections: u64,
    /// Idle connections closed to make room for new ones (at `max_connections` /
    /// `max_connections_per_peer`).
    #[serde(default)]
    pub idle_evictions: u64,
    /// Reads refused because `max_buffered_bytes` was reached (each closes a connection).
    #[serde(default)]
    pub buffer_refusals: u64,
    /// Bytes read from clients and not yet answered, now.
    #[serde(default)]
    pub buffered_bytes: u64,
}

impl Stats {
    pub fn snapshot(&self) -> StatsSnapshot {
        let l = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let batches = l(&self.batches);
        let items = l(&self.batched_items);
        let div = |x: f64| {
            if batches == 0 {
                0.0
            } else {
                x / batches as f64
            }
        };
        StatsSnapshot {
            requests: l(&self.requests),
            batches,
            max_batch_size: l(&self.max_batch_size),
            mean_batch_size: div(items as f64),
            mean_infer_ms: div(l(&self.infer_ms_total_micros) as f64 / 1000.0),
            policy_errors: l(&self.policy_errors),
            bad_requests: l(&self.bad_requests),
            busy_rejections: l(&self.busy_rejections),
            ws_connections: l(&self.ws_connections),
            ws_active: l(&self.ws_active),
            http_connections: l(&self.http_connections),
            idle_evictions: 0,
            buffer_refusals: 0,
            buffered_bytes: 0,
        }
    }
}

/// Handle to submit requests to the batcher task.
#[derive(Clone)]
pub struct Batcher {
    tx: mpsc::Sender<Job>,
    stats: Arc<Stats>,
}

impl Batcher {
    /// Spawns the batcher task on the current tokio runtime. It ends when every handle is
    /// dropped.
    pub fn spawn(
        runner: Arc<dyn PolicyRunner>,
        meta: ServerMetadata,
        stats: Arc<Stats>,
        batch_wait: Duration,
        max_batch: usize,
        queue: usize,
    ) -> Self {
        let (tx, rx) = mpsc::channel(queue.max(1));
        tokio::spawn(run(
            rx,
            runner,
            meta,
            stats.clone(),
            batch_wait,
            max_batch.max(1),
            queue.max(1),
        ));
        Self { tx, stats }
    }

    /// Queues one request whose prompt is `prompt_tokens` long and waits for its actions.
    pub async fn submit(
        &self,
        input: PolicyInput,
        prompt_tokens: usize,
    ) -> Result<JobOutput, ServeError> {
        let (reply, rx) = oneshot::channel();
        let job = Job {
            input,
            bucket: prompt_bucket(prompt_tokens),
            enqueued: Instant::now(),
            reply,
        };
        match self.tx.try_send(job) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(_)) => {
                self.stats.busy_rejections.fetch_add(1, Ordering::Relaxed);
                return Err(ServeError::Busy("request queue is full".to_string()));
            }
            Err(mpsc::error::TrySendError::Closed(_)) => return Err(ServeError::ShuttingDown),
        }
        self.stats.requests.fetch_add(1, Ordering::Relaxed);
        rx.await.unwrap_or(Err(ServeError::ShuttingDown))
    }
}

async fn run(
    mut rx: mpsc::Receiver<Job>,
    runner: Arc<dyn PolicyRunner>,
    meta: ServerMetadata,
    stats: Arc<Stats>,
    batch_wait: Duration,
    max_batch: usize,
    queue: usize,
) {
    // Requests taken off the channel but left out of a batch (another bucket), oldest first.
    let mut pending: VecDeque<Job> = VecDeque::new();
    loop {
        // Requests whose client went away are dropped before the forward.
        pending.retain(|j| !j.reply.is_closed());
        if pending.is_empty() {
            match rx.recv().await {
                Some(j) => pending.push_back(j),
                None => break,
            }
        }
        // The oldest request picks the bucket; its wait started when it was queued.
        let bucket = pending[0].bucket;
        let deadline = tokio::time::Instant::from_std(pending[0].enqueued + batch_wait);
        let mut same = pending.iter().filter(|j| j.bucket == bucket).count();
        // Held back requests count against the queue bound too.
        while same < max_batch && pending.len() < queue {
            // Take whatever is already queued without waiting, then wait until the deadline,
            // unless every client that could still send is already waiting (a websocket has at
            // most one request outstanding): a lone client pays no batching delay.
            let j = match rx.try_recv() {
                Ok(j) => j,
                Err(mpsc::error::TryRecvError::Disconnected) => break,
                Err(mpsc::error::TryRecvError::Empty) => {
                    let could_send = stats.ws_active.load(Ordering::Relaxed)
                        + stats.http_inflight.load(Ordering::Relaxed);
                    if pending.len() as u64 >= could_send {
                        break;
                    }
                    match tokio::time::timeout_at(deadline, rx.recv()).await {
                        Ok(Some(j)) => j,
                        Ok(None) | Err(_) => break,
                    }
                }
            };
            same += usize::from(j.bucket == bucket);
            pending.push_back(j);
        }
        let mut jobs = Vec::with_capacity(same.min(max_batch));
        let mut rest = VecDeque::with_capacity(pending.len());
        for j in pending.drain(..) {
            if j.bucket == bucket && jobs.len() < max_batch && !j.reply.is_closed() {
                jobs.push(j);
            } else {
                rest.push_back(j);
            }
        }
        pending = rest;
        if jobs.is_empty() {
            continue;
        }
        let n = jobs.len();
        let (inputs, rest): (Vec<PolicyInput>, Vec<(Instant, oneshot::Sender<_>)>) = jobs
            .into_iter()
            .map(|j| (j.input, (j.enqueued, j.reply)))
            .unzip();
        let start = Instant::now();
        let r = runner.clone();
        let m = meta.clone();
        let results = tokio::task::spawn_blocking(move || run_items(&*r, &inputs, &m))
            .await
            .unwrap_or_else(|join| vec![Err(format!("policy task failed: {join}")); n]);
        let infer = start.elapsed();
        let infer_ms = infer.as_secs_f64() * 1000.0;
        stats.batches.fetch_add(1, Ordering::Relaxed);
        stats.batched_items.fetch_add(n as u64, Ordering::Relaxed);
        stats.max_batch_size.fetch_max(n as u64, Ordering::Relaxed);
        stats
            .infer_ms_total_micros
            .fetch_add(infer.as_micros() as u64, Ordering::Relaxed);
        for ((enq, reply), res) in rest.into_iter().zip(results) {
            let msg = match res {
                Ok(actions) => Ok(JobOutput {
                    actions,
                    infer_ms,
                    queue_ms: start.duration_since(enq).as_secs_f64() * 1000.0,
                    batch_size: n,
                }),
                Err(e) => {
                    stats.policy_errors.fetch_add(1, Ordering::Relaxed);
                    Err(ServeError::Policy(e))
                }
            };
            let _ = reply.send(msg);
        }
    }
}

/// One guarded `infer_batch` call: errors, panics and wrong output shapes become `Err`.
fn guarded(
    runner: &dyn PolicyRunner,
    inputs: &[PolicyInput],
    meta: &ServerMetadata,
) -> Result<Vec<Vec<Vec<f32>>>, String> {
    match catch_unwind(AssertUnwindSafe(|| runner.infer_batch(inputs))) {
        Ok(Ok(out)) => check_output(&out, inputs.len(), meta).map(|()| out),
        Ok(Err(e)) => Err(format!("{e:#}")),
        Err(panic) => Err(format!("policy panicked: {}", panic_message(&*panic))),
    }
}

/// Runs a batch; when the batched call fails, each item is retried alone so that one bad
/// input (or a panic it triggers) only fails its own request.
fn run_items(
    runner: &dyn PolicyRunner,
    inputs: &[PolicyInput],
    meta: &ServerMetadata,
) -> Vec<Result<Vec<Vec<f32>>, String>> {
    match guarded(runner, inputs, meta) {
        Ok(out) => out.into_iter().map(Ok).collect(),
        Err(e) if inputs.len() == 1 => vec![Err(e)],
        Err(e) => {
            tracing::warn!(
                "infer_batch failed for {} requests ({e}); retrying one by one",
                inputs.len()
            );
            inputs
                .iter()
                .map(|x| {
                    guarded(runner, std::slice::from_ref(x), meta)
                        .and_then(|mut v| v.pop().ok_or_else(|| "empty output".to_string()))
                })
                .collect()
        }
    }
}

fn check_output(out: &[Vec<Vec<f32>>], n: usize, meta: &ServerMetadata) -> Result<(), String> {
    if out.len() != n {
        return Err(format!(
            "infer_batch returned {} chunks for {n} inputs",
            out.len()
        ));
    }
    for (i, chunk) in out.iter().enumerate() {
        let ok =
            chunk.len() == meta.action_horizon && chunk.iter().all(|a| a.len() == meta.action_dim);
        if !ok {
            return Err(format!(
                "infer_batch chunk {i} is not {} x {}",
                meta.action_horizon, meta.action_dim
            ));
        }
        if let Some((t, d)) = chunk
            .iter()
            .enumerate()
            .find_map(|(t, a)| a.iter().position(|v| !v.is_finite()).map(|d| (t, d)))
        {
            let msg = format!(
                "infer_batch chunk {i} has a non-finite action ({} at step {t}, dim {d})",
                chunk[t][d]
            );
            tracing::warn!("{msg}");
            return Err(msg);
        }
    }
    Ok(())
}

fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        s.to_string()
    } else if let Some(s) = p.downcast_ref::<String>() {
        s.clone()
    } else {
        "unknown panic payload".to_string()
    }
}
