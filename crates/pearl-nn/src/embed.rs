//! Sinusoidal embeddings (DiT timestep embedding; PearlVLA's round embedding `e_k`).

use candle_core::{Device, Result, Tensor};

/// DiT / UWM `timestep_embedding`: `[cos(t f_i), sin(t f_i)]`, `f_i = max_period^(-i / half)`.
/// `t`: values (one per batch row) -> (B, dim).
pub fn sinusoidal(t: &[f32], dim: usize, max_period: f64, dev: &Device) -> Result<Tensor> {
    let half = dim / 2;
    let mut out = Vec::with_capacity(t.len() * dim);
    for &ti in t {
        let mut row = vec![0f32; dim];
        for i in 0..half {
            let f = (-(max_period.ln()) * i as f64 / half as f64).exp();
            let a = ti as f64 * f;
            row[i] = a.cos() as f32;
            row[half + i] = a.sin() as f32;
        }
        out.extend(row);
    }
    Tensor::from_vec(out, (t.len(), dim), dev)
}

#[cfg(test)]
mod tests {
    #[test]
    fn zero_time_is_cos_one_sin_zero() -> anyhow::Result<()> {
        let e = super::sinusoidal(&[0.0, 3.0], 8, 10000.0, &candle_core::Device::Cpu)?
            .to_vec2::<f32>()?;
        assert_eq!(&e[0][..4], &[1.0; 4]);
        assert_eq!(&e[0][4..], &[0.0; 4]);
        assert!((e[1][0] - 3f32.cos()).abs() < 1e-6);
        Ok(())
    }
}
