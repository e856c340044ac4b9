//! Hugging Face `transformers` checkpoints -> OpenVLA / timm names, so the same tower and decoder
//! code serves OpenVLA's checkpoint and HF's `Dinov2WithRegistersModel`, `SiglipVisionModel` and
//! `LlamaModel` (used by the parity fixtures).
//!
//! - DINOv2-with-registers: q/k/v are concatenated into `attn.qkv`; HF's position table has a cls
//!   row, which timm's `no_embed_class` layout folds into `cls_token` (`cls + pos[0]`), keeping
//!   `pos[1:]` as `pos_embed`; `layer_scaleN.lambda1` -> `lsN.scale_factor`.
//! - SigLIP: keys with or without the `vision_model.` prefix (transformers 5 may drop it);
//!   `self_attn.out_proj` -> `attn.proj`; the MAP `head.*` is dropped (unused).
//! - LLaMA: `LlamaModel` keys (`embed_tokens`, `layers.N...`, `norm`) or `LlamaForCausalLM`
//!   keys (`model.` prefix, `lm_head`).

use std::collections::HashMap;
use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use candle_core::{Device, Tensor};
use pearl_nn::activation::Activation;
use serde_json::Value;

use crate::config::{LlamaConfig, VitConfig};

type Tensors = HashMap<String, Tensor>;

fn take(t: &mut Tensors, k: &str, source: &str) -> Result<Tensor> {
    t.remove(k)
        .ok_or_else(|| anyhow!("missing tensor `{k}` in {source}"))
}

fn layer_indices(t: &Tensors, prefix: &str) -> Vec<usize> {
    let mut v: Vec<usize> = t
        .keys()
        .filter_map(|k| k.strip_prefix(prefix)?.split('.').next()?.parse().ok())
        .collect();
    v.sort_unstable();
    v.dedup();
    v
}

fn cat_rows(parts: [Tensor; 3]) -> Result<Tensor> {
    Ok(Tensor::cat(&parts, 0)?)
}

/// `Dinov2WithRegistersModel` state dict -> timm names under `out_prefix` (e.g.
/// `"vision_backbone.featurizer."`).
pub fn dinov2_to_timm(mut t: Tensors, out_prefix: &str, source: &str) -> Result<Tensors> {
    let mut out = Tensors::new();
    let o = |k: &str| format!("{out_prefix}{k}");
    let pos = take(&mut t, "embeddings.position_embeddings", source)?;
    let n = pos.dim(1)?;
    let cls = take(&mut t, "embeddings.cls_token", source)?;
    out.insert(o("cls_token"), cls.broadcast_add(&pos.narrow(1, 0, 1)?)?);
    out.insert(o("pos_embed"), pos.narrow(1, 1, n - 1)?.contiguous()?);
    if let Some(r) = t.remove("embeddings.register_tokens") {
        out.insert(o("reg_token"), r);
    }
    for s in ["weight", "bias"] {
        out.insert(
            o(&format!("patch_embed.proj.{s}")),
            take(
                &mut t,
                &format!("embeddings.patch_embeddings.projection.{s}"),
                source,
            )?,
        );
    }
    for i in layer_indices(&t, "encoder.layer.") {
        let hp = format!("encoder.layer.{i}.");
        let tp = format!("blocks.{i}.");
        for s in ["weight", "bias"] {
            let qkv = ["query", "key", "value"]
                .map(|n| take(&mut t, &format!("{hp}attention.attention.{n}.{s}"), source));
            let [q, k, v] = qkv;
            out.insert(o(&format!("{tp}attn.qkv.{s}")), cat_rows([q?, k?, v?])?);
            out.insert(
                o(&format!("{tp}attn.proj.{s}")),
                take(&mut t, &format!("{hp}attention.output.dense.{s}"), source)?,
            );
            for m in ["norm1", "norm2", "mlp.fc1", "mlp.fc2"] {
                out.insert(
                    o(&format!("{tp}{m}.{s}")),
                    take(&mut t, &format!("{hp}{m}.{s}"), source)?,
                );
            }
        }
        for j in [1, 2] {
            if let Some(l) = t.remove(&format!("{hp}layer_scale{j}.lambda1")) {
                out.insert(o(&format!("{tp}ls{j}.scale_factor")), l);
            }
        }
    }
    for s in ["weight", "bias"] {
        if let Some(x) = t.remove(&format!("layernorm.{s}")) {
            out.insert(o(&format!("norm.{s}")), x);
        }
    }
    Ok(out)
}

