//! LLaMA decoder written for PearlVLA (candle-transformers' `llama` returns last-position logits,
//! always applies a causal mask and uses fused ops only). HF weight names under
//! `language_model.model`: `embed_tokens`, `layers.N.{self_attn.{q,k,v,o}_proj,
//! mlp.{gate,up,down}_proj, input_layernorm, post_attention_layernorm}`, `norm`.
//!
//! Takes `inputs_embeds` and an additive attention mask `(B | 1, 1, T, T)`, returns all
//! final-layer hidden states after the final norm. GQA; RoPE in HF's `rotate_half` layout
//! (`pearl_nn::fused::rope`, with a backward, in train mode; candle's fused `rotary_emb::rope`, the same half-split layout,
//! in inference).

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};
use pearl_nn::attention::{merge_heads, scaled_dot_product, split_heads};
use pearl_nn::fused::{rope, swiglu};
use pearl_nn::linear::{Linear, LoraConfig};
use pearl_nn::norm::RmsNorm;

use crate::config::LlamaConfig;

/// RoPE tables for given positions: `(cos, sin)`, each `(B, T, head_dim / 2)`.
pub fn rope_tables(
    positions: &Tensor,
    head_dim: usize,
    theta: f64,
    dtype: DType,
) -> Result<(Tensor, Tensor)> {
    let half = head_dim / 2;
    let inv: Vec<f32> = (0..half)
        .map(|i| (1.0 / theta.powf((2 * i) as f64 / head_dim as f64)) as f32)
        .collect();
    let dev = positions.device();
    let inv = Tensor::from_vec(inv, (1, 1, half), dev)?;
    let pos = positions.to_dtype(DType::F32)?.unsqueeze(D::Minus1)?; // (B, T, 1)
    let freqs = pos.broadcast_mul(&inv)?;
    Ok((freqs.cos()?.to_dtype(dtype)?, freqs.sin()?.to_dtype(dtype)?))
}

fn apply_rope(x: &Tensor, cos: &Tensor, sin: &Tensor, train: bool) -> Result<Tensor> {
    if train {
        rope(x, cos, sin)
    } else {
        candle_nn::rotary_emb::rope(&x.contiguous()?, &cos.contiguous()?, &sin.contiguous()?)
    }
}

/// `(B, KV, T, Dh) -> (B, KV * n_rep, T, Dh)` (each kv head serves `n_rep` query heads).
fn repeat_kv(x: &Tensor, n_rep: usize) -> Result<Tensor> {
    if n_rep == 1 {
        return Ok(x.clone());
    }
    let (b, kv, t, dh) = x.dims4()?;
    x.unsqueeze(2)?
        .broadcast_as((b, kv, n_rep, t, dh))?
        .contiguous()?
        .reshape((b, kv * n_rep, t, dh))
}

#[derive(Clone, Debug)]
struct SelfAttention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    heads: usize,
    kv_heads: usize,
}

impl SelfAttention {
    fn new(cfg: &LlamaConfig, lora: Option<LoraConfig>, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden_size;
        let kv = cfg.head_dim() * cfg.num_key_value_heads;
        Ok(Self {
            q: Linear::with_lora(d, d, false, lora, vb.pp("q_proj"))?,
            k: Linear::with_lora(d, kv, false, lora, vb.pp("k_proj"))?,
            v: Linear::with_lora(d, kv, false, lora, vb.pp("v_proj"))?,
            o: Linear::with_lora(d, d, false, lora, vb.pp("o_proj"))?,
            heads: cfg.num_attention_heads,
            kv_heads: cfg.num_key_value_heads,
        })
    }

