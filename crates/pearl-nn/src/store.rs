//! `ParamStore`: the one place where a parameter is created, loaded, marked trainable or frozen.
//!
//! It is a candle `SimpleBackend`, so models are built with an ordinary `VarBuilder` and their
//! weight names come from `vb.pp(...)`. For each requested name the store
//! 1. returns the tensor already created under that name (shared weights), else
//! 2. takes it from the loaded safetensors (pretrained weights or a Pearl checkpoint), else
//! 3. initialises it from a stream seeded by `(seed, name)`, so init does not depend on the
//!    order in which modules are built.
//!
//! Trainable names (decided by a predicate) become `Var`s; every other parameter is a plain
//! `Tensor`, which backprop skips at no cost.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::init::NormalOrUniform;
use candle_nn::{Init, VarBuilder};

use crate::rng::Rng;

type Predicate = Arc<dyn Fn(&str) -> bool + Send + Sync>;

#[derive(Default)]
struct Inner {
    loaded: HashMap<String, Tensor>,
    loaded_used: BTreeSet<String>,
    vars: BTreeMap<String, Var>,
    frozen: BTreeMap<String, Tensor>,
    initialised: BTreeSet<String>,
    /// Meta mode: name -> (shape, trainable); no storage is allocated.
    meta: BTreeMap<String, (Vec<usize>, bool)>,
}

/// Parameter store shared by the `VarBuilder`s of one model.
#[derive(Clone)]
pub struct ParamStore {
    seed: u64,
    meta: bool,
    trainable: Predicate,
    inner: Arc<Mutex<Inner>>,
}

impl std::fmt::Debug for ParamStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let g = self.lock();
        f.debug_struct("ParamStore")
            .field("seed", &self.seed)
            .field("vars", &g.vars.len())
            .field("frozen", &g.frozen.len())
            .finish()
    }
}

impl ParamStore {
    /// A store whose parameters are all initialised from `seed`; `trainable(name)` picks the `Var`s.
    pub fn new(seed: u64, trainable: impl Fn(&str) -> bool + Send + Sync + 'static) -> Self {
        Self {
            seed,
            meta: false,
            trainable: Arc::new(trainable),
            inner: Arc::new(Mutex::new(Inner::default())),
        }
    }

    /// Meta mode: builds a model without allocating its weights (each parameter is a stride-0
    /// view of one zero), recording names and shapes. Used to count the 7B preset's parameters
    /// from the very code that builds it, and to list weight names.
    pub fn meta(trainable: impl Fn(&str) -> bool + Send + Sync + 'static) -> Self {
        Self {
            meta: true,
            ..Self::new(0, trainable)
        }
    }

    /// `(name, shape, trainable)` of every parameter requested so far in meta mode.
    pub fn meta_params(&self) -> Vec<(String, Vec<usize>, bool)> {
        self.lock()
            .meta
            .iter()
            .map(|(k, (s, t))| (k.clone(), s.clone(), *t))
            .collect()
    }

    /// Every parameter trainable (handy in tests).
    pub fn all_trainable(seed: u64) -> Self {
        Self::new(seed, |_| true)
    }

