//! Which parameters train in which stage, and the buckets `pearl info` reports (Table 6).

/// Weight-name prefixes of PearlVLA's own (non-backbone, non-world-model) modules.
pub const PEARL_MODULES: [&str; 9] = [
    "proprio_encoder.",
    "meta_queries.",
    "meta_query_bottleneck.",
    "visual_projector.",
    "plan_projector.",
    "composer.",
    "future_encoder.",
    "refine_net.",
    "action_head.",
];

/// Supervised stage (Sec. 3.4): LoRA adapters and every PearlVLA module train; the backbone's
/// base weights, the world model and the VAE stay frozen.
pub fn trainable_sft(name: &str) -> bool {
    name.contains(".lora_") || PEARL_MODULES.iter().any(|p| name.starts_with(p))
}

/// Weight-name prefixes of the Prismatic backbone (vision towers, projector, LLaMA).
pub const BACKBONE_MODULES: [&str; 3] = ["vision_backbone.", "projector.", "language_model."];

pub fn is_backbone(name: &str) -> bool {
    BACKBONE_MODULES.iter().any(|p| name.starts_with(p))
}

/// The supervised rule of a config: [`trainable_sft`], plus every backbone weight when
/// `training.train_backbone` is set (the small preset, which has no pretrained backbone).
/// These are also the weights a policy checkpoint holds.
pub fn sft_rule(cfg: &crate::PearlConfig) -> impl Fn(&str) -> bool + Send + Sync + Clone + 'static {
    let full = cfg.training.train_backbone;
    move |n: &str| trainable_sft(n) || (full && is_backbone(n))
}

/// Weight-name prefixes of the refinement loop's learned modules (Sec. 3.3): the world-query
/// composer and `P_plan`, the FutureEncoder and RefineNet.
pub const REFINEMENT_MODULES: [&str; 4] = [
    "composer.",
    "plan_projector.",
    "future_encoder.",
    "refine_net.",
];

pub fn is_refinement(name: &str) -> bool {
    REFINEMENT_MODULES.iter().any(|p| name.starts_with(p))
}

/// The weights a supervised run updates: [`sft_rule`], restricted to [`is_refinement`] under
/// `training.refinement_only` (the rest of the policy stays as loaded).
pub fn sft_trainable(
    cfg: &crate::PearlConfig,
) -> impl Fn(&str) -> bool + Send + Sync + Clone + 'static {
    let (rule, only) = (sft_rule(cfg), cfg.training.refinement_only);
    move |n: &str| rule(n) && (!only || is_refinement(n))
}

/// CRG-PRL (App. B.1, Table 7): only RefineNet and FutureEncoder are updated.
pub fn trainable_rl(name: &str) -> bool {
    (name.starts_with("refine_net.") || name.starts_with("future_encoder."))
        && !crate::refine::future_readout::is_readout(name)
}

/// The bucket of `pearl info` a weight belongs to.
pub fn bucket(name: &str) -> &'static str {
    if name.contains(".lora_") {
        return "lora";
    }
    match name.split('.').next().unwrap_or("") {
        "proprio_encoder" => "proprio_encoder",
        "visual_projector" => "visual_projector",
        "plan_projector" => "plan_projector",
        "future_encoder" => "future_encoder",
        "refine_net" => "refine_net",
        "action_head" => "action_head",
        "meta_queries" | "composer" => "meta_queries_and_composer",
        "meta_query_bottleneck" => "meta_query_bottleneck",
        "vision_backbone" | "projector" | "language_model" => "backbone_frozen",
        "world_model" => {
            if name.starts_with("world_model.obs_encoder.vae.") {
                "vae_frozen"
            } else {
                "world_model_frozen"
            }
        }
        _ => "other",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stage_rules() {
        assert!(trainable_sft(
            "language_model.model.layers.0.self_attn.q_proj.lora_A.weight"
        ));
        assert!(!trainable_sft(
            "language_model.model.layers.0.self_attn.q_proj.weight"
        ));
        assert!(!trainable_sft(
            "world_model.noise_pred_net.blocks.0.attn.qkv.weight"
        ));
        assert!(trainable_sft("refine_net.layers.0.mlp.fc1.weight"));
        assert!(trainable_rl("future_encoder.norm.weight"));
        assert!(!trainable_rl("action_head.out_proj.weight"));
        assert_eq!(bucket("composer.beta"), "meta_queries_and_composer");
        assert_eq!(
            bucket("world_model.obs_encoder.vae.decoder.conv_in.weight"),
            "vae_frozen"
        );
    }
}
