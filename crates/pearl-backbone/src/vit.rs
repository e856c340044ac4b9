//! Generic timm-style ViT serving both OpenVLA towers: DINOv2-with-registers (cls + registers,
//! LayerScale) and SigLIP (no prefix tokens). Weight names are timm's as in OpenVLA's checkpoint:
//! `{cls_token, reg_token, pos_embed, patch_embed.proj, blocks.N.{norm1, attn.qkv, attn.proj,
//! ls1.scale_factor, norm2, mlp.fc1, mlp.fc2, ls2.scale_factor}}`.
//!
//! timm's DINOv2-with-registers is a `no_embed_class` model: `pos_embed` covers the patches only
//! and the cls position is folded into `cls_token`; the token order is `[cls][registers][patches]`.

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};
use pearl_nn::activation::Activation;
use pearl_nn::attention::{merge_heads, scaled_dot_product};
use pearl_nn::linear::{Linear, LoraConfig};
use pearl_nn::norm::LayerNorm;

use crate::config::VitConfig;
use crate::interp::resize_grid;

/// ImageNet mean / std (DINOv2 input normalisation).
pub const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];

/// Images in `[0, 1]` with channels at dim `-3` (e.g. `(N, 3, S, S)` or `(B, cams, 3, S, S)`) ->
/// `(dino_in, siglip_in)`: ImageNet-normalised for DINOv2, `(x - 0.5) / 0.5` for SigLIP
/// (OpenVLA's 6-channel input, split per tower).
pub fn preprocess(images: &Tensor) -> Result<(Tensor, Tensor)> {
    let rank = images.rank();
    if rank < 3 || images.dim(rank - 3)? != 3 {
        candle_core::bail!(
            "preprocess expects 3 channels at dim -3, got shape {:?}",
            images.dims()
        );
    }
    let mut shape = vec![1usize; rank];
    shape[rank - 3] = 3;
    let dev = images.device();
    let dt = images.dtype();
    let mean = Tensor::from_vec(
        IMAGENET_MEAN.map(|v| v as f32).to_vec(),
        shape.as_slice(),
        dev,
    )?
    .to_dtype(dt)?;
    let inv_std = Tensor::from_vec(
        IMAGENET_STD.map(|v| (1.0 / v) as f32).to_vec(),
        shape.as_slice(),
        dev,
    )?
    .to_dtype(dt)?;
    let dino = images.broadcast_sub(&mean)?.broadcast_mul(&inv_std)?;
    let siglip = images.affine(2.0, -1.0)?;
    Ok((dino, siglip))
}

/// timm `Attention` with a fused `qkv` projection (rows `[q; k; v]`) and `proj`.
#[derive(Clone, Debug)]
struct Attention {
    qkv: Linear,
    proj: Linear,
    heads: usize,
}

impl Attention {
    fn new(dim: usize, heads: usize, lora: Option<LoraConfig>, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            qkv: Linear::with_lora(dim, 3 * dim, true, lora, vb.pp("qkv"))?,
            proj: Linear::with_lora(dim, dim, true, lora, vb.pp("proj"))?,
            heads,
        })
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (b, n, d) = x.dims3()?;
        let dh = d / self.heads;
        // (B, N, 3, H, Dh) -> (3, B, H, N, Dh)
        let qkv = self
            .qkv
            .forward(x)?
            .reshape((b, n, 3, self.heads, dh))?
            .permute((2, 0, 3, 1, 4))?;
        let q = qkv.get(0)?;
        let k = qkv.get(1)?;
        let v = qkv.get(2)?;
        let y = scaled_dot_product(&q, &k, &v, None, train)?;
        self.proj.forward(&merge_heads(&y)?)
    }

    fn merge_lora(&self) -> Result<Self> {
        Ok(Self {
            qkv: self.qkv.merge()?,
            proj: self.proj.merge()?,
            heads: self.heads,
        })
    }
}

/// `fc1 -> act -> fc2` with LoRA-able layers (pearl_nn's `Mlp` has no merge).
#[derive(Clone, Debug)]
pub(crate) struct Mlp2 {
    pub(crate) fc1: Linear,
    pub(crate) fc2: Linear,
    pub(crate) act: Activation,
}

impl Mlp2 {
    pub(crate) fn new(
        d: usize,
        h: usize,
        o: usize,
        act: Activation,
        lora: Option<LoraConfig>,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            fc1: Linear::with_lora(d, h, true, lora, vb.pp("fc1"))?,
            fc2: Linear::with_lora(h, o, true, lora, vb.pp("fc2"))?,
            act,
        })
    }
    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.act.apply(&self.fc1.forward(x)?)?)
    }
    pub(crate) fn merge_lora(&self) -> Result<Self> {
        Ok(Self {
            fc1: self.fc1.merge()?,
            fc2: self.fc2.merge()?,
            act: self.act,
        })
    }
}

