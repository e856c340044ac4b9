//! Backbone configurations (serde, candle-transformers style) with the `paper()` (OpenVLA-7B)
//! and `small()` (CPU) presets, and parameter counts computed without allocating weights.

use pearl_nn::activation::Activation;
pub use pearl_nn::linear::LoraConfig;
use serde::{Deserialize, Serialize};

/// A timm-style ViT tower: DINOv2-with-registers (`featurizer`) or SigLIP (`fused_featurizer`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VitConfig {
    pub hidden: usize,
    /// Blocks in the checkpoint (the tower reads block `layers - 2`, see [`VitConfig::readout_block`]).
    pub layers: usize,
    pub heads: usize,
    pub mlp: usize,
    pub patch: usize,
    /// Image size the checkpoint's `pos_embed` grid was made for (`(image_size / patch)^2` rows).
    pub image_size: usize,
    pub num_registers: usize,
    pub has_cls: bool,
    /// LayerScale (`ls1/ls2.scale_factor`, DINOv2).
    pub layer_scale: bool,
    pub act: Activation,
    pub eps: f64,
    /// SigLIP's timm `attn_pool` (MAP head) exists in the checkpoint (unused: counted only).
    #[serde(default)]
    pub attn_pool: bool,
    /// Bicubic position-grid resize with `antialias=True` (HF DINOv2-with-registers and timm's
    /// `resample_abs_pos_embed`) or without (HF SigLIP).
    #[serde(default)]
    pub pos_antialias: bool,
}

impl VitConfig {
    /// DINOv2 ViT-L/14 with 4 registers (timm `vit_large_patch14_reg4_dinov2`, OpenVLA's
    /// `featurizer`): timm's default exact GELU and LayerNorm eps 1e-6.
    pub fn dinov2_vit_l_reg4() -> Self {
        Self {
            hidden: 1024,
            layers: 24,
            heads: 16,
            mlp: 4096,
            patch: 14,
            image_size: 224,
            num_registers: 4,
            has_cls: true,
            layer_scale: true,
            act: Activation::Gelu,
            eps: 1e-6,
            attn_pool: false,
            pos_antialias: true,
        }
    }

    /// SigLIP So400m/14 (timm `vit_so400m_patch14_siglip_224`, OpenVLA's `fused_featurizer`):
    /// 27 blocks, MLP `int(1152 * 3.7362) = 4304`. timm builds it with its default `nn.GELU`
    /// (exact) and no override in OpenVLA (`timm_override_act_layers = [None, None]`); the HF
    /// `SiglipVisionModel` uses tanh GELU instead (set `act` accordingly when loading HF weights).
    pub fn siglip_so400m() -> Self {
        Self {
            hidden: 1152,
            layers: 27,
            heads: 16,
            mlp: 4304,
            patch: 14,
            image_size: 224,
            num_registers: 0,
            has_cls: false,
            layer_scale: false,
            act: Activation::Gelu,
            eps: 1e-6,
            attn_pool: true,
            pos_antialias: false,
        }
    }

    /// Small DINOv2-like tower: 64 px, patch 8, hidden 64, 3 blocks, 4 heads, cls + 4 registers.
    pub fn small_dino() -> Self {
        Self {
            hidden: 64,
            layers: 3,
            heads: 4,
            mlp: 256,
            patch: 8,
            image_size: 64,
            num_registers: 4,
            has_cls: true,
            layer_scale: true,
            act: Activation::Gelu,
            eps: 1e-6,
            attn_pool: false,
            pos_antialias: true,
        }
    }

    /// Small SigLIP-like tower: 64 px, patch 8, hidden 64, 3 blocks, 4 heads, tanh GELU.
    pub fn small_siglip() -> Self {
        Self {
            hidden: 64,
            layers: 3,
            heads: 4,
            mlp: 256,
            patch: 8,
            image_size: 64,
            num_registers: 0,
            has_cls: false,
            layer_scale: false,
            act: Activation::GeluTanh,
            eps: 1e-6,
            attn_pool: false,
            pos_antialias: false,
        }
    }

    /// Index of the block whose output is read (second-to-last, as OpenVLA's
    /// `get_intermediate_layers(n={len(blocks) - 2})`).
    pub fn readout_block(&self) -> usize {
        self.layers.saturating_sub(2)
    }

