//! Group-relative advantage (paper App. B.4): within each group of M branches sharing
//! `x^base_k`, `A^(i) = (r^(i) - mean) / (std + eps)` with the population std (divide by M);
//! groups whose std is below a threshold carry no usable preference and are skipped.

use candle_core::{Device, Tensor};

/// Advantages of `n_groups * M` branches (same order as the rewards), with a 0/1 mask.
#[derive(Clone, Debug, PartialEq)]
pub struct GroupAdvantages {
    /// `A^(i)_k`; 0 for branches of skipped groups.
    pub adv: Vec<f32>,
    /// 1 for branches that enter the PPO loss, 0 for branches of skipped groups.
    pub mask: Vec<f32>,
    /// Population std of each group's rewards (a Table 7 diagnostic).
    pub group_std: Vec<f32>,
    /// Mean reward of each group (the sampled baseline; "score" diagnostic).
    pub group_mean: Vec<f32>,
    /// Groups skipped for near-zero spread.
    pub skipped: usize,
}

impl GroupAdvantages {
    pub fn groups(&self) -> usize {
        self.group_std.len()
    }

    /// `(adv, mask)` as 1-D f32 tensors for [`crate::objective::ppo_clip_loss`].
    pub fn to_tensors(&self, dev: &Device) -> anyhow::Result<(Tensor, Tensor)> {
        let n = self.adv.len();
        Ok((
            Tensor::from_vec(self.adv.clone(), n, dev)?,
            Tensor::from_vec(self.mask.clone(), n, dev)?,
        ))
    }
}

/// Paper App. B.4 on `rewards` laid out group-major with the `m` branches of a group contiguous
/// (the layout of [`crate::branching`]; several rounds may be concatenated). `eps` is the
/// stabiliser in the denominator, `min_std` the skip threshold (`std < min_std` is skipped).
pub fn group_advantages(
    rewards: &[f32],
    m: usize,
    eps: f64,
    min_std: f64,
) -> anyhow::Result<GroupAdvantages> {
    if m == 0 || !rewards.len().is_multiple_of(m) {
        anyhow::bail!(
            "group_advantages: {} rewards are not a whole number of groups of M = {m}",
            rewards.len()
        );
    }
    if let Some(i) = rewards.iter().position(|r| !r.is_finite()) {
        anyhow::bail!(
            "group_advantages: reward {i} is not finite ({})",
            rewards[i]
        );
    }
    let mut out = GroupAdvantages {
        adv: Vec::with_capacity(rewards.len()),
        mask: Vec::with_capacity(rewards.len()),
        group_std: vec![],
        group_mean: vec![],
        skipped: 0,
    };
    for g in rewards.chunks(m) {
        let mean = g.iter().map(|&r| r as f64).sum::<f64>() / m as f64;
        let var = g.iter().map(|&r| (r as f64 - mean).powi(2)).sum::<f64>() / m as f64;
        let std = var.sqrt();
        out.group_mean.push(mean as f32);
        out.group_std.push(std as f32);
        if std < min_std {
            out.skipped += 1;
            out.adv.extend(std::iter::repeat_n(0.0, m));
            out.mask.extend(std::iter::repeat_n(0.0, m));
        } else {
            out.adv
                .extend(g.iter().map(|&r| ((r as f64 - mean) / (std + eps)) as f32));
            out.mask.extend(std::iter::repeat_n(1.0, m));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn z_score_with_population_std_and_skips() -> anyhow::Result<()> {
        // Group 1: [1, 2, 3, 4]: mean 2.5, population var 1.25.
        // Group 2: constant -> skipped. Group 3: [0, 0, 0, 1]: mean 0.25, std sqrt(3)/4.
        let r = [1.0, 2.0, 3.0, 4.0, 0.5, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 1.0];
        let a = group_advantages(&r, 4, 1e-6, 1e-4)?;
        let s = 1.25f64.sqrt() + 1e-6;
        let want = [-1.5 / s, -0.5 / s, 0.5 / s, 1.5 / s];
        for (got, want) in a.adv.iter().zip(want) {
            assert!((*got as f64 - want).abs() < 1e-6, "{:?}", a.adv);
        }
        assert_eq!(&a.adv[4..8], &[0.0; 4]);
        assert_eq!(a.mask, vec![1., 1., 1., 1., 0., 0., 0., 0., 1., 1., 1., 1.]);
        assert_eq!((a.skipped, a.groups()), (1, 3));
        let s3 = 3f64.sqrt() / 4.0 + 1e-6;
        assert!((a.adv[11] as f64 - 0.75 / s3).abs() < 1e-5);
        // Standardised groups have zero mean and unit population std (up to eps).
        let g = &a.adv[0..4];
        let mean: f32 = g.iter().sum::<f32>() / 4.0;
        let var: f32 = g.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / 4.0;
        assert!(mean.abs() < 1e-6 && (var - 1.0).abs() < 1e-4);
        assert!(group_advantages(&r[..5], 4, 1e-6, 1e-4).is_err());
        assert!(group_advantages(&[f32::NAN, 0.0], 2, 1e-6, 1e-4).is_err());
        Ok(())
    }
}
