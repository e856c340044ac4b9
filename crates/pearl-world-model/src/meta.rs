//! A "meta" parameter backend: records every requested parameter's name and shape and hands
//! back a zero-stride broadcast view of a single zero, so building the 300M-parameter paper
//! model allocates (almost) nothing. Used to enumerate state_dict names and count parameters.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Result, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};

/// Records `(name -> shape)` of every parameter a module asks for.
#[derive(Clone, Default)]
pub struct ShapeRecorder {
    shapes: Arc<Mutex<BTreeMap<String, Vec<usize>>>>,
}

impl ShapeRecorder {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn vb(&self, dtype: DType, dev: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self.clone()), dtype, dev.clone())
    }

    /// Recorded names and shapes, sorted by name.
    pub fn shapes(&self) -> BTreeMap<String, Vec<usize>> {
        self.shapes
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// Total number of scalars recorded.
    pub fn num_params(&self) -> usize {
        self.shapes()
            .values()
            .map(|s| s.iter().product::<usize>())
            .sum()
    }
}

impl SimpleBackend for ShapeRecorder {
    fn get(&self, s: Shape, name: &str, _h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        self.shapes
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(name.to_string(), s.dims().to_vec());
        let ones = vec![1usize; s.rank()];
        Tensor::zeros(ones, dtype, dev)?.broadcast_as(s)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("ShapeRecorder cannot provide `{name}` without a shape")
    }

    /// candle's VAE attention picks diffusers' current names (`to_q`, `to_k`, `to_v`,
    /// `to_out.0`) when `to_q.weight` exists, else the deprecated `query`/`key`/... names.
    /// A PyTorch `AutoencoderKL` state_dict (diffusers >= 0.15) has the current names.
    fn contains_tensor(&self, name: &str) -> bool {
        name.ends_with("to_q.weight")
    }
}
