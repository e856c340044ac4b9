//! The supervised (SFT) objective of paper Sec. 3.4, Eq. (L_SFT):
//!
//! `L_SFT(n) = omega(n) * lambda_mse * MSE(a_hat, a*) + lambda_dct * L_dct
//!             + lambda_align * (1/K) sum_k MSE(q_k, q*_wm)`, with `omega(n) = min(1, n / T_warm)`.
//!
//! Every function here uses only ops that record a backward pass (the DCT is a matmul with a
//! precomputed orthonormal DCT-II matrix), so the losses are differentiable end to end.

use candle_core::{DType, Device, Result, Tensor};
use serde::{Deserialize, Serialize};

/// Primary action regression loss (LIBERO: MSE; RoboCasa, paper Table 10: MAE).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ActionLoss {
    #[default]
    Mse,
    Mae,
}

/// Loss weights of Eq. (L_SFT). Defaults: paper App. A Table 9 (LIBERO); the DCT band weights
/// are VLANeXt's released LIBERO config (see `docs/training.md`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LossWeights {
    /// Scale of the primary action loss ("scaled by 25").
    pub lambda_mse: f64,
    /// Weight of the DCT auxiliary loss (0.1).
    pub lambda_dct: f64,
    /// Weight of the teacher-alignment loss (1 on LIBERO, 8 on RoboCasa).
    pub lambda_align: f64,
    /// Length of the linear warm-up of the primary action loss, in optimizer steps (1000).
    pub t_warm: u64,
    /// Fraction of the DCT coefficients counted as "low frequency" (0.125).
    pub dct_freq_split: f64,
    /// Weight of the low-frequency DCT coefficients (VLANeXt config: 5.0).
    pub dct_low_freq_weight: f64,
    /// Weight of the remaining DCT coefficients (VLANeXt config: 0.0).
    pub dct_high_freq_weight: f64,
    /// MSE (LIBERO) or MAE (RoboCasa) for the primary action term.
    pub primary: ActionLoss,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self::libero()
    }
}

impl LossWeights {
    /// Paper Table 9 (LIBERO).
    pub fn libero() -> Self {
        Self {
            lambda_mse: 25.0,
            lambda_dct: 0.1,
            lambda_align: 1.0,
            t_warm: 1000,
            dct_freq_split: 0.125,
            dct_low_freq_weight: 5.0,
            dct_high_freq_weight: 0.0,
            primary: ActionLoss::Mse,
        }
    }

    /// Paper Table 10 (RoboCasa): MAE scaled by 25, 2000-step warm-up, alignment scaled by 8.
    pub fn robocasa() -> Self {
        Self {
            lambda_align: 8.0,
            t_warm: 2000,
            primary: ActionLoss::Mae,
            ..Self::libero()
        }
    }
}

fn check_same_shape(a: &Tensor, b: &Tensor, what: &str) -> Result<()> {
    if a.shape() != b.shape() {
        candle_core::bail!(
            "{what}: prediction has shape {:?}, target has {:?}",
            a.shape(),
            b.shape()
        );
    }
    Ok(())
}

/// Paper Sec. 3.4, Eq. (L_SFT), first term: `MSE(a_hat, a*)`, the mean of squared errors over
/// every element of the action chunk (normalised actions).
pub fn action_mse(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    check_same_shape(pred, target, "action_mse")?;
    (pred - target)?.sqr()?.mean_all()
}

/// Mean absolute error, the primary action loss of the RoboCasa recipe (paper Table 10).
pub fn action_mae(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    check_same_shape(pred, target, "action_mae")?;
    (pred - target)?.abs()?.mean_all()
}

/// Paper Sec. 3.4, Eq. (L_SFT): `omega(n) = min(1, n / T_warm)`, the linear warm-up factor of the
/// primary action loss at optimizer step `n`. `t_warm == 0` means no warm-up (`omega == 1`).
pub fn omega(n: u64, t_warm: u64) -> f64 {
    if t_warm == 0 {
        1.0
    } else {
        (n as f64 / t_warm as f64).min(1.0)
    }
}

