//! 2-D convolution as im2col + one GEMM, built from differentiable ops.
//!
//! candle's CPU `conv2d` backward computes the input gradient with `conv_transpose2d`, a direct
//! loop that dominates the small VAE's and the ResNet-GN encoder's training step. Here the
//! patches are gathered by one `im2col` custom op (its backward: `col2im`, a scatter-add, whose
//! backward is `im2col` again) and the convolution is a single matmul, so the backward is two
//! GEMMs plus one scatter pass.
//! Same weight layout and names as `candle_nn::Conv2d` (`weight` (O, C, k, k), `bias` (O,)), so
//! checkpoints are unchanged.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, DType, Layout, Module, Result, Shape, Tensor};
use candle_nn::VarBuilder;

/// Square-kernel convolution with symmetric zero padding, `groups = 1`, `dilation = 1`.
#[derive(Clone, Debug)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    stride: usize,
    padding: usize,
}

impl Conv2d {
    pub fn from_weights(
        weight: Tensor,
        bias: Option<Tensor>,
        stride: usize,
        padding: usize,
    ) -> Result<Self> {
        let (_, _, kh, kw) = weight.dims4()?;
        if kh != kw || stride == 0 {
            candle_core::bail!(
                "conv2d needs a square kernel and stride > 0, got {kh}x{kw}/{stride}"
            );
        }
        Ok(Self {
            weight,
            bias,
            stride,
            padding,
        })
    }

    /// `candle_nn::conv2d`'s initialisation (Kaiming-uniform weight, uniform bias).
    pub fn new(
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        padding: usize,
        bias: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let weight = vb.get_with_hints(
            (cout, cin, k, k),
            "weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        let bias = if bias {
            Some(crate::linear::uniform_bias(cout, cin * k * k, &vb)?)
        } else {
            None
        };
        Self::from_weights(weight, bias, stride, padding)
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// Output side for an input side `n`.
    pub fn out_size(&self, n: usize) -> usize {
        let k = self.weight.dims()[2];
        (n + 2 * self.padding).saturating_sub(k) / self.stride + 1
    }
}

/// Geometry of one im2col: input (N, C, H, W) -> columns (C*k*k, N*Ho*Wo).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Geometry {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    padding: usize,
    ho: usize,
    wo: usize,
}

impl Geometry {
    fn new(dims: &[usize], k: usize, stride: usize, padding: usize) -> Result<Self> {
        let [n, c, h, w] = dims else {
            candle_core::bail!("conv2d input must be (N, C, H, W), got {dims:?}");
        };
        if h + 2 * padding < k || w + 2 * padding < k {
            candle_core::bail!("conv2d kernel {k} larger than the padded input {h}x{w}");
        }
        Ok(Self {
            n: *n,
            c: *c,
            h: *h,
            w: *w,
            k,
            stride,
            padding,
            ho: (h + 2 * padding - k) / stride + 1,
            wo: (w + 2 * padding - k) / stride + 1,
        })
    }

    fn cols_shape(&self) -> (usize, usize) {
        (self.c * self.k * self.k, self.n * self.ho * self.wo)
    }

    /// Visit every valid tap run: `f(dst, src, len)` means column elements `dst + x` read input
    /// elements `src + x * stride` for `x < len` (one output row of one tap).
    fn for_each_run(&self, mut f: impl FnMut(usize, usize, usize)) {
        let l = self.n * self.ho * self.wo;
        let (s, p) = (self.stride, self.padding);
        for c in 0..self.c {
            for i in 0..self.k {
                for j in 0..self.k {
                    let row = (c * self.k + i) * self.k + j;
                    // Output columns whose input column ix = x * s + j - p lies in [0, w).
                    let x_lo = p.saturating_sub(j).div_ceil(s);
                    let x_hi = (self.w + p).saturating_sub(j).div_ceil(s).min(self.wo);
                    if x_lo >= x_hi {
                        continue;
                    }
                    for n in 0..self.n {
                        for y in 0..self.ho {
                            let iy = (y * s + i) as isize - p as isize;
                            if iy < 0 || iy >= self.h as isize {
                                continue;
                            }
                            let src = ((n * self.c + c) * self.h + iy as usize) * self.w
                                + (x_lo * s + j - p);
                            let dst = row * l + (n * self.ho + y) * self.wo + x_lo;
                            f(dst, src, x_hi - x_lo);
                        }
                    }
                }
            }
        }
    }
}