    fn forward_t(
        &self,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let q = split_heads(&self.q.forward(x)?, self.heads)?.contiguous()?;
        let k = split_heads(&self.k.forward(x)?, self.kv_heads)?.contiguous()?;
        let v = split_heads(&self.v.forward(x)?, self.kv_heads)?;
        let q = apply_rope(&q, cos, sin, train)?;
        let k = apply_rope(&k, cos, sin, train)?;
        let rep = self.heads / self.kv_heads;
        let k = repeat_kv(&k, rep)?;
        let v = repeat_kv(&v.contiguous()?, rep)?;
        let y = scaled_dot_product(&q, &k, &v, mask, train)?;
        self.o.forward(&merge_heads(&y)?)
    }

    fn merge_lora(&self) -> Result<Self> {
        Ok(Self {
            q: self.q.merge()?,
            k: self.k.merge()?,
            v: self.v.merge()?,
            o: self.o.merge()?,
            heads: self.heads,
            kv_heads: self.kv_heads,
        })
    }
}

#[derive(Clone, Debug)]
struct SwiGlu {
    gate: Linear,
    up: Linear,
    down: Linear,
}

impl SwiGlu {
    fn new(cfg: &LlamaConfig, lora: Option<LoraConfig>, vb: VarBuilder) -> Result<Self> {
        let (d, i) = (cfg.hidden_size, cfg.intermediate_size);
        Ok(Self {
            gate: Linear::with_lora(d, i, false, lora, vb.pp("gate_proj"))?,
            up: Linear::with_lora(d, i, false, lora, vb.pp("up_proj"))?,
            down: Linear::with_lora(i, d, false, lora, vb.pp("down_proj"))?,
        })
    }
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.down
            .forward(&swiglu(&self.gate.forward(x)?, &self.up.forward(x)?)?)
    }
    fn merge_lora(&self) -> Result<Self> {
        Ok(Self {
            gate: self.gate.merge()?,
            up: self.up.merge()?,
            down: self.down.merge()?,
        })
    }
}

#[derive(Clone, Debug)]
struct DecoderLayer {
    input_layernorm: RmsNorm,
    self_attn: SelfAttention,
    post_attention_layernorm: RmsNorm,
    mlp: SwiGlu,
}

impl DecoderLayer {
    fn new(cfg: &LlamaConfig, lora: Option<LoraConfig>, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden_size;
        Ok(Self {
            input_layernorm: RmsNorm::new(d, cfg.rms_norm_eps, vb.pp("input_layernorm"))?,
            self_attn: SelfAttention::new(cfg, lora, vb.pp("self_attn"))?,
            post_attention_layernorm: RmsNorm::new(
                d,
                cfg.rms_norm_eps,
                vb.pp("post_attention_layernorm"),
            )?,
            mlp: SwiGlu::new(cfg, lora, vb.pp("mlp"))?,
        })
    }

    fn forward_t(
        &self,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let h = self.input_layernorm.forward_t(x, train)?;
        let x = (x + self.self_attn.forward_t(&h, cos, sin, mask, train)?)?;
        let h = self.post_attention_layernorm.forward_t(&x, train)?;
        &x + self.mlp.forward(&h)?
    }

    fn merge_lora(&self) -> Result<Self> {
        Ok(Self {
            input_layernorm: self.input_layernorm.clone(),
            self_attn: self.self_attn.merge_lora()?,
            post_attention_layernorm: self.post_attention_layernorm.clone(),
            mlp: self.mlp.merge_lora()?,
        })
    }
}

/// The LLaMA decoder stack (HF `LlamaModel`): `vb` points at `language_model.model`.
#[derive(Clone, Debug)]
pub struct Llama {
    cfg: LlamaConfig,
    embed_tokens: Tensor,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
}

