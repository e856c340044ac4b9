//! `pearl bench`: policy-query latency and effective throughput `H * 1000 / latency`, shaped
//! like paper Table 8, with the share of time in backbone / world model / RefineNet (+ the
//! FutureEncoder and composer) / action head.

use std::path::PathBuf;
use std::time::Instant;

use candle_core::{DType, Device};
use clap::Args;
use pearl_model::params::trainable_sft;
use pearl_model::synthetic::synthetic_input;
use pearl_model::{PearlConfig, PearlPolicy};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use pearl_runtime::Policy;

#[derive(Args)]
pub struct BenchArgs {
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Timed queries per setting (after 2 warm-up queries).
    #[arg(long, default_value_t = 10)]
    pub iters: usize,
    /// Rounds to measure.
    #[arg(long, value_delimiter = ',', default_value = "0,1,2,4")]
    pub k: Vec<usize>,
    /// Chunk lengths to measure.
    #[arg(long, value_delimiter = ',', default_value = "8,20")]
    pub horizon: Vec<usize>,
    #[arg(long, value_delimiter = ',', default_value = "1,8")]
    pub batch: Vec<usize>,
    /// Time supervised training steps instead of queries: forward with the differentiable ops,
    /// `25 * action MSE`, backward through the frozen world model, global-norm clipping and the
    /// fused AdamW update of every SFT-trainable tensor (the teacher condition and the DCT /
    /// alignment terms are left out, as in `benches/torch_policy/torch_policy.py --train`).
    #[arg(long)]
    pub train: bool,
    /// Time this checkpoint's policy (a run directory or its `checkpoint/`) instead of freshly
    /// initialised `--preset` weights; its own chunk length is measured (`--horizon` unused).
    #[arg(long, conflicts_with = "train")]
    pub checkpoint: Option<PathBuf>,
}