fn contiguous_slice<'a, T: candle_core::WithDType>(s: &'a [T], l: &Layout) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s[a..b]),
        None => candle_core::bail!("im2col/col2im need a contiguous input"),
    }
}

/// `im2col` as a custom op with its backward (`col2im`, a scatter-add).
#[derive(Clone, Debug)]
struct Im2Col(Geometry);

/// `col2im`: columns (C*k*k, N*Ho*Wo) -> (N, C, H, W), summing overlapping taps; its backward
/// is `im2col`.
#[derive(Clone, Debug)]
struct Col2Im(Geometry);

fn im2col_vec<T: candle_core::WithDType>(g: &Geometry, x: &[T]) -> Vec<T> {
    let (r, l) = g.cols_shape();
    let mut out = vec![T::zero(); r * l];
    let st = g.stride;
    g.for_each_run(|d, s, n| {
        if st == 1 {
            out[d..d + n].copy_from_slice(&x[s..s + n]);
        } else {
            for (o, v) in out[d..d + n].iter_mut().zip(x[s..].iter().step_by(st)) {
                *o = *v;
            }
        }
    });
    out
}

fn col2im_vec<T: candle_core::WithDType>(g: &Geometry, cols: &[T]) -> Vec<T> {
    let mut out = vec![T::zero(); g.n * g.c * g.h * g.w];
    let st = g.stride;
    g.for_each_run(|d, s, n| {
        for (o, v) in out[s..].iter_mut().step_by(st).zip(&cols[d..d + n]) {
            *o += *v;
        }
    });
    out
}

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "im2col"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = &self.0;
        let out = match s {
            CpuStorage::F32(v) => CpuStorage::F32(im2col_vec(g, contiguous_slice(v, l)?)),
            CpuStorage::F64(v) => CpuStorage::F64(im2col_vec(g, contiguous_slice(v, l)?)),
            _ => candle_core::bail!("im2col: f32 / f64 only, got {:?}", s.dtype()),
        };
        Ok((out, Shape::from(g.cols_shape())))
    }
    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1(Col2Im(self.0))?))
    }
}

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "col2im"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = &self.0;
        let out = match s {
            CpuStorage::F32(v) => CpuStorage::F32(col2im_vec(g, contiguous_slice(v, l)?)),
            CpuStorage::F64(v) => CpuStorage::F64(col2im_vec(g, contiguous_slice(v, l)?)),
            _ => candle_core::bail!("col2im: f32 / f64 only, got {:?}", s.dtype()),
        };
        Ok((out, Shape::from((g.n, g.c, g.h, g.w))))
    }
    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1(Im2Col(self.0))?))
    }
}

