//! Our parameter names and shapes for the paper config equal UWM's state_dict
//! (`tests/uwm_state_dict_keys.txt`, derived from UWM's code, see its header). The paper model
//! is built on a `ShapeRecorder` (meta) backend: every parameter is a zero-stride view of one
//! zero, so nothing close to 390M scalars is allocated.

use std::collections::BTreeMap;

use candle_core::{DType, Device};
use pearl_world_model::{ShapeRecorder, Uwm, UwmConfig};

fn expected() -> BTreeMap<String, Vec<usize>> {
    let text = include_str!("uwm_state_dict_keys.txt");
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let (k, s) = l.split_once(' ').expect("name shape");
            let shape = s
                .split(',')
                .map(|d| d.trim().parse::<usize>().expect("dim"))
                .collect();
            (k.to_string(), shape)
        })
        .collect()
}

#[test]
fn paper_parameter_names_equal_uwm_state_dict() -> anyhow::Result<()> {
    let rec = ShapeRecorder::new();
    let _model = Uwm::sdxl(&UwmConfig::paper(), rec.vb(DType::F32, &Device::Cpu))?;
    let ours = rec.shapes();
    let want = expected();
    let missing: Vec<_> = want.keys().filter(|k| !ours.contains_key(*k)).collect();
    let extra: Vec<_> = ours.keys().filter(|k| !want.contains_key(*k)).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "missing {missing:?}\nextra {extra:?}"
    );
    for (k, s) in &want {
        assert_eq!(&ours[k], s, "shape of {k}");
    }
    assert_eq!(want.len(), 454);
    // UWM without its frozen SDXL VAE is the paper's "~300M" model.
    let no_vae: usize = ours
        .iter()
        .filter(|(k, _)| !k.starts_with("obs_encoder.vae."))
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    assert!((300_000_000..320_000_000).contains(&no_vae), "{no_vae}");
    assert_eq!(rec.num_params(), 392_814_006);
    Ok(())
}

#[test]
fn small_preset_has_the_same_dit_layout() -> anyhow::Result<()> {
    let rec = ShapeRecorder::new();
    let cfg = UwmConfig::small(4);
    let _m = Uwm::small(&cfg, rec.vb(DType::F32, &Device::Cpu))?;
    let s = rec.shapes();
    assert_eq!(s["noise_pred_net.pos_embed"], vec![1, 40, 128]);
    assert_eq!(
        s["noise_pred_net.obs_patchifier.patch_encoder.weight"],
        vec![128, 4, 2, 4, 4]
    );
    assert_eq!(
        s["noise_pred_net.blocks.1.adaLN_modulation.1.weight"],
        vec![6 * 128, 256 + 64]
    );
    assert_eq!(s["obs_encoder.img_encoder.model.fc.weight"], vec![64, 128]);
    assert!(!s.contains_key("noise_pred_net.blocks.2.attn.qkv.weight"));
    eprintln!(
        "small preset: {} tensors, {} parameters",
        s.len(),
        rec.num_params()
    );
    Ok(())
}
