//! `pearl info --preset openvla-7b` against paper Table 6 (LoRA within 10%, the rest within 30%).

use pearl_model::info::param_counts;
use pearl_model::PearlConfig;

#[test]
fn paper_preset_matches_table_6() -> anyhow::Result<()> {
    let c = param_counts(&PearlConfig::openvla_7b())?;
    let paper = [
        ("lora", 55e6, 0.10),
        ("proprio_encoder", 2e6, 0.30),
        ("visual_projector", 2e6, 0.30),
        ("plan_projector", 2e6, 0.30),
        ("future_encoder", 14e6, 0.30),
        ("refine_net", 59e6, 0.30),
        ("action_head", 27e6, 0.30),
        ("meta_queries_and_composer", 0.06e6, 0.30),
    ];
    for (k, want, tol) in paper {
        let got = c[k] as f64;
        assert!(
            ((got - want) / want).abs() <= tol,
            "{k}: {got} vs paper {want}"
        );
    }
    // The frozen parts are billions / hundreds of millions.
    assert!(
        c["backbone_frozen"] > 7_000_000_000,
        "{}",
        c["backbone_frozen"]
    );
    assert!(
        c["world_model_frozen"] > 100_000_000,
        "{}",
        c["world_model_frozen"]
    );
    Ok(())
}

/// The small preset trains its backbone: `pearl info` counts it as trained, not frozen.
#[test]
fn small_preset_counts_its_backbone_as_trained() -> anyhow::Result<()> {
    let cfg = pearl_model::PearlConfig::small();
    let v = pearl_model::info::info_json(&cfg)?;
    let p = &v["params"];
    assert_eq!(p["backbone_frozen"], 0);
    let trained = p["backbone_trained"].as_u64().unwrap_or(0);
    assert!(trained > 0);
    assert!(p["trainable_total"].as_u64().unwrap_or(0) > trained);
    Ok(())
}
