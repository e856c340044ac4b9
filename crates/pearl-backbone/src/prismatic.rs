//! The OpenVLA-7B (Prismatic) backbone of PearlVLA: two vision towers, the fused projector and
//! the LLaMA decoder, run over `[BOS][vision][proprio][text][meta_query]` with the prefix-LM mask.

use std::path::Path;

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use pearl_nn::linear::{Linear, LoraConfig};
use pearl_nn::store::ParamStore;

use crate::config::{PrismaticConfig, ProjectorConfig};
use crate::llama::Llama;
use crate::mask::PrefixLayout;
use crate::vit::{preprocess, VisionTower};

/// OpenVLA's `PrismaticProjector` (fused): `fc1 -> GELU -> fc2 -> GELU -> fc3`.
#[derive(Clone, Debug)]
pub struct Projector {
    fc1: Linear,
    fc2: Linear,
    fc3: Linear,
    cfg: ProjectorConfig,
}

impl Projector {
    pub fn new(cfg: &ProjectorConfig, lora: Option<LoraConfig>, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc1: Linear::with_lora(cfg.vision_dim, cfg.hidden, true, lora, vb.pp("fc1"))?,
            fc2: Linear::with_lora(cfg.hidden, cfg.llm_dim, true, lora, vb.pp("fc2"))?,
            fc3: Linear::with_lora(cfg.llm_dim, cfg.llm_dim, true, lora, vb.pp("fc3"))?,
            cfg: cfg.clone(),
        })
    }

    pub fn merge_lora(&self) -> Result<Self> {
        Ok(Self {
            fc1: self.fc1.merge()?,
            fc2: self.fc2.merge()?,
            fc3: self.fc3.merge()?,
            cfg: self.cfg.clone(),
        })
    }
}

impl Module for Projector {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.cfg.act.apply(&self.fc1.forward(x)?)?;
        let h = self.cfg.act.apply(&self.fc2.forward(&h)?)?;
        self.fc3.forward(&h)
    }
}

/// Tokens the policy splices into the sequence: proprio tokens after the vision tokens and the
/// learnable meta-queries at the end (both already in the LLM width).
#[derive(Clone, Debug)]
pub struct ExtraTokens {
    /// `(B, P_tok, hidden)`.
    pub proprio: Tensor,
    /// `(B | 1, n_meta, hidden)` (paper: 12).
    pub meta_queries: Tensor,
}

/// `vision_backbone.{featurizer, fused_featurizer}`, `projector`, `language_model.model`.
#[derive(Clone, Debug)]
pub struct PrismaticBackbone {
    cfg: PrismaticConfig,
    featurizer: VisionTower,
    fused_featurizer: VisionTower,
    projector: Projector,
    llm: Llama,
}

impl PrismaticBackbone {
    /// Build from a `VarBuilder` rooted at the checkpoint's top level.
    pub fn new(cfg: &PrismaticConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let lora = cfg.lora;
        Ok(Self {
            cfg: cfg.clone(),
            featurizer: VisionTower::new(
                &cfg.featurizer,
                lora,
                vb.pp("vision_backbone.featurizer"),
            )?,
            fused_featurizer: VisionTower::new(
                &cfg.fused_featurizer,
                lora,
                vb.pp("vision_backbone.fused_featurizer"),
            )?,
            projector: Projector::new(&cfg.projector, lora, vb.pp("projector"))?,
            llm: Llama::new(&cfg.llm, lora, vb.pp("language_model.model"))?,
        })
    }

    /// Load frozen weights from safetensors files (OpenVLA names) into a new store whose only
    /// trainable parameters are the LoRA adapters (initialised from `seed` unless a file holds
    /// them). Every non-LoRA parameter must come from the files: a missing one is an error
    /// naming it.
    pub fn load(
        cfg: &PrismaticConfig,
        files: &[&Path],
        seed: u64,
        dtype: DType,
        dev: &Device,
    ) -> anyhow::Result<(Self, ParamStore)> {
        let store = ParamStore::new(seed, |n| n.contains("lora_"));
        for f in files {
            store.load_safetensors(f, "", dev)?;
        }
        let source = files
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ");
        let model = Self::new(cfg, store.vb(dtype, dev))
            .map_err(|e| anyhow::anyhow!("building the backbone from {source}: {e}"))?;
        store.require_loaded(|n| !n.contains("lora_"), &source)?;
        Ok((model, store))
    }

    pub fn config(&self) -> &PrismaticConfig {
        &self.cfg
    }

    pub fn llm(&self) -> &Llama {
        &self.llm
    }

    pub fn featurizer(&self) -> &VisionTower {
        &self.featurizer
    }

    pub fn fused_featurizer(&self) -> &VisionTower {
        &self.fused_featurizer
    }

    pub fn projector(&self) -> &Projector {
        &self.projector
    }

