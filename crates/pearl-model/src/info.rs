//! Parameter counts per Table 6 bucket, computed by building the real model in meta mode (no
//! weights allocated, so the 7B preset is counted from the very code that builds it).

use std::collections::BTreeMap;

use candle_core::{DType, Device};
use pearl_nn::store::ParamStore;
use serde_json::{json, Value};

use crate::config::PearlConfig;
use crate::params::{bucket, trainable_sft};
use crate::policy::PearlPolicy;
use crate::refine::schedule::RefineSchedule;

/// Scalars per bucket.
pub fn param_counts(cfg: &PearlConfig) -> anyhow::Result<BTreeMap<String, usize>> {
    let store = ParamStore::meta(trainable_sft);
    let _policy = PearlPolicy::new(cfg, store.vb(DType::F32, &Device::Cpu))?;
    let mut out = BTreeMap::new();
    for (name, shape, _) in store.meta_params() {
        *out.entry(bucket(&name).to_string()).or_insert(0) += shape.iter().product::<usize>();
    }
    Ok(out)
}

/// The JSON of `pearl info --json`.
pub fn info_json(cfg: &PearlConfig) -> anyhow::Result<Value> {
    let counts = param_counts(cfg)?;
    let sched = RefineSchedule::new(&cfg.refine)?;
    let get = |k: &str| counts.get(k).copied().unwrap_or(0);
    // The small preset trains its whole backbone (`training.train_backbone`): count it as
    // trained there, as frozen where LoRA adapts a frozen base (the paper).
    let backbone = get("backbone_frozen");
    let (backbone_frozen, backbone_trained) = if cfg.training.train_backbone {
        (0, backbone)
    } else {
        (backbone, 0)
    };
    let trainable: usize = counts
        .iter()
        .filter(|(k, _)| !k.ends_with("_frozen"))
        .map(|(_, v)| *v)
        .sum::<usize>()
        + backbone_trained;
    Ok(json!({
        "preset": cfg.preset,
        "params": {
            "lora": get("lora"),
            "proprio_encoder": get("proprio_encoder"),
            "visual_projector": get("visual_projector"),
            "plan_projector": get("plan_projector"),
            "future_encoder": get("future_encoder"),
            "refine_net": get("refine_net"),
            "action_head": get("action_head"),
            "meta_queries_and_composer": get("meta_queries_and_composer"),
            "meta_query_bottleneck": get("meta_query_bottleneck"),
            "trainable_total": trainable,
            "backbone_frozen": backbone_frozen,
            "backbone_trained": backbone_trained,
            "world_model_frozen": get("world_model_frozen"),
            "vae_frozen": get("vae_frozen"),
        },
        "schedule": {
            "plan_noise_std": sched.plan_noise_std(),
            "write_back": sched.write_backs(),
            "timesteps": sched.timesteps(),
        },
        "tokens": {
            "meta_queries": cfg.meta_queries.total(),
            "visual": cfg.meta_queries.num_visual,
            "plan": cfg.meta_queries.num_plan,
        },
        "k": cfg.refine.k,
        "horizon": cfg.action_head.horizon,
        "action_dim": cfg.action_head.action_dim,
        "proprio_dim": cfg.proprio.state_dim,
        "proprio_history": cfg.proprio.history,
        "image_size": cfg.image_size,
        "cameras": cfg.cameras,
        "refine_dim": cfg.refine.dim,
        "world_model_condition_dim": cfg.world_model.cond_dim(),
    }))
}
