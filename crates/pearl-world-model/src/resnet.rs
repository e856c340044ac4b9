//! UWM's image encoder: torchvision ResNet-18 whose BatchNorms are replaced by
//! `GroupNorm(num_groups = channels / 16, channels)` (UWM `models/common/vision.py:get_resnet`),
//! `fc` replaced by `Linear(512, embed_dim)`. Parameter names follow torchvision
//! (`conv1`, `bn1`, `layerN.M.{conv1,bn1,conv2,bn2,downsample.0,downsample.1}`, `fc`).
//!
//! Everything here records a backward pass: GroupNorm is candle's composite implementation,
//! and the stem's 3x3/2 max-pool is composed from strided selections and `maximum` (candle's
//! pooling with kernel != stride has no backward).

use candle_core::{Module, Result, Tensor, D};
use candle_nn::{GroupNorm, VarBuilder};
use pearl_nn::conv::Conv2d;
use pearl_nn::linear::Linear;

use crate::config::ObsEncoderConfig;

/// ImageNet mean / std (torchvision `Normalize`, applied by UWM's `ResNetImageEncoder`).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

fn gn(channels: usize, group_size: usize, vb: VarBuilder) -> Result<GroupNorm> {
    let groups = (channels / group_size).max(1);
    candle_nn::group_norm(groups, channels, 1e-5, vb)
}

fn conv(
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
    vb: VarBuilder,
) -> Result<Conv2d> {
    Conv2d::new(cin, cout, k, stride, pad, false, vb)
}

#[derive(Clone, Debug)]
struct BasicBlock {
    conv1: Conv2d,
    bn1: GroupNorm,
    conv2: Conv2d,
    bn2: GroupNorm,
    downsample: Option<(Conv2d, GroupNorm)>,
}