/// Orthonormal DCT-II matrix `C` of size `(t, t)`:
/// `C[k, n] = s_k cos(pi/t * (n + 1/2) * k)`, `s_0 = sqrt(1/t)`, `s_k = sqrt(2/t)` for `k > 0`
/// (scipy's `dct(type=2, norm="ortho")`; `C C^T = I`). `C x` transforms a length-`t` signal.
pub fn dct_matrix(t: usize, dtype: DType, dev: &Device) -> Result<Tensor> {
    let tf = t as f64;
    let mut m = Vec::with_capacity(t * t);
    for k in 0..t {
        let s = if k == 0 {
            (1.0 / tf).sqrt()
        } else {
            (2.0 / tf).sqrt()
        };
        for n in 0..t {
            m.push(s * (std::f64::consts::PI / tf * (n as f64 + 0.5) * k as f64).cos());
        }
    }
    Tensor::from_vec(m, (t, t), dev)?.to_dtype(dtype)
}

/// Per-coefficient weights of the DCT loss: the first `max(1, floor(t * freq_split))` coefficients
/// get `low`, the rest `high` (VLANeXt `_compute_dct_loss`).
pub fn dct_band_weights(t: usize, freq_split: f64, low: f64, high: f64) -> Vec<f64> {
    let split = ((t as f64 * freq_split).floor() as usize).max(1);
    (0..t).map(|k| if k < split { low } else { high }).collect()
}

/// DCT-II of an action chunk along its time axis: `(B, T, D) -> (B, T, D)` (coefficient `k` in
/// row `k`), as a differentiable matmul with [`dct_matrix`].
pub fn dct_time(x: &Tensor) -> Result<Tensor> {
    let (b, t, _d) = x.dims3()?;
    let c = dct_matrix(t, x.dtype(), x.device())?;
    c.broadcast_left(b)?.contiguous()?.matmul(&x.contiguous()?)
}

/// Paper Sec. 3.4, Eq. (L_SFT), second term `L_dct` ("DCT auxiliary loss with weight 0.1 and
/// frequency split 0.125", Table 9), following VLANeXt's frequency-domain action loss: the
/// orthonormal DCT-II of prediction and target along the time axis of the `(B, T, D)` chunk, the
/// squared coefficient errors weighted per frequency band, averaged over all `B*T*D` entries.
/// Band weights are `low_weight` for the first `max(1, floor(T * freq_split))` coefficients and
/// `high_weight` for the rest; VLANeXt's released config uses 5.0 / 0.0 (see [`dct_loss`]).
pub fn dct_loss_weighted(
    pred: &Tensor,
    target: &Tensor,
    freq_split: f64,
    low_weight: f64,
    high_weight: f64,
) -> Result<Tensor> {
    check_same_shape(pred, target, "dct_loss")?;
    if pred.rank() != 3 {
        candle_core::bail!(
            "dct_loss expects (batch, time, dim) action chunks, got shape {:?}",
            pred.shape()
        );
    }
    if !(0.0..=1.0).contains(&freq_split) {
        candle_core::bail!("dct_loss: freq_split must be in [0, 1], got {freq_split}");
    }
    let t = pred.dim(1)?;
    // The DCT is linear, so DCT(pred) - DCT(target) = DCT(pred - target): one matmul.
    let coeff = dct_time(&(pred - target)?)?;
    let w = dct_band_weights(t, freq_split, low_weight, high_weight);
    let w = Tensor::from_vec(w, (1, t, 1), pred.device())?.to_dtype(pred.dtype())?;
    coeff.sqr()?.broadcast_mul(&w)?.mean_all()
}

/// [`dct_loss_weighted`] with VLANeXt's released LIBERO band weights (low 5.0, high 0.0).
/// With `T = 8` and split 0.125 only the DC coefficient counts, and the loss equals
/// `5 * mean_{b,d} (mean_t (pred - target))^2`.
pub fn dct_loss(pred: &Tensor, target: &Tensor, freq_split: f64) -> Result<Tensor> {
    dct_loss_weighted(pred, target, freq_split, 5.0, 0.0)
}

