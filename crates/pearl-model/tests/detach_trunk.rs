//! `RefineConfig::detach_trunk`: the rounds' edit of the plan passes no gradient into the trunk
//! (meta-queries, backbone, proprio encoder), while the rounds' own modules still train.

use candle_core::{DType, Device, Tensor};
use pearl_model::params::trainable_sft;
use pearl_model::synthetic::synthetic_input;
use pearl_model::{ForwardOptions, PearlConfig, PearlPolicy};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;

/// Largest |gradient| of `sum_k sum(delta_k)` over the variables whose name starts with each
/// prefix (0 where a variable gets none).
fn edit_grads(detach: bool, prefixes: &[&str]) -> anyhow::Result<Vec<f32>> {
    let mut cfg = PearlConfig::small().with_dims(4, 4).with_vocab(64);
    cfg.backbone.llm.num_hidden_layers = 1;
    // A non-zero output projection, so that delta_k depends on its inputs at step 0.
    cfg.refine.zero_out_proj = false;
    cfg.refine.detach_trunk = detach;
    let store = ParamStore::new(0, trainable_sft);
    let p = PearlPolicy::new(&cfg, store.vb(DType::F32, &Device::Cpu))?;
    let x = synthetic_input(&cfg, 2, 5, &mut Rng::new(1), &Device::Cpu)?;
    let opts = ForwardOptions {
        k: 2,
        train: true,
        plan_noise: true,
    };
    let out = p.forward(&x, opts, &mut Rng::new(7))?;
    let deltas: Vec<Tensor> = out.trace.rounds.iter().map(|r| r.delta.clone()).collect();
    let grads = Tensor::stack(&deltas, 0)?.sum_all()?.backward()?;
    prefixes
        .iter()
        .map(|pre| {
            let mut m = 0f32;
            for (_, v) in store.vars_where(|n| n.starts_with(pre)) {
                if let Some(g) = grads.get(v.as_tensor()) {
                    m = m.max(g.abs()?.max_all()?.to_scalar::<f32>()?);
                }
            }
            Ok(m)
        })
        .collect()
}

#[test]
fn detached_rounds_pass_no_gradient_into_the_trunk() -> anyhow::Result<()> {
    let prefixes = ["meta_queries", "refine_net"];
    let attached = edit_grads(false, &prefixes)?;
    let detached = edit_grads(true, &prefixes)?;
    assert!(attached[0] > 0.0, "the rounds reach the trunk by default");
    assert_eq!(detached[0], 0.0, "detached: no gradient into the trunk");
    assert!(
        attached[1] > 0.0 && detached[1] > 0.0,
        "RefineNet trains either way"
    );
    Ok(())
}

#[test]
fn configs_without_the_field_do_not_detach() -> anyhow::Result<()> {
    assert!(!PearlConfig::small().refine.detach_trunk);
    let mut v = serde_json::to_value(PearlConfig::small().refine)?;
    v.as_object_mut()
        .ok_or_else(|| anyhow::anyhow!("RefineConfig is not a JSON object"))?
        .remove("detach_trunk");
    let cfg: pearl_model::refine::RefineConfig = serde_json::from_value(v)?;
    assert!(!cfg.detach_trunk);
    Ok(())
}
