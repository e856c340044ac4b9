//! Training-step benchmark, the candle side of `benches/torch_step/` (same shapes as
//! `torch_step.py`): a stack of 4 pre-LN `EncoderBlock`s (MLP ratio 4, exact GELU), an MSE loss
//! against a fixed random target, backward, and an AdamW step (lr 1e-4, weight decay 0.01).
//!
//! ```text
//! RAYON_NUM_THREADS=1 cargo run --release -p pearl-train --example step_bench -- \
//!     [--shape small|policy|all] [--iters 10] [--warmup 2] [--opt fused|candle|both] [--json]
//! ```
//! `small`: d=128, T=24, B=32 (4 heads); `policy`: d=768, T=8, B=1 (12 heads). Prints the median
//! milliseconds of forward, backward, optimizer step and their total; `--json` prints one JSON
//! object per (shape, optimizer) line for the interleaved runner.

use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use candle_nn::Optimizer;
use pearl_nn::optim::{AdamW, AdamWConfig};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use pearl_nn::transformer::EncoderBlock;

#[derive(Clone, Copy, Debug)]
struct Shape {
    name: &'static str,
    d: usize,
    t: usize,
    b: usize,
    heads: usize,
}

const SHAPES: [Shape; 2] = [
    Shape {
        name: "small",
        d: 128,
        t: 24,
        b: 32,
        heads: 4,
    },
    Shape {
        name: "policy",
        d: 768,
        t: 8,
        b: 1,
        heads: 12,
    },
];
const LAYERS: usize = 4;

enum Opt {
    Fused(AdamW),
    Candle(candle_nn::AdamW),
}

fn median(xs: &mut [f64]) -> f64 {
    xs.sort_by(|a, b| a.total_cmp(b));
    let n = xs.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        xs[n / 2]
    } else {
        0.5 * (xs[n / 2 - 1] + xs[n / 2])
    }
}

fn run(shape: Shape, opt_name: &str, iters: usize, warmup: usize, json: bool) -> Result<()> {
    let dev = Device::Cpu;
    let store = ParamStore::all_trainable(0);
    let vb = store.vb(DType::F32, &dev);
    let blocks: Vec<EncoderBlock> = (0..LAYERS)
        .map(|i| EncoderBlock::new(shape.d, shape.heads, 4, vb.pp(format!("blocks.{i}"))))
        .collect::<candle_core::Result<_>>()?;
    let params = store.vars();
    let n_params: usize = params.iter().map(|(_, v)| v.elem_count()).sum();
    let mut rng = Rng::new(1);
    let x = rng.randn((shape.b, shape.t, shape.d), DType::F32, &dev)?;
    let target = rng.randn((shape.b, shape.t, shape.d), DType::F32, &dev)?;
    let cfg = AdamWConfig {
        lr: 1e-4,
        weight_decay: 0.01,
        ..AdamWConfig::default()
    };
    let mut opt = match opt_name {
        "fused" => Opt::Fused(AdamW::new(params.clone(), cfg)?),
        "candle" => Opt::Candle(candle_nn::AdamW::new(
            params.iter().map(|(_, v)| v.clone()).collect(),
            candle_nn::ParamsAdamW {
                lr: 1e-4,
                beta1: 0.9,
                beta2: 0.999,
                eps: 1e-8,
                weight_decay: 0.01,
            },
        )?),
        other => bail!("unknown optimizer `{other}` (fused|candle)"),
    };
    let (mut fwd, mut bwd, mut stp, mut tot) = (vec![], vec![], vec![], vec![]);
    let mut last_loss = 0.0;
    for it in 0..warmup + iters {
        let t0 = Instant::now();
        let mut h = x.clone();
        for b in &blocks {
            h = b.forward_t(&h, None, true)?;
        }
        let loss = (h - &target)?.sqr()?.mean_all()?;
        last_loss = loss.to_scalar::<f32>()? as f64;
        let t1 = Instant::now();
        let grads = loss.backward()?;
        let t2 = Instant::now();
        match &mut opt {
            Opt::Fused(o) => o.step(&grads)?,
            Opt::Candle(o) => o.step(&grads)?,
        }
        let t3 = Instant::now();
        if it >= warmup {
            let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
            fwd.push(ms(t0, t1));
            bwd.push(ms(t1, t2));
            stp.push(ms(t2, t3));
            tot.push(ms(t0, t3));
        }
    }
    let (f, b, s, t) = (
        median(&mut fwd),
        median(&mut bwd),
        median(&mut stp),
        median(&mut tot),
    );
    let threads = candle_core::utils::get_num_threads();
    if json {
        println!(
            "{}",
            serde_json::json!({
                "impl": format!("candle-{opt_name}"), "shape": shape.name, "d": shape.d, "t": shape.t,
                "b": shape.b, "params": n_params, "threads": threads, "iters": iters,
                "fwd_ms": f, "bwd_ms": b, "opt_ms": s, "step_ms": t, "loss": last_loss,
            })
        );
    } else {
        println!(
            "candle-{opt_name:6} {:6} d={:<4} T={:<3} B={:<3} params={:>9} threads={threads}: \
             fwd {f:8.2} ms  bwd {b:8.2} ms  opt {s:8.2} ms  step {t:8.2} ms",
            shape.name, shape.d, shape.t, shape.b, n_params
        );
    }
    Ok(())
}

fn main() -> Result<()> {
    let mut shape = "all".to_string();
    let mut opt = "both".to_string();
    let mut iters = 10usize;
    let mut warmup = 2usize;
    let mut json = false;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut val = |name: &str| args.next().with_context(|| format!("{name} needs a value"));
        match a.as_str() {
            "--shape" => shape = val("--shape")?,
            "--opt" => opt = val("--opt")?,
            "--iters" => iters = val("--iters")?.parse().context("--iters")?,
            "--warmup" => warmup = val("--warmup")?.parse().context("--warmup")?,
            "--json" => json = true,
            "-h" | "--help" => {
                println!("step_bench [--shape small|policy|all] [--iters N] [--warmup N] [--opt fused|candle|both] [--json]");
                return Ok(());
            }
            other => bail!("unknown argument `{other}`"),
        }
    }
    let shapes: Vec<Shape> = SHAPES
        .iter()
        .copied()
        .filter(|s| shape == "all" || s.name == shape)
        .collect();
    if shapes.is_empty() {
        bail!("unknown shape `{shape}` (small|policy|all)");
    }
    let opts: Vec<&str> = match opt.as_str() {
        "both" => vec!["fused", "candle"],
        o => vec![o],
    };
    for s in shapes {
        for o in &opts {
            run(s, o, iters, warmup, json)?;
        }
    }
    Ok(())
}