    /// Every parameter frozen (inference).
    pub fn all_frozen(seed: u64) -> Self {
        Self::new(seed, |_| false)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Make tensors available under their names (later loads override earlier ones).
    pub fn load_tensors(&self, tensors: HashMap<String, Tensor>) {
        let mut g = self.lock();
        g.loaded.extend(tensors);
    }

    /// Load a safetensors file; `prefix` is prepended to every name (e.g. `"world_model."`).
    pub fn load_safetensors(&self, path: &Path, prefix: &str, dev: &Device) -> anyhow::Result<()> {
        let tensors = candle_core::safetensors::load(path, dev)
            .map_err(|e| anyhow::anyhow!("cannot read safetensors file {}: {e}", path.display()))?;
        self.load_tensors(
            tensors
                .into_iter()
                .map(|(k, v)| (format!("{prefix}{k}"), v))
                .collect(),
        );
        Ok(())
    }

    pub fn vb(&self, dtype: DType, dev: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self.clone()), dtype, dev.clone())
    }

    /// Trainable variables, sorted by name.
    pub fn vars(&self) -> Vec<(String, Var)> {
        self.lock()
            .vars
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    }

    /// Trainable variables whose names satisfy `keep`.
    pub fn vars_where(&self, keep: impl Fn(&str) -> bool) -> Vec<(String, Var)> {
        self.vars().into_iter().filter(|(k, _)| keep(k)).collect()
    }

    /// Frozen tensors, sorted by name.
    pub fn frozen(&self) -> Vec<(String, Tensor)> {
        self.lock()
            .frozen
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    }

    /// Names that were initialised from the seed rather than loaded.
    pub fn initialised_names(&self) -> Vec<String> {
        self.lock().initialised.iter().cloned().collect()
    }

    /// Loaded names that no module asked for (usually a sign of a naming mismatch).
    pub fn unused_loaded(&self) -> Vec<String> {
        let g = self.lock();
        let mut v: Vec<String> = g
            .loaded
            .keys()
            .filter(|k| !g.loaded_used.contains(*k))
            .cloned()
            .collect();
        v.sort();
        v
    }

    /// Error naming the first parameter matching `must_load` that was initialised, not loaded.
    pub fn require_loaded(
        &self,
        must_load: impl Fn(&str) -> bool,
        source: &str,
    ) -> anyhow::Result<()> {
        let missing: Vec<String> = self
            .initialised_names()
            .into_iter()
            .filter(|n| must_load(n))
            .collect();
        if let Some(first) = missing.first() {
            anyhow::bail!(
                "missing tensor `{first}` in {source} ({} missing in all)",
                missing.len()
            );
        }
        Ok(())
    }

    /// All trainable tensors by name (for checkpoints).
    pub fn trainable_tensors(&self) -> HashMap<String, Tensor> {
        self.vars()
            .into_iter()
            .map(|(k, v)| (k, v.as_tensor().clone()))
            .collect()
    }

    /// Overwrite a trainable variable in place (resume, CRG-PRL reference copies, tests).
    pub fn set_var(&self, name: &str, value: &Tensor) -> anyhow::Result<()> {
        let g = self.lock();
        let var = g
            .vars
            .get(name)
            .ok_or_else(|| anyhow::anyhow!("no trainable parameter named `{name}`"))?;
        if var.shape() != value.shape() {
            anyhow::bail!(
                "shape mismatch for `{name}`: model has {:?}, value has {:?}",
                var.shape(),
                value.shape()
            );
        }
        var.set(&value.to_dtype(var.dtype())?)?;
        Ok(())
    }

    /// Number of scalars in parameters whose names satisfy `keep` (trainable and frozen).
    pub fn count_where(&self, keep: impl Fn(&str) -> bool) -> usize {
        let g = self.lock();
        let m: usize = g
            .meta
            .iter()
            .filter(|(k, _)| keep(k))
            .map(|(_, (s, _))| s.iter().product::<usize>())
            .sum();
        let v: usize = g
            .vars
            .iter()
            .filter(|(k, _)| keep(k))
            .map(|(_, t)| t.elem_count())
            .sum();
        let f: usize = g
            .frozen
            .iter()
            .filter(|(k, _)| keep(k))
            .map(|(_, t)| t.elem_count())
            .sum();
        v + f + m
    }
}

/// Draw the initial value of a parameter from the `(seed, name)` stream.
pub fn init_tensor(
    seed: u64,
    name: &str,
    shape: &Shape,
    init: Init,
    dtype: DType,
    dev: &Device,
) -> Result<Tensor> {
    let mut rng = Rng::derive(seed, name);
    let t = match init {
        Init::Const(v) => Tensor::full(v as f32, shape, dev)?,
        Init::Randn { mean, stdev } => {
            (rng.randn(shape.clone(), DType::F32, dev)? * stdev)?.affine(1.0, mean)?
        }
        Init::Uniform { lo, up } => {
            rng.rand(shape.clone(), lo as f32, up as f32, DType::F32, dev)?
        }
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let fan = fan.for_shape(shape);
            let std = non_linearity.gain() / (fan as f64).sqrt();
            match dist {
                NormalOrUniform::Normal => (rng.randn(shape.clone(), DType::F32, dev)? * std)?,
                NormalOrUniform::Uniform => {
                    let b = (3f64).sqrt() * std;
                    rng.rand(shape.clone(), -b as f32, b as f32, DType::F32, dev)?
                }
            }
        }
    };
    t.to_dtype(dtype)
}

