//! `pearl bench`: policy-query latency and effective throughput `H * 1000 / latency`, shaped
//! like paper Table 8, with the share of time in backbone / world model / RefineNet (+ the
//! FutureEncoder and composer) / action head; or the wall time of supervised training steps.

use std::path::PathBuf;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use pearl_model::params::trainable_sft;
use pearl_model::policy::build_world_model;
use pearl_model::synthetic::synthetic_input;
use pearl_model::{ForwardOptions, PearlConfig, PearlPolicy, PolicyInput};
use pearl_nn::optim::{clip_grad_norm, vars_of, AdamW, AdamWConfig};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use pearl_runtime::Policy;

/// Prompt tokens of the synthetic observations.
const PROMPT_TOKENS: usize = 16;
/// Untimed queries before each setting's timed ones.
const WARMUP_QUERIES: usize = 2;

/// The settings `pearl bench` measures: every (horizon, `K`, batch) combination.
#[derive(Clone, Debug)]
pub struct BenchSpec {
    pub preset: String,
    /// Time this checkpoint's policy (a run directory or its `checkpoint/`) instead of freshly
    /// initialised `preset` weights; its own chunk length is measured (`horizons` unused).
    pub checkpoint: Option<PathBuf>,
    pub ks: Vec<usize>,
    pub horizons: Vec<usize>,
    pub batches: Vec<usize>,
    /// Timed queries (or training steps) per setting, at least 1.
    pub iters: usize,
    pub device: Device,
}

/// Milliseconds per stage of one query, percent of the total ([`QueryTiming::share`]), or
/// GFLOP ([`QueryTiming::gflop`]).
#[derive(Default, Clone, Copy, Debug, PartialEq)]
pub struct StageTimes {
    pub backbone: f64,
    pub world_model: f64,
    pub refine: f64,
    pub head: f64,
}

impl StageTimes {
    pub fn total(&self) -> f64 {
        self.backbone + self.world_model + self.refine + self.head
    }

    fn add(&mut self, o: &StageTimes) {
        self.backbone += o.backbone;
        self.world_model += o.world_model;
        self.refine += o.refine;
        self.head += o.head;
    }

    fn percent(&self) -> StageTimes {
        let p = |x: f64| 100.0 * x / self.total();
        StageTimes {
            backbone: p(self.backbone),
            world_model: p(self.world_model),
            refine: p(self.refine),
            head: p(self.head),
        }
    }
}

/// One row of the query table.
#[derive(Clone, Debug, PartialEq)]
pub struct QueryTiming {
    pub k: usize,
    pub horizon: usize,
    pub batch: usize,
    pub median_ms: f64,
    pub p90_ms: f64,
    /// Percent of the summed time of the timed queries in each stage.
    pub share: StageTimes,
    /// GFLOP of one query's matrix products per stage, as the fused kernels count them
    /// (`pearl_nn::fused::flops`; products candle evaluates itself are not counted).
    pub gflop: StageTimes,
}

impl QueryTiming {
    /// Actions per second of one client: `H * 1000 / median latency`.
    pub fn throughput_hz(&self) -> f64 {
        self.horizon as f64 * 1000.0 / self.median_ms
    }
}

/// One row of the training-step table.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainStepTiming {
    pub k: usize,
    pub horizon: usize,
    pub batch: usize,
    pub median_ms: f64,
    pub p90_ms: f64,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// The `q` quantile (nearest rank) of `v`, sorted in place.
fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((v.len() - 1) as f64 * q).round() as usize;
    v[i]
}

/// Waits for `t` (reads one element back to the host), whatever its dtype.
fn sync(t: &Tensor) -> anyhow::Result<()> {
    let _ = t
        .flatten_all()?
        .get(0)?
        .to_dtype(DType::F32)?
        .to_scalar::<f32>()?;
    Ok(())
}

/// Freshly initialised `cfg` weights (seed 0) for a `dtype` benchmark: the policy in `dtype`
/// around a frozen world model kept in f32, as the supervised stage builds it for bf16.
fn mixed_precision_policy(
    cfg: &PearlConfig,
    dtype: DType,
    dev: &Device,
) -> anyhow::Result<(ParamStore, PearlPolicy)> {
    let store = ParamStore::new(0, trainable_sft);
    let wm = build_world_model(cfg, store.vb(DType::F32, dev).pp("world_model"))?;
    let policy = PearlPolicy::with_world_model(cfg, store.vb(dtype, dev), wm)?;
    Ok((store, policy))
}

/// `input` with its images and proprio in `dtype` (the token ids stay integers).
fn input_in(input: PolicyInput, dtype: DType) -> anyhow::Result<PolicyInput> {
    Ok(PolicyInput {
        images: input.images.to_dtype(dtype)?,
        proprio: input.proprio.to_dtype(dtype)?,
        ..input
    })
}

fn check_precision(dtype: DType) -> anyhow::Result<()> {
    anyhow::ensure!(
        matches!(dtype, DType::F32 | DType::BF16),
        "bench precision must be f32 or bf16, got {dtype:?}"
    );
    Ok(())
}

