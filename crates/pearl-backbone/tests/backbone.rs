//! Prismatic assembly: shapes, padding invariance, LoRA merge, gradients, loading.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use pearl_backbone::vit::max_abs_diff;
use pearl_backbone::{ExtraTokens, PrismaticBackbone, PrismaticConfig};
use pearl_nn::gradcheck::{check_var, dead_gradients};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;

fn lora_store(seed: u64) -> ParamStore {
    ParamStore::new(seed, |n| n.contains("lora_"))
}

/// Move every LoRA B away from zero so the adapters change the output.
fn perturb_lora_b(store: &ParamStore, seed: u64) -> anyhow::Result<()> {
    let mut rng = Rng::new(seed);
    for (name, var) in store.vars_where(|n| n.contains("lora_B")) {
        let v = (rng.randn(var.shape().clone(), DType::F32, var.device())? * 0.05)?;
        store.set_var(&name, &v)?;
    }
    Ok(())
}

struct Inputs {
    images: Tensor,
    text: Tensor,
    extra: ExtraTokens,
}

fn inputs(
    cfg: &PrismaticConfig,
    b: usize,
    cams: usize,
    l: usize,
    p: usize,
    dtype: DType,
) -> anyhow::Result<Inputs> {
    let dev = Device::Cpu;
    let mut rng = Rng::new(11);
    let s = cfg.featurizer.image_size;
    let h = cfg.llm.hidden_size;
    let images = rng.rand((b, cams, 3, s, s), 0.0, 1.0, dtype, &dev)?;
    let ids: Vec<u32> = (0..b * l)
        .map(|_| 2 + rng.below(cfg.llm.vocab_size - 2) as u32)
        .collect();
    let text = Tensor::from_vec(ids, (b, l), &dev)?;
    let proprio = rng.randn((b, p, h), dtype, &dev)?;
    let meta_queries = rng.randn((1, cfg.n_meta_queries, h), dtype, &dev)?;
    Ok(Inputs {
        images,
        text,
        extra: ExtraTokens {
            proprio,
            meta_queries,
        },
    })
}

#[test]
fn small_preset_forward_shape_and_paths_agree() -> anyhow::Result<()> {
    let cfg = PrismaticConfig::small();
    let store = lora_store(1);
    let m = PrismaticBackbone::new(&cfg, store.vb(DType::F32, &Device::Cpu))?;
    let x = inputs(&cfg, 2, 2, 6, 2, DType::F32)?;
    assert_eq!(m.vision_features(&x.images, false)?.dims(), &[2, 128, 128]);
    let a = m.forward_t(&x.images, &x.text, &[6, 4], &x.extra, true)?;
    let b = m.forward_t(&x.images, &x.text, &[6, 4], &x.extra, false)?;
    assert_eq!(a.dims(), &[2, 12, 128]);
    let e = max_abs_diff(&a, &b)?;
    assert!(e < 1e-4, "train vs fused inference: {e}");
    // Bad user input is an error, not a panic.
    assert!(m
        .forward_t(&x.images, &x.text, &[7, 4], &x.extra, false)
        .is_err());
    assert!(m
        .forward_t(&x.images, &x.text, &[6], &x.extra, false)
        .is_err());
    Ok(())
}

#[test]
fn output_does_not_depend_on_text_padding() -> anyhow::Result<()> {
    let cfg = PrismaticConfig::tiny();
    let store = lora_store(2);
    let m = PrismaticBackbone::new(&cfg, store.vb(DType::F32, &Device::Cpu))?;
    perturb_lora_b(&store, 3)?;
    let x = inputs(&cfg, 2, 2, 5, 2, DType::F32)?;
    let padded = m.forward_t(&x.images, &x.text, &[5, 3], &x.extra, true)?;
    // Sample 1 alone, text cut to its 3 real tokens.
    let one = |t: &Tensor| t.narrow(0, 1, 1);
    let extra1 = ExtraTokens {
        proprio: one(&x.extra.proprio)?,
        meta_queries: x.extra.meta_queries.clone(),
    };
    let alone = m.forward_t(
        &one(&x.images)?,
        &x.text.narrow(0, 1, 1)?.narrow(1, 0, 3)?,
        &[],
        &extra1,
        true,
    )?;
    let e = max_abs_diff(&padded.narrow(0, 1, 1)?, &alone)?;
    assert!(e < 1e-5, "padding changed the output by {e}");
    // Changing a padded token id changes nothing; changing a real one does.
    let mut ids = x.text.to_vec2::<u32>()?;
    ids[1][4] = 7;
    let t2 = Tensor::new(ids.clone(), &Device::Cpu)?;
    let e = max_abs_diff(
        &m.forward_t(&x.images, &t2, &[5, 3], &x.extra, true)?,
        &padded,
    )?;
    assert!(e < 1e-6, "{e}");
    ids[1][0] = if ids[1][0] == 5 { 6 } else { 5 };
    let t3 = Tensor::new(ids, &Device::Cpu)?;
    let e = max_abs_diff(
        &m.forward_t(&x.images, &t3, &[5, 3], &x.extra, true)?,
        &padded,
    )?;
    assert!(e > 1e-4, "a real token must matter: {e}");
    Ok(())
}

