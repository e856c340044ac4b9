//! Causal process reward (paper App. B.3): `r_k = p^prog_H + lambda_succ p^succ_H` on the final
//! retained frame of the post-edit reward-source future `~o_{k+1}`, and the reward scorer trait.

use serde::{Deserialize, Serialize};

/// One decoded RGB frame, `height x width x 3` bytes, row-major HWC (what Robometer reads).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameRgb {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl FrameRgb {
    /// Checked constructor: `data.len()` must be `height * width * 3`.
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> anyhow::Result<Self> {
        let f = Self {
            width,
            height,
            data,
        };
        f.check()?;
        Ok(f)
    }

    pub fn check(&self) -> anyhow::Result<()> {
        if self.width == 0 || self.height == 0 {
            anyhow::bail!("frame has an empty size {}x{}", self.width, self.height);
        }
        let want = self.width * self.height * 3;
        if self.data.len() != want {
            anyhow::bail!(
                "frame {}x{} RGB needs {want} bytes, got {}",
                self.width,
                self.height,
                self.data.len()
            );
        }
        Ok(())
    }

    /// Pixel `(y, x)` channel `c`.
    pub fn at(&self, y: usize, x: usize, c: usize) -> u8 {
        self.data[(y * self.width + x) * 3 + c]
    }
}

/// Per-frame progress and success predictions of one sample (same length as its frames).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameScores {
    pub progress: Vec<f32>,
    pub success: Vec<f32>,
}

/// A frozen reward model scoring ordered imagined frames against the task instruction
/// (paper: Robometer-4B). `frames[s]` are the ordered frames of sample `s`, `instructions[s]`
/// its instruction; the result has one [`FrameScores`] per sample, one entry per frame.
pub trait RewardScorer: Send + Sync {
    /// [`Self::score`] after its check that every sample has one instruction.
    fn score_samples(
        &self,
        frames: &[Vec<FrameRgb>],
        instructions: &[String],
    ) -> anyhow::Result<Vec<FrameScores>>;

    /// Scores each sample; errors unless `frames` and `instructions` have the same length.
    fn score(
        &self,
        frames: &[Vec<FrameRgb>],
        instructions: &[String],
    ) -> anyhow::Result<Vec<FrameScores>> {
        anyhow::ensure!(
            frames.len() == instructions.len(),
            "reward scorer: {} frame sequences but {} instructions",
            frames.len(),
            instructions.len()
        );
        self.score_samples(frames, instructions)
    }
}

/// Paper App. B.3: `r_k = p^prog_{H_judge} + lambda_succ p^succ_{H_judge}` (final retained frame).
pub fn process_reward(progress_final: f32, success_final: f32, lambda_succ: f64) -> f32 {
    (progress_final as f64 + lambda_succ * success_final as f64) as f32
}

/// [`process_reward`] of each scored sample, reading its frame `h_judge - 1` (the final retained
/// one). Errors on a sample with fewer frames or non-finite scores.
pub fn process_rewards(
    scores: &[FrameScores],
    h_judge: usize,
    lambda_succ: f64,
) -> anyhow::Result<Vec<f32>> {
    if h_judge == 0 {
        anyhow::bail!("process_rewards: h_judge must be >= 1");
    }
    scores
        .iter()
        .enumerate()
        .map(|(s, sc)| {
            let (p, q) = match (sc.progress.get(h_judge - 1), sc.success.get(h_judge - 1)) {
                (Some(p), Some(q)) => (*p, *q),
                _ => anyhow::bail!(
                    "sample {s}: {} progress / {} success scores, need H_judge = {h_judge}",
                    sc.progress.len(),
                    sc.success.len()
                ),
            };
            if !(p.is_finite() && q.is_finite()) {
                anyhow::bail!("sample {s}: non-finite score (progress {p}, success {q})");
            }
            Ok(process_reward(p, q, lambda_succ))
        })
        .collect()
}

/// Paper App. B.2: frozen world-model calls per sample, `K + K M + K M (H_judge - 1)`
/// (one base rollout per round, one seed rollout per branch, `H_judge - 1` AR steps per branch;
/// 100 at K = 4, M = 8, H_judge = 3).
pub fn wm_calls_per_sample(k: usize, m: usize, h_judge: usize) -> usize {
    k + k * m + k * m * h_judge.saturating_sub(1)
}

/// Paper App. B.3 reward-source rule: the composer index whose `beta` forms the reward query of
/// edit `a_k`. For `k < K - 1` the next-round query `q_{k+1}` uses `beta_{k+1}`; the final edit
/// (`k = K - 1`) has no `beta_K`, so the extra reward-only call reuses `beta_{K-1}`.
pub fn reward_beta_index(k: usize, rounds: usize) -> anyhow::Result<usize> {
    if k >= rounds {
        anyhow::bail!("reward_beta_index: round {k} out of range (K = {rounds})");
    }
    Ok(if k + 1 < rounds { k + 1 } else { rounds - 1 })
}

/// Whether the reward source of edit `a_k` is the extra reward-only rollout `o^rew_K`
/// (`k = K - 1`) rather than the next round's future `o_{k+1}`.
pub fn needs_extra_reward_call(k: usize, rounds: usize) -> bool {
    rounds > 0 && k + 1 == rounds
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reward_formula_call_count_and_beta_rule() -> anyhow::Result<()> {
        assert!((process_reward(0.7, 0.5, 0.2) - 0.8).abs() < 1e-6);
        assert_eq!(wm_calls_per_sample(4, 8, 3), 100);
        assert_eq!(wm_calls_per_sample(1, 1, 1), 2);
        let idx: Vec<usize> = (0..4)
            .map(|k| reward_beta_index(k, 4))
            .collect::<anyhow::Result<_>>()?;
        assert_eq!(idx, vec![1, 2, 3, 3]);
        assert_eq!(reward_beta_index(0, 1)?, 0);
        assert!(reward_beta_index(4, 4).is_err());
        assert!(needs_extra_reward_call(3, 4) && !needs_extra_reward_call(2, 4));
        Ok(())
    }

    #[test]
    fn rewards_read_the_final_retained_frame() -> anyhow::Result<()> {
        let s = vec![
            FrameScores {
                progress: vec![0.1, 0.2, 0.9],
                success: vec![0.0, 0.0, 1.0],
            },
            FrameScores {
                progress: vec![0.3, 0.3, 0.4],
                success: vec![0.0, 0.5, 0.25],
            },
        ];
        let r = process_rewards(&s, 3, 0.2)?;
        assert!(
            (r[0] - 1.1).abs() < 1e-6 && (r[1] - 0.45).abs() < 1e-6,
            "{r:?}"
        );
        assert!(process_rewards(&s, 4, 0.2).is_err());
        let bad = vec![FrameScores {
            progress: vec![f32::NAN],
            success: vec![0.0],
        }];
        assert!(process_rewards(&bad, 1, 0.2).is_err());
        assert!(FrameRgb::new(2, 2, vec![0; 11]).is_err());
        Ok(())
    }
}