#[derive(Default, Clone, Copy)]
struct Split {
    backbone: f64,
    world_model: f64,
    refine: f64,
    head: f64,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// One inference query, timed per stage (same computation as `PearlPolicy::forward`).
fn timed_query(
    policy: &PearlPolicy,
    input: &pearl_model::PolicyInput,
    k: usize,
    rng: &mut Rng,
) -> anyhow::Result<Split> {
    let mut s = Split::default();
    let t = Instant::now();
    let (z_vis, z_tilde0) = policy.encode(input, false)?;
    let loop_ = policy.refinement();
    let eps = rng.randn(z_tilde0.shape(), DType::F32, z_tilde0.device())?;
    let mut z = loop_.schedule.init_plan(&z_tilde0, &eps)?;
    let _ = z.flatten_all()?.get(0)?.to_scalar::<f32>()?;
    s.backbone = ms(t);
    let t = Instant::now();
    let q_anchor = loop_.composer.anchor(&z_vis, false)?;
    let noise = policy.rollout_noise(z.dim(0)?, rng, DType::F32)?;
    s.refine += ms(t);
    let wm = policy.world_model().as_ref();
    for r in 0..k {
        let t = Instant::now();
        let q = loop_.composer.query(&q_anchor, &z, r, false)?;
        s.refine += ms(t);
        let t = Instant::now();
        let o = loop_.imagine(wm, &q, &noise, false)?;
        let _ = o.flatten_all()?.get(0)?.to_scalar::<f32>()?;
        s.world_model += ms(t);
        let t = Instant::now();
        let summary = loop_.summarize(&o, false)?;
        let delta = loop_.residual(&z_vis, &z, &summary, r, false)?;
        z = loop_.schedule.write_back_update(&z, &delta, r)?;
        let _ = z.flatten_all()?.get(0)?.to_scalar::<f32>()?;
        s.refine += ms(t);
    }
    let t = Instant::now();
    let a = policy.action_head().forward_t(&z, false)?;
    let _ = a.flatten_all()?.get(0)?.to_scalar::<f32>()?;
    s.head = ms(t);
    Ok(s)
}

fn pct(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((v.len() - 1) as f64 * q).round() as usize;
    v[i]
}

/// Median and p90 wall time (ms) of SFT-style training steps (see [`BenchArgs::train`]).
fn train_steps(cfg: &PearlConfig, k: usize, b: usize, iters: usize) -> anyhow::Result<(f64, f64)> {
    let dev = Device::Cpu;
    let store = ParamStore::new(0, trainable_sft);
    let policy = PearlPolicy::new(cfg, store.vb(DType::F32, &dev))?;
    let vars = store.vars();
    let var_list = pearl_nn::optim::vars_of(&vars);
    let mut opt = pearl_nn::optim::AdamW::new(vars, pearl_nn::optim::AdamWConfig::paper_sft())?;
    let mut rng = Rng::new(1);
    let input = synthetic_input(cfg, b, 16, &mut rng, &dev)?;
    let (h, ad) = (cfg.action_head.horizon, cfg.action_head.action_dim);
    let target = rng.randn((b, h, ad), DType::F32, &dev)?;
    let opts = pearl_model::ForwardOptions {
        k,
        train: true,
        plan_noise: true,
    };
    let mut lat = vec![];
    for i in 0..iters + 1 {
        let t = Instant::now();
        let out = policy.forward(&input, opts, &mut rng)?;
        let loss = (pearl_train::losses::action_mse(&out.actions, &target)? * 25.0)?;
        let mut grads = loss.backward()?;
        pearl_nn::optim::clip_grad_norm(&mut grads, &var_list, 1.0)?;
        opt.step(&grads)?;
        if i > 0 {
            lat.push(ms(t)); // the first step allocates the optimizer state
        }
    }
    Ok((pct(&mut lat, 0.5), pct(&mut lat, 0.9)))
}

pub fn run(a: BenchArgs) -> anyhow::Result<()> {
    let dev = Device::Cpu;
    if a.train {
        println!("| K | H | batch | train step median (ms) | p90 (ms) |");
        println!("|---|---|---|---|---|");
        for &h in &a.horizon {
            let mut cfg = PearlConfig::preset(&a.preset)?;
            cfg.action_head.horizon = h;
            for &k in &a.k {
                for &b in &a.batch {
                    let (med, p90) = train_steps(&cfg, k, b, a.iters.max(1))?;
                    println!("| {k} | {h} | {b} | {med:.1} | {p90:.1} |");
                }
            }
        }
        return Ok(());
    }
    println!("| K | H | batch | latency median (ms) | p90 (ms) | throughput (Hz) | backbone | world model | refine | head |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    // The runtime's policy: the checkpoint's (its own chunk length), or the preset's with
    // chunk length `h`.
    let load = |h: usize| match &a.checkpoint {
        Some(dir) => Policy::from_checkpoint(dir, &dev),
        None => {
            let mut cfg = PearlConfig::preset(&a.preset)?;
            cfg.action_head.horizon = h;
            Policy::random_init(cfg, 0, &dev)
        }
    };
    let horizons = match a.checkpoint {
        Some(_) => &[0][..],
        None => &a.horizon[..],
    };
    for &h in horizons {
        let policy = load(h)?;
        let (cfg, model) = (policy.config(), policy.model());
        let h = cfg.action_head.horizon;
        for &k in &a.k {
            for &b in &a.batch {
                let mut rng = Rng::new(1);
                let input = synthetic_input(cfg, b, 16, &mut rng, &dev)?;
                for _ in 0..2 {
                    timed_query(model, &input, k, &mut rng)?;
                }
                let mut lat = vec![];
                let mut tot = Split::default();
                for _ in 0..a.iters.max(1) {
                    let s = timed_query(model, &input, k, &mut rng)?;
                    lat.push(s.backbone + s.world_model + s.refine + s.head);
                    tot.backbone += s.backbone;
                    tot.world_model += s.world_model;
                    tot.refine += s.refine;
                    tot.head += s.head;
                }
                let sum = tot.backbone + tot.world_model + tot.refine + tot.head;
                let med = pct(&mut lat, 0.5);
                let p90 = pct(&mut lat, 0.9);
                println!(
                    "| {k} | {h} | {b} | {med:.1} | {p90:.1} | {:.1} | {:.0}% | {:.0}% | {:.0}% | {:.0}% |",
                    h as f64 * 1000.0 / med,
                    100.0 * tot.backbone / sum,
                    100.0 * tot.world_model / sum,
                    100.0 * tot.refine / sum,
                    100.0 * tot.head / sum
                );
            }
        }
    }
    println!("\nthroughput = H * 1000 / median latency (actions per second of one client; batch > 1 serves that many clients at once)");
    Ok(())
}
