//! `PearlPolicy::forward_under_scaled`, the `pearl wm-eval --policy` diagnostic of the rounds'
//! edit at other sizes: scale 1 is the forward itself, scale 0 keeps the initial plan (the K = 0
//! plan from the same draws), and with one round the edit grows linearly with the scale.

use candle_core::{Device, Tensor};
use pearl_model::refine::FutureControl;
use pearl_model::synthetic::{synthetic_input, tiny_config, tiny_policy};
use pearl_model::ForwardOptions;
use pearl_nn::rng::Rng;

fn max_diff(a: &Tensor, b: &Tensor) -> anyhow::Result<f32> {
    Ok((a - b)?.abs()?.max_all()?.to_scalar::<f32>()?)
}

#[test]
fn scaled_write_backs() -> anyhow::Result<()> {
    let mut cfg = tiny_config();
    // A non-zero output projection, so that the rounds edit the plan at step 0.
    cfg.refine.zero_out_proj = false;
    let p = tiny_policy(&cfg)?;
    let x = synthetic_input(&cfg, 2, 5, &mut Rng::new(1), &Device::Cpu)?;
    let run = |k: usize, scale: f64| {
        p.forward_under_scaled(
            FutureControl::Imagined,
            scale,
            &x,
            ForwardOptions::noisy(k, false),
            &mut Rng::new(7),
        )
    };
    // (The action head's zero-initialised output makes every chunk 0 here: compare the plans.)
    let own = p.forward(&x, ForwardOptions::noisy(2, false), &mut Rng::new(7))?;
    let one = run(2, 1.0)?;
    assert_eq!(max_diff(&one.trace.z_final, &own.trace.z_final)?, 0.0);
    let none = run(2, 0.0)?;
    let k0 = p.forward(&x, ForwardOptions::noisy(0, false), &mut Rng::new(7))?;
    assert_eq!(max_diff(&none.trace.z_final, &k0.trace.z_final)?, 0.0);
    assert!(
        max_diff(&one.trace.z_final, &k0.trace.z_final)? > 0.0,
        "the rounds edit"
    );
    let (a, b) = (run(1, 1.0)?.trace, run(1, 3.0)?.trace);
    let edit = |t: &pearl_model::refine::rollout::RefineTrace| &t.z_final - &t.rounds[0].z;
    let (ea, eb) = (edit(&a)?, edit(&b)?);
    let scale = ea.abs()?.max_all()?.to_scalar::<f32>()?;
    assert!(scale > 0.0);
    assert!(max_diff(&(ea * 3.0)?, &eb)? < 1e-5 * scale.max(1.0));
    Ok(())
}
