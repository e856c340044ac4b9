//! Parity with Hugging Face `transformers` on the tiny random checkpoints written by
//! `tools/fixtures/make_backbone_fixtures.py` (f32, max abs error < 1e-4, train and inference).

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use pearl_backbone::hf;
use pearl_backbone::interp::resize_grid;
use pearl_backbone::vit::max_abs_diff;
use pearl_backbone::{Llama, VisionTower};
use pearl_nn::store::ParamStore;

const TOL: f64 = 1e-4;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tools/fixtures/backbone")
}

fn io(name: &str) -> anyhow::Result<std::collections::HashMap<String, Tensor>> {
    hf::read_safetensors(&fixtures().join(name), &Device::Cpu)
}

fn get(m: &std::collections::HashMap<String, Tensor>, k: &str) -> anyhow::Result<Tensor> {
    m.get(k)
        .cloned()
        .ok_or_else(|| anyhow::anyhow!("fixture lacks `{k}`"))
}

#[test]
fn bicubic_resize_matches_torch_interpolate() -> anyhow::Result<()> {
    let m = io("interp_io.safetensors")?;
    let grid = get(&m, "grid")?; // (1, 3, 5, 5)
    let pos = grid.squeeze(0)?.flatten_from(1)?.t()?.contiguous()?; // (25, 3)
    for (oh, ow) in [(7, 9), (3, 4), (5, 5)] {
        for aa in [false, true] {
            let want = get(&m, &format!("out_{oh}x{ow}_aa{}", aa as u8))?
                .squeeze(0)?
                .flatten_from(1)?
                .t()?;
            let got = resize_grid(&pos, (5, 5), (oh, ow), aa)?;
            let e = max_abs_diff(&got, &want)?;
            eprintln!("bicubic {oh}x{ow} antialias={aa}: max abs err {e:.2e}");
            assert!(e < 1e-5, "{oh}x{ow} aa={aa}: {e}");
        }
    }
    Ok(())
}

fn tower(kind: &str) -> anyhow::Result<VisionTower> {
    tower_with(kind, |_| {})
}

fn tower_with(
    kind: &str,
    edit: impl Fn(&mut pearl_backbone::VitConfig),
) -> anyhow::Result<VisionTower> {
    let dev = Device::Cpu;
    let dir = fixtures().join(kind);
    let mut cfg = hf::vit_config_from_hf(&dir.join("config.json"))?;
    edit(&mut cfg);
    let src = dir.join("model.safetensors").display().to_string();
    let raw = hf::read_safetensors(&dir.join("model.safetensors"), &dev)?;
    let mapped = if kind == "dinov2" {
        hf::dinov2_to_timm(raw, "", &src)?
    } else {
        hf::siglip_to_timm(raw, "", &src)?
    };
    let store = ParamStore::all_frozen(0);
    store.load_tensors(mapped);
    let t = VisionTower::new(&cfg, None, store.vb(DType::F32, &dev))?;
    store.require_loaded(|_| true, &src)?;
    Ok(t)
}

fn check_tower(kind: &str, sizes: &[usize]) -> anyhow::Result<()> {
    let t = tower(kind)?;
    let m = io(&format!("{kind}_io.safetensors"))?;
    for s in sizes {
        let px = get(&m, &format!("pixels_{s}"))?;
        let want = get(&m, &format!("hidden_{s}"))?;
        for train in [true, false] {
            let got = t.forward_t(&px, train)?;
            assert_eq!(got.dims(), want.dims());
            let e = max_abs_diff(&got, &want)?;
            eprintln!("{kind} {s}px train={train}: max abs err {e:.2e}");
            assert!(e < TOL, "{kind} {s}px train={train}: {e}");
        }
    }
    Ok(())
}

/// Negative control: the same tower with a wrong detail must miss the reference clearly.
fn error_with(
    kind: &str,
    size: usize,
    edit: impl Fn(&mut pearl_backbone::VitConfig),
) -> anyhow::Result<f64> {
    let t = tower_with(kind, edit)?;
    let m = io(&format!("{kind}_io.safetensors"))?;
    let got = t.forward_t(&get(&m, &format!("pixels_{size}"))?, false)?;
    Ok(max_abs_diff(&got, &get(&m, &format!("hidden_{size}"))?)?)
}

#[test]
fn dinov2_with_registers_second_to_last_layer_matches_transformers() -> anyhow::Result<()> {
    // 16 px = the checkpoint grid; 24 px and 12 px exercise the antialiased bicubic resize.
    check_tower("dinov2", &[16, 24, 12])?;
    let e = error_with("dinov2", 24, |c| c.pos_antialias = false)?;
    eprintln!("dinov2 24px without antialias: {e:.2e}");
    assert!(e > 1e-3);
    let e = error_with("dinov2", 16, |c| {
        c.act = pearl_nn::activation::Activation::GeluTanh
    })?;
    eprintln!("dinov2 16px with tanh GELU: {e:.2e}");
    assert!(e > 1e-4);
    let e = error_with("dinov2", 16, |c| c.eps = 1e-5)?;
    eprintln!("dinov2 16px with eps 1e-5: {e:.2e}");
    Ok(())
}