/// Milliseconds and counted GFLOP of one stage of a query.
struct Meter {
    t: Instant,
    flops: u64,
}

impl Meter {
    fn start() -> Self {
        Self {
            t: Instant::now(),
            flops: pearl_nn::fused::flops::gemm_flops(),
        }
    }
    /// Add the time and operations since [`Meter::start`] to `(ms, gflop)`.
    fn stop(self, (ms, gflop): (&mut f64, &mut f64)) {
        *ms += self.t.elapsed().as_secs_f64() * 1e3;
        *gflop += (pearl_nn::fused::flops::gemm_flops() - self.flops) as f64 * 1e-9;
    }
}

/// One inference query, timed per stage (same computation as `PearlPolicy::forward`):
/// (milliseconds, GFLOP) per stage.
fn timed_query(
    policy: &PearlPolicy,
    input: &PolicyInput,
    k: usize,
    rng: &mut Rng,
) -> anyhow::Result<(StageTimes, StageTimes)> {
    let (mut s, mut f) = (StageTimes::default(), StageTimes::default());
    let t = Meter::start();
    let (z_vis, z_tilde0) = policy.encode(input, false)?;
    let loop_ = policy.refinement();
    let eps = rng.randn(z_tilde0.shape(), z_tilde0.dtype(), z_tilde0.device())?;
    let mut z = loop_.schedule.init_plan(&z_tilde0, &eps)?;
    sync(&z)?;
    t.stop((&mut s.backbone, &mut f.backbone));
    let t = Meter::start();
    let q_anchor = loop_.composer.anchor(&z_vis, false)?;
    let noise = policy.rollout_noise(z.dim(0)?, rng, z_vis.dtype())?;
    t.stop((&mut s.refine, &mut f.refine));
    let wm = policy.world_model().as_ref();
    for r in 0..k {
        let t = Meter::start();
        let q = loop_.composer.query(&q_anchor, &z, r, false)?;
        t.stop((&mut s.refine, &mut f.refine));
        let t = Meter::start();
        let o = loop_.imagine(wm, &q, &noise, false)?;
        sync(&o)?;
        t.stop((&mut s.world_model, &mut f.world_model));
        let t = Meter::start();
        let summary = loop_.summarize(&o, false)?;
        let delta = loop_.residual(&z_vis, &z, &summary, r, false)?;
        z = loop_.schedule.write_back_update(&z, &delta, r)?;
        sync(&z)?;
        t.stop((&mut s.refine, &mut f.refine));
    }
    let t = Meter::start();
    let a = policy.action_head().forward_t(&z, false)?;
    sync(&a)?;
    t.stop((&mut s.head, &mut f.head));
    Ok((s, f))
}

/// Query latency of `model` (built for `cfg`, weights in `dtype`) with `k` rounds on batches of
/// `batch` synthetic observations.
fn query_timing(
    cfg: &PearlConfig,
    model: &PearlPolicy,
    dtype: DType,
    k: usize,
    batch: usize,
    iters: usize,
    dev: &Device,
) -> anyhow::Result<QueryTiming> {
    let mut rng = Rng::new(1);
    let input = input_in(
        synthetic_input(cfg, batch, PROMPT_TOKENS, &mut rng, dev)?,
        dtype,
    )?;
    for _ in 0..WARMUP_QUERIES {
        timed_query(model, &input, k, &mut rng)?;
    }
    let mut lat = vec![];
    let mut tot = StageTimes::default();
    let mut gflop = StageTimes::default();
    for _ in 0..iters.max(1) {
        let (s, f) = timed_query(model, &input, k, &mut rng)?;
        lat.push(s.total());
        tot.add(&s);
        gflop = f;
    }
    Ok(QueryTiming {
        k,
        horizon: cfg.action_head.horizon,
        batch,
        median_ms: quantile(&mut lat, 0.5),
        p90_ms: quantile(&mut lat, 0.9),
        share: tot.percent(),
        gflop,
    })
}

/// Every query setting of `spec`, each row handed to `row` as soon as it is measured. The
/// policy is the checkpoint's (its own chunk length), or the preset's at each horizon.
pub fn query_latencies(spec: &BenchSpec, row: impl FnMut(&QueryTiming)) -> anyhow::Result<()> {
    query_latencies_in(spec, DType::F32, row)
}

