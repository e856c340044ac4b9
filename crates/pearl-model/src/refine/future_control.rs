//! World-model controls of the ablation study (paper Table 5 asks what the world model's
//! future is worth): the imagined future `o_k` the FutureEncoder reads is either the world
//! model's own (the method), another sample's, or a constant. Applied at training and at
//! inference alike, so a control arm is trained and evaluated under the same replacement.
//! One more, `Real`, is an oracle of training and validation only: the sample's recorded
//! future, what a perfect world model would imagine.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

use candle_core::{Result, Tensor};
use pearl_nn::rng::Rng;
use pearl_world_model::{ImagineOverride, LatentWorldModel, RolloutNoise};
use serde::{Deserialize, Serialize};

/// What the FutureEncoder reads in place of `o_k = WM(q_k; eps_o)`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FutureControl {
    /// The world model's imagined future of this sample (the paper's method).
    #[default]
    Imagined,
    /// Another sample's imagined future: within a batch of B > 1, sample i reads sample
    /// (i + 1) mod B's (a derangement); a lone query (B = 1, serving) reads one drawn at random
    /// from the last [`SHUFFLE_BANK`] futures imagined at inference, zeros before the first.
    Shuffled,
    /// A constant future (zeros); the world model is not called.
    Zeros,
    /// The sample's real future: its recorded frames t+H, t+H+1 (the world model's training
    /// target) encoded by the world model's codec, the same in every round; the world model is
    /// not called. An upper bound on what a future can tell RefineNet: known in training and
    /// validation batches only, so a policy trained with it cannot act in a simulator.
    Real,
}

impl FutureControl {
    pub const NAMES: [&'static str; 4] = ["imagined", "shuffled", "zeros", "real"];

    pub fn parse(name: &str) -> anyhow::Result<Self> {
        match name {
            "imagined" => Ok(Self::Imagined),
            "shuffled" => Ok(Self::Shuffled),
            "zeros" => Ok(Self::Zeros),
            "real" => Ok(Self::Real),
            other => anyhow::bail!(
                "unknown future control `{other}` (known: {})",
                Self::NAMES.join(", ")
            ),
        }
    }
}

/// How many inference-time futures per round a lone `Shuffled` query draws from (about four
/// Meta-World episodes of 63 queries, so mostly another episode's future).
pub const SHUFFLE_BANK: usize = 256;

/// Recent inference-time futures per round, for `Shuffled` at B = 1. Shared by clones of a
/// policy; the draw is seeded by the number of futures banked so far, so the same query
/// sequence reads the same futures.
#[derive(Clone, Debug, Default)]
pub struct FutureBank {
    rounds: Arc<Mutex<Vec<RoundBank>>>,
}

#[derive(Debug, Default)]
struct RoundBank {
    futures: VecDeque<Tensor>,
    banked: u64,
}

impl FutureBank {
    /// Another sample's future for each row of `o` (B, ...) in round `k` (see
    /// [`FutureControl::Shuffled`]). At inference `o`'s rows are banked afterwards.
    pub fn shuffled(&self, o: &Tensor, k: usize, train: bool) -> Result<Tensor> {
        let b = o.dim(0)?;
        if b > 1 {
            let rotated: Vec<u32> = (0..b as u32).map(|i| (i + 1) % b as u32).collect();
            return o.index_select(&Tensor::new(rotated, o.device())?, 0);
        }
        if train {
            // One training sample has no other: a constant is the only uninformative choice.
            return o.zeros_like();
        }
        let mut rounds = self
            .rounds
            .lock()
            .map_err(|_| candle_core::Error::Msg("future bank lock poisoned".into()))?;
        if rounds.len() <= k {
            rounds.resize_with(k + 1, RoundBank::default);
        }
        let bank = &mut rounds[k];
        let out = if bank.futures.is_empty() {
            o.zeros_like()?
        } else {
            let i = Rng::derive(bank.banked, &format!("future_bank/{k}")).below(bank.futures.len());
            bank.futures[i].clone()
        };
        bank.futures.push_back(o.detach());
        if bank.futures.len() > SHUFFLE_BANK {
            bank.futures.pop_front();
        }
        bank.banked += 1;
        Ok(out)
    }
}

/// A world model that answers every query with one known future latent (B, V, C, F, h, w), for
/// [`FutureControl::Real`]; everything else is the wrapped model's ([`ImagineOverride`]).
pub struct KnownFuture<'a> {
    inner: &'a dyn LatentWorldModel,
    latent: Tensor,
}

impl<'a> KnownFuture<'a> {
    /// `frames` (B, V, F, 3, S, S) in [0, 1], encoded once by `inner`'s codec (no gradient).
    pub fn encode(inner: &'a dyn LatentWorldModel, frames: &Tensor) -> Result<Self> {
        let latent = inner.encode_frames(frames)?.detach();
        Ok(Self { inner, latent })
    }
}

impl ImagineOverride for KnownFuture<'_> {
    fn inner(&self) -> &dyn LatentWorldModel {
        self.inner
    }
    fn imagine(&self, cond: &Tensor, _noise: &RolloutNoise, _train: bool) -> Result<Tensor> {
        if cond.dim(0)? != self.latent.dim(0)? {
            candle_core::bail!(
                "known future has {} rows but the query {}",
                self.latent.dim(0)?,
                cond.dim(0)?
            );
        }
        self.latent.to_dtype(cond.dtype())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn rows(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    #[test]
    fn batch_rotation_is_a_derangement() -> Result<()> {
        let o = Tensor::arange(0f32, 6., &Device::Cpu)?.reshape((3, 2))?;
        let s = FutureBank::default().shuffled(&o, 0, true)?;
        assert_eq!(rows(&s), vec![2., 3., 4., 5., 0., 1.]);
        Ok(())
    }

    #[test]
    fn lone_queries_read_earlier_futures_deterministically() -> Result<()> {
        let draw = || -> Result<Vec<Vec<f32>>> {
            let bank = FutureBank::default();
            (0..6)
                .map(|i| {
                    let o = Tensor::full(i as f32 + 1.0, (1, 2), &Device::Cpu)?;
                    Ok(rows(&bank.shuffled(&o, 0, false)?))
                })
                .collect()
        };
        let a = draw()?;
        assert_eq!(a[0], vec![0., 0.], "nothing banked yet: zeros");
        for (i, r) in a.iter().enumerate().skip(1) {
            // Always an earlier query's future, never this query's own.
            assert!(r[0] >= 1.0 && r[0] <= i as f32, "call {i}: {r:?}");
        }
        assert_eq!(a, draw()?, "same query sequence, same futures");
        Ok(())
    }

    #[test]
    fn parse_names() {
        for n in FutureControl::NAMES {
            assert!(FutureControl::parse(n).is_ok());
        }
        assert!(FutureControl::parse("noise")
            .unwrap_err()
            .to_string()
            .contains("imagined, shuffled, zeros, real"));
    }
}
