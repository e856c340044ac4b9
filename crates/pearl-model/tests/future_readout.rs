//! The auxiliary future readout (`refine::future_readout`): built only when its loss weight is
//! set, and trained through a stop-gradient at the imagined future, so its loss reaches the
//! FutureEncoder and the readout (with finite-difference-exact gradients) and nothing upstream
//! of `o_k`: not the plan, the world query, RefineNet or the trunk.

use candle_core::{DType, Device, Tensor};
use pearl_model::params::trainable_sft;
use pearl_model::refine::future_readout::is_readout;
use pearl_model::synthetic::synthetic_input;
use pearl_model::{ForwardOptions, PearlConfig, PearlPolicy};
use pearl_nn::gradcheck::check_var;
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;

fn cfg(lambda: f64) -> PearlConfig {
    let mut c = PearlConfig::small().with_dims(4, 4).with_vocab(64);
    c.backbone.llm.num_hidden_layers = 1;
    c.training.lambda_future_readout = lambda;
    c
}

fn build(cfg: &PearlConfig, dtype: DType) -> anyhow::Result<(ParamStore, PearlPolicy)> {
    let store = ParamStore::new(0, trainable_sft);
    let policy = PearlPolicy::new(cfg, store.vb(dtype, &Device::Cpu))?;
    Ok((store, policy))
}

#[test]
fn the_readout_exists_only_with_its_weight() -> anyhow::Result<()> {
    let (store, policy) = build(&cfg(0.0), DType::F32)?;
    assert!(policy.refinement().future_readout.is_none());
    assert!(store.vars().iter().all(|(n, _)| !is_readout(n)));
    let (store, policy) = build(&cfg(0.5), DType::F32)?;
    assert!(policy.refinement().future_readout.is_some());
    assert!(store.vars().iter().any(|(n, _)| is_readout(n)));
    // Configs written before the field read as "no readout".
    let mut v = serde_json::to_value(PearlConfig::small().training)?;
    v.as_object_mut()
        .ok_or_else(|| anyhow::anyhow!("TrainingConfig is not a JSON object"))?
        .remove("lambda_future_readout");
    let t: pearl_model::config::TrainingConfig = serde_json::from_value(v)?;
    assert_eq!(t.lambda_future_readout, 0.0);
    assert!(cfg(f64::NAN).validate().is_err() && cfg(-1.0).validate().is_err());
    Ok(())
}

#[test]
fn the_readout_trains_the_future_encoder_through_a_stop_gradient() -> anyhow::Result<()> {
    let cfg = cfg(1.0);
    let (store, policy) = build(&cfg, DType::F64)?;
    let dev = Device::Cpu;
    let mut rng = Rng::new(3);
    let x = synthetic_input(&cfg, 2, 4, &mut rng, &dev)?;
    let x = pearl_model::PolicyInput {
        images: x.images.to_dtype(DType::F64)?,
        proprio: x.proprio.to_dtype(DType::F64)?,
        ..x
    };
    let target = rng.randn(
        (2, cfg.action_head.horizon, cfg.action_head.action_dim),
        DType::F64,
        &dev,
    )?;
    // Non-zero edits, so that round 1's future depends on RefineNet (through the plan).
    for (name, v) in store.vars() {
        if name.starts_with("refine_net.out_proj") {
            store.set_var(&name, &(rng.randn(v.shape(), DType::F64, &dev)? * 0.05)?)?;
        }
    }
    let loss = || -> candle_core::Result<Tensor> {
        let out = policy.forward(&x, ForwardOptions::noisy(2, true), &mut Rng::new(11))?;
        let reads = policy.refinement().read_futures(&out.trace, true)?;
        assert_eq!(reads.len(), 2);
        let mut l = Tensor::zeros((), DType::F64, &dev)?;
        for r in &reads {
            l = (l + (r - &target)?.sqr()?.mean_all()?)?;
        }
        Ok(l)
    };
    let vars = store.vars();
    let checked = [
        "future_encoder.readout.proj.weight",
        "future_encoder.input_proj.weight",
    ];
    let mut seen = 0;
    for (name, var) in vars.iter().filter(|(n, _)| checked.contains(&n.as_str())) {
        let c = check_var(name, var, 3, 1e-5, &loss)?;
        assert!(
            c.max_rel_err < 1e-3 && c.analytic.iter().any(|g| g.abs() > 1e-9),
            "{c:?}"
        );
        seen += 1;
    }
    assert_eq!(seen, checked.len());
    let grads = loss()?.backward()?;
    for (name, v) in &vars {
        let upstream = [
            "plan_projector.",
            "composer.",
            "refine_net.",
            "meta_queries.",
        ]
        .iter()
        .any(|p| name.starts_with(p));
        if !upstream {
            continue;
        }
        if let Some(g) = grads.get(v.as_tensor()) {
            let m = g.abs()?.max_all()?.to_scalar::<f64>()?;
            assert_eq!(m, 0.0, "{name}: the readout's loss leaked past o_k");
        }
    }
    Ok(())
}
