//! Same-state local branching (paper App. B.2):
//! `a^(i)_k = mu(x^base_k) + sigma_k eps^(i)_k`, `z^(i)_{k+1} = z^base_k + w_k a^(i)_k`.
//!
//! Batch layout: branch tensors have `B * M` rows, **b-major with the M branches of one sample
//! contiguous**: row `b * M + i` is branch `i` of sample `b`. [`crate::advantage`] groups rows
//! in the same order.

use candle_core::Tensor;
use pearl_nn::rng::Rng;

/// Repeat each sample's row `m` times, b-major: `(B, ...) -> (B * m, ...)`, row `b * m + i` is
/// row `b`. Differentiable (broadcast + reshape), so `mu_theta` can be expanded for the ratio.
pub fn repeat_branches(x: &Tensor, m: usize) -> anyhow::Result<Tensor> {
    if m == 0 {
        anyhow::bail!("repeat_branches: m must be >= 1");
    }
    let dims = x.dims().to_vec();
    let (b, rest) = dims
        .split_first()
        .ok_or_else(|| anyhow::anyhow!("repeat_branches: scalar tensor has no batch dim"))?;
    let mut exp = vec![*b, m];
    exp.extend_from_slice(rest);
    let mut out = vec![b * m];
    out.extend_from_slice(rest);
    Ok(x.unsqueeze(1)?
        .broadcast_as(exp)?
        .contiguous()?
        .reshape(out)?)
}

/// Paper App. B.2: draw `m` exploration branches around the base-path mean `mu` (`(B, 8, D)`):
/// returns `(a, eps)`, both `(B * m, 8, D)`, with `a = repeat(mu) + sigma_k eps`,
/// `eps ~ N(0, I)` from the seeded `rng`.
///
/// `mu` is detached: sampled actions are stored constants of the rollout buffer; the PPO
/// ratio recomputes `mu_theta` with gradients ([`crate::objective::log_ratio`]).
pub fn branch_actions(
    mu: &Tensor,
    sigma_k: f64,
    m: usize,
    rng: &mut Rng,
) -> anyhow::Result<(Tensor, Tensor)> {
    if !(sigma_k.is_finite() && sigma_k >= 0.0) {
        anyhow::bail!("branch_actions: sigma_k must be finite and >= 0, got {sigma_k}");
    }
    let base = repeat_branches(&mu.detach(), m)?;
    let eps = rng.randn(base.shape().clone(), base.dtype(), base.device())?;
    let a = (&base + (&eps * sigma_k)?)?;
    Ok((a, eps))
}

/// Paper App. B.2: the single-round branch latents `z^(i)_{k+1} = z^base_k + w_k a^(i)_k`,
/// `z_base_k`: `(B, 8, D)`, `a`: `(B * M, 8, D)` (b-major) -> `(B * M, 8, D)`. A new tensor:
/// the base path `z_base_k` is never modified (branches are never propagated into round k+1).
pub fn branch_latents(z_base_k: &Tensor, a: &Tensor, w_k: f64) -> anyhow::Result<Tensor> {
    let b = z_base_k.dim(0)?;
    let n = a.dim(0)?;
    if b == 0 || !n.is_multiple_of(b) {
        anyhow::bail!("branch_latents: {n} branch rows are not a multiple of {b} base rows");
    }
    if a.dims()[1..] != z_base_k.dims()[1..] {
        anyhow::bail!(
            "branch_latents: branch shape {:?} does not match base shape {:?}",
            a.dims(),
            z_base_k.dims()
        );
    }
    let z = repeat_branches(z_base_k, n / b)?;
    Ok((z + (a * w_k)?)?)
}

/// Deterministic base-path step `z^base_{k+1} = z^base_k + w_k mu(x^base_k)` (App. B.2).
pub fn base_step(z_base_k: &Tensor, mu: &Tensor, w_k: f64) -> anyhow::Result<Tensor> {
    Ok((z_base_k + (mu * w_k)?)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn branches_are_b_major_and_noise_is_scaled() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let (b, m, d) = (2, 3, 4);
        let mu = Tensor::arange(0f32, (b * 8 * d) as f32, &dev)?.reshape((b, 8, d))?;
        let mut rng = Rng::new(5);
        let (a, eps) = branch_actions(&mu, 0.5, m, &mut rng)?;
        assert_eq!(a.dims(), &[b * m, 8, d]);
        let mu_v = mu.to_vec3::<f32>()?;
        let a_v = a.to_vec3::<f32>()?;
        let e_v = eps.to_vec3::<f32>()?;
        for (r, (ar, er)) in a_v.iter().zip(&e_v).enumerate() {
            let mr = &mu_v[r / m];
            for t in 0..8 {
                for j in 0..d {
                    let want = mr[t][j] + 0.5 * er[t][j];
                    assert!((ar[t][j] - want).abs() < 1e-5);
                }
            }
        }
        // Branches of one sample differ (independent noise); same seed, same draws.
        assert_ne!(a_v[0], a_v[1]);
        let (a2, _) = branch_actions(&mu, 0.5, m, &mut Rng::new(5))?;
        assert_eq!(a2.to_vec3::<f32>()?, a_v);
        // sigma = 0 collapses every branch onto the mean (deployment).
        let (a0, _) = branch_actions(&mu, 0.0, m, &mut rng)?;
        assert_eq!(a0.to_vec3::<f32>()?[m], mu_v[1]);
        assert!(branch_actions(&mu, f64::NAN, m, &mut rng).is_err());
        Ok(())
    }

    #[test]
    fn branch_latents_fork_from_base_without_touching_it() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let (b, m, d) = (2, 4, 3);
        let mut rng = Rng::new(9);
        let z = rng.randn((b, 8, d), DType::F32, &dev)?;
        let z_before = z.to_vec3::<f32>()?;
        let mu = rng.randn((b, 8, d), DType::F32, &dev)?;
        let (a, _) = branch_actions(&mu, 0.3, m, &mut rng)?;
        let zb = branch_latents(&z, &a, 0.169)?;
        assert_eq!(zb.dims(), &[b * m, 8, d]);
        // The base latent is unchanged, and the base step uses mu, not any branch.
        assert_eq!(z.to_vec3::<f32>()?, z_before);
        let next = base_step(&z, &mu, 0.169)?;
        let want = (&z + (&mu * 0.169)?)?;
        assert_eq!(next.to_vec3::<f32>()?, want.to_vec3::<f32>()?);
        // Each branch row = its sample's base latent + w_k a^(i).
        let (zv, av, bv) = (zb.to_vec3::<f32>()?, a.to_vec3::<f32>()?, z_before);
        for r in 0..b * m {
            for t in 0..8 {
                for j in 0..d {
                    let want = bv[r / m][t][j] + 0.169 * av[r][t][j];
                    assert!((zv[r][t][j] - want).abs() < 1e-6);
                }
            }
        }
        assert!(branch_latents(&z, &a.narrow(0, 0, 3)?, 0.1).is_err());
        Ok(())
    }
}