impl BasicBlock {
    fn new(cin: usize, cout: usize, stride: usize, gs: usize, vb: VarBuilder) -> Result<Self> {
        let downsample = if stride != 1 || cin != cout {
            Some((
                conv(cin, cout, 1, stride, 0, vb.pp("downsample").pp("0"))?,
                gn(cout, gs, vb.pp("downsample").pp("1"))?,
            ))
        } else {
            None
        };
        Ok(Self {
            conv1: conv(cin, cout, 3, stride, 1, vb.pp("conv1"))?,
            bn1: gn(cout, gs, vb.pp("bn1"))?,
            conv2: conv(cout, cout, 3, 1, 1, vb.pp("conv2"))?,
            bn2: gn(cout, gs, vb.pp("bn2"))?,
            downsample,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.bn1.forward(&self.conv1.forward(x)?)?.relu()?;
        let h = self.bn2.forward(&self.conv2.forward(&h)?)?;
        let skip = match &self.downsample {
            Some((c, n)) => n.forward(&c.forward(x)?)?,
            None => x.clone(),
        };
        (h + skip)?.relu()
    }
}

/// Every second row (`dim`) starting at `start`, `n` of them: `x[..., start::2][:n]`.
fn every_other(x: &Tensor, dim: usize, start: usize, n: usize) -> Result<Tensor> {
    let y = x.narrow(dim, start, 2 * n)?.contiguous()?;
    let mut shape = y.dims().to_vec();
    shape[dim] = n;
    shape.insert(dim + 1, 2);
    y.reshape(shape)?.narrow(dim + 1, 0, 1)?.squeeze(dim + 1)
}

/// `MaxPool2d(3, stride=2, padding=1)` for non-negative inputs (post-ReLU, so zero padding is
/// equivalent to PyTorch's -inf padding), built from differentiable ops.
pub fn max_pool_3x3_s2_p1(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let (ho, wo) = ((h + 2 - 3) / 2 + 1, (w + 2 - 3) / 2 + 1);
    let xp = x
        .pad_with_zeros(2, 1, 1 + (2 * ho).saturating_sub(h))?
        .pad_with_zeros(3, 1, 1 + (2 * wo).saturating_sub(w))?;
    let mut rows: Option<Tensor> = None;
    for dy in 0..3 {
        let r = every_other(&xp, 2, dy, ho)?;
        rows = Some(match rows {
            None => r,
            Some(m) => m.maximum(&r)?,
        });
    }
    let rows = rows.ok_or_else(|| candle_core::Error::Msg("empty pool".into()))?;
    let mut out: Option<Tensor> = None;
    for dx in 0..3 {
        let c = every_other(&rows, 3, dx, wo)?;
        out = Some(match out {
            None => c,
            Some(m) => m.maximum(&c)?,
        });
    }
    out.ok_or_else(|| candle_core::Error::Msg("empty pool".into()))
}

/// ResNet-18-shaped image encoder with GroupNorm (UWM `get_resnet("resnet18", embed_dim)`).
#[derive(Clone, Debug)]
pub struct ResNetGn {
    conv1: Conv2d,
    bn1: GroupNorm,
    layers: Vec<Vec<BasicBlock>>,
    fc: Linear,
}

impl ResNetGn {
    /// `vb` at the ResNet root (UWM: `obs_encoder.img_encoder.model`).
    pub fn new(cfg: &ObsEncoderConfig, vb: VarBuilder) -> Result<Self> {
        let gs = cfg.group_size;
        let w0 = cfg.widths[0];
        let conv1 = conv(3, w0, 7, 2, 3, vb.pp("conv1"))?;
        let bn1 = gn(w0, gs, vb.pp("bn1"))?;
        let mut layers = vec![];
        let mut cin = w0;
        for (i, (&wd, &nb)) in cfg.widths.iter().zip(cfg.blocks.iter()).enumerate() {
            let vbl = vb.pp(format!("layer{}", i + 1));
            let mut blocks = vec![];
            for j in 0..nb {
                let stride = if i > 0 && j == 0 { 2 } else { 1 };
                blocks.push(BasicBlock::new(cin, wd, stride, gs, vbl.pp(j.to_string()))?);
                cin = wd;
            }
            layers.push(blocks);
        }
        let fc = Linear::new(cin, cfg.embed_dim, true, vb.pp("fc"))?;
        Ok(Self {
            conv1,
            bn1,
            layers,
            fc,
        })
    }

    /// `x`: ImageNet-normalised images (N, 3, S, S) -> (N, embed_dim).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.bn1.forward(&self.conv1.forward(x)?)?.relu()?;
        let mut h = max_pool_3x3_s2_p1(&h)?;
        for layer in &self.layers {
            for b in layer {
                h = b.forward(&h)?;
            }
        }
        let pooled = h.mean(D::Minus1)?.mean(D::Minus1)?;
        self.fc.forward(&pooled)
    }
}

/// ImageNet normalisation of (N, 3, S, S) images in [0, 1].
pub fn imagenet_normalize(x: &Tensor) -> Result<Tensor> {
    let dev = x.device();
    let mean = Tensor::new(&IMAGENET_MEAN, dev)?
        .to_dtype(x.dtype())?
        .reshape((1, 3, 1, 1))?;
    let std = Tensor::new(&IMAGENET_STD, dev)?
        .to_dtype(x.dtype())?
        .reshape((1, 3, 1, 1))?;
    x.broadcast_sub(&mean)?.broadcast_div(&std)
}

/// UWM's eval-time image transform: bilinear resize to `resize` (torchvision `Resize`; the
/// 128 -> 240 upsampling is unaffected by antialiasing), then centre crop to `crop`.
pub fn resize_and_crop(x: &Tensor, resize: Option<usize>, crop: Option<usize>) -> Result<Tensor> {
    let mut x = x.clone();
    if let Some(r) = resize {
        let (_, _, h, w) = x.dims4()?;
        if h != r || w != r {
            x = x.upsample_bilinear2d(r, r, false)?;
        }
    }
    if let Some(c) = crop {
        let (_, _, h, w) = x.dims4()?;
        if c > h || c > w {
            candle_core::bail!("crop {c} larger than image {h} x {w}");
        }
        // torchvision center_crop: top = round((h - c) / 2).
        let top = ((h - c) as f64 / 2.0).round() as usize;
        let left = ((w - c) as f64 / 2.0).round() as usize;
        x = x.narrow(2, top, c)?.narrow(3, left, c)?;
    }
    Ok(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use pearl_nn::rng::Rng;

    #[test]
    #[allow(clippy::needless_range_loop)]
    fn max_pool_matches_reference_loop() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        for (h, w) in [(8usize, 8usize), (7, 5)] {
            let x = Rng::new(1).rand((1, 2, h, w), 0.0, 1.0, DType::F32, &dev)?;
            let y = max_pool_3x3_s2_p1(&x)?;
            let xs = x.squeeze(0)?.to_vec3::<f32>()?;
            let ys = y.squeeze(0)?.to_vec3::<f32>()?;
            let (ho, wo) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
            assert_eq!((ys[0].len(), ys[0][0].len()), (ho, wo));
            for c in 0..2 {
                for i in 0..ho {
                    for j in 0..wo {
                        let mut m = f32::MIN;
                        for di in 0..3 {
                            for dj in 0..3 {
                                let (r, s) = ((2 * i + di) as isize - 1, (2 * j + dj) as isize - 1);
                                if r >= 0 && s >= 0 && (r as usize) < h && (s as usize) < w {
                                    m = m.max(xs[c][r as usize][s as usize]);
                                }
                            }
                        }
                        assert_eq!(ys[c][i][j], m);
                    }
                }
            }
        }
        Ok(())
    }

    #[test]
    fn resize_and_center_crop_shapes() -> anyhow::Result<()> {
        let x = Tensor::zeros((2, 3, 128, 128), DType::F32, &Device::Cpu)?;
        let y = resize_and_crop(&x, Some(240), Some(224))?;
        assert_eq!(y.dims(), &[2, 3, 224, 224]);
        assert!(resize_and_crop(&x, None, Some(200)).is_err());
        Ok(())
    }
}