/// Paper Sec. 3.4, Eq. (L_SFT), third term: `(1/K) sum_{k<K} MSE(q_k, q*_wm)`, the input-side
/// teacher alignment of every world query to the frozen WM observation-encoder output. `q_star`
/// must have the shape of each `q_k` (or broadcast to it). `K == 0` (no refinement) gives 0.
pub fn align_loss(q_list: &[Tensor], q_star: &Tensor) -> Result<Tensor> {
    if q_list.is_empty() {
        return Tensor::zeros((), q_star.dtype(), q_star.device());
    }
    let mut sum: Option<Tensor> = None;
    for (k, q) in q_list.iter().enumerate() {
        let d = q.broadcast_sub(q_star).map_err(|e| {
            candle_core::Error::Msg(format!(
                "align_loss: q_{k} has shape {:?}, teacher has {:?}: {e}",
                q.shape(),
                q_star.shape()
            ))
        })?;
        let m = d.sqr()?.mean_all()?;
        sum = Some(match sum {
            None => m,
            Some(s) => (s + m)?,
        });
    }
    let sum = sum.expect("non-empty list");
    sum.affine(1.0 / q_list.len() as f64, 0.0)
}

/// The auxiliary future-readout term (not in the paper; `pearl_model::refine::future_readout`):
/// `(1/K) sum_k MSE(readout(s_k), a*)` over the chunks read from each round's imagined future.
/// No rounds (K = 0, or no readout) gives 0.
pub fn future_readout_loss(reads: &[Tensor], a_star: &Tensor) -> Result<Tensor> {
    if reads.is_empty() {
        return Tensor::zeros((), a_star.dtype(), a_star.device());
    }
    let terms = reads
        .iter()
        .map(|r| action_mse(&r.to_dtype(a_star.dtype())?, a_star))
        .collect::<Result<Vec<_>>>()?;
    Tensor::stack(&terms, 0)?.mean_all()
}

/// Components of the SFT objective. `mse`, `dct`, `align` are the raw (unweighted) terms;
/// `total` is Eq. (L_SFT) and is what to call `backward` on.
#[derive(Clone, Debug)]
pub struct SftLoss {
    pub total: Tensor,
    /// Primary action loss (MSE, or MAE in the RoboCasa recipe), before `omega * lambda_mse`.
    pub mse: Tensor,
    pub dct: Tensor,
    pub align: Tensor,
    /// `omega(n)` used for this step.
    pub omega: f64,
}

impl SftLoss {
    /// `(name, value)` of every term as f64, for logging (`total`, `mse`, `dct`, `align`).
    pub fn scalars(&self) -> Result<Vec<(&'static str, f64)>> {
        let f = |t: &Tensor| t.to_dtype(DType::F64)?.to_scalar::<f64>();
        Ok(vec![
            ("total", f(&self.total)?),
            ("mse", f(&self.mse)?),
            ("dct", f(&self.dct)?),
            ("align", f(&self.align)?),
        ])
    }
}