/// The columns of `x` (N, C, H, W): (C*k*k, N*Ho*Wo), differentiable.
fn im2col(x: &Tensor, k: usize, stride: usize, padding: usize) -> Result<(Tensor, Geometry)> {
    let g = Geometry::new(x.dims(), k, stride, padding)?;
    Ok((x.contiguous()?.apply_op1(Im2Col(g))?, g))
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !x.device().is_cpu() {
            // GPU convolutions (cuDNN / candle's kernels) are fast both ways.
            let y = x.conv2d(&self.weight, self.padding, self.stride, 1, 1)?;
            return match &self.bias {
                Some(b) => y.broadcast_add(&b.reshape((b.dim(0)?, 1, 1))?),
                None => Ok(y),
            };
        }
        let (n, c, _, _) = x.dims4()?;
        let (o, wc, k, _) = self.weight.dims4()?;
        if wc != c {
            candle_core::bail!("conv2d weight expects {wc} input channels, got {c}");
        }
        let x = if matches!(x.dtype(), DType::F32 | DType::F64) {
            x.clone()
        } else {
            x.to_dtype(DType::F32)?
        };
        let (cols, g) = im2col(&x, k, self.stride, self.padding)?;
        let w = self.weight.reshape((o, c * k * k))?.to_dtype(x.dtype())?;
        let y = w.matmul(&cols)?.reshape((o, n, g.ho, g.wo))?;
        let y = match &self.bias {
            Some(b) => y.broadcast_add(&b.reshape((o, 1, 1, 1))?)?,
            None => y,
        };
        y.transpose(0, 1)?
            .contiguous()?
            .to_dtype(self.weight.dtype())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use candle_core::{DType, Device, Var};

    fn reference(x: &Tensor, w: &Tensor, b: &Tensor, stride: usize, pad: usize) -> Result<Tensor> {
        x.conv2d(w, pad, stride, 1, 1)?
            .broadcast_add(&b.reshape((w.dim(0)?, 1, 1))?)
    }

    /// Forward equals candle's conv2d; gradients equal the composite conv2d's (which has a
    /// correct but slow backward) for stride 1 and 2, odd and even sides.
    #[test]
    fn matches_candle_conv2d_forward_and_backward() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(3);
        for &(side, stride, k, pad) in &[
            (8, 1, 3, 1),
            (9, 2, 3, 1),
            (8, 2, 3, 1),
            (7, 2, 1, 0),
            (10, 2, 7, 3),
        ] {
            let x = Var::from_tensor(&rng.randn((2, 3, side, side), DType::F64, &dev)?)?;
            let w = Var::from_tensor(&rng.randn((4, 3, k, k), DType::F64, &dev)?)?;
            let b = Var::from_tensor(&rng.randn(4, DType::F64, &dev)?)?;
            let conv = Conv2d::from_weights(
                w.as_tensor().clone(),
                Some(b.as_tensor().clone()),
                stride,
                pad,
            )?;
            let ours = conv.forward(x.as_tensor())?;
            let theirs = reference(x.as_tensor(), w.as_tensor(), b.as_tensor(), stride, pad)?;
            assert_eq!(ours.dims(), theirs.dims());
            let d = (&ours - &theirs)?.abs()?.max_all()?.to_scalar::<f64>()?;
            assert!(d < 1e-10, "forward {side}/{stride}/{k}: {d}");
            let probe = rng.randn(ours.shape(), DType::F64, &dev)?;
            let g1 = (ours * &probe)?.sum_all()?.backward()?;
            let g2 = (theirs * &probe)?.sum_all()?.backward()?;
            for v in [&x, &w, &b] {
                let a = g1.get(v.as_tensor()).unwrap();
                let c = g2.get(v.as_tensor()).unwrap();
                let d = (a - c)?.abs()?.max_all()?.to_scalar::<f64>()?;
                assert!(d < 1e-9, "gradient {side}/{stride}/{k}: {d}");
            }
        }
        Ok(())
    }

    /// Central differences in f64 through im2col / col2im (stride 2, padding 1).
    #[test]
    fn finite_differences_in_f64() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(5);
        let x = Var::from_tensor(&rng.randn((2, 3, 7, 7), DType::F64, &dev)?)?;
        let w = Var::from_tensor(&rng.randn((4, 3, 3, 3), DType::F64, &dev)?)?;
        let probe = rng.randn((2, 4, 4, 4), DType::F64, &dev)?;
        let loss = || -> Result<Tensor> {
            let conv = Conv2d::from_weights(w.as_tensor().clone(), None, 2, 1)?;
            // A non-linear read-out so second-order terms cannot hide sign errors.
            (conv.forward(x.as_tensor())?.sqr()? * &probe)?.sum_all()
        };
        for (name, v) in [("x", &x), ("w", &w)] {
            let c = crate::gradcheck::check_var(name, v, 12, 1e-5, &loss)?;
            assert!(c.max_rel_err < 1e-6, "{name}: {c:?}");
        }
        Ok(())
    }

    #[test]
    fn rejects_wrong_channels() -> Result<()> {
        let dev = Device::Cpu;
        let w = Tensor::zeros((4, 3, 3, 3), DType::F32, &dev)?;
        let conv = Conv2d::from_weights(w, None, 1, 1)?;
        assert!(conv
            .forward(&Tensor::zeros((1, 2, 5, 5), DType::F32, &dev)?)
            .is_err());
        Ok(())
    }
}
