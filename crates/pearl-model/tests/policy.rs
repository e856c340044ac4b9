//! End-to-end behaviour of the small-preset policy: shapes, zero-init, K = 0 vs K > 0, the
//! write-back equation, determinism, and gradients reaching every trainable parameter.

use candle_core::{DType, Device, Tensor};
use pearl_model::params::trainable_sft;
use pearl_model::synthetic::{synthetic_input, synthetic_window};
use pearl_model::{ForwardOptions, PearlConfig, PearlPolicy};
use pearl_nn::gradcheck::{check_var, dead_gradients};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;

fn tiny_cfg() -> PearlConfig {
    // The small preset, shrunk further so f64 finite differences stay fast.
    let mut c = PearlConfig::small().with_dims(4, 4).with_vocab(64);
    c.backbone.llm.num_hidden_layers = 2;
    c
}

fn build(cfg: &PearlConfig, seed: u64, dtype: DType) -> anyhow::Result<(ParamStore, PearlPolicy)> {
    let store = ParamStore::new(seed, trainable_sft);
    let policy = PearlPolicy::new(cfg, store.vb(dtype, &Device::Cpu))?;
    Ok((store, policy))
}

/// Give every all-zero trainable tensor (zero-initialised projections, LoRA B) small random
/// values: with them at exactly zero, upstream gradients are zero by construction.
fn perturb_zero_init(store: &ParamStore, seed: u64) -> anyhow::Result<()> {
    let mut rng = Rng::new(seed);
    for (name, v) in store.vars() {
        let t = v.as_tensor();
        if t.abs()?
            .max_all()?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()?
            == 0.0
        {
            let r = (rng.randn(t.shape(), t.dtype(), t.device())? * 0.05)?;
            store.set_var(&name, &r)?;
        }
    }
    Ok(())
}

fn max_abs(t: &Tensor) -> anyhow::Result<f64> {
    Ok(t.abs()?
        .max_all()?
        .to_dtype(DType::F64)?
        .to_scalar::<f64>()?)
}

#[test]
fn zero_init_head_and_refine_residual() -> anyhow::Result<()> {
    let cfg = tiny_cfg();
    let (_, policy) = build(&cfg, 0, DType::F32)?;
    let mut rng = Rng::new(1);
    let x = synthetic_input(&cfg, 2, 5, &mut rng, &Device::Cpu)?;
    let out = policy.forward(
        &x,
        ForwardOptions {
            k: 4,
            train: false,
            plan_noise: true,
        },
        &mut rng,
    )?;
    assert_eq!(out.actions.dims(), &[2, cfg.action_head.horizon, 4]);
    assert_eq!(
        max_abs(&out.actions)?,
        0.0,
        "zero-initialised final projection"
    );
    for r in &out.trace.rounds {
        assert_eq!(max_abs(&r.delta)?, 0.0, "RefineNet residual starts at zero");
    }
    Ok(())
}

#[test]
fn k_rounds_follow_the_write_back_equation() -> anyhow::Result<()> {
    let cfg = tiny_cfg();
    let (store, policy) = build(&cfg, 0, DType::F32)?;
    perturb_zero_init(&store, 9)?;
    let x = synthetic_input(&cfg, 2, 5, &mut Rng::new(1), &Device::Cpu)?;
    let k0 = policy.forward(
        &x,
        ForwardOptions {
            k: 0,
            train: false,
            plan_noise: false,
        },
        &mut Rng::new(2),
    )?;
    assert!(k0.trace.rounds.is_empty());
    assert_eq!(
        max_abs(&(&k0.trace.z_final - &k0.trace.z_tilde0)?)?,
        0.0,
        "K = 0 decodes z_0"
    );
    let k4 = policy.forward(
        &x,
        ForwardOptions {
            k: 4,
            train: false,
            plan_noise: false,
        },
        &mut Rng::new(2),
    )?;
    assert_eq!(k4.trace.rounds.len(), 4);
    let sched = &policy.refinement().schedule;
    for (k, r) in k4.trace.rounds.iter().enumerate() {
        let next = k4
            .trace
            .rounds
            .get(k + 1)
            .map(|n| n.z.clone())
            .unwrap_or(k4.trace.z_final.clone());
        let expect = (&r.z + (&r.delta * sched.write_back(k))?)?;
        assert!(max_abs(&(next - expect)?)? < 1e-6);
        assert!(max_abs(&r.delta)? > 0.0);
    }
    let d = max_abs(&(&k4.actions - &k0.actions)?)?;
    assert!(d > 1e-6, "refinement changes the actions ({d})");
    // The world queries move with the plan: q_0 != q_3.
    assert!(max_abs(&(&k4.trace.rounds[0].q - &k4.trace.rounds[3].q)?)? > 0.0);
    assert!(policy
        .forward(
            &x,
            ForwardOptions {
                k: 5,
                train: false,
                plan_noise: false
            },
            &mut Rng::new(2)
        )
        .is_err());
    Ok(())
}

