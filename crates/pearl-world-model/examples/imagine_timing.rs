//! Forward + backward time of K = 4 action-free rollouts at batch 32 with the `small` preset,
//! as one PearlVLA SFT step calls them (gradients flow through the frozen WM into the
//! condition). `cargo run -p pearl-world-model --example imagine_timing [-- reps batch K]`.

use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use pearl_world_model::{LatentWorldModel, Uwm, UwmConfig};

fn main() -> anyhow::Result<()> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let reps = *args.first().unwrap_or(&5);
    let batch = *args.get(1).unwrap_or(&32);
    let k = *args.get(2).unwrap_or(&4);
    let dev = Device::Cpu;
    let cfg = UwmConfig::small(4);
    let store = ParamStore::all_frozen(0);
    let wm = Uwm::small(&cfg, store.vb(DType::F32, &dev))?;
    let mut rng = Rng::new(1);
    let noise = wm.rollout_noise(batch, &mut rng)?;
    let cond = Var::from_tensor(&rng.randn((batch, cfg.cond_dim()), DType::F32, &dev)?)?;
    let mut fwd = vec![];
    let mut tot = vec![];
    for _ in 0..reps {
        let t0 = Instant::now();
        let mut loss = Tensor::zeros((), DType::F32, &dev)?;
        for r in 0..k {
            let q = (cond.as_tensor() + 0.01 * r as f64)?;
            let o = wm.imagine(&q, &noise, true)?;
            loss = (loss + o.sqr()?.mean_all()?)?;
        }
        let _ = loss.to_scalar::<f32>()?;
        let t1 = Instant::now();
        let g = loss.backward()?;
        let gc = g
            .get(cond.as_tensor())
            .ok_or_else(|| anyhow::anyhow!("no gradient at the condition"))?;
        let _ = gc.abs()?.sum_all()?.to_scalar::<f32>()?;
        fwd.push(t1.duration_since(t0).as_secs_f64());
        tot.push(t0.elapsed().as_secs_f64());
    }
    fwd.sort_by(f64::total_cmp);
    tot.sort_by(f64::total_cmp);
    println!(
        "small preset, {k} x imagine (10 DDIM steps each), batch {batch}: forward median {:.3} s, forward+backward median {:.3} s (min {:.3}, max {:.3}, {reps} reps)",
        fwd[fwd.len() / 2],
        tot[tot.len() / 2],
        tot[0],
        tot[tot.len() - 1]
    );
    Ok(())
}