#[test]
fn siglip_second_to_last_layer_matches_transformers() -> anyhow::Result<()> {
    // 24 px with `interpolate_pos_encoding=True` exercises the plain bicubic resize.
    check_tower("siglip", &[16, 24])?;
    let e = error_with("siglip", 24, |c| c.pos_antialias = true)?;
    eprintln!("siglip 24px with antialias: {e:.2e}");
    assert!(e > 1e-3);
    let e = error_with("siglip", 16, |c| c.layers += 1)?;
    eprintln!("siglip 16px reading the last block instead: {e:.2e}");
    assert!(e > 1e-1);
    Ok(())
}

/// What candle-transformers' `siglip::VisionModel` gives on the same checkpoint: it exposes only
/// the last block after `post_layernorm` (optionally the MAP head), not the second-to-last block
/// OpenVLA reads. Measured here, documented in docs/backbone.md.
#[test]
fn candle_siglip_exposes_only_the_last_layer() -> anyhow::Result<()> {
    use candle_core::Module;
    let dev = Device::Cpu;
    let dir = fixtures().join("siglip");
    let json = std::fs::read_to_string(dir.join("config.json"))?;
    let mut cfg: candle_transformers::models::siglip::VisionConfig = serde_json::from_str(&json)?;
    let raw = hf::read_safetensors(&dir.join("model.safetensors"), &dev)?;
    let m = io("siglip_io.safetensors")?;
    let px = get(&m, "pixels_16")?;
    let want = get(&m, "hidden_16")?;
    let vb = candle_nn::VarBuilder::from_tensors(raw.clone(), DType::F32, &dev);
    let full =
        candle_transformers::models::siglip::VisionModel::new(&cfg, false, vb.pp("vision_model"))?;
    let e_full = max_abs_diff(&full.forward(&px)?, &want)?;
    // Truncating the config to L-1 blocks still applies post_layernorm.
    cfg.num_hidden_layers -= 1;
    let vb = candle_nn::VarBuilder::from_tensors(raw, DType::F32, &dev);
    let cut =
        candle_transformers::models::siglip::VisionModel::new(&cfg, false, vb.pp("vision_model"))?;
    let e_cut = max_abs_diff(&cut.forward(&px)?, &want)?;
    eprintln!("candle siglip vs second-to-last block: full model {e_full:.3}, truncated to L-1 blocks {e_cut:.3}");
    assert!(e_full > 0.1 && e_cut > 0.1);
    Ok(())
}

#[test]
fn llama_with_prefix_lm_mask_matches_transformers() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let dir = fixtures().join("llama");
    let cfg = hf::llama_config_from_hf(&dir.join("config.json"))?;
    assert_eq!(cfg.num_key_value_heads, 2, "fixture exercises GQA");
    let raw = hf::read_safetensors(&dir.join("model.safetensors"), &dev)?;
    let store = ParamStore::all_frozen(0);
    store.load_tensors(hf::llama_to_openvla(raw));
    let llama = Llama::new(
        &cfg,
        None,
        store.vb(DType::F32, &dev).pp("language_model.model"),
    )?;
    store.require_loaded(|_| true, "llama fixture")?;
    let m = io("llama_io.safetensors")?;
    let x = get(&m, "inputs_embeds")?;
    let mask = get(&m, "mask")?;
    let pos = get(&m, "position_ids")?;
    let want = get(&m, "last_hidden_state")?;
    // The fixture's mask is the one PrefixLayout builds (prefix 7, 3 meta-queries, pads [0, 2]).
    let layout = pearl_backbone::PrefixLayout::new(7, 3, &[0, 2]);
    let ours = layout.mask(&dev)?;
    assert_eq!(max_abs_diff(&ours, &mask)?, 0.0);
    let ours_pos = layout.positions(&dev)?;
    assert_eq!(max_abs_diff(&ours_pos, &pos)?, 0.0);
    for train in [true, false] {
        let got = llama.forward_t(&x, Some(&ours), Some(&ours_pos), train)?;
        let e = max_abs_diff(&got, &want)?;
        eprintln!("llama train={train}: max abs err {e:.2e}");
        assert!(e < TOL, "llama train={train}: {e}");
    }
    let ids = get(&m, "ids")?;
    let e = max_abs_diff(&llama.embed_tokens(&ids)?, &get(&m, "ids_embeds")?)?;
    assert_eq!(e, 0.0);
    assert!(
        llama.embed_tokens(&Tensor::new(&[[64u32]], &dev)?).is_err(),
        "out-of-vocab id"
    );
    Ok(())
}

#[test]
fn hf_mapping_names_missing_tensors() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let dir = fixtures().join("siglip");
    let mut raw = hf::read_safetensors(&dir.join("model.safetensors"), &dev)?;
    raw.remove("vision_model.encoder.layers.1.self_attn.k_proj.weight");
    let err = hf::siglip_to_timm(raw, "", "siglip fixture")
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("encoder.layers.1.self_attn.k_proj.weight"),
        "{err}"
    );
    // Keys without the `vision_model.` prefix (transformers 5 layout) map the same way.
    let raw = hf::read_safetensors(&dir.join("model.safetensors"), &dev)?;
    let stripped = raw
        .iter()
        .map(|(k, v)| (k.trim_start_matches("vision_model.").to_string(), v.clone()))
        .collect();
    let a = hf::siglip_to_timm(raw, "", "a")?;
    let b = hf::siglip_to_timm(stripped, "", "b")?;
    assert_eq!(a.len(), b.len());
    Ok(())
}