#[derive(Clone, Debug)]
struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: Option<Tensor>,
    norm2: LayerNorm,
    mlp: Mlp2,
    ls2: Option<Tensor>,
}

impl Block {
    fn new(cfg: &VitConfig, lora: Option<LoraConfig>, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden;
        let ls = |name: &str| -> Result<Option<Tensor>> {
            if cfg.layer_scale {
                Ok(Some(vb.pp(name).get_with_hints(
                    d,
                    "scale_factor",
                    Init::Const(1e-5),
                )?))
            } else {
                Ok(None)
            }
        };
        Ok(Self {
            norm1: LayerNorm::new(d, cfg.eps, vb.pp("norm1"))?,
            attn: Attention::new(d, cfg.heads, lora, vb.pp("attn"))?,
            ls1: ls("ls1")?,
            norm2: LayerNorm::new(d, cfg.eps, vb.pp("norm2"))?,
            mlp: Mlp2::new(d, cfg.mlp, d, cfg.act, lora, vb.pp("mlp"))?,
            ls2: ls("ls2")?,
        })
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let scale = |y: Tensor, s: &Option<Tensor>| match s {
            Some(s) => y.broadcast_mul(s),
            None => Ok(y),
        };
        let h = self
            .attn
            .forward_t(&self.norm1.forward_t(x, train)?, train)?;
        let x = (x + scale(h, &self.ls1)?)?;
        let h = self.mlp.forward(&self.norm2.forward_t(&x, train)?)?;
        &x + scale(h, &self.ls2)?
    }

    fn merge_lora(&self) -> Result<Self> {
        Ok(Self {
            norm1: self.norm1.clone(),
            attn: self.attn.merge_lora()?,
            ls1: self.ls1.clone(),
            norm2: self.norm2.clone(),
            mlp: self.mlp.merge_lora()?,
            ls2: self.ls2.clone(),
        })
    }
}

/// A ViT tower that returns the patch tokens of its second-to-last block (no final norm).
#[derive(Clone, Debug)]
pub struct VisionTower {
    cfg: VitConfig,
    patch_w: Tensor, // (D, 3 * p * p)
    patch_b: Tensor,
    pos_embed: Tensor, // (N, D)
    cls_token: Option<Tensor>,
    reg_token: Option<Tensor>,
    blocks: Vec<Block>,
}