/// `SiglipVisionModel` state dict (with or without `vision_model.`) -> timm names.
pub fn siglip_to_timm(t: Tensors, out_prefix: &str, source: &str) -> Result<Tensors> {
    let mut t: Tensors = t
        .into_iter()
        .map(|(k, v)| {
            (
                k.strip_prefix("vision_model.")
                    .map(str::to_string)
                    .unwrap_or(k),
                v,
            )
        })
        .collect();
    let mut out = Tensors::new();
    let o = |k: &str| format!("{out_prefix}{k}");
    let pos = take(&mut t, "embeddings.position_embedding.weight", source)?;
    out.insert(o("pos_embed"), pos.unsqueeze(0)?);
    for s in ["weight", "bias"] {
        out.insert(
            o(&format!("patch_embed.proj.{s}")),
            take(&mut t, &format!("embeddings.patch_embedding.{s}"), source)?,
        );
    }
    for i in layer_indices(&t, "encoder.layers.") {
        let hp = format!("encoder.layers.{i}.");
        let tp = format!("blocks.{i}.");
        for s in ["weight", "bias"] {
            let [q, k, v] = ["q", "k", "v"]
                .map(|n| take(&mut t, &format!("{hp}self_attn.{n}_proj.{s}"), source));
            out.insert(o(&format!("{tp}attn.qkv.{s}")), cat_rows([q?, k?, v?])?);
            out.insert(
                o(&format!("{tp}attn.proj.{s}")),
                take(&mut t, &format!("{hp}self_attn.out_proj.{s}"), source)?,
            );
            for (h, m) in [
                ("layer_norm1", "norm1"),
                ("layer_norm2", "norm2"),
                ("mlp.fc1", "mlp.fc1"),
                ("mlp.fc2", "mlp.fc2"),
            ] {
                out.insert(
                    o(&format!("{tp}{m}.{s}")),
                    take(&mut t, &format!("{hp}{h}.{s}"), source)?,
                );
            }
        }
    }
    for s in ["weight", "bias"] {
        if let Some(x) = t.remove(&format!("post_layernorm.{s}")) {
            out.insert(o(&format!("norm.{s}")), x);
        }
    }
    Ok(out)
}

/// `LlamaModel` / `LlamaForCausalLM` state dict -> `language_model.model.*` (+ `language_model.lm_head`).
pub fn llama_to_openvla(t: Tensors) -> Tensors {
    t.into_iter()
        .map(|(k, v)| {
            let k = if let Some(rest) = k.strip_prefix("model.") {
                format!("language_model.model.{rest}")
            } else if k.starts_with("lm_head.") {
                format!("language_model.{k}")
            } else {
                format!("language_model.model.{k}")
            };
            (k, v)
        })
        .collect()
}

/// Read a safetensors file (errors name the file).
pub fn read_safetensors(path: &Path, dev: &Device) -> Result<Tensors> {
    candle_core::safetensors::load(path, dev)
        .with_context(|| format!("cannot read safetensors file {}", path.display()))
}

fn read_json(path: &Path) -> Result<Value> {
    let s =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&s).with_context(|| format!("{} is not valid JSON", path.display()))
}

fn get_usize(v: &Value, k: &str, path: &Path) -> Result<usize> {
    v.get(k)
        .and_then(Value::as_u64)
        .map(|x| x as usize)
        .ok_or_else(|| anyhow!("{}: missing integer field `{k}`", path.display()))
}

fn get_f64(v: &Value, k: &str) -> Option<f64> {
    v.get(k).and_then(Value::as_f64)
}