#[test]
fn same_seed_same_actions() -> anyhow::Result<()> {
    let cfg = tiny_cfg();
    let run = |seed: u64| -> anyhow::Result<Vec<f32>> {
        let (store, policy) = build(&cfg, 3, DType::F32)?;
        perturb_zero_init(&store, 4)?;
        let x = synthetic_input(&cfg, 1, 5, &mut Rng::new(5), &Device::Cpu)?;
        let out = policy.forward(
            &x,
            ForwardOptions {
                k: 2,
                train: false,
                plan_noise: true,
            },
            &mut Rng::new(seed),
        )?;
        Ok(out.actions.flatten_all()?.to_vec1::<f32>()?)
    };
    assert_eq!(run(7)?, run(7)?);
    assert_ne!(
        run(7)?,
        run(8)?,
        "the plan noise and rollout template come from the seed"
    );
    Ok(())
}

#[test]
fn fused_inference_matches_differentiable_path() -> anyhow::Result<()> {
    let cfg = tiny_cfg();
    let (store, policy) = build(&cfg, 0, DType::F32)?;
    perturb_zero_init(&store, 1)?;
    let x = synthetic_input(&cfg, 2, 5, &mut Rng::new(1), &Device::Cpu)?;
    let a = policy.forward(
        &x,
        ForwardOptions {
            k: 2,
            train: false,
            plan_noise: true,
        },
        &mut Rng::new(2),
    )?;
    let b = policy.forward(
        &x,
        ForwardOptions {
            k: 2,
            train: true,
            plan_noise: true,
        },
        &mut Rng::new(2),
    )?;
    let d = max_abs(&(&a.actions - &b.actions)?)?;
    assert!(d < 1e-4, "{d}");
    Ok(())
}

/// SFT-style loss: action MSE (x25) plus the mean over rounds of MSE(q_k, q*).
fn sft_like_loss(
    policy: &PearlPolicy,
    cfg: &PearlConfig,
    seed: u64,
    dtype: DType,
    align_weight: f64,
) -> candle_core::Result<Tensor> {
    let dev = Device::Cpu;
    let mut rng = Rng::new(seed);
    let x = synthetic_input(cfg, 2, 4, &mut rng, &dev).map_err(candle_core::Error::wrap)?;
    let x = pearl_model::PolicyInput {
        images: x.images.to_dtype(dtype)?,
        proprio: x.proprio.to_dtype(dtype)?,
        ..x
    };
    let window = synthetic_window(cfg, 2, &mut rng, &dev)?.to_dtype(dtype)?;
    let target = rng.randn(
        (2, cfg.action_head.horizon, cfg.action_head.action_dim),
        dtype,
        &dev,
    )?;
    let out = policy.forward(
        &x,
        ForwardOptions {
            k: 2,
            train: true,
            plan_noise: true,
        },
        &mut rng,
    )?;
    let q_star = policy.teacher_condition(&window)?;
    let mse = ((&out.actions - &target)?.sqr()?.mean_all()? * 25.0)?;
    let mut align = Tensor::zeros((), dtype, &dev)?;
    for q in out.trace.queries() {
        align = (align + (&q - &q_star)?.sqr()?.mean_all()?)?;
    }
    mse + (align * (align_weight / out.trace.rounds.len() as f64))?
}