    /// Blocks that are actually built and run (`0..=readout_block`).
    pub fn blocks_used(&self) -> usize {
        self.readout_block() + 1
    }

    pub fn grid(&self) -> usize {
        self.image_size / self.patch.max(1)
    }

    pub fn num_patches(&self) -> usize {
        self.grid() * self.grid()
    }

    pub fn prefix_tokens(&self) -> usize {
        self.has_cls as usize + self.num_registers
    }

    fn block_params(&self) -> usize {
        let d = self.hidden;
        let ls = if self.layer_scale { 2 * d } else { 0 };
        4 * d // norm1, norm2
            + (d * 3 * d + 3 * d) + (d * d + d) // qkv, proj
            + (d * self.mlp + self.mlp) + (self.mlp * d + d) // fc1, fc2
            + ls
    }

    fn block_lora(&self, lora: &LoraConfig) -> usize {
        let d = self.hidden;
        lora.params(d, 3 * d)
            + lora.params(d, d)
            + lora.params(d, self.mlp)
            + lora.params(self.mlp, d)
    }

    /// timm MAP head (`attn_pool.{latent,q,kv,proj,norm,mlp.fc1,mlp.fc2}`).
    fn attn_pool_params(&self) -> usize {
        if !self.attn_pool {
            return 0;
        }
        let d = self.hidden;
        d + (d * d + d)
            + (d * 2 * d + 2 * d)
            + (d * d + d)
            + 2 * d
            + (d * self.mlp + self.mlp)
            + (self.mlp * d + d)
    }

    fn attn_pool_lora(&self, lora: &LoraConfig) -> usize {
        if !self.attn_pool {
            return 0;
        }
        let d = self.hidden;
        lora.params(d, d)
            + lora.params(d, 2 * d)
            + lora.params(d, d)
            + lora.params(d, self.mlp)
            + lora.params(self.mlp, d)
    }

    fn embed_params(&self) -> usize {
        let d = self.hidden;
        (3 * self.patch * self.patch * d + d) + self.num_patches() * d + self.prefix_tokens() * d
    }

    /// Every parameter of the checkpoint's tower (all blocks, final norm, timm MAP head).
    pub fn params_checkpoint(&self) -> usize {
        self.embed_params()
            + self.layers * self.block_params()
            + 2 * self.hidden
            + self.attn_pool_params()
    }

    /// Parameters this crate builds (embeddings and blocks `0..=readout_block`).
    pub fn params_used(&self) -> usize {
        self.embed_params() + self.blocks_used() * self.block_params()
    }

    /// LoRA scalars as PEFT `all-linear` puts them on the checkpoint's tower (every block and the
    /// MAP head, used or not).
    pub fn lora_params_checkpoint(&self, lora: &LoraConfig) -> usize {
        self.layers * self.block_lora(lora) + self.attn_pool_lora(lora)
    }

    /// LoRA scalars on the blocks this crate builds.
    pub fn lora_params_used(&self, lora: &LoraConfig) -> usize {
        self.blocks_used() * self.block_lora(lora)
    }
}

/// OpenVLA's fused projector `fc1 -> GELU -> fc2 -> GELU -> fc3`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProjectorConfig {
    pub vision_dim: usize,
    pub hidden: usize,
    pub llm_dim: usize,
    pub act: Activation,
}

impl ProjectorConfig {
    /// 2176 -> 8704 -> 4096 -> 4096 (`initial_projection_dim = 4 * vision_dim`), exact GELU.
    pub fn paper() -> Self {
        Self {
            vision_dim: 2176,
            hidden: 8704,
            llm_dim: 4096,
            act: Activation::Gelu,
        }
    }

    /// 128 -> 512 -> 128 -> 128.
    pub fn small() -> Self {
        Self {
            vision_dim: 128,
            hidden: 512,
            llm_dim: 128,
            act: Activation::Gelu,
        }
    }

    pub fn params(&self) -> usize {
        let (v, h, l) = (self.vision_dim, self.hidden, self.llm_dim);
        (v * h + h) + (h * l + l) + (l * l + l)
    }