#[test]
fn meta_queries_are_causal_among_themselves() -> anyhow::Result<()> {
    let cfg = PrismaticConfig::tiny();
    let store = lora_store(4);
    let m = PrismaticBackbone::new(&cfg, store.vb(DType::F32, &Device::Cpu))?;
    let x = inputs(&cfg, 1, 1, 4, 1, DType::F32)?;
    let base = m.forward_t(&x.images, &x.text, &[], &x.extra, false)?;
    // Changing the last meta-query leaves the earlier meta-query outputs unchanged.
    let mq = x.extra.meta_queries.clone();
    let n = cfg.n_meta_queries;
    let last = (mq.narrow(1, n - 1, 1)? + 1.0)?;
    let mq2 = Tensor::cat(&[mq.narrow(1, 0, n - 1)?, last], 1)?;
    let extra2 = ExtraTokens {
        proprio: x.extra.proprio.clone(),
        meta_queries: mq2,
    };
    let out = m.forward_t(&x.images, &x.text, &[], &extra2, false)?;
    assert!(max_abs_diff(&out.narrow(1, 0, n - 1)?, &base.narrow(1, 0, n - 1)?)? < 1e-6);
    assert!(max_abs_diff(&out.narrow(1, n - 1, 1)?, &base.narrow(1, n - 1, 1)?)? > 1e-3);
    Ok(())
}

#[test]
fn merged_lora_matches_adapters() -> anyhow::Result<()> {
    let cfg = PrismaticConfig::small();
    let store = lora_store(5);
    let m = PrismaticBackbone::new(&cfg, store.vb(DType::F32, &Device::Cpu))?;
    perturb_lora_b(&store, 6)?;
    let x = inputs(&cfg, 2, 2, 4, 2, DType::F32)?;
    let merged = m.merge_lora()?;
    assert!(merged.config().lora.is_none());
    let a = m.forward_t(&x.images, &x.text, &[4, 2], &x.extra, false)?;
    let b = merged.forward_t(&x.images, &x.text, &[4, 2], &x.extra, false)?;
    let e = max_abs_diff(&a, &b)?;
    eprintln!("LoRA merge drift (small preset, f32): {e:.2e}");
    assert!(e < 1e-4, "merge drift {e}");
    // The adapters really change the output (B was perturbed).
    let plain = PrismaticBackbone::new(
        &PrismaticConfig {
            lora: None,
            ..cfg.clone()
        },
        store.vb(DType::F32, &Device::Cpu),
    )?;
    let c = plain.forward_t(&x.images, &x.text, &[4, 2], &x.extra, false)?;
    assert!(max_abs_diff(&a, &c)? > 1e-3);
    Ok(())
}