    /// `(B, cams, 3, S, S)` images in `[0, 1]` -> `(B, cams * patches, 2176)` fused patch
    /// features (DINOv2 channels first, then SigLIP), cameras concatenated along the sequence.
    pub fn vision_features(&self, images: &Tensor, train: bool) -> Result<Tensor> {
        let (b, cams, c, h, w) = images.dims5()?;
        let flat = images.reshape((b * cams, c, h, w))?;
        let (dino, siglip) = preprocess(&flat)?;
        let a = self.featurizer.forward_t(&dino, train)?;
        let s = self.fused_featurizer.forward_t(&siglip, train)?;
        if a.dim(1)? != s.dim(1)? {
            candle_core::bail!(
                "towers disagree on patch count: {} vs {}",
                a.dim(1)?,
                s.dim(1)?
            );
        }
        let f = Tensor::cat(&[a, s], 2)?;
        let (_, n, d) = f.dims3()?;
        f.reshape((b, cams * n, d))
    }

    /// Projected vision tokens `(B, cams * patches, hidden)`.
    pub fn vision_tokens(&self, images: &Tensor, train: bool) -> Result<Tensor> {
        self.projector
            .forward(&self.vision_features(images, train)?)
    }

    /// Paper Sec. 3.2: run `[BOS][vision][proprio][text][meta_query]` through the LLM under the
    /// prefix-LM mask ([`PrefixLayout::mask`]) and return the final-layer hidden states of the
    /// meta-query positions, `(B, n_meta, hidden)`.
    ///
    /// `images`: `(B, cams, 3, S, S)` in `[0, 1]`; `text_ids`: `(B, L)` prompt ids *without* BOS
    /// (the BOS id is `cfg.llm.bos_token_id`), padded to `L`; `text_len[b] <= L` real tokens of
    /// sample `b` (empty: all `L`). Padded text positions are masked out as keys and skipped by
    /// the RoPE positions, so a sample's output does not depend on the padding.
    pub fn forward_t(
        &self,
        images: &Tensor,
        text_ids: &Tensor,
        text_len: &[usize],
        extra: &ExtraTokens,
        train: bool,
    ) -> Result<Tensor> {
        let b = images.dim(0)?;
        let (tb, l) = text_ids.dims2()?;
        let hidden = self.cfg.llm.hidden_size;
        if tb != b {
            candle_core::bail!("text_ids batch {tb} != images batch {b}");
        }
        let (pb, _, pd) = extra.proprio.dims3()?;
        if pb != b || pd != hidden {
            candle_core::bail!(
                "proprio tokens {:?} must be (B={b}, P, {hidden})",
                extra.proprio.dims()
            );
        }
        let (mb, n_meta, md) = extra.meta_queries.dims3()?;
        if (mb != b && mb != 1) || md != hidden {
            candle_core::bail!(
                "meta_queries {:?} must be (B={b} or 1, n_meta, {hidden})",
                extra.meta_queries.dims()
            );
        }
        let pads: Vec<usize> = if text_len.is_empty() {
            vec![0; b]
        } else {
            if text_len.len() != b {
                candle_core::bail!("text_len has {} entries for a batch of {b}", text_len.len());
            }
            text_len
                .iter()
                .map(|&n| {
                    if n > l {
                        Err(candle_core::Error::Msg(format!(
                            "text_len {n} > padded length {l}"
                        )))
                    } else {
                        Ok(l - n)
                    }
                })
                .collect::<Result<_>>()?
        };
        let dev = images.device();
        let vision = self.vision_tokens(images, train)?;
        let dtype = vision.dtype();
        let bos_ids = Tensor::full(self.cfg.llm.bos_token_id, (b, 1), dev)?;
        let bos = self.llm.embed_tokens(&bos_ids)?.to_dtype(dtype)?;
        let text = self.llm.embed_tokens(text_ids)?.to_dtype(dtype)?;
        let meta = extra
            .meta_queries
            .to_dtype(dtype)?
            .broadcast_as((b, n_meta, hidden))?
            .contiguous()?;
        let seq = Tensor::cat(
            &[bos, vision, extra.proprio.to_dtype(dtype)?, text, meta],
            1,
        )?;
        let t = seq.dim(1)?;
        let prefix = t - n_meta;
        let layout = PrefixLayout::new(prefix, n_meta, &pads);
        let mask = layout.mask(dev)?.to_dtype(dtype)?;
        let pos = layout.positions(dev)?;
        let h = self.llm.forward_t(&seq, Some(&mask), Some(&pos), train)?;
        h.narrow(1, prefix, n_meta)
    }

    /// Inference copy with every LoRA adapter folded into its base weight.
    pub fn merge_lora(&self) -> Result<Self> {
        let mut cfg = self.cfg.clone();
        cfg.lora = None;
        Ok(Self {
            cfg,
            featurizer: self.featurizer.merge_lora()?,
            fused_featurizer: self.fused_featurizer.merge_lora()?,
            projector: self.projector.merge_lora()?,
            llm: self.llm.merge_lora()?,
        })
    }
}
