//! PPO objective and guardrails (paper App. B.5-B.6). Every loss here records a backward pass
//! (only elementwise ops, sums, `exp`, `minimum` / `clamp`); gradients flow into `mu_theta`.

use candle_core::{DType, Tensor};

use crate::branching::repeat_branches;
use crate::config::RlConfig;

/// `||x_b||^2` per row: `(N, ...) -> (N,)`.
fn row_sq_norm(x: &Tensor) -> candle_core::Result<Tensor> {
    x.sqr()?.flatten_from(1)?.sum(1)
}

/// Expand a per-sample mean `(B, ...)` to the `(B * M, ...)` branch rows of `a` (b-major).
fn match_rows(mu: &Tensor, a: &Tensor, what: &str) -> anyhow::Result<Tensor> {
    let (n, b) = (a.dim(0)?, mu.dim(0)?);
    if mu.dims()[1..] != a.dims()[1..] {
        anyhow::bail!(
            "{what}: mean shape {:?} does not match action shape {:?}",
            mu.dims(),
            a.dims()
        );
    }
    if b == n {
        return Ok(mu.clone());
    }
    if b == 0 || !n.is_multiple_of(b) {
        anyhow::bail!("{what}: {n} action rows are not a multiple of {b} mean rows");
    }
    repeat_branches(mu, n / b)
}

/// Paper App. B.5, log importance ratio of a fixed-variance Gaussian (the `log sigma_k` terms
/// cancel): `log rho = (||a - mu_old||^2 - ||a - mu_new||^2) / (2 sigma_k^2)` per branch row.
/// `a`: `(N, 8, D)`; `mu_new` (with gradients) and `mu_old` (rollout-time, detached here) are
/// `(N, 8, D)` or per-sample `(B, 8, D)` with `N = B * M` (expanded b-major). Returns `(N,)`.
///
/// Evaluated as the algebraically identical `(mu_new - mu_old) . (2a - mu_new - mu_old)`, which
/// avoids cancelling two large squared norms of size ~`N_z sigma_k^2`.
pub fn log_ratio(
    a: &Tensor,
    mu_new: &Tensor,
    mu_old: &Tensor,
    sigma_k: f64,
) -> anyhow::Result<Tensor> {
    if !(sigma_k.is_finite() && sigma_k > 0.0) {
        anyhow::bail!("log_ratio: sigma_k must be finite and > 0, got {sigma_k}");
    }
    let new = match_rows(mu_new, a, "log_ratio")?;
    let old = match_rows(&mu_old.detach(), a, "log_ratio")?;
    let diff = (&new - &old)?;
    let sum = ((a * 2.0)? - &new)?.broadcast_sub(&old)?;
    let dot = (diff * sum)?.flatten_from(1)?.sum(1)?;
    Ok((dot / (2.0 * sigma_k * sigma_k))?)
}

/// Paper App. B.5: `L = -E[min(rho A, clip(rho, 1 - eps, 1 + eps) A)]` over the branches with
/// `mask = 1` (skipped groups excluded from the mean). `log_ratio`, `adv`, `mask`: `(N,)`.
/// Returns the scalar loss and the clip fraction (share of used branches with `|rho - 1| > eps`).
pub fn ppo_clip_loss(
    log_ratio: &Tensor,
    adv: &Tensor,
    mask: &Tensor,
    eps_clip: f64,
) -> anyhow::Result<(Tensor, f32)> {
    let n = log_ratio.dims1()?;
    if adv.dims1()? != n || mask.dims1()? != n {
        anyhow::bail!(
            "ppo_clip_loss: log_ratio has {n} rows, adv {:?}, mask {:?}",
            adv.dims(),
            mask.dims()
        );
    }
    let dt = log_ratio.dtype();
    let (adv, mask) = (adv.to_dtype(dt)?.detach(), mask.to_dtype(dt)?.detach());
    let rho = log_ratio.exp()?;
    let surr1 = (&rho * &adv)?;
    let surr2 = (rho.clamp(1.0 - eps_clip, 1.0 + eps_clip)? * &adv)?;
    let obj = surr1.minimum(&surr2)?;
    let used = mask.to_dtype(DType::F64)?.sum_all()?.to_scalar::<f64>()?;
    let loss = ((obj * &mask)?.sum_all()?.neg()? / used.max(1.0))?;
    let clipped = (rho.detach() - 1.0)?
        .abs()?
        .gt(eps_clip)?
        .to_dtype(DType::F64)?
        .mul(&mask.to_dtype(DType::F64)?)?
        .sum_all()?
        .to_scalar::<f64>()?;
    let frac = if used > 0.0 { clipped / used } else { 0.0 };
    Ok((loss, frac as f32))
}