impl VisionTower {
    /// Builds the embeddings and blocks `0..=readout_block`; the last block, final norm and the
    /// SigLIP MAP head of a checkpoint are not needed and left unread.
    pub fn new(cfg: &VitConfig, lora: Option<LoraConfig>, vb: VarBuilder) -> Result<Self> {
        let (d, p) = (cfg.hidden, cfg.patch);
        let n = cfg.num_patches();
        let pw = vb.pp("patch_embed.proj").get_with_hints(
            (d, 3, p, p),
            "weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        let patch_b = vb
            .pp("patch_embed.proj")
            .get_with_hints(d, "bias", Init::Const(0.0))?;
        let std = Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        };
        let pos_embed = vb
            .get_with_hints((1, n, d), "pos_embed", std)?
            .reshape((n, d))?;
        let cls_token = if cfg.has_cls {
            Some(vb.get_with_hints((1, 1, d), "cls_token", std)?)
        } else {
            None
        };
        let reg_token = if cfg.num_registers > 0 {
            Some(vb.get_with_hints((1, cfg.num_registers, d), "reg_token", std)?)
        } else {
            None
        };
        let blocks = (0..cfg.blocks_used())
            .map(|i| Block::new(cfg, lora, vb.pp(format!("blocks.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            patch_w: pw.reshape((d, 3 * p * p))?,
            patch_b,
            pos_embed,
            cls_token,
            reg_token,
            blocks,
        })
    }

    pub fn config(&self) -> &VitConfig {
        &self.cfg
    }

    /// Non-overlapping patch embedding (a stride-`p` conv2d, written as unfold + matmul, which is
    /// differentiable and one GEMM): `(N, 3, H, W) -> (N, gh * gw, D)`; rows/columns beyond a
    /// whole patch are dropped as by the conv.
    fn patchify(&self, x: &Tensor) -> Result<(Tensor, usize, usize)> {
        let (n, c, h, w) = x.dims4()?;
        let p = self.cfg.patch;
        if c != 3 {
            candle_core::bail!("vision tower expects 3 input channels, got {c}");
        }
        let (gh, gw) = (h / p, w / p);
        if gh == 0 || gw == 0 {
            candle_core::bail!("image {h}x{w} is smaller than one {p}x{p} patch");
        }
        let x = x.narrow(2, 0, gh * p)?.narrow(3, 0, gw * p)?;
        let x = x
            .reshape((n, c, gh, p, gw, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((n, gh * gw, c * p * p))?;
        let y = pearl_nn::linear::matmul_t(&x, &self.patch_w)?.broadcast_add(&self.patch_b)?;
        Ok((y, gh, gw))
    }

    /// Position embeddings for a `gh x gw` grid (bicubic resize when it differs from the checkpoint's).
    pub fn pos_embed_for(&self, gh: usize, gw: usize) -> Result<Tensor> {
        let g = self.cfg.grid();
        resize_grid(&self.pos_embed, (g, g), (gh, gw), self.cfg.pos_antialias)
    }

    /// Token sequence entering block 0: `[cls][registers][patches + pos]`.
    fn embed(&self, x: &Tensor) -> Result<Tensor> {
        let (patches, gh, gw) = self.patchify(x)?;
        let b = patches.dim(0)?;
        let d = self.cfg.hidden;
        let pos = self.pos_embed_for(gh, gw)?.to_dtype(patches.dtype())?;
        let patches = patches.broadcast_add(&pos.unsqueeze(0)?)?;
        let mut parts = vec![];
        if let Some(c) = &self.cls_token {
            parts.push(c.broadcast_as((b, 1, d))?.contiguous()?);
        }
        if let Some(r) = &self.reg_token {
            parts.push(
                r.broadcast_as((b, self.cfg.num_registers, d))?
                    .contiguous()?,
            );
        }
        if parts.is_empty() {
            return Ok(patches);
        }
        parts.push(patches);
        Tensor::cat(&parts, 1)
    }

    /// `(N, 3, H, W)` normalised images -> `(N, gh * gw, D)` patch tokens of the second-to-last
    /// block (prefix tokens dropped, no final norm), as OpenVLA's `get_intermediate_layers`.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut h = self.embed(&x.to_dtype(self.patch_w.dtype())?)?;
        for blk in &self.blocks {
            h = blk.forward_t(&h, train)?;
        }
        let pre = self.cfg.prefix_tokens();
        let n = h.dim(1)? - pre;
        h.narrow(1, pre, n)
    }

    /// Inference copy with every LoRA adapter folded into its base weight.
    pub fn merge_lora(&self) -> Result<Self> {
        let mut out = self.clone();
        out.blocks = self
            .blocks
            .iter()
            .map(|b| b.merge_lora())
            .collect::<Result<_>>()?;
        Ok(out)
    }
}

/// Max |a - b| (test helper shared by the crate's tests).
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f64> {
    (a.to_dtype(DType::F64)? - b.to_dtype(DType::F64)?)?
        .abs()?
        .flatten_all()?
        .max(D::Minus1)?
        .to_scalar::<f64>()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use pearl_nn::rng::Rng;
    use pearl_nn::store::ParamStore;

    #[test]
    fn patchify_equals_conv2d() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let cfg = VitConfig::small_dino();
        let s = ParamStore::all_frozen(1);
        let t = VisionTower::new(&cfg, None, s.vb(DType::F32, &dev))?;
        let x = Rng::new(2).randn((2, 3, 20, 17), DType::F32, &dev)?;
        let (y, gh, gw) = t.patchify(&x)?;
        let w = t.patch_w.reshape((64, 3, 8, 8))?;
        let c = x
            .conv2d(&w, 0, 8, 1, 1)?
            .broadcast_add(&t.patch_b.reshape((1, 64, 1, 1))?)?;
        let c = c.flatten_from(2)?.transpose(1, 2)?;
        assert_eq!((gh, gw), (2, 2));
        assert!(max_abs_diff(&y, &c)? < 1e-5);
        Ok(())
    }

    #[test]
    fn preprocess_normalises_per_tower() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::full(0.5f32, (1, 2, 3, 4, 4), &dev)?;
        let (d, s) = preprocess(&x)?;
        assert!(s.abs()?.max_all()?.to_scalar::<f32>()? < 1e-7);
        let d = d.get(0)?.get(1)?.to_vec3::<f32>()?;
        for c in 0..3 {
            let want = (0.5 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
            assert!((d[c][2][3] as f64 - want).abs() < 1e-6);
        }
        assert!(preprocess(&Tensor::zeros((2, 4, 8, 8), DType::F32, &dev)?).is_err());
        Ok(())
    }

    #[test]
    fn output_is_patch_tokens_and_fused_paths_agree() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        for cfg in [VitConfig::small_dino(), VitConfig::small_siglip()] {
            let s = ParamStore::all_frozen(3);
            let t = VisionTower::new(&cfg, None, s.vb(DType::F32, &dev))?;
            assert_eq!(t.blocks.len(), 2, "second-to-last of 3 blocks");
            let x = Rng::new(4).randn((2, 3, 64, 64), DType::F32, &dev)?;
            let a = t.forward_t(&x, true)?;
            let b = t.forward_t(&x, false)?;
            assert_eq!(a.dims(), &[2, 64, 64]);
            assert!(max_abs_diff(&a, &b)? < 1e-4);
        }
        Ok(())
    }
}