/// [`query_latencies`] in compute precision `dtype`: `F32`, or `BF16` (freshly initialised
/// weights only: the policy in bf16 around the f32 frozen world model, as bf16 training runs it).
pub fn query_latencies_in(
    spec: &BenchSpec,
    dtype: DType,
    mut row: impl FnMut(&QueryTiming),
) -> anyhow::Result<()> {
    check_precision(dtype)?;
    let dev = &spec.device;
    if dtype != DType::F32 {
        anyhow::ensure!(
            spec.checkpoint.is_none(),
            "bench: a checkpoint is timed in f32 only (drop --precision or --checkpoint)"
        );
        for &h in &spec.horizons {
            let mut cfg = PearlConfig::preset(&spec.preset)?;
            cfg.action_head.horizon = h;
            let (_store, model) = mixed_precision_policy(&cfg, dtype, dev)?;
            for &k in &spec.ks {
                for &b in &spec.batches {
                    row(&query_timing(&cfg, &model, dtype, k, b, spec.iters, dev)?);
                }
            }
        }
        return Ok(());
    }
    let horizons = match spec.checkpoint {
        Some(_) => &[0][..],
        None => &spec.horizons[..],
    };
    for &h in horizons {
        let policy = match &spec.checkpoint {
            Some(dir) => Policy::from_checkpoint(dir, dev)?,
            None => {
                let mut cfg = PearlConfig::preset(&spec.preset)?;
                cfg.action_head.horizon = h;
                Policy::random_init(cfg, 0, dev)?
            }
        };
        for &k in &spec.ks {
            for &b in &spec.batches {
                let (cfg, model) = (policy.config(), policy.model());
                row(&query_timing(cfg, model, dtype, k, b, spec.iters, dev)?);
            }
        }
    }
    Ok(())
}

/// Median and p90 wall time (ms) of SFT-style training steps: forward with the differentiable
/// ops, `25 * action MSE`, backward through the frozen world model, global-norm clipping and the
/// fused AdamW update of every SFT-trainable tensor (the teacher condition and the DCT /
/// alignment terms are left out, as in `benches/torch_policy/torch_policy.py --train`). In
/// `BF16` the policy's weights, activations and gradients are bf16 (the world model, the loss
/// and AdamW's master weights f32), as the supervised stage trains.
fn train_step_times(
    cfg: &PearlConfig,
    k: usize,
    b: usize,
    iters: usize,
    dtype: DType,
    dev: &Device,
) -> anyhow::Result<(f64, f64)> {
    let (store, policy) = if dtype == DType::F32 {
        let store = ParamStore::new(0, trainable_sft);
        let policy = PearlPolicy::new(cfg, store.vb(DType::F32, dev))?;
        (store, policy)
    } else {
        mixed_precision_policy(cfg, dtype, dev)?
    };
    let vars = store.vars();
    let var_list = vars_of(&vars);
    let mut opt = AdamW::new(vars, AdamWConfig::paper_sft())?;
    let mut rng = Rng::new(1);
    let input = input_in(
        synthetic_input(cfg, b, PROMPT_TOKENS, &mut rng, dev)?,
        dtype,
    )?;
    let (h, ad) = (cfg.action_head.horizon, cfg.action_head.action_dim);
    let target = rng.randn((b, h, ad), DType::F32, dev)?;
    let opts = ForwardOptions {
        k,
        train: true,
        plan_noise: true,
    };
    let mut lat = vec![];
    for i in 0..iters + 1 {
        let t = Instant::now();
        let out = policy.forward(&input, opts, &mut rng)?;
        let actions = out.actions.to_dtype(DType::F32)?;
        let loss = (crate::losses::action_mse(&actions, &target)? * 25.0)?;
        let mut grads = loss.backward()?;
        clip_grad_norm(&mut grads, &var_list, 1.0)?;
        opt.step(&grads)?;
        dev.synchronize()?; // the update has run (GPU work is queued)
        if i > 0 {
            lat.push(ms(t)); // the first step allocates the optimizer state
        }
    }
    Ok((quantile(&mut lat, 0.5), quantile(&mut lat, 0.9)))
}

/// Every training-step setting of `spec` (freshly initialised `preset` weights), each row
/// handed to `row` as soon as it is measured.
pub fn train_step_latencies(
    spec: &BenchSpec,
    row: impl FnMut(&TrainStepTiming),
) -> anyhow::Result<()> {
    train_step_latencies_in(spec, DType::F32, row)
}

/// [`train_step_latencies`] in compute precision `dtype` (`F32` or `BF16`).
pub fn train_step_latencies_in(
    spec: &BenchSpec,
    dtype: DType,
    mut row: impl FnMut(&TrainStepTiming),
) -> anyhow::Result<()> {
    check_precision(dtype)?;
    for &h in &spec.horizons {
        let mut cfg = PearlConfig::preset(&spec.preset)?;
        cfg.action_head.horizon = h;
        for &k in &spec.ks {
            for &b in &spec.batches {
                let (median_ms, p90_ms) =
                    train_step_times(&cfg, k, b, spec.iters.max(1), dtype, &spec.device)?;
                row(&TrainStepTiming {
                    k,
                    horizon: h,
                    batch: b,
                    median_ms,
                    p90_ms,
                });
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_and_shares() {
        let mut v = vec![5.0, 1.0, 3.0, 2.0, 4.0];
        assert_eq!(quantile(&mut v, 0.5), 3.0);
        assert_eq!(quantile(&mut v, 0.9), 5.0);
        let s = StageTimes {
            backbone: 1.0,
            world_model: 2.0,
            refine: 1.0,
            head: 0.0,
        };
        assert_eq!(s.percent().world_model, 50.0);
        let q = QueryTiming {
            k: 1,
            horizon: 8,
            batch: 1,
            median_ms: 4.0,
            p90_ms: 5.0,
            share: s,
            gflop: StageTimes::default(),
        };
        assert_eq!(q.throughput_hz(), 2000.0);
    }
}