#[test]
fn every_lora_parameter_gets_a_gradient_and_finite_differences_agree() -> anyhow::Result<()> {
    let cfg = PrismaticConfig::tiny();
    let store = lora_store(7);
    let m = PrismaticBackbone::new(&cfg, store.vb(DType::F64, &Device::Cpu))?;
    perturb_lora_b(&store, 8)?;
    let x = inputs(&cfg, 2, 2, 3, 1, DType::F64)?;
    let loss = || {
        m.forward_t(&x.images, &x.text, &[3, 2], &x.extra, true)?
            .sqr()?
            .mean_all()
    };
    let vars = store.vars();
    // 2 towers x 2 blocks x 4 linears + 3 projector + 2 layers x 7 LLaMA linears, A and B each.
    assert_eq!(vars.len(), 2 * (16 + 3 + 14));
    let dead = dead_gradients(&loss()?, &vars)?;
    assert!(dead.is_empty(), "dead LoRA gradients: {dead:?}");
    let pick = [
        "vision_backbone.featurizer.blocks.0.attn.qkv.lora_A.weight",
        "vision_backbone.featurizer.blocks.1.mlp.fc2.lora_B.weight",
        "vision_backbone.fused_featurizer.blocks.0.attn.proj.lora_B.weight",
        "vision_backbone.fused_featurizer.blocks.1.mlp.fc1.lora_A.weight",
        "projector.fc1.lora_A.weight",
        "projector.fc3.lora_B.weight",
        "language_model.model.layers.0.self_attn.q_proj.lora_B.weight",
        "language_model.model.layers.1.self_attn.k_proj.lora_A.weight",
        "language_model.model.layers.1.mlp.down_proj.lora_A.weight",
    ];
    for name in pick {
        let (_, var) = vars
            .iter()
            .find(|(n, _)| n == name)
            .ok_or_else(|| anyhow::anyhow!("no var {name}"))?;
        let c = check_var(name, var, 3, 1e-5, &loss)?;
        assert!(c.max_rel_err < 1e-4, "{name}: {c:?}");
    }
    Ok(())
}

#[test]
fn load_refuses_a_missing_tensor_and_names_it() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let cfg = PrismaticConfig::tiny();
    let src = ParamStore::all_frozen(9);
    let _ = PrismaticBackbone::new(&cfg, src.vb(DType::F32, &dev))?;
    let mut weights: HashMap<String, Tensor> = src
        .frozen()
        .into_iter()
        .filter(|(n, _)| !n.contains("lora_"))
        .collect();
    let dir = tempfile::tempdir()?;
    let full = dir.path().join("full.safetensors");
    candle_core::safetensors::save(&weights, &full)?;
    let (m, store) = PrismaticBackbone::load(&cfg, &[&full], 0, DType::F32, &dev)?;
    assert!(store.vars().iter().all(|(n, _)| n.contains("lora_")));
    let x = inputs(&cfg, 1, 1, 2, 1, DType::F32)?;
    let _ = m.forward_t(&x.images, &x.text, &[], &x.extra, false)?;

    let gone = "language_model.model.layers.1.mlp.up_proj.weight";
    weights.remove(gone);
    let partial = dir.path().join("partial.safetensors");
    candle_core::safetensors::save(&weights, &partial)?;
    let err = PrismaticBackbone::load(&cfg, &[&partial], 0, DType::F32, &dev)
        .unwrap_err()
        .to_string();
    assert!(err.contains(gone), "{err}");
    let err = PrismaticBackbone::load(
        &cfg,
        &[&dir.path().join("nope.safetensors")],
        0,
        DType::F32,
        &dev,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("nope.safetensors"), "{err}");
    Ok(())
}

#[test]
fn bf16_forward_runs_and_stays_close_to_f32() -> anyhow::Result<()> {
    let cfg = PrismaticConfig::tiny();
    let store = lora_store(12);
    let m32 = PrismaticBackbone::new(&cfg, store.vb(DType::F32, &Device::Cpu))?;
    // Same names, same seeded values, cast to bf16 by a second store.
    let s16 = lora_store(12);
    let m16 = PrismaticBackbone::new(&cfg, s16.vb(DType::BF16, &Device::Cpu))?;
    // f32 inputs are cast to the model dtype.
    let x = inputs(&cfg, 2, 2, 3, 1, DType::F32)?;
    let a = m32.forward_t(&x.images, &x.text, &[3, 1], &x.extra, false)?;
    let b = m16.forward_t(&x.images, &x.text, &[3, 1], &x.extra, false)?;
    assert_eq!(b.dtype(), DType::BF16);
    let e = max_abs_diff(&a, &b)?;
    let scale = a.abs()?.max_all()?.to_scalar::<f32>()? as f64;
    assert!(
        e.is_finite() && e < 0.1 * scale,
        "bf16 vs f32: {e} (scale {scale})"
    );
    Ok(())
}