fn check_rounds(
    what: &str,
    mu: &[Tensor],
    mu_sft: &[Tensor],
    scal: &[(&str, &[f64])],
    n_z: usize,
) -> anyhow::Result<()> {
    if mu.is_empty() || mu.len() != mu_sft.len() {
        anyhow::bail!(
            "{what}: {} policy means but {} SFT means (need one per round)",
            mu.len(),
            mu_sft.len()
        );
    }
    for (name, v) in scal {
        if v.len() != mu.len() {
            anyhow::bail!(
                "{what}: {} rounds but {} values of {name}",
                mu.len(),
                v.len()
            );
        }
    }
    if n_z == 0 {
        anyhow::bail!("{what}: N_z must be > 0");
    }
    for (k, (m, s)) in mu.iter().zip(mu_sft).enumerate() {
        if m.dims() != s.dims() {
            anyhow::bail!(
                "{what}: round {k} mean {:?} vs SFT mean {:?}",
                m.dims(),
                s.dims()
            );
        }
    }
    Ok(())
}

/// Paper App. B.6: `L_KL = sum_k ||mu_theta(x^base_k) - mu_SFT(x^base_k)||^2 / (2 sigma_k^2) / N_z`,
/// `N_z = 8 D`. The paper writes it per sample and sums over rounds; we sum over rounds and take
/// the mean over the batch. `mu[k]`, `mu_sft[k]`: base-path means of round `k`, `(B, 8, D)`.
pub fn kl_guardrail(
    mu: &[Tensor],
    mu_sft: &[Tensor],
    sigma: &[f64],
    n_z: usize,
) -> anyhow::Result<Tensor> {
    check_rounds("kl_guardrail", mu, mu_sft, &[("sigma_k", sigma)], n_z)?;
    let mut total: Option<Tensor> = None;
    for k in 0..mu.len() {
        if !(sigma[k].is_finite() && sigma[k] > 0.0) {
            anyhow::bail!(
                "kl_guardrail: sigma_{k} must be finite and > 0, got {}",
                sigma[k]
            );
        }
        let d = (&mu[k] - &mu_sft[k].detach())?;
        let term = (row_sq_norm(&d)?.mean_all()? / (2.0 * sigma[k] * sigma[k] * n_z as f64))?;
        total = Some(match total {
            None => term,
            Some(t) => (t + term)?,
        });
    }
    total.ok_or_else(|| anyhow::anyhow!("kl_guardrail: no rounds"))
}

/// Paper App. B.6: `L_edit = sum_k ||(u_k - u^SFT_k) / c_k||^2 / N_z` with `u_k = w_k mu_theta`,
/// `u^SFT_k = w_k mu_SFT`; summed over rounds, mean over the batch (as [`kl_guardrail`]).
pub fn edit_penalty(
    mu: &[Tensor],
    mu_sft: &[Tensor],
    w: &[f64],
    c: &[f64],
    n_z: usize,
) -> anyhow::Result<Tensor> {
    check_rounds("edit_penalty", mu, mu_sft, &[("w_k", w), ("c_k", c)], n_z)?;
    let mut total: Option<Tensor> = None;
    for k in 0..mu.len() {
        if !(c[k].is_finite() && c[k] > 0.0) {
            anyhow::bail!("edit_penalty: c_{k} must be finite and > 0, got {}", c[k]);
        }
        let du = ((&mu[k] - &mu_sft[k].detach())? * (w[k] / c[k]))?;
        let term = (row_sq_norm(&du)?.mean_all()? / n_z as f64)?;
        total = Some(match total {
            None => term,
            Some(t) => (t + term)?,
        });
    }
    total.ok_or_else(|| anyhow::anyhow!("edit_penalty: no rounds"))
}

/// Table 7 diagnostic: normalised write-back magnitude `RMS((u_k - u^SFT_k) / c_k)` of a round.
pub fn edit_rms_diag(u: &Tensor, u_sft: &Tensor, c_k: f64) -> anyhow::Result<f32> {
    if u.dims() != u_sft.dims() {
        anyhow::bail!(
            "edit_rms_diag: u {:?} vs u_sft {:?}",
            u.dims(),
            u_sft.dims()
        );
    }
    let d = ((u - u_sft)? / c_k)?;
    Ok(crate::mdp::rms(&d)? as f32)
}