impl Llama {
    pub fn new(cfg: &LlamaConfig, lora: Option<LoraConfig>, vb: VarBuilder) -> Result<Self> {
        let embed_tokens = vb.pp("embed_tokens").get_with_hints(
            (cfg.vocab_size, cfg.hidden_size),
            "weight",
            Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| DecoderLayer::new(cfg, lora, vb.pp(format!("layers.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            embed_tokens,
            layers,
            norm: RmsNorm::new(cfg.hidden_size, cfg.rms_norm_eps, vb.pp("norm"))?,
        })
    }

    pub fn config(&self) -> &LlamaConfig {
        &self.cfg
    }

    /// Token embeddings `(B, L) -> (B, L, hidden)`; ids outside the vocabulary are an error.
    pub fn embed_tokens(&self, ids: &Tensor) -> Result<Tensor> {
        let ids = ids.to_dtype(DType::U32)?;
        let flat = ids.flatten_all()?;
        if flat.elem_count() > 0 {
            let max = flat.max(0)?.to_scalar::<u32>()?;
            if max as usize >= self.cfg.vocab_size {
                candle_core::bail!(
                    "token id {max} is outside the vocabulary ({})",
                    self.cfg.vocab_size
                );
            }
        }
        let e = self.embed_tokens.index_select(&flat, 0)?;
        let mut shape = ids.dims().to_vec();
        shape.push(self.cfg.hidden_size);
        e.reshape(shape)
    }

    /// `inputs_embeds`: (B, T, hidden); `mask`: additive, broadcastable to (B, 1, T, T) (None:
    /// full attention); `positions`: (B, T) or (1, T) RoPE positions (None: `0..T`). Returns the
    /// final hidden states (B, T, hidden) after the final norm.
    pub fn forward_t(
        &self,
        inputs_embeds: &Tensor,
        mask: Option<&Tensor>,
        positions: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let (b, t, d) = inputs_embeds.dims3()?;
        if d != self.cfg.hidden_size {
            candle_core::bail!(
                "inputs_embeds width {d} != hidden_size {}",
                self.cfg.hidden_size
            );
        }
        let pos = match positions {
            Some(p) => p.clone(),
            None => default_positions(t, inputs_embeds.device())?,
        };
        let pos = if pos.dim(0)? == b {
            pos
        } else {
            pos.broadcast_as((b, t))?.contiguous()?
        };
        let (cos, sin) = rope_tables(
            &pos,
            self.cfg.head_dim(),
            self.cfg.rope_theta,
            inputs_embeds.dtype(),
        )?;
        let mut h = inputs_embeds.clone();
        for l in &self.layers {
            h = l.forward_t(&h, &cos, &sin, mask, train)?;
        }
        self.norm.forward_t(&h, train)
    }

    /// Inference copy with every LoRA adapter folded in.
    pub fn merge_lora(&self) -> Result<Self> {
        Ok(Self {
            cfg: self.cfg.clone(),
            embed_tokens: self.embed_tokens.clone(),
            layers: self
                .layers
                .iter()
                .map(|l| l.merge_lora())
                .collect::<Result<_>>()?,
            norm: self.norm.clone(),
        })
    }
}

/// `(1, T)` positions `0..T` as f32.
pub fn default_positions(t: usize, dev: &Device) -> Result<Tensor> {
    Tensor::arange(0u32, t as u32, dev)?
        .to_dtype(DType::F32)?
        .unsqueeze(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vit::max_abs_diff;
    use pearl_nn::fused::rope_composite;
    use pearl_nn::rng::Rng;

    #[test]
    fn fused_rope_matches_rotate_half() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let x = Rng::new(1).randn((2, 3, 5, 8), DType::F32, &dev)?;
        let pos = Tensor::from_vec(
            vec![0f32, 1., 2., 3., 4., 3., 7., 9., 10., 11.],
            (2, 5),
            &dev,
        )?;
        let (c, s) = rope_tables(&pos, 8, 10000.0, DType::F32)?;
        let a = rope_composite(&x, &c, &s)?;
        let b = candle_nn::rotary_emb::rope(&x, &c, &s)?;
        assert!(max_abs_diff(&a, &b)? < 1e-5);
        // The interleaved variant is a different layout.
        let i = candle_nn::rotary_emb::rope_i(&x, &c, &s)?;
        assert!(max_abs_diff(&a, &i)? > 1e-2);
        Ok(())
    }
}
