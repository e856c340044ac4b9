//! `pearl bench`: policy-query latency and effective throughput `H * 1000 / latency`, shaped
//! like paper Table 8, with the share of time per stage (`pearl_train::bench`).

use std::path::PathBuf;

use clap::Args;
use pearl_train::bench::{query_latencies_in, train_step_latencies_in, BenchSpec};

use super::args::DeviceArg;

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
    /// Time freshly initialised `--preset` weights (what happens without `--checkpoint`; the
    /// flag only says so explicitly).
    #[arg(long, conflicts_with = "checkpoint")]
    pub random_init: bool,
    /// Compute precision: `f32`, or `bf16` (the policy in bf16 around the f32 frozen world
    /// model, as `pearl train --precision bf16` runs it; freshly initialised weights only).
    #[arg(long, default_value = "f32")]
    pub precision: String,
    /// One JSON object per measured setting (a line each) instead of the Markdown table.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub device: DeviceArg,
}

fn precision(name: &str) -> anyhow::Result<candle_core::DType> {
    match name {
        "f32" => Ok(candle_core::DType::F32),
        "bf16" => Ok(candle_core::DType::BF16),
        other => anyhow::bail!("unknown --precision `{other}` (f32 or bf16)"),
    }
}

pub fn run(a: BenchArgs) -> anyhow::Result<()> {
    let dtype = precision(&a.precision)?;
    anyhow::ensure!(
        dtype == candle_core::DType::F32 || a.checkpoint.is_none(),
        "bench: a checkpoint is timed in f32 only (drop --precision or --checkpoint)"
    );
    let (json, prec) = (a.json, a.precision.clone());
    let spec = BenchSpec {
        preset: a.preset,
        checkpoint: a.checkpoint,
        ks: a.k,
        horizons: a.horizon,
        batches: a.batch,
        iters: a.iters,
        device: a.device.device()?,
    };
    let preset = spec.preset.clone();
    if a.train {
        if !json {
            println!("| K | H | batch | train step median (ms) | p90 (ms) |");
            println!("|---|---|---|---|---|");
        }
        return train_step_latencies_in(&spec, dtype, |r| {
            if json {
                let row = serde_json::json!({
                    "kind": "train_step", "preset": preset, "precision": prec,
                    "k": r.k, "horizon": r.horizon, "batch": r.batch,
                    "median_ms": r.median_ms, "p90_ms": r.p90_ms,
                });
                println!("{row}");
                return;
            }
            println!(
                "| {} | {} | {} | {:.1} | {:.1} |",
                r.k, r.horizon, r.batch, r.median_ms, r.p90_ms
            )
        });
    }
    if !json {
        println!("| K | H | batch | latency median (ms) | p90 (ms) | throughput (Hz) | backbone | world model | refine | head | GFLOP (backbone / world model / refine / head) |");
        println!("|---|---|---|---|---|---|---|---|---|---|---|");
    }
    query_latencies_in(&spec, dtype, |r| {
        let (s, f) = (&r.share, &r.gflop);
        if json {
            let row = serde_json::json!({
                "kind": "query", "preset": preset, "precision": prec,
                "k": r.k, "horizon": r.horizon, "batch": r.batch,
                "median_ms": r.median_ms, "p90_ms": r.p90_ms,
                "throughput_hz": r.throughput_hz(),
                "share_percent": {
                    "backbone": s.backbone, "world_model": s.world_model,
                    "refine": s.refine, "head": s.head,
                },
                "gflop": {
                    "total": f.total(), "backbone": f.backbone, "world_model": f.world_model,
                    "refine": f.refine, "head": f.head,
                },
            });
            println!("{row}");
            return;
        }
        println!(
            "| {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.0}% | {:.0}% | {:.0}% | {:.0}% | {:.3} ({:.3} / {:.3} / {:.3} / {:.3}) |",
            r.k,
            r.horizon,
            r.batch,
            r.median_ms,
            r.p90_ms,
            r.throughput_hz(),
            s.backbone,
            s.world_model,
            s.refine,
            s.head,
            f.total(),
            f.backbone,
            f.world_model,
            f.refine,
            f.head
        )
    })?;
    if json {
        return Ok(());
    }
    println!("\nthroughput = H * 1000 / median latency (actions per second of one client; batch > 1 serves that many clients at once)");
    Ok(())
}
