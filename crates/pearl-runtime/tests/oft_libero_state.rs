//! The paper preset's server accepts OpenVLA-OFT's LIBERO observation unmodified: two 224 x 224
//! uint8 cameras and the 8-D float64 state (eef position 3, axis-angle 3, gripper qpos 2) as
//! `observation/state` (docs/architecture.md, "Proprio state"). Built from the config alone:
//! the metadata a server reports does not need the 7B weights.

use pearl_model::config::LIBERO_STATE_DIM;
use pearl_model::PearlConfig;
use pearl_runtime::server_metadata;
use pearl_serve::obs::{parse_request, to_input, History, ParseLimits};
use pearl_serve::wire::{Field, NdArray};

/// What OFT's / openpi's LIBERO client sends: `observation/image`, `observation/wrist_image`
/// (uint8 224 x 224 x 3), `observation/state` (float64), `prompt`.
fn oft_libero_request(state: &[f64]) -> anyhow::Result<Vec<(String, Field)>> {
    let mut map = vec![];
    for (i, name) in ["image", "wrist_image"].iter().enumerate() {
        let pixels = (0..224 * 224 * 3)
            .map(|j| ((j + 7 * i) % 251) as u8)
            .collect();
        let arr = NdArray::new("|u1", vec![224, 224, 3], pixels)?;
        map.push((format!("observation/{name}"), Field::Array(arr)));
    }
    let bytes = state.iter().flat_map(|x| x.to_le_bytes()).collect();
    let arr = NdArray::new("<f8", vec![state.len()], bytes)?;
    map.push(("observation/state".into(), Field::Array(arr)));
    map.push((
        "prompt".into(),
        Field::Str("pick up the alphabet soup and place it in the basket".into()),
    ));
    Ok(map)
}

#[test]
fn paper_preset_takes_the_oft_libero_state_unchanged() -> anyhow::Result<()> {
    let cfg = PearlConfig::openvla_7b();
    assert_eq!(cfg.proprio.state_dim, LIBERO_STATE_DIM);
    let meta = server_metadata(&cfg, 4);
    assert_eq!((meta.state_dim, meta.image_size), (8, 224));
    let lim = ParseLimits {
        max_image_side: 1024,
    };
    // A LIBERO state: eef position, axis-angle, the two finger joints (open: +q, -q).
    let state = [-0.21, 0.03, 1.17, 3.1, -0.02, 0.05, 0.0391, -0.0389];
    let req = parse_request(&oft_libero_request(&state)?, &meta, lim)?;
    let want: Vec<f32> = state.iter().map(|&x| x as f32).collect();
    assert_eq!(
        req.obs.state, want,
        "the state must reach the policy as sent"
    );
    let input = to_input(req, &mut History::new(meta.history));
    assert_eq!(input.images.len(), 2);
    Ok(())
}

#[test]
fn a_7d_state_is_refused_naming_both_sizes() -> anyhow::Result<()> {
    let meta = server_metadata(&PearlConfig::openvla_7b(), 4);
    let lim = ParseLimits {
        max_image_side: 1024,
    };
    let Err(err) = parse_request(&oft_libero_request(&[0.0; 7])?, &meta, lim) else {
        panic!("a 7-D state must be refused");
    };
    let err = err.to_string();
    assert!(err.contains("[8]") && err.contains("[7]"), "{err}");
    Ok(())
}
