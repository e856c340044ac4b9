//! RefineNet's output-projection init (`RefineConfig::zero_out_proj`): exactly zero by default,
//! so the first update is the identity; PyTorch's default init as an ablation.

use candle_core::Device;
use pearl_model::synthetic::{synthetic_input, tiny_config, tiny_policy};
use pearl_model::{ForwardOptions, PearlConfig};
use pearl_nn::rng::Rng;

fn delta_max(zero_out_proj: bool) -> anyhow::Result<f32> {
    let mut cfg = tiny_config();
    cfg.refine.zero_out_proj = zero_out_proj;
    let p = tiny_policy(&cfg)?;
    let x = synthetic_input(&cfg, 2, 5, &mut Rng::new(1), &Device::Cpu)?;
    let opts = ForwardOptions {
        k: 2,
        train: false,
        plan_noise: true,
    };
    let out = p.forward(&x, opts, &mut Rng::new(7))?;
    let mut m = 0f32;
    for r in &out.trace.rounds {
        m = m.max(r.delta.abs()?.max_all()?.to_scalar::<f32>()?);
    }
    Ok(m)
}

#[test]
fn default_out_proj_starts_at_the_identity_update() -> anyhow::Result<()> {
    assert!(PearlConfig::small().refine.zero_out_proj);
    assert_eq!(delta_max(true)?, 0.0);
    Ok(())
}

#[test]
fn default_init_out_proj_writes_a_nonzero_residual_at_step_0() -> anyhow::Result<()> {
    assert!(delta_max(false)? > 1e-3);
    Ok(())
}

#[test]
fn configs_without_the_field_keep_the_zero_init() -> anyhow::Result<()> {
    let mut v = serde_json::to_value(PearlConfig::small().refine)?;
    v.as_object_mut()
        .ok_or_else(|| anyhow::anyhow!("RefineConfig is not a JSON object"))?
        .remove("zero_out_proj");
    let cfg: pearl_model::refine::RefineConfig = serde_json::from_value(v)?;
    assert!(cfg.zero_out_proj);
    Ok(())
}
