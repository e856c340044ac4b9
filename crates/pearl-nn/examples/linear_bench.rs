//! Times the fused linear layer (`pearl_nn::fused::linear`, forward and input-gradient
//! backward) on the small preset's layer shapes over a range of row counts, single-threaded.
//! `PEARL_FUSED` picks the kernels, so the direct small-row GEMM is compared with the `gemm`
//! crate's packed kernel by two runs:
//!
//! ```text
//! RAYON_NUM_THREADS=1 cargo run --release -p pearl-nn --example linear_bench
//! RAYON_NUM_THREADS=1 PEARL_FUSED=linear cargo run --release -p pearl-nn --example linear_bench
//! ```
//!
//! Prints one line per (rows, d_out, d_in): median microseconds of the forward pass and of
//! forward + backward with a frozen weight (the input gradient only, `dy W`).

use std::time::Instant;

use candle_core::{DType, Device, Var};
use pearl_nn::rng::Rng;

/// (d_out, d_in) of the small preset's linear layers: attention in / out (width 128), the MLP
/// up / down (ratio 4), the backbone LLM's MLP (344), and one attention head's shapes (a 40-token
/// sequence, head width 32: the forward is `Q K^T`'s product, the input gradient `P V`'s).
const LAYERS: [(usize, usize); 6] = [
    (384, 128),
    (128, 128),
    (512, 128),
    (128, 512),
    (344, 128),
    (40, 32),
];
const ROWS: [usize; 10] = [1, 2, 4, 8, 12, 16, 24, 32, 48, 64];

fn median_us(mut f: impl FnMut() -> candle_core::Result<()>) -> candle_core::Result<f64> {
    let mut times = Vec::new();
    for _ in 0..3 {
        f()?;
    }
    for _ in 0..15 {
        let t = Instant::now();
        for _ in 0..20 {
            f()?;
        }
        times.push(t.elapsed().as_secs_f64() * 1e6 / 20.0);
    }
    times.sort_by(f64::total_cmp);
    Ok(times[times.len() / 2])
}

fn main() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let mut rng = Rng::new(0);
    println!(
        "PEARL_FUSED={}",
        std::env::var("PEARL_FUSED").unwrap_or_else(|_| "(unset: all)".into())
    );
    println!("rows  d_out  d_in  forward_us  fwd+bwd_us");
    for (n, k) in LAYERS {
        let w = (rng.randn((n, k), DType::F32, &dev)? * 0.05)?;
        let b = (rng.randn(n, DType::F32, &dev)? * 0.05)?;
        for m in ROWS {
            let x = Var::from_tensor(&rng.randn((m, k), DType::F32, &dev)?)?;
            let fwd = median_us(|| pearl_nn::fused::linear(x.as_tensor(), &w, Some(&b)).map(drop))?;
            let both = median_us(|| {
                let y = pearl_nn::fused::linear(x.as_tensor(), &w, Some(&b))?;
                y.sum_all()?.backward().map(drop)
            })?;
            println!("{m:4}  {n:5}  {k:4}  {fwd:10.2}  {both:10.2}");
        }
    }
    Ok(())
}