    pub fn lora_params(&self, lora: &LoraConfig) -> usize {
        let (v, h, l) = (self.vision_dim, self.hidden, self.llm_dim);
        lora.params(v, h) + lora.params(h, l) + lora.params(l, l)
    }
}

/// LLaMA decoder (HF `LlamaConfig` field names where they exist).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LlamaConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub rms_norm_eps: f64,
    pub rope_theta: f64,
    pub vocab_size: usize,
    #[serde(default = "default_bos")]
    pub bos_token_id: u32,
    #[serde(default = "default_pad")]
    pub pad_token_id: u32,
}

fn default_bos() -> u32 {
    1
}
fn default_pad() -> u32 {
    0
}

impl LlamaConfig {
    /// LLaMA-2-7B as in OpenVLA-7B (vocab 32064, pad id 32000).
    pub fn paper() -> Self {
        Self {
            hidden_size: 4096,
            intermediate_size: 11008,
            num_hidden_layers: 32,
            num_attention_heads: 32,
            num_key_value_heads: 32,
            rms_norm_eps: 1e-6,
            rope_theta: 10000.0,
            vocab_size: 32064,
            bos_token_id: 1,
            pad_token_id: 32000,
        }
    }

    /// 128 hidden, 4 layers, 4 heads (4 kv heads), MLP 344, vocab 256 (overridable).
    pub fn small() -> Self {
        Self {
            hidden_size: 128,
            intermediate_size: 344,
            num_hidden_layers: 4,
            num_attention_heads: 4,
            num_key_value_heads: 4,
            rms_norm_eps: 1e-6,
            rope_theta: 10000.0,
            vocab_size: 256,
            bos_token_id: 1,
            pad_token_id: 0,
        }
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads.max(1)
    }

    fn kv_dim(&self) -> usize {
        self.head_dim() * self.num_key_value_heads
    }

    /// Embedding, decoder layers and final norm (no `lm_head`, which PearlVLA does not use).
    pub fn params(&self) -> usize {
        let (d, i, kv) = (self.hidden_size, self.intermediate_size, self.kv_dim());
        let layer = 2 * d + 2 * d * d + 2 * d * kv + 3 * d * i;
        self.vocab_size * d + self.num_hidden_layers * layer + d
    }

    /// `lm_head` (in the checkpoint, unused here).
    pub fn lm_head_params(&self) -> usize {
        self.vocab_size * self.hidden_size
    }

    pub fn lora_params(&self, lora: &LoraConfig) -> usize {
        let (d, i, kv) = (self.hidden_size, self.intermediate_size, self.kv_dim());
        let layer = 2 * lora.params(d, d)
            + 2 * lora.params(d, kv)
            + 2 * lora.params(d, i)
            + lora.params(i, d);
        self.num_hidden_layers * layer
    }
}

/// The whole Prismatic backbone.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PrismaticConfig {
    /// DINOv2 tower (`vision_backbone.featurizer`).
    pub featurizer: VitConfig,
    /// SigLIP tower (`vision_backbone.fused_featurizer`).
    pub fused_featurizer: VitConfig,
    pub projector: ProjectorConfig,
    pub llm: LlamaConfig,
    /// LoRA on every linear layer of both towers, the projector and the LLM (None: no adapters).
    pub lora: Option<LoraConfig>,
    /// Meta-query tokens appended after the text (paper: 12).
    pub n_meta_queries: usize,
}

/// Parameter counts of a configuration (no weights allocated).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ParamCounts {
    /// Frozen backbone as in the checkpoint (both towers, projector, LLM without `lm_head`).
    pub frozen_checkpoint: usize,
    /// Frozen parameters this crate builds (towers up to the read-out block).
    pub frozen_used: usize,
    /// LoRA scalars as PEFT `all-linear` places them on the checkpoint (paper Table 6: 55M).
    pub lora_checkpoint: usize,
    /// LoRA scalars on the modules this crate builds (the trainable adapters).
    pub lora_used: usize,
}

impl PrismaticConfig {
    /// OpenVLA-7B with LoRA rank 16 (alpha 16).
    pub fn paper() -> Self {
        Self {
            featurizer: VitConfig::dinov2_vit_l_reg4(),
            fused_featurizer: VitConfig::siglip_so400m(),
            projector: ProjectorConfig::paper(),
            llm: LlamaConfig::paper(),
            lora: Some(LoraConfig::oft(16)),
            n_meta_queries: 12,
        }
    }