impl candle_nn::var_builder::SimpleBackend for ParamStore {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut g = self.lock();
        if self.meta {
            if let Some((shape, _)) = g.meta.get(name) {
                if shape.as_slice() != s.dims() {
                    candle_core::bail!("shape mismatch for `{name}`: {shape:?} vs {:?}", s.dims());
                }
            }
            let trainable = (self.trainable)(name);
            g.meta
                .insert(name.to_string(), (s.dims().to_vec(), trainable));
            return Tensor::zeros((), dtype, dev)?.broadcast_as(s);
        }
        if let Some(v) = g.vars.get(name) {
            return check_shape(name, v.as_tensor(), &s);
        }
        if let Some(t) = g.frozen.get(name) {
            return check_shape(name, t, &s);
        }
        let value = match g.loaded.get(name) {
            Some(t) => {
                let t = check_shape(name, t, &s)?.to_dtype(dtype)?.to_device(dev)?;
                g.loaded_used.insert(name.to_string());
                t
            }
            None => {
                g.initialised.insert(name.to_string());
                init_tensor(self.seed, name, &s, h, dtype, dev)?
            }
        };
        if (self.trainable)(name) {
            let var = Var::from_tensor(&value)?;
            let t = var.as_tensor().clone();
            g.vars.insert(name.to_string(), var);
            Ok(t)
        } else {
            g.frozen.insert(name.to_string(), value.clone());
            Ok(value)
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> Result<Tensor> {
        let g = self.lock();
        if let Some(v) = g.vars.get(name) {
            return Ok(v.as_tensor().clone());
        }
        if let Some(t) = g.frozen.get(name).or_else(|| g.loaded.get(name)) {
            return t.to_dtype(dtype)?.to_device(dev);
        }
        candle_core::bail!("cannot find tensor `{name}`")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        let g = self.lock();
        g.vars.contains_key(name)
            || g.frozen.contains_key(name)
            || g.loaded.contains_key(name)
            || g.meta.contains_key(name)
    }
}

fn check_shape(name: &str, t: &Tensor, s: &Shape) -> Result<Tensor> {
    if t.shape() != s {
        candle_core::bail!(
            "shape mismatch for `{name}`: expected {:?}, found {:?}",
            s.dims(),
            t.dims()
        );
    }
    Ok(t.clone())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_is_order_independent_and_split_by_predicate() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let a = ParamStore::new(3, |n| n.starts_with("head"));
        let vb = a.vb(DType::F32, &dev);
        let x1 = vb.pp("body").get_with_hints(
            4,
            "w",
            Init::Randn {
                mean: 0.,
                stdev: 1.,
            },
        )?;
        let y1 = vb.pp("head").get_with_hints(
            2,
            "w",
            Init::Randn {
                mean: 0.,
                stdev: 1.,
            },
        )?;
        let b = ParamStore::new(3, |_| false);
        let vb = b.vb(DType::F32, &dev);
        let y2 = vb.pp("head").get_with_hints(
            2,
            "w",
            Init::Randn {
                mean: 0.,
                stdev: 1.,
            },
        )?;
        let x2 = vb.pp("body").get_with_hints(
            4,
            "w",
            Init::Randn {
                mean: 0.,
                stdev: 1.,
            },
        )?;
        assert_eq!(x1.to_vec1::<f32>()?, x2.to_vec1::<f32>()?);
        assert_eq!(y1.to_vec1::<f32>()?, y2.to_vec1::<f32>()?);
        assert_eq!(a.vars().len(), 1);
        assert_eq!(a.frozen().len(), 1);
        Ok(())
    }

    #[test]
    fn meta_mode_counts_without_allocating() -> anyhow::Result<()> {
        let s = ParamStore::meta(|n| n.contains("lora"));
        let vb = s.vb(DType::F32, &Device::Cpu);
        let big = vb.pp("big").get((4096, 4096, 64), "weight")?;
        assert_eq!(big.dims(), &[4096, 4096, 64]);
        let _ = vb.pp("x.lora").get((3, 5), "w")?;
        assert_eq!(s.count_where(|_| true), 4096 * 4096 * 64 + 15);
        assert_eq!(s.count_where(|n| n.contains("lora")), 15);
        assert_eq!(s.meta_params().iter().filter(|p| p.2).count(), 1);
        Ok(())
    }

    #[test]
    fn loaded_tensors_win_and_missing_ones_are_named() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let s = ParamStore::all_frozen(0);
        s.load_tensors(HashMap::from([(
            "a.w".to_string(),
            Tensor::ones(3, DType::F32, &dev)?,
        )]));
        let vb = s.vb(DType::F32, &dev);
        let a = vb.pp("a").get(3, "w")?;
        assert_eq!(a.to_vec1::<f32>()?, vec![1.0; 3]);
        assert!(vb.pp("a").get(4, "w").is_err(), "shape mismatch must error");
        let _ = vb.pp("b").get(2, "w")?;
        let err = s
            .require_loaded(|n| n.starts_with('b'), "ckpt.safetensors")
            .unwrap_err();
        assert!(err.to_string().contains("b.w"), "{err}");
        Ok(())
    }
}
