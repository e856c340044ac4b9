//! Seeded randomness. candle's CPU `Tensor::randn` cannot be seeded, so every stochastic piece of
//! Pearl draws from this ChaCha8 stream instead: the same seed gives the same numbers.

use candle_core::{DType, Device, Result, Shape, Tensor};
use rand::{Rng as _, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// A seeded random stream whose position can be saved and restored (for resumable training).
#[derive(Clone, Debug)]
pub struct Rng {
    seed: u64,
    inner: ChaCha8Rng,
}

/// Serialisable position of an [`Rng`].
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, Eq)]
pub struct RngState {
    pub seed: u64,
    pub word_pos: u128,
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self {
            seed,
            inner: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// An independent stream derived from this seed and a label (e.g. a parameter name).
    pub fn derive(seed: u64, label: &str) -> Self {
        Self::new(seed ^ fnv1a(label.as_bytes()).rotate_left(17))
    }

    pub fn state(&self) -> RngState {
        RngState {
            seed: self.seed,
            word_pos: self.inner.get_word_pos(),
        }
    }

    pub fn from_state(state: &RngState) -> Self {
        let mut rng = Self::new(state.seed);
        rng.inner.set_word_pos(state.word_pos);
        rng
    }

    pub fn next_u64(&mut self) -> u64 {
        self.inner.random()
    }

    pub fn uniform_f32(&mut self) -> f32 {
        self.inner.random::<f32>()
    }

    /// Uniform integer in `0..n` (n > 0).
    pub fn below(&mut self, n: usize) -> usize {
        self.inner.random_range(0..n.max(1))
    }

    pub fn normal_vec(&mut self, n: usize) -> Vec<f32> {
        (0..n)
            .map(|_| StandardNormal.sample(&mut self.inner))
            .collect()
    }

    pub fn uniform_vec(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n)
            .map(|_| lo + (hi - lo) * self.inner.random::<f32>())
            .collect()
    }

    /// Standard-normal tensor.
    pub fn randn<S: Into<Shape>>(
        &mut self,
        shape: S,
        dtype: DType,
        dev: &Device,
    ) -> Result<Tensor> {
        let shape = shape.into();
        let v = self.normal_vec(shape.elem_count());
        Tensor::from_vec(v, shape, dev)?.to_dtype(dtype)
    }

    /// Uniform tensor in `[lo, hi)`.
    pub fn rand<S: Into<Shape>>(
        &mut self,
        shape: S,
        lo: f32,
        hi: f32,
        dtype: DType,
        dev: &Device,
    ) -> Result<Tensor> {
        let shape = shape.into();
        let v = self.uniform_vec(shape.elem_count(), lo, hi);
        Tensor::from_vec(v, shape, dev)?.to_dtype(dtype)
    }

    /// In-place Fisher-Yates shuffle.
    pub fn shuffle<T>(&mut self, xs: &mut [T]) {
        for i in (1..xs.len()).rev() {
            let j = self.inner.random_range(0..=i);
            xs.swap(i, j);
        }
    }
}

/// FNV-1a: a stable (cross-platform, cross-version) 64-bit hash for deriving seeds from names.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_numbers_and_state_restores() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        assert_eq!(a.normal_vec(5), b.normal_vec(5));
        let st = a.state();
        let x = a.normal_vec(3);
        let mut c = Rng::from_state(&st);
        assert_eq!(x, c.normal_vec(3));
        assert_ne!(Rng::new(8).normal_vec(3), Rng::new(7).normal_vec(3));
    }

    #[test]
    fn derived_streams_differ_by_label() {
        let a = Rng::derive(1, "a.weight").normal_vec(4);
        let b = Rng::derive(1, "b.weight").normal_vec(4);
        assert_ne!(a, b);
        assert_eq!(a, Rng::derive(1, "a.weight").normal_vec(4));
    }
}