    /// CPU preset (64 px images, 64 patches per camera and tower, LLM width 128).
    pub fn small() -> Self {
        Self {
            featurizer: VitConfig::small_dino(),
            fused_featurizer: VitConfig::small_siglip(),
            projector: ProjectorConfig::small(),
            llm: LlamaConfig::small(),
            lora: Some(LoraConfig::oft(16)),
            n_meta_queries: 12,
        }
    }

    /// Minimal shapes for fast unit tests (f64 gradient checks): 16 px images, patch 8, towers of
    /// width 16, LLaMA width 32 with 4 heads over 2 kv heads (GQA), LoRA rank 4.
    pub fn tiny() -> Self {
        let tower = |dino: bool| VitConfig {
            hidden: 16,
            layers: 3,
            heads: 2,
            mlp: 32,
            patch: 8,
            image_size: 16,
            num_registers: if dino { 2 } else { 0 },
            has_cls: dino,
            layer_scale: dino,
            act: if dino {
                Activation::Gelu
            } else {
                Activation::GeluTanh
            },
            eps: 1e-6,
            attn_pool: false,
            pos_antialias: dino,
        };
        Self {
            featurizer: tower(true),
            fused_featurizer: tower(false),
            projector: ProjectorConfig {
                vision_dim: 32,
                hidden: 64,
                llm_dim: 32,
                act: Activation::Gelu,
            },
            llm: LlamaConfig {
                hidden_size: 32,
                intermediate_size: 48,
                num_hidden_layers: 2,
                num_attention_heads: 4,
                num_key_value_heads: 2,
                rms_norm_eps: 1e-6,
                rope_theta: 10000.0,
                vocab_size: 32,
                bos_token_id: 1,
                pad_token_id: 0,
            },
            lora: Some(LoraConfig::oft(4)),
            n_meta_queries: 3,
        }
    }

    /// Small preset with the vocabulary size of a dataset-built tokenizer.
    pub fn small_with_vocab(vocab_size: usize) -> Self {
        let mut c = Self::small();
        c.llm.vocab_size = vocab_size;
        c
    }

    pub fn vision_dim(&self) -> usize {
        self.featurizer.hidden + self.fused_featurizer.hidden
    }

    /// Patch tokens per camera (both towers share the grid).
    pub fn patches_per_camera(&self) -> usize {
        self.featurizer.num_patches()
    }

    /// Check the pieces fit together (errors name the offending fields).
    pub fn validate(&self) -> anyhow::Result<()> {
        for (name, v) in [
            ("featurizer", &self.featurizer),
            ("fused_featurizer", &self.fused_featurizer),
        ] {
            if v.patch == 0 || v.heads == 0 || !v.hidden.is_multiple_of(v.heads) {
                anyhow::bail!(
                    "{name}: hidden {} must be divisible by heads {} and patch > 0",
                    v.hidden,
                    v.heads
                );
            }
            if v.layers < 2 {
                anyhow::bail!("{name}: needs at least 2 blocks to read the second-to-last");
            }
        }
        if self.featurizer.grid() != self.fused_featurizer.grid() {
            anyhow::bail!(
                "featurizer grid {} != fused_featurizer grid {}: channel concat needs equal patch counts",
                self.featurizer.grid(),
                self.fused_featurizer.grid()
            );
        }
        if self.projector.vision_dim != self.vision_dim() {
            anyhow::bail!(
                "projector.vision_dim {} != featurizer.hidden + fused_featurizer.hidden = {}",
                self.projector.vision_dim,
                self.vision_dim()
            );
        }
        if self.projector.llm_dim != self.llm.hidden_size {
            anyhow::bail!(
                "projector.llm_dim {} != llm.hidden_size {}",
                self.projector.llm_dim,
                self.llm.hidden_size
            );
        }
        let l = &self.llm;
        if l.num_attention_heads == 0
            || l.num_key_value_heads == 0
            || !l.hidden_size.is_multiple_of(l.num_attention_heads)
            || !l.num_attention_heads.is_multiple_of(l.num_key_value_heads)
            || !l.head_dim().is_multiple_of(2)
        {
            anyhow::bail!(
                "llm: hidden {} / heads {} / kv heads {} do not form an even head dim with GQA",
                l.hidden_size,
                l.num_attention_heads,
                l.num_key_value_heads
            );
        }
        Ok(())
    }

