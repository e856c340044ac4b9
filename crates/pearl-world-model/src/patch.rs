//! UWM's `MultiViewVideoPatchifier` token layout, public because the policy's FutureEncoder
//! reads the same patch tokens: `b v c (t pt) (h ph) (w pw) <-> b (v t h w) (c pt ph pw)`.

use candle_core::{Result, Tensor};

/// `latent`: (B, V, C, F, h, w) -> (B, V * F/pf * h/ph * w/pw, C * pf * ph * pw).
pub fn patchify(latent: &Tensor, patch: [usize; 3]) -> Result<Tensor> {
    let dims = latent.dims();
    if dims.len() != 6 {
        candle_core::bail!("patchify expects (B, V, C, F, h, w), got {dims:?}");
    }
    let (b, v, c, f, h, w) = (dims[0], dims[1], dims[2], dims[3], dims[4], dims[5]);
    let [pf, ph, pw] = patch;
    if pf == 0
        || ph == 0
        || pw == 0
        || !f.is_multiple_of(pf)
        || !h.is_multiple_of(ph)
        || !w.is_multiple_of(pw)
    {
        candle_core::bail!("latent {dims:?} is not divisible by patch {patch:?}");
    }
    let (t, hh, ww) = (f / pf, h / ph, w / pw);
    // (B V) is merged so every intermediate has rank <= 8 (candle's CPU MAX_DIMS).
    latent
        .reshape(vec![b * v, c, t, pf, hh, ph, ww, pw])?
        .permute(vec![0, 2, 4, 6, 1, 3, 5, 7])?
        .contiguous()?
        .reshape((b, v * t * hh * ww, c * pf * ph * pw))
}

/// Inverse of [`patchify`]: (B, N, C * pf * ph * pw) -> (B, V, C, F, h, w) for
/// `latent_shape = [V, C, F, h, w]`.
pub fn unpatchify(tokens: &Tensor, latent_shape: [usize; 5], patch: [usize; 3]) -> Result<Tensor> {
    let (b, n, p) = tokens.dims3()?;
    let [v, c, f, h, w] = latent_shape;
    let [pf, ph, pw] = patch;
    if pf == 0
        || ph == 0
        || pw == 0
        || !f.is_multiple_of(pf)
        || !h.is_multiple_of(ph)
        || !w.is_multiple_of(pw)
    {
        candle_core::bail!("latent {latent_shape:?} is not divisible by patch {patch:?}");
    }
    let (t, hh, ww) = (f / pf, h / ph, w / pw);
    if n != v * t * hh * ww || p != c * pf * ph * pw {
        candle_core::bail!(
            "unpatchify: tokens (B, {n}, {p}) do not fit latent {latent_shape:?} with patch {patch:?}"
        );
    }
    tokens
        .reshape(vec![b * v, t, hh, ww, c, pf, ph, pw])?
        .permute(vec![0, 4, 1, 5, 2, 6, 3, 7])?
        .contiguous()?
        .reshape(vec![b, v, c, f, h, w])
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn round_trip_and_token_order() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let shape = [2usize, 4, 2, 8, 8];
        let n: usize = 3 * shape.iter().product::<usize>();
        let x = Tensor::arange(0f32, n as f32, &dev)?.reshape(vec![3, 2, 4, 2, 8, 8])?;
        let tok = patchify(&x, [2, 4, 4])?;
        assert_eq!(tok.dims(), &[3, 8, 128]);
        let back = unpatchify(&tok, shape, [2, 4, 4])?;
        let d = (back - &x)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert_eq!(d, 0.0);
        // Token 1 of view 0 = patch (t=0, h=0, w=1): its first entry is x[0, 0, c=0, f=0, 0, 4].
        let xv = x.to_dtype(DType::F32)?;
        let want = xv
            .get(0)?
            .get(0)?
            .get(0)?
            .get(0)?
            .get(0)?
            .get(4)?
            .to_scalar::<f32>()?;
        assert_eq!(tok.get(0)?.get(1)?.get(0)?.to_scalar::<f32>()?, want);
        // Entry order inside a token is (c, pf, ph, pw): entry 1 is pw = 1.
        assert_eq!(tok.get(0)?.get(0)?.get(1)?.to_scalar::<f32>()?, 1.0);
        // Token 4 is the first token of view 1.
        let v1 = xv
            .get(0)?
            .get(1)?
            .get(0)?
            .get(0)?
            .get(0)?
            .get(0)?
            .to_scalar::<f32>()?;
        assert_eq!(tok.get(0)?.get(4)?.get(0)?.to_scalar::<f32>()?, v1);
        assert!(patchify(&x, [2, 3, 4]).is_err());
        assert!(unpatchify(&tok, [2, 4, 2, 8, 4], [2, 4, 4]).is_err());
        Ok(())
    }
}
