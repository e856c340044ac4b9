//! Parity with UWM's own PyTorch `DualNoisePredictionNet` (fixture from
//! `tests/gen_dit_fixture.py`: UWM's code, tiny width, random non-zero weights, f64).

use std::path::Path;

use candle_core::{DType, Device};
use pearl_nn::store::ParamStore;
use pearl_world_model::dit::DualNoisePredictionNet;
use pearl_world_model::UwmConfig;

#[test]
fn dit_forward_matches_uwm_pytorch() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/uwm_dit_tiny.safetensors");
    let t = candle_core::safetensors::load(&path, &dev)?;
    let mut cfg = UwmConfig::small(3);
    cfg.action_len = 2;
    cfg.embed_dim = 16;
    cfg.timestep_embed_dim = 8;
    cfg.num_heads = 2;
    cfg.num_registers = 2;
    cfg.obs_encoder.embed_dim = 6; // 2 views x 2 frames x 6 = global_cond_dim 24
    cfg.latent_condition = false; // UWM's DiT has no current-frame branch
                                  // The fixture's latent geometry: 8 x 8 per frame (an 8x codec at 64 px).
    if let pearl_world_model::CodecConfig::Small(c) = &mut cfg.codec {
        c.widths = vec![32, 64, 64, 64];
    }
    let store = ParamStore::all_frozen(0);
    store.load_tensors(
        t.iter()
            .filter(|(k, _)| k.starts_with("noise_pred_net."))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect(),
    );
    let net = DualNoisePredictionNet::new(&cfg, store.vb(DType::F64, &dev).pp("noise_pred_net"))?;
    assert!(
        store.initialised_names().is_empty(),
        "{:?}",
        store.initialised_names()
    );
    assert!(
        store.unused_loaded().is_empty(),
        "{:?}",
        store.unused_loaded()
    );
    let ta = t["input.action_t"].to_vec1::<f64>()?;
    let to = t["input.next_obs_t"].to_vec1::<f64>()?;
    for train in [true, false] {
        let (a, o) = net.forward(
            &t["input.cond"],
            &t["input.action"],
            &ta,
            &t["input.next_obs"],
            &to,
            train,
        )?;
        let da = (a - &t["output.action"])?
            .abs()?
            .max_all()?
            .to_scalar::<f64>()?;
        let dob = (o - &t["output.next_obs"])?
            .abs()?
            .max_all()?
            .to_scalar::<f64>()?;
        let scale = t["output.next_obs"].abs()?.max_all()?.to_scalar::<f64>()?;
        assert!(scale > 0.1, "fixture output is not trivial");
        eprintln!("train={train}: max abs diff action {da:e}, next_obs {dob:e}");
        assert!(
            da < 1e-7 && dob < 1e-7,
            "train={train}: action {da}, next_obs {dob}"
        );
    }
    Ok(())
}

#[test]
fn eval_transform_matches_torchvision() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/uwm_transform.safetensors");
    let t = candle_core::safetensors::load(&path, &dev)?;
    let y = pearl_world_model::resnet::resize_and_crop(&t["input"], Some(240), Some(224))?;
    let d = (y - &t["output"])?.abs()?.max_all()?.to_scalar::<f32>()?;
    eprintln!("resize 128 -> 240 + centre crop 224 vs torchvision: max abs diff {d:e}");
    // Same interpolation (half-pixel centres, no antialias effect when upsampling); the residue
    // is f32 rounding of the source coordinates.
    assert!(d < 5e-5, "{d}");
    Ok(())
}

/// Needs the 45 MB fixture written by `tests/gen_resnet_fixture.py` (not committed).
#[test]
#[ignore]
fn resnet_matches_uwm_pytorch() -> anyhow::Result<()> {
    let Ok(path) = std::env::var("UWM_RESNET_FIXTURE") else {
        anyhow::bail!("set UWM_RESNET_FIXTURE (see tests/gen_resnet_fixture.py)");
    };
    let dev = Device::Cpu;
    let t = candle_core::safetensors::load(&path, &dev)?;
    let store = ParamStore::all_frozen(0);
    store.load_tensors(
        t.iter()
            .filter(|(k, _)| k.starts_with("obs_encoder."))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect(),
    );
    let cfg = UwmConfig::paper();
    let net = pearl_world_model::resnet::ResNetGn::new(
        &cfg.obs_encoder,
        store
            .vb(DType::F32, &dev)
            .pp("obs_encoder.img_encoder.model"),
    )?;
    assert!(
        store.initialised_names().is_empty(),
        "{:?}",
        store.initialised_names()
    );
    assert!(
        store.unused_loaded().is_empty(),
        "{:?}",
        store.unused_loaded()
    );
    let x = pearl_world_model::resnet::imagenet_normalize(&t["input"])?;
    let y = net.forward(&x)?;
    let d = (y - &t["output"])?.abs()?.max_all()?.to_scalar::<f32>()?;
    let s = t["output"].abs()?.max_all()?.to_scalar::<f32>()?;
    eprintln!("ResNet-18 GN vs UWM/torchvision: max abs diff {d:e} (output scale {s})");
    assert!(d < 1e-4 * s.max(1.0), "{d}");
    Ok(())
}