fn act_from_hf(name: &str, path: &Path) -> Result<Activation> {
    Ok(match name {
        "gelu" => Activation::Gelu,
        "gelu_pytorch_tanh" | "gelu_new" | "gelu_fast" => Activation::GeluTanh,
        "silu" | "swish" => Activation::Silu,
        "relu" => Activation::Relu,
        other => bail!("{}: unsupported hidden_act `{other}`", path.display()),
    })
}

/// `VitConfig` from an HF `Dinov2WithRegistersConfig` / `SiglipVisionConfig` `config.json`.
pub fn vit_config_from_hf(path: &Path) -> Result<VitConfig> {
    let v = read_json(path)?;
    let v = v.get("vision_config").cloned().unwrap_or(v);
    let model_type = v.get("model_type").and_then(Value::as_str).unwrap_or("");
    let hidden = get_usize(&v, "hidden_size", path)?;
    let dino = model_type.starts_with("dinov2");
    let mlp = match v.get("intermediate_size").and_then(Value::as_u64) {
        Some(m) => m as usize,
        None => (hidden as f64 * get_f64(&v, "mlp_ratio").unwrap_or(4.0)) as usize,
    };
    let act = act_from_hf(
        v.get("hidden_act")
            .and_then(Value::as_str)
            .unwrap_or("gelu"),
        path,
    )?;
    Ok(VitConfig {
        hidden,
        layers: get_usize(&v, "num_hidden_layers", path)?,
        heads: get_usize(&v, "num_attention_heads", path)?,
        mlp,
        patch: get_usize(&v, "patch_size", path)?,
        image_size: get_usize(&v, "image_size", path)?,
        num_registers: if dino {
            v.get("num_register_tokens")
                .and_then(Value::as_u64)
                .unwrap_or(0) as usize
        } else {
            0
        },
        has_cls: dino,
        layer_scale: dino,
        act,
        eps: get_f64(&v, "layer_norm_eps").unwrap_or(1e-6),
        attn_pool: false,
        pos_antialias: dino,
    })
}

/// `LlamaConfig` from an HF `config.json` (`rope_theta` at top level or, in transformers 5,
/// inside `rope_parameters`; only the default RoPE type is supported).
pub fn llama_config_from_hf(path: &Path) -> Result<LlamaConfig> {
    let v = read_json(path)?;
    let rope = v
        .get("rope_parameters")
        .or_else(|| v.get("rope_scaling"))
        .filter(|r| !r.is_null());
    if let Some(r) = rope {
        let ty = r
            .get("rope_type")
            .or_else(|| r.get("type"))
            .and_then(Value::as_str)
            .unwrap_or("default");
        if ty != "default" {
            bail!("{}: rope_type `{ty}` is not supported", path.display());
        }
    }
    let theta = get_f64(&v, "rope_theta")
        .or_else(|| rope.and_then(|r| get_f64(r, "rope_theta")))
        .unwrap_or(10000.0);
    let heads = get_usize(&v, "num_attention_heads", path)?;
    let hidden = get_usize(&v, "hidden_size", path)?;
    if let Some(hd) = v.get("head_dim").and_then(Value::as_u64) {
        if hd as usize * heads != hidden {
            bail!(
                "{}: head_dim {hd} * heads {heads} != hidden_size {hidden} (unsupported)",
                path.display()
            );
        }
    }
    Ok(LlamaConfig {
        hidden_size: hidden,
        intermediate_size: get_usize(&v, "intermediate_size", path)?,
        num_hidden_layers: get_usize(&v, "num_hidden_layers", path)?,
        num_attention_heads: heads,
        num_key_value_heads: v
            .get("num_key_value_heads")
            .and_then(Value::as_u64)
            .map(|x| x as usize)
            .unwrap_or(heads),
        rms_norm_eps: get_f64(&v, "rms_norm_eps").unwrap_or(1e-6),
        rope_theta: theta,
        vocab_size: get_usize(&v, "vocab_size", path)?,
        bos_token_id: v.get("bos_token_id").and_then(Value::as_u64).unwrap_or(1) as u32,
        pad_token_id: v.get("pad_token_id").and_then(Value::as_u64).unwrap_or(0) as u32,
    })
}