/// Paper Sec. 3.4, Eq. (L_SFT): `omega(n) lambda_mse MSE(a_hat, a*) + lambda_dct L_dct +
/// lambda_align (1/K) sum_k MSE(q_k, q*)`, at optimizer step `n`. The warm-up `omega(n)` applies
/// to the primary action term only.
pub fn sft_objective(
    n: u64,
    a_hat: &Tensor,
    a_star: &Tensor,
    q_list: &[Tensor],
    q_star: &Tensor,
    w: &LossWeights,
) -> Result<SftLoss> {
    let mse = match w.primary {
        ActionLoss::Mse => action_mse(a_hat, a_star)?,
        ActionLoss::Mae => action_mae(a_hat, a_star)?,
    };
    let dct = dct_loss_weighted(
        a_hat,
        a_star,
        w.dct_freq_split,
        w.dct_low_freq_weight,
        w.dct_high_freq_weight,
    )?;
    let align = align_loss(q_list, q_star)?.to_dtype(mse.dtype())?;
    let om = omega(n, w.t_warm);
    let total = ((mse.affine(om * w.lambda_mse, 0.0)? + dct.affine(w.lambda_dct, 0.0)?)?
        + align.affine(w.lambda_align, 0.0)?)?;
    Ok(SftLoss {
        total,
        mse,
        dct,
        align,
        omega: om,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;
    use pearl_nn::gradcheck::check_var;
    use pearl_nn::rng::Rng;

    fn scalar(t: &Tensor) -> f64 {
        t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
    }

    #[test]
    fn mse_and_omega_by_hand() -> Result<()> {
        let dev = Device::Cpu;
        let p = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0], (1, 2, 2), &dev)?;
        let t = Tensor::from_slice(&[0.0f32, 2.0, 5.0, 3.0], (1, 2, 2), &dev)?;
        // (1 + 0 + 4 + 1) / 4
        assert!((scalar(&action_mse(&p, &t)?) - 1.5).abs() < 1e-7);
        assert!((scalar(&action_mae(&p, &t)?) - 1.0).abs() < 1e-7);
        assert_eq!(omega(0, 1000), 0.0);
        assert_eq!(omega(250, 1000), 0.25);
        assert_eq!(omega(1000, 1000), 1.0);
        assert_eq!(omega(5000, 1000), 1.0);
        assert_eq!(omega(3, 0), 1.0);
        assert!(action_mse(&p, &t.reshape((2, 2))?).is_err());
        Ok(())
    }

    #[test]
    fn dct_matches_direct_formula_and_is_orthonormal() -> Result<()> {
        let dev = Device::Cpu;
        // A 4-step, 2-dim chunk.
        let x = [[1.0f64, 0.5], [2.0, -1.0], [-1.0, 0.0], [0.5, 3.0]];
        let flat: Vec<f64> = x.iter().flatten().copied().collect();
        let xt = Tensor::from_vec(flat, (1, 4, 2), &dev)?;
        let y = dct_time(&xt)?.squeeze(0)?.to_vec2::<f64>()?;
        let t = 4.0f64;
        for (k, row) in y.iter().enumerate() {
            for (d, got) in row.iter().enumerate() {
                let s = if k == 0 {
                    (1.0 / t).sqrt()
                } else {
                    (2.0 / t).sqrt()
                };
                let direct: f64 = x
                    .iter()
                    .enumerate()
                    .map(|(n, xn)| {
                        xn[d]
                            * (std::f64::consts::PI * (2 * n + 1) as f64 * k as f64 / (2.0 * t))
                                .cos()
                    })
                    .sum::<f64>()
                    * s;
                assert!(
                    (got - direct).abs() < 1e-12,
                    "k={k} d={d}: {got} vs {direct}"
                );
            }
        }
        // DC coefficient of dim 0 by hand: (1 + 2 - 1 + 0.5) / 2 = 1.25.
        assert!((y[0][0] - 1.25).abs() < 1e-12);
        let c = dct_matrix(8, DType::F64, &dev)?;
        let eye = c.matmul(&c.t()?)?.to_vec2::<f64>()?;
        for (i, row) in eye.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                assert!((v - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
        Ok(())
    }

    #[test]
    fn dct_loss_band_weights_and_dc_identity() -> Result<()> {
        let dev = Device::Cpu;
        assert_eq!(
            dct_band_weights(8, 0.125, 5.0, 0.0),
            vec![5.0, 0., 0., 0., 0., 0., 0., 0.]
        );
        assert_eq!(dct_band_weights(16, 0.125, 5.0, 1.0)[..3], [5.0, 5.0, 1.0]);
        assert_eq!(
            dct_band_weights(4, 0.125, 2.0, 1.0),
            vec![2.0, 1.0, 1.0, 1.0]
        );
        let mut rng = Rng::new(4);
        let p = rng.randn((3, 8, 7), DType::F64, &dev)?;
        let t = rng.randn((3, 8, 7), DType::F64, &dev)?;
        // T = 8, split 0.125, weights (5, 0): only the DC term, 5 * mean_{b,d}(mean_t diff)^2.
        let l = scalar(&dct_loss(&p, &t, 0.125)?);
        let dc = (&p - &t)?.mean(1)?.sqr()?.mean_all()?;
        assert!((l - 5.0 * scalar(&dc)).abs() < 1e-12);
        // Weights (1, 1): Parseval, the DCT loss equals the plain MSE.
        let l = scalar(&dct_loss_weighted(&p, &t, 0.125, 1.0, 1.0)?);
        assert!((l - scalar(&action_mse(&p, &t)?)).abs() < 1e-12);
        // Tiny chunk by hand: B=1, T=2, D=1, diff [1, 3]; coefficients [4/sqrt2, -2/sqrt2]
        // -> squared [8, 2]; split max(1, floor(0.25)) = 1; weights (5, 1): (5*8 + 1*2) / 2 = 21.
        let a = Tensor::from_slice(&[1.0f64, 3.0], (1, 2, 1), &dev)?;
        let z = Tensor::zeros((1, 2, 1), DType::F64, &dev)?;
        assert!((scalar(&dct_loss_weighted(&a, &z, 0.125, 5.0, 1.0)?) - 21.0).abs() < 1e-12);
        assert!(dct_loss(&a.squeeze(0)?, &z.squeeze(0)?, 0.125).is_err());
        assert!(dct_loss(&a, &z, 1.5).is_err());
        Ok(())
    }

    #[test]
    fn align_is_mean_over_rounds() -> Result<()> {
        let dev = Device::Cpu;
        let star = Tensor::zeros((1, 2), DType::F32, &dev)?;
        let q0 = Tensor::from_slice(&[1.0f32, 1.0], (1, 2), &dev)?; // MSE 1
        let q1 = Tensor::from_slice(&[2.0f32, 0.0], (1, 2), &dev)?; // MSE 2
        assert!((scalar(&align_loss(&[q0, q1], &star)?) - 1.5).abs() < 1e-7);
        assert_eq!(scalar(&align_loss(&[], &star)?), 0.0);
        let bad = Tensor::zeros((1, 3), DType::F32, &dev)?;
        assert!(align_loss(&[bad], &star).is_err());
        Ok(())
    }

    #[test]
    fn omega_scales_only_the_mse_term() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(9);
        let a_hat = rng.randn((2, 8, 7), DType::F32, &dev)?;
        let a_star = rng.randn((2, 8, 7), DType::F32, &dev)?;
        let qs = vec![
            rng.randn((2, 4, 6), DType::F32, &dev)?,
            rng.randn((2, 4, 6), DType::F32, &dev)?,
        ];
        let q_star = rng.randn((2, 4, 6), DType::F32, &dev)?;
        let w = LossWeights::default();
        let l0 = sft_objective(0, &a_hat, &a_star, &qs, &q_star, &w)?;
        let l5 = sft_objective(500, &a_hat, &a_star, &qs, &q_star, &w)?;
        let l9 = sft_objective(9000, &a_hat, &a_star, &qs, &q_star, &w)?;
        let (mse, dct, align) = (scalar(&l0.mse), scalar(&l0.dct), scalar(&l0.align));
        for l in [&l5, &l9] {
            assert_eq!(scalar(&l.mse), mse);
            assert_eq!(scalar(&l.dct), dct);
            assert_eq!(scalar(&l.align), align);
        }
        let fixed = 0.1 * dct + 1.0 * align;
        assert!((scalar(&l0.total) - fixed).abs() < 1e-5);
        assert!((scalar(&l5.total) - (fixed + 0.5 * 25.0 * mse)).abs() < 1e-4);
        assert!((scalar(&l9.total) - (fixed + 25.0 * mse)).abs() < 1e-4);
        assert_eq!(l5.omega, 0.5);
        assert_eq!(l9.scalars()?.len(), 4);
        Ok(())
    }

    #[test]
    fn sft_objective_gradients_match_finite_differences() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(21);
        let a = Var::from_tensor(&rng.randn((2, 8, 3), DType::F64, &dev)?)?;
        let q = Var::from_tensor(&rng.randn((2, 5), DType::F64, &dev)?)?;
        let a_star = rng.randn((2, 8, 3), DType::F64, &dev)?;
        let q_star = rng.randn((2, 5), DType::F64, &dev)?;
        // Non-trivial DCT bands so every coefficient contributes.
        let w = LossWeights {
            dct_high_freq_weight: 0.7,
            ..LossWeights::default()
        };
        let loss = || {
            let q1 = (q.as_tensor() * 2.0)?;
            sft_objective(
                400,
                a.as_tensor(),
                &a_star,
                &[q.as_tensor().clone(), q1],
                &q_star,
                &w,
            )
            .map(|l| l.total)
        };
        for (name, var) in [("a_hat", &a), ("q", &q)] {
            let c = check_var(name, var, 6, 1e-5, &loss)?;
            assert!(c.max_rel_err < 1e-6, "{name}: {c:?}");
        }
        Ok(())
    }
}