    pub fn param_counts(&self) -> ParamCounts {
        let none = LoraConfig {
            rank: 0,
            alpha: 0.0,
        };
        let lora = self.lora.unwrap_or(none);
        let (f, s) = (&self.featurizer, &self.fused_featurizer);
        ParamCounts {
            frozen_checkpoint: f.params_checkpoint()
                + s.params_checkpoint()
                + self.projector.params()
                + self.llm.params(),
            frozen_used: f.params_used()
                + s.params_used()
                + self.projector.params()
                + self.llm.params(),
            lora_checkpoint: f.lora_params_checkpoint(&lora)
                + s.lora_params_checkpoint(&lora)
                + self.projector.lora_params(&lora)
                + self.llm.lora_params(&lora),
            lora_used: f.lora_params_used(&lora)
                + s.lora_params_used(&lora)
                + self.projector.lora_params(&lora)
                + self.llm.lora_params(&lora),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_roundtrip_json() -> anyhow::Result<()> {
        for c in [
            PrismaticConfig::paper(),
            PrismaticConfig::small(),
            PrismaticConfig::tiny(),
        ] {
            c.validate()?;
            let s = serde_json::to_string(&c)?;
            let back: PrismaticConfig = serde_json::from_str(&s)?;
            assert_eq!(back, c);
        }
        let s = PrismaticConfig::small();
        assert_eq!(s.patches_per_camera(), 64);
        assert_eq!(PrismaticConfig::paper().patches_per_camera(), 256);
        assert_eq!(PrismaticConfig::paper().vision_dim(), 2176);
        Ok(())
    }

    #[test]
    fn paper_lora_count_is_near_55m() {
        let c = PrismaticConfig::paper().param_counts();
        eprintln!("paper preset: {c:?}");
        eprintln!(
            "small preset: {:?}",
            PrismaticConfig::small().param_counts()
        );
        let p = PrismaticConfig::paper();
        eprintln!(
            "paper towers (checkpoint / used): dino {} / {}, siglip {} / {}; projector {}; llm {} (+ lm_head {})",
            p.featurizer.params_checkpoint(),
            p.featurizer.params_used(),
            p.fused_featurizer.params_checkpoint(),
            p.fused_featurizer.params_used(),
            p.projector.params(),
            p.llm.params(),
            p.llm.lm_head_params()
        );
        let rel = (c.lora_checkpoint as f64 - 55e6).abs() / 55e6;
        assert!(rel < 0.10, "LoRA {} vs paper 55M", c.lora_checkpoint);
        // Hand count: LLaMA 32 * 1,249,280; DINOv2 24 * 262,144; SigLIP 27 * 285,184 + MAP head
        // 303,616; projector 509,952.
        assert_eq!(
            c.lora_checkpoint,
            39_976_960 + 6_291_456 + 7_699_968 + 303_616 + 509_952
        );
        // LLaMA-2-7B without lm_head: 6.74B - 131M (lm_head) + extra 64 vocab rows.
        let llm = LlamaConfig::paper().params();
        assert_eq!(
            llm + LlamaConfig::paper().lm_head_params(),
            6_738_415_616 + 2 * 64 * 4096
        );
        assert!(c.frozen_used < c.frozen_checkpoint);
        // The Hub lists openvla-7b at 7.54B parameters (checkpoint backbone + lm_head).
        let total = (c.frozen_checkpoint + LlamaConfig::paper().lm_head_params()) as f64;
        assert!((total - 7.54e9).abs() / 7.54e9 < 1e-3, "{total}");
    }

    #[test]
    fn bad_configs_are_rejected_with_field_names() {
        let mut c = PrismaticConfig::small();
        c.projector.vision_dim = 100;
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("projector.vision_dim"));
        let mut c = PrismaticConfig::small();
        c.llm.num_key_value_heads = 3;
        assert!(c.validate().is_err());
    }
}