#[test]
fn every_trainable_parameter_gets_a_gradient() -> anyhow::Result<()> {
    let cfg = tiny_cfg();
    let (store, policy) = build(&cfg, 0, DType::F32)?;
    perturb_zero_init(&store, 2)?;
    let loss = sft_like_loss(&policy, &cfg, 11, DType::F32, 1.0)?;
    let vars = store.vars();
    assert!(vars.len() > 100, "{} trainable tensors", vars.len());
    let dead = dead_gradients(&loss, &vars)?;
    assert!(
        dead.is_empty(),
        "parameters without a usable gradient: {dead:?}"
    );
    // Frozen parts are plain tensors: the backbone base and the world model are not Vars.
    assert!(vars.iter().all(|(n, _)| trainable_sft(n)));
    assert!(store
        .frozen()
        .iter()
        .any(|(n, _)| n.starts_with("world_model.")));
    Ok(())
}

#[test]
fn gradients_match_finite_differences() -> anyhow::Result<()> {
    let cfg = tiny_cfg();
    let (store, policy) = build(&cfg, 0, DType::F64)?;
    perturb_zero_init(&store, 2)?;
    let loss = || sft_like_loss(&policy, &cfg, 11, DType::F64, 1.0);
    let vars = store.vars();
    // One tensor from each stage of the data flow, including ones whose gradient only arrives
    // through the frozen world model (the projectors and the composer's beta).
    let picks = [
        "language_model.model.layers.0.self_attn.q_proj.lora_A.weight",
        "proprio_encoder.input_proj.weight",
        "meta_queries.tokens",
        "visual_projector.attn.q_proj.weight",
        "plan_projector.attn.v_proj.weight",
        "composer.beta",
        "future_encoder.input_proj.weight",
        "refine_net.layers.0.adaLN_modulation.1.weight",
        "action_head.out_proj.weight",
    ];
    for name in picks {
        let (_, var) = vars
            .iter()
            .find(|(n, _)| n == name)
            .ok_or_else(|| anyhow::anyhow!("no var {name}"))?;
        let c = check_var(name, var, 2, 1e-5, &loss)?;
        assert!(c.max_rel_err < 1e-3, "{name}: {c:?}");
        assert!(
            c.analytic.iter().any(|g| *g != 0.0),
            "{name}: zero gradient"
        );
    }
    Ok(())
}

/// With the teacher-alignment weight at 0, the plan projector and the composer still learn: the
/// action loss reaches them only through the frozen world model's rollout
/// (z_k -> q_k -> o_k -> s_k -> delta_k -> z_K -> actions), and that gradient matches finite
/// differences.
#[test]
fn plan_projector_learns_from_the_action_loss_alone() -> anyhow::Result<()> {
    let cfg = tiny_cfg();
    let (store, policy) = build(&cfg, 0, DType::F64)?;
    perturb_zero_init(&store, 2)?;
    let loss = || sft_like_loss(&policy, &cfg, 11, DType::F64, 0.0);
    let vars = store.vars();
    for name in ["plan_projector.attn.v_proj.weight", "composer.beta"] {
        let (_, var) = vars
            .iter()
            .find(|(n, _)| n == name)
            .ok_or_else(|| anyhow::anyhow!("no var {name}"))?;
        let c = check_var(name, var, 3, 1e-5, &loss)?;
        assert!(c.max_rel_err < 1e-3, "{name}: {c:?}");
        assert!(
            c.analytic.iter().any(|g| g.abs() > 1e-12),
            "{name}: no gradient from the action loss"
        );
    }
    Ok(())
}

/// The small preset trains its whole backbone (`training.train_backbone`): every backbone
/// weight must then get a usable gradient too (no fused op without a backward on the path).
#[test]
fn full_backbone_training_reaches_every_backbone_weight() -> anyhow::Result<()> {
    let mut cfg = tiny_cfg();
    cfg.training.train_backbone = true;
    let store = ParamStore::new(0, pearl_model::params::sft_rule(&cfg));
    let policy = PearlPolicy::new(&cfg, store.vb(DType::F32, &Device::Cpu))?;
    perturb_zero_init(&store, 2)?;
    let loss = sft_like_loss(&policy, &cfg, 11, DType::F32, 1.0)?;
    let vars = store.vars();
    assert!(vars
        .iter()
        .any(|(n, _)| pearl_model::params::is_backbone(n) && !n.contains("lora")));
    let dead = dead_gradients(&loss, &vars)?;
    assert!(
        dead.is_empty(),
        "backbone weights without a gradient: {dead:?}"
    );
    Ok(())
}