/// Paper App. B.6: `L = L_CRG-PRL + lambda_KL L_KL + lambda_edit L_edit + lambda_act L^BC_act`.
/// `bc` is the action loss through the frozen action head on `z^base_K`, computed by the caller.
pub fn total_loss(
    crg: &Tensor,
    kl: &Tensor,
    edit: &Tensor,
    bc: &Tensor,
    cfg: &RlConfig,
) -> anyhow::Result<Tensor> {
    let l = (crg + (kl * cfg.lambda_kl)?)?;
    let l = (l + (edit * cfg.lambda_edit)?)?;
    Ok((l + (bc * cfg.lambda_act)?)?)
}

/// `N_z = 8 D`: scalars per sample of a `(B, 8, D)` plan tensor.
pub fn n_z_of(mu: &Tensor) -> anyhow::Result<usize> {
    let dims = mu.dims();
    if dims.len() < 2 {
        anyhow::bail!("n_z_of: expected (B, 8, D), got {dims:?}");
    }
    Ok(dims[1..].iter().product())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use pearl_nn::rng::Rng;

    fn gauss_logpdf(a: &[f64], mu: &[f64], s: f64) -> f64 {
        let n = a.len() as f64;
        let q: f64 = a.iter().zip(mu).map(|(x, m)| (x - m).powi(2)).sum();
        -q / (2.0 * s * s) - 0.5 * n * (2.0 * std::f64::consts::PI * s * s).ln()
    }

    #[test]
    fn log_ratio_equals_difference_of_gaussian_log_densities() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(11);
        let (b, m, d, s) = (2, 3, 4, 0.37);
        let mu_old = rng.randn((b, 8, d), DType::F64, &dev)?;
        let mu_new = (&mu_old + (rng.randn((b, 8, d), DType::F64, &dev)? * 0.05)?)?;
        let (a, _) = crate::branching::branch_actions(&mu_old, s, m, &mut rng)?;
        let lr = log_ratio(&a, &mu_new, &mu_old, s)?.to_vec1::<f64>()?;
        let av = a.flatten_from(1)?.to_vec2::<f64>()?;
        let nv = mu_new.flatten_from(1)?.to_vec2::<f64>()?;
        let ov = mu_old.flatten_from(1)?.to_vec2::<f64>()?;
        for r in 0..b * m {
            let want = gauss_logpdf(&av[r], &nv[r / m], s) - gauss_logpdf(&av[r], &ov[r / m], s);
            assert!(
                (lr[r] - want).abs() < 1e-9 * want.abs().max(1.0),
                "row {r}: {} vs {want}",
                lr[r]
            );
        }
        // Same mean, ratio 1.
        let z = log_ratio(&a, &mu_old, &mu_old, s)?
            .abs()?
            .max_all()?
            .to_scalar::<f64>()?;
        assert_eq!(z, 0.0);
        // Hand example: D = 1 token of 1 dim, a = 1, old = 0, new = 0.5, sigma = 1:
        // (1 - 0.25) / 2 = 0.375.
        let t = |v: f64| Tensor::new(&[[v]], &dev);
        let h = log_ratio(&t(1.0)?, &t(0.5)?, &t(0.0)?, 1.0)?.to_vec1::<f64>()?;
        assert!((h[0] - 0.375).abs() < 1e-12);
        assert!(log_ratio(&a, &mu_new, &mu_old, 0.0).is_err());
        Ok(())
    }

    #[test]
    fn ppo_clip_hand_example_and_gradient() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        // rho = [1.5, 0.5, 1.1, 2.0]; A = [1, 1, -1, 5] ; mask drops the last.
        let lr = Var::new(&[1.5f64.ln(), 0.5f64.ln(), 1.1f64.ln(), 2.0f64.ln()], &dev)?;
        let adv = Tensor::new(&[1.0f64, 1.0, -1.0, 5.0], &dev)?;
        let mask = Tensor::new(&[1.0f64, 1.0, 1.0, 0.0], &dev)?;
        let (loss, frac) = ppo_clip_loss(lr.as_tensor(), &adv, &mask, 0.2)?;
        // min terms: min(1.5, 1.2) = 1.2; min(0.5, 0.8) = 0.5; min(-1.1, -1.1) = -1.1.
        let want = -(1.2 + 0.5 - 1.1) / 3.0;
        assert!((loss.to_scalar::<f64>()? - want).abs() < 1e-12);
        assert!(
            (frac - 2.0 / 3.0).abs() < 1e-6,
            "rho 1.5 and 0.5 are outside [0.8, 1.2]"
        );
        // d loss / d log rho: clipped entry -> 0; 0.5 (unclipped branch of the min) -> -rho A / 3.
        let g = loss
            .backward()?
            .get(lr.as_tensor())
            .expect("grad")
            .to_vec1::<f64>()?;
        assert!(g[0].abs() < 1e-12 && g[3].abs() < 1e-12, "{g:?}");
        assert!(
            (g[1] + 0.5 / 3.0).abs() < 1e-12 && (g[2] - 1.1 / 3.0).abs() < 1e-12,
            "{g:?}"
        );
        // Everything masked: zero loss, zero clip fraction.
        let (l0, f0) = ppo_clip_loss(lr.as_tensor(), &adv, &mask.zeros_like()?, 0.2)?;
        assert_eq!((l0.to_scalar::<f64>()?, f0), (0.0, 0.0));
        assert!(ppo_clip_loss(lr.as_tensor(), &adv.narrow(0, 0, 2)?, &mask, 0.2).is_err());
        Ok(())
    }

    #[test]
    fn guardrails_hand_examples_and_gradients() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        // B = 2, 8 tokens, D = 1 -> N_z = 8. Round 0: sample 0 differs by 1 in one entry,
        // sample 1 by 2 in one entry: squared norms 1 and 4 (mean 2.5). Round 1: all zero.
        let sft = Tensor::zeros((2, 8, 1), DType::F64, &dev)?;
        let mut v = vec![0f64; 16];
        v[3] = 1.0;
        v[8 + 5] = 2.0;
        let mu0 = Var::from_tensor(&Tensor::from_vec(v, (2, 8, 1), &dev)?)?;
        let mu = vec![mu0.as_tensor().clone(), sft.clone()];
        let sfts = vec![sft.clone(), sft.clone()];
        let n_z = n_z_of(&sft)?;
        assert_eq!(n_z, 8);
        let kl = kl_guardrail(&mu, &sfts, &[0.5, 0.1], n_z)?;
        // 2.5 / (2 * 0.25) / 8 = 0.625
        assert!((kl.to_scalar::<f64>()? - 0.625).abs() < 1e-12);
        let ed = edit_penalty(&mu, &sfts, &[0.2, 0.1], &[0.1, 0.1], n_z)?;
        // (w / c)^2 = 4 -> 4 * 2.5 / 8 = 1.25
        assert!((ed.to_scalar::<f64>()? - 1.25).abs() < 1e-12);
        // Gradient of KL wrt mu0 entry (1, 5): d/dx [x^2 / 2 / (2 s^2 N_z)] = x / (2 s^2 N_z) = 0.5.
        let g = kl
            .backward()?
            .get(mu0.as_tensor())
            .expect("grad")
            .flatten_all()?
            .to_vec1::<f64>()?;
        assert!((g[13] - 0.5).abs() < 1e-12 && g[0] == 0.0);
        let g = ed
            .backward()?
            .get(mu0.as_tensor())
            .expect("grad")
            .flatten_all()?
            .to_vec1::<f64>()?;
        // d/dx [4 x^2 / 2 / 8] = x / 2 = 1 at x = 2.
        assert!((g[13] - 1.0).abs() < 1e-12);
        // Diagnostic: u - u_sft = w * mu0 = 0.2 * [.., 1, .., 2, ..] over 16 entries, / c = 0.1.
        let u = (mu0.as_tensor() * 0.2)?;
        let r = edit_rms_diag(&u, &(&sft * 0.2)?, 0.1)?;
        assert!((r as f64 - (20.0f64 / 16.0).sqrt()).abs() < 1e-6, "{r}");
        // Total objective weights (Table 7).
        let one = Tensor::new(1.0f64, &dev)?;
        let tl = total_loss(
            &one,
            &(&one * 2.0)?,
            &(&one * 3.0)?,
            &(&one * 4.0)?,
            &RlConfig::paper(),
        )?;
        assert!((tl.to_scalar::<f64>()? - (1.0 + 0.2 + 0.03 + 0.4)).abs() < 1e-12);
        assert!(kl_guardrail(&mu, &sfts[..1], &[0.5, 0.1], n_z).is_err());
        assert!(edit_penalty(&mu, &sfts, &[0.2], &[0.1, 0.1], n_z).is_err());
        Ok(())
    }
}
