//! Optimisation: a fused in-place AdamW, the warm-up + cosine learning-rate schedule and global
//! gradient-norm clipping (paper App. A, Table 9: AdamW, lr 2e-4 with 200-step warm-up and cosine
//! decay, weight decay 0.01, grad clip 1.0).
//!
//! [`AdamW`] follows `torch.optim.AdamW` (decoupled weight decay `p -= lr*wd*p`, bias correction,
//! `eps` added after `sqrt(v_hat)`). On CPU with contiguous f32 parameters it updates parameter,
//! first and second moment in a single pass over the raw slices (a candle in-place custom op on
//! the parameter's storage; the moments live in plain `Vec<f32>`s), with no per-op allocation.
//! candle's own `AdamW` builds about 14 temporary tensors per parameter per step. On other
//! devices or dtypes it falls back to tensor ops, with moments kept in f32.

use std::cell::RefCell;
use std::collections::{BTreeSet, HashMap};

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, DType, Device, InplaceOp2, Layout, Result, Tensor, Var};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Hyper-parameters shared by every group unless a [`ParamGroup`] overrides `lr`/`weight_decay`.
/// Defaults are PyTorch's (`lr` 1e-3, betas (0.9, 0.999), eps 1e-8, weight decay 0.01).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AdamWConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

impl AdamWConfig {
    /// Paper Table 9 (LIBERO SFT): lr 2e-4, weight decay 0.01.
    pub fn paper_sft() -> Self {
        Self {
            lr: 2e-4,
            ..Self::default()
        }
    }
}

/// A named set of parameters with its own learning rate / weight decay (PyTorch param groups).
/// CRG-PRL, for instance, trains one module at 1e-5 and another at 5e-6.
#[derive(Clone, Debug)]
pub struct ParamGroup {
    pub name: String,
    pub params: Vec<(String, Var)>,
    /// `None`: the optimizer's `AdamWConfig::lr`.
    pub lr: Option<f64>,
    /// `None`: the optimizer's `AdamWConfig::weight_decay`.
    pub weight_decay: Option<f64>,
}

impl ParamGroup {
    pub fn new(name: impl Into<String>, params: Vec<(String, Var)>) -> Self {
        Self {
            name: name.into(),
            params,
            lr: None,
            weight_decay: None,
        }
    }

    pub fn with_lr(mut self, lr: f64) -> Self {
        self.lr = Some(lr);
        self
    }

    pub fn with_weight_decay(mut self, wd: f64) -> Self {
        self.weight_decay = Some(wd);
        self
    }
}

/// Adam moments of one parameter: host vectors for the fused CPU path, f32 tensors otherwise.
#[derive(Debug)]
enum Moments {
    Host { m: Vec<f32>, v: Vec<f32> },
    Device { m: Tensor, v: Tensor },
}

#[derive(Debug)]
struct ParamState {
    name: String,
    var: Var,
    /// Optimizer steps this parameter has taken (PyTorch keeps a per-parameter `step`).
    step: u64,
    moments: Moments,
    /// f32 master copy of a bf16 / f16 parameter (mixed precision): updates accumulate here
    /// and the parameter holds its rounded value, so steps below the parameter's precision are
    /// not lost. `None` for f32 / f64 parameters.
    master: Option<Tensor>,
}

/// The f32 master copy a low-precision parameter needs (see [`ParamState::master`]).
fn master_of(var: &Var) -> Result<Option<Tensor>> {
    Ok(match var.dtype() {
        DType::BF16 | DType::F16 => Some(var.as_tensor().to_dtype(DType::F32)?.copy()?),
        _ => None,
    })
}

#[derive(Debug)]
struct GroupState {
    name: String,
    lr: f64,
    weight_decay: f64,
    params: Vec<ParamState>,
}

/// Per-step constants of one parameter update.
#[derive(Clone, Copy, Debug)]
struct StepConsts {
    /// `1 - lr * wd`
    decay: f32,
    beta1: f32,
    beta2: f32,
    one_minus_beta1: f32,
    one_minus_beta2: f32,
    /// `lr / (1 - beta1^t)`
    step_size: f32,
    /// `1 / sqrt(1 - beta2^t)`
    inv_bc2_sqrt: f32,
    eps: f32,
    /// Gradient multiplier (clipping coefficient folded into the update).
    grad_scale: f32,
}

impl StepConsts {
    fn new(lr: f64, wd: f64, cfg: &AdamWConfig, t: u64, grad_scale: f64) -> Self {
        let t = t.min(i32::MAX as u64) as i32;
        let bc1 = 1.0 - cfg.beta1.powi(t);
        let bc2 = 1.0 - cfg.beta2.powi(t);
        Self {
            decay: (1.0 - lr * wd) as f32,
            beta1: cfg.beta1 as f32,
            beta2: cfg.beta2 as f32,
            one_minus_beta1: (1.0 - cfg.beta1) as f32,
            one_minus_beta2: (1.0 - cfg.beta2) as f32,
            step_size: (lr / bc1) as f32,
            inv_bc2_sqrt: (1.0 / bc2.sqrt()) as f32,
            eps: cfg.eps as f32,
            grad_scale: grad_scale as f32,
        }
    }
}

/// The single-pass update over one contiguous chunk.
#[inline]
fn adamw_kernel(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: StepConsts) {
    for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
        let g = g * c.grad_scale;
        let mi = c.beta1 * *m + c.one_minus_beta1 * g;
        let vi = c.beta2 * *v + c.one_minus_beta2 * (g * g);
        *m = mi;
        *v = vi;
        let denom = vi.sqrt() * c.inv_bc2_sqrt + c.eps;
        *p = *p * c.decay - c.step_size * (mi / denom);
    }
}

/// Tensors at least this large are updated in parallel chunks (rayon).
const PAR_MIN: usize = 1 << 16;
const PAR_CHUNK: usize = 1 << 14;

fn adamw_slices(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: StepConsts) {
    if p.len() >= PAR_MIN && rayon::current_num_threads() > 1 {
        p.par_chunks_mut(PAR_CHUNK)
            .zip(g.par_chunks(PAR_CHUNK))
            .zip(m.par_chunks_mut(PAR_CHUNK))
            .zip(v.par_chunks_mut(PAR_CHUNK))
            .for_each(|(((p, g), m), v)| adamw_kernel(p, g, m, v, c));
    } else {
        adamw_kernel(p, g, m, v, c);
    }
}

/// candle in-place op: `dst` is the parameter's storage, the source is its gradient; the moments
/// are borrowed for the duration of the call.
struct FusedAdamWOp<'a> {
    m: RefCell<&'a mut [f32]>,
    v: RefCell<&'a mut [f32]>,
    c: StepConsts,
}

impl InplaceOp2 for FusedAdamWOp<'_> {
    fn name(&self) -> &'static str {
        "pearl-fused-adamw"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let (CpuStorage::F32(p), CpuStorage::F32(g)) = (s1, s2) else {
            candle_core::bail!("fused AdamW needs f32 parameter and gradient");
        };
        let (Some((p0, p1)), Some((g0, g1))) = (l1.contiguous_offsets(), l2.contiguous_offsets())
        else {
            candle_core::bail!("fused AdamW needs contiguous parameter and gradient");
        };
        let mut m = self.m.borrow_mut();
        let mut v = self.v.borrow_mut();
        let n = p1 - p0;
        if g1 - g0 != n || m.len() != n || v.len() != n {
            candle_core::bail!(
                "fused AdamW length mismatch: param {n}, grad {}, m {}, v {}",
                g1 - g0,
                m.len(),
                v.len()
            );
        }
        adamw_slices(&mut p[p0..p1], &g[g0..g1], &mut m, &mut v, self.c);
        Ok(())
    }
}

fn fused_eligible(var: &Var, grad: &Tensor) -> bool {
    matches!(var.device(), Device::Cpu)
        && var.dtype() == DType::F32
        && grad.dtype() == DType::F32
        && matches!(grad.device(), Device::Cpu)
        && var.as_tensor().is_contiguous()
}

/// AdamW with PyTorch semantics, parameter groups, a fused CPU path and resumable state.
///
/// Per parameter and step `t` (1-based, per parameter as in PyTorch):
/// `p *= 1 - lr*wd; m = b1*m + (1-b1)*g; v = b2*v + (1-b2)*g^2;
///  p -= lr/(1-b1^t) * m / (sqrt(v)/sqrt(1-b2^t) + eps)`.
/// Parameters without a gradient in a step are skipped (their `t` does not advance).
#[derive(Debug)]
pub struct AdamW {
    cfg: AdamWConfig,
    groups: Vec<GroupState>,
    lr_scale: f64,
    steps: u64,
    fused: bool,
}

/// Key prefix of per-parameter entries in [`AdamW::state`].
pub const STATE_PREFIX: &str = "state.";
/// Key of the optimizer-level step counter in [`AdamW::state`].
pub const STATE_STEP_KEY: &str = "meta.step";

impl AdamW {
    /// One group holding every parameter.
    pub fn new(params: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<Self> {
        Self::with_groups(vec![ParamGroup::new("default", params)], cfg)
    }

    /// Several groups; parameter names must be unique across groups. Non-float parameters are
    /// an error (they cannot be optimised).
    pub fn with_groups(groups: Vec<ParamGroup>, cfg: AdamWConfig) -> Result<Self> {
        let mut seen = BTreeSet::new();
        let mut gs = Vec::with_capacity(groups.len());
        for g in groups {
            let mut params = Vec::with_capacity(g.params.len());
            for (name, var) in g.params {
                if !seen.insert(name.clone()) {
                    candle_core::bail!("parameter `{name}` appears twice in the optimizer groups");
                }
                if !var.dtype().is_float() {
                    candle_core::bail!("parameter `{name}` has non-float dtype {:?}", var.dtype());
                }
                let moments = Self::zero_moments(&var)?;
                let master = master_of(&var)?;
                params.push(ParamState {
                    name,
                    var,
                    step: 0,
                    moments,
                    master,
                });
            }
            gs.push(GroupState {
                name: g.name,
                lr: g.lr.unwrap_or(cfg.lr),
                weight_decay: g.weight_decay.unwrap_or(cfg.weight_decay),
                params,
            });
        }
        Ok(Self {
            cfg,
            groups: gs,
            lr_scale: 1.0,
            steps: 0,
            fused: true,
        })
    }

    fn zero_moments(var: &Var) -> Result<Moments> {
        if matches!(var.device(), Device::Cpu) && var.dtype() == DType::F32 {
            let n = var.elem_count();
            Ok(Moments::Host {
                m: vec![0.0; n],
                v: vec![0.0; n],
            })
        } else {
            let z = Tensor::zeros(var.shape(), DType::F32, var.device())?;
            Ok(Moments::Device { m: z.clone(), v: z })
        }
    }

    pub fn config(&self) -> &AdamWConfig {
        &self.cfg
    }

    /// `false` forces the tensor-op path everywhere (reference / debugging).
    pub fn set_fused(&mut self, fused: bool) {
        self.fused = fused;
    }

    /// Multiplier applied to every group's base lr (drive it with [`LrSchedule::factor`]).
    pub fn set_lr_scale(&mut self, scale: f64) {
        self.lr_scale = scale;
    }

    pub fn lr_scale(&self) -> f64 {
        self.lr_scale
    }

    /// Set the base lr of every group.
    pub fn set_lr(&mut self, lr: f64) {
        for g in &mut self.groups {
            g.lr = lr;
        }
    }

    /// Set the base lr of the group called `name`.
    pub fn set_group_lr(&mut self, name: &str, lr: f64) -> Result<()> {
        match self.groups.iter_mut().find(|g| g.name == name) {
            Some(g) => {
                g.lr = lr;
                Ok(())
            }
            None => candle_core::bail!("no optimizer parameter group named `{name}`"),
        }
    }

    /// `(group name, effective lr = base lr * scale)` for every group.
    pub fn group_lrs(&self) -> Vec<(String, f64)> {
        self.groups
            .iter()
            .map(|g| (g.name.clone(), g.lr * self.lr_scale))
            .collect()
    }

    /// Effective lr of the first group (the only one in the common case).
    pub fn lr(&self) -> f64 {
        self.groups.first().map_or(0.0, |g| g.lr * self.lr_scale)
    }

    /// Number of `step` calls so far (also restored by `load_state`).
    pub fn step_count(&self) -> u64 {
        self.steps
    }

    /// Total number of optimised parameters.
    pub fn num_params(&self) -> usize {
        self.groups
            .iter()
            .flat_map(|g| &g.params)
            .map(|p| p.var.elem_count())
            .sum()
    }

    /// `(name, var)` of every optimised parameter, in group order.
    pub fn vars(&self) -> Vec<(String, Var)> {
        self.groups
            .iter()
            .flat_map(|g| &g.params)
            .map(|p| (p.name.clone(), p.var.clone()))
            .collect()
    }

    /// One optimizer step with the gradients in `grads`.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step_scaled(grads, 1.0)
    }

    /// One optimizer step with every gradient multiplied by `grad_scale` on the fly (no scaled
    /// copy is made): pair it with [`grad_norm`] and [`clip_coef`] to clip without allocating.
    pub fn step_scaled(&mut self, grads: &GradStore, grad_scale: f64) -> Result<()> {
        self.steps += 1;
        let cfg = self.cfg.clone();
        for g in &mut self.groups {
            let lr = g.lr * self.lr_scale;
            let wd = g.weight_decay;
            for p in &mut g.params {
                let Some(grad) = grads.get(p.var.as_tensor()) else {
                    continue;
                };
                p.step += 1;
                let c = StepConsts::new(lr, wd, &cfg, p.step, grad_scale);
                if self.fused && fused_eligible(&p.var, grad) {
                    Self::ensure_host(p)?;
                    let grad = grad.contiguous()?;
                    let Moments::Host { m, v } = &mut p.moments else {
                        unreachable!("ensure_host just made the moments host vectors")
                    };
                    let op = FusedAdamWOp {
                        m: RefCell::new(m.as_mut_slice()),
                        v: RefCell::new(v.as_mut_slice()),
                        c,
                    };
                    p.var.as_tensor().inplace_op2(&grad, &op).map_err(|e| {
                        candle_core::Error::Msg(format!("AdamW step on `{}`: {e}", p.name))
                    })?;
                } else {
                    Self::ensure_device(p)?;
                    Self::tensor_step(p, grad, lr, wd, grad_scale, &cfg)?;
                }
            }
        }
        Ok(())
    }

    /// Reference path with candle tensor ops (any device / dtype; moments in f32).
    fn tensor_step(
        p: &mut ParamState,
        grad: &Tensor,
        lr: f64,
        wd: f64,
        grad_scale: f64,
        cfg: &AdamWConfig,
    ) -> Result<()> {
        let Moments::Device { m, v } = &mut p.moments else {
            candle_core::bail!("AdamW internal: moments of `{}` not on device", p.name);
        };
        let t = p.step.min(i32::MAX as u64) as i32;
        let bc1 = 1.0 - cfg.beta1.powi(t);
        let bc2 = 1.0 - cfg.beta2.powi(t);
        let mut g = grad.to_dtype(DType::F32)?;
        if grad_scale != 1.0 {
            g = (g * grad_scale)?;
        }
        let next_m = ((&*m * cfg.beta1)? + (&g * (1.0 - cfg.beta1))?)?;
        let next_v = ((&*v * cfg.beta2)? + (g.sqr()? * (1.0 - cfg.beta2))?)?;
        let denom = ((next_v.sqrt()? / bc2.sqrt())? + cfg.eps)?;
        let current = match &p.master {
            Some(w) => w.clone(),
            None => p.var.as_tensor().to_dtype(DType::F32)?,
        };
        let theta = (current * (1.0 - lr * wd))?;
        let theta = (theta - ((&next_m / denom)? * (lr / bc1))?)?;
        p.var.set(&theta.to_dtype(p.var.dtype())?)?;
        if p.master.is_some() {
            p.master = Some(theta);
        }
        *m = next_m;
        *v = next_v;
        Ok(())
    }

    fn ensure_host(p: &mut ParamState) -> Result<()> {
        if let Moments::Device { m, v } = &p.moments {
            let to_vec = |t: &Tensor| t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>();
            p.moments = Moments::Host {
                m: to_vec(m)?,
                v: to_vec(v)?,
            };
        }
        Ok(())
    }

    fn ensure_device(p: &mut ParamState) -> Result<()> {
        if let Moments::Host { m, v } = &p.moments {
            let shape = p.var.shape().clone();
            let dev = p.var.device().clone();
            p.moments = Moments::Device {
                m: Tensor::from_slice(m, shape.clone(), &dev)?,
                v: Tensor::from_slice(v, shape, &dev)?,
            };
        }
        Ok(())
    }

    /// Resumable state as named tensors (save with safetensors): for every parameter `P`,
    /// `state.P.exp_avg` and `state.P.exp_avg_sq` (f32, parameter shape, on CPU) and
    /// `state.P.step` (f64, shape `[1]`); plus `meta.step` (f64, `[1]`), the number of steps.
    pub fn state(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for p in self.groups.iter().flat_map(|g| &g.params) {
            let (m, v) = match &p.moments {
                Moments::Host { m, v } => (
                    Tensor::from_slice(m, p.var.shape(), &Device::Cpu)?,
                    Tensor::from_slice(v, p.var.shape(), &Device::Cpu)?,
                ),
                Moments::Device { m, v } => {
                    (m.to_device(&Device::Cpu)?, v.to_device(&Device::Cpu)?)
                }
            };
            out.insert(format!("{STATE_PREFIX}{}.exp_avg", p.name), m);
            out.insert(format!("{STATE_PREFIX}{}.exp_avg_sq", p.name), v);
            out.insert(
                format!("{STATE_PREFIX}{}.step", p.name),
                Tensor::from_slice(&[p.step as f64], 1, &Device::Cpu)?,
            );
            if let Some(w) = &p.master {
                out.insert(
                    format!("{STATE_PREFIX}{}.master", p.name),
                    w.to_device(&Device::Cpu)?,
                );
            }
        }
        out.insert(
            STATE_STEP_KEY.to_string(),
            Tensor::from_slice(&[self.steps as f64], 1, &Device::Cpu)?,
        );
        Ok(out)
    }

    /// Restore what [`AdamW::state`] produced. Every parameter of this optimizer must be present
    /// with a matching shape; the error names the missing or mismatched key. Nothing is changed
    /// unless the whole state is valid.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>) -> Result<()> {
        let get = |key: &str| -> Result<&Tensor> {
            state.get(key).ok_or_else(|| {
                candle_core::Error::Msg(format!("optimizer state has no tensor `{key}`"))
            })
        };
        let scalar = |key: &str| -> Result<u64> {
            let t = get(key)?;
            let v = t
                .flatten_all()?
                .to_dtype(DType::F64)?
                .to_vec1::<f64>()
                .map_err(|e| candle_core::Error::Msg(format!("optimizer state `{key}`: {e}")))?;
            match v.as_slice() {
                [x] if *x >= 0.0 && x.fract() == 0.0 => Ok(*x as u64),
                _ => candle_core::bail!(
                    "optimizer state `{key}` is not a single non-negative integer"
                ),
            }
        };
        let steps = scalar(STATE_STEP_KEY)?;
        let mut staged = Vec::new();
        for p in self.groups.iter().flat_map(|g| &g.params) {
            let mut pair = Vec::with_capacity(2);
            for suffix in ["exp_avg", "exp_avg_sq"] {
                let key = format!("{STATE_PREFIX}{}.{suffix}", p.name);
                let t = get(&key)?;
                if t.shape() != p.var.shape() {
                    candle_core::bail!(
                        "optimizer state `{key}` has shape {:?}, parameter has {:?}",
                        t.shape(),
                        p.var.shape()
                    );
                }
                pair.push(t.to_dtype(DType::F32)?);
            }
            let step = scalar(&format!("{STATE_PREFIX}{}.step", p.name))?;
            let v = pair.pop().expect("two moments pushed");
            let m = pair.pop().expect("two moments pushed");
            // A low-precision parameter resumes from its master copy when the state has one
            // (older states without it fall back to the parameter's own value).
            let master = match (
                &p.master,
                state.get(&format!("{STATE_PREFIX}{}.master", p.name)),
            ) {
                (Some(_), Some(w)) if w.shape() == p.var.shape() => Some(w.to_dtype(DType::F32)?),
                (Some(_), _) => master_of(&p.var)?,
                (None, _) => None,
            };
            staged.push((m, v, step, master));
        }
        let params = self.groups.iter_mut().flat_map(|g| g.params.iter_mut());
        for (p, (m, v, step, master)) in params.zip(staged) {
            p.step = step;
            p.master = match master {
                Some(w) => Some(w.to_device(p.var.device())?),
                None => None,
            };
            p.moments = Moments::Device {
                m: m.to_device(p.var.device())?,
                v: v.to_device(p.var.device())?,
            };
            if matches!(p.var.device(), Device::Cpu) && p.var.dtype() == DType::F32 {
                Self::ensure_host(p)?;
            }
        }
        self.steps = steps;
        Ok(())
    }
}

impl candle_nn::Optimizer for AdamW {
    type Config = AdamWConfig;

    /// Parameters are named by position (`"0"`, `"1"`, ...).
    fn new(vars: Vec<Var>, config: AdamWConfig) -> Result<Self> {
        let params = vars
            .into_iter()
            .filter(|v| v.dtype().is_float())
            .enumerate()
            .map(|(i, v)| (i.to_string(), v))
            .collect();
        AdamW::new(params, config)
    }

    fn step(&mut self, grads: &GradStore) -> Result<()> {
        AdamW::step(self, grads)
    }

    fn learning_rate(&self) -> f64 {
        self.lr()
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.set_lr(lr);
        self.lr_scale = 1.0;
    }
}

/// Learning-rate schedule: linear warm-up from 0 to `peak_lr` over `warmup` steps, then cosine
/// decay to `min_lr` at step `total` (flat at `min_lr` afterwards). Paper Table 9: peak 2e-4,
/// 200-step warm-up, cosine decay. Same curve as `transformers.get_cosine_schedule_with_warmup`
/// (with `min_lr` as in its `cosine_with_min_lr` variant): `lr(n)` is the rate for the optimizer
/// step with 0-based index `n`, so `lr(0) == 0` when `warmup > 0`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LrSchedule {
    pub peak_lr: f64,
    pub warmup: u64,
    pub total: u64,
    #[serde(default)]
    pub min_lr: f64,
}

impl LrSchedule {
    pub fn new(peak_lr: f64, warmup: u64, total: u64) -> Self {
        Self {
            peak_lr,
            warmup,
            total,
            min_lr: 0.0,
        }
    }

    /// Paper Table 9, LIBERO: 2e-4, 200-step warm-up, cosine to 0 over `total` steps.
    pub fn paper_libero(total: u64) -> Self {
        Self::new(2e-4, 200, total)
    }

    pub fn with_min_lr(mut self, min_lr: f64) -> Self {
        self.min_lr = min_lr;
        self
    }

    /// Learning rate for 0-based optimizer step `n`.
    pub fn lr(&self, n: u64) -> f64 {
        if n < self.warmup {
            return self.peak_lr * n as f64 / self.warmup.max(1) as f64;
        }
        let span = self.total.saturating_sub(self.warmup).max(1) as f64;
        let progress = ((n - self.warmup) as f64 / span).min(1.0);
        let cos = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
        self.min_lr + (self.peak_lr - self.min_lr) * cos
    }

    /// `lr(n) / peak_lr`, for [`AdamW::set_lr_scale`] with per-group base rates.
    pub fn factor(&self, n: u64) -> f64 {
        if self.peak_lr == 0.0 {
            0.0
        } else {
            self.lr(n) / self.peak_lr
        }
    }
}

/// Sum of squares of a tensor, in one read pass for CPU f32 tensors.
fn sum_sq(t: &Tensor) -> Result<f64> {
    if matches!(t.device(), Device::Cpu) && t.dtype() == DType::F32 && t.is_contiguous() {
        let (storage, layout) = t.storage_and_layout();
        if let (candle_core::Storage::Cpu(CpuStorage::F32(xs)), Some((a, b))) =
            (&*storage, layout.contiguous_offsets())
        {
            return Ok(xs[a..b].iter().map(|&x| (x as f64) * (x as f64)).sum());
        }
    }
    t.to_dtype(DType::F64)?.sqr()?.sum_all()?.to_scalar::<f64>()
}

/// Global L2 norm of the gradients of `vars` (missing gradients count as zero).
pub fn grad_norm(grads: &GradStore, vars: &[Var]) -> Result<f64> {
    let mut total = 0.0;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            total += sum_sq(g)?;
        }
    }
    Ok(total.sqrt())
}

/// Clipping coefficient of `torch.nn.utils.clip_grad_norm_`: `max_norm / (norm + 1e-6)` when
/// that is below 1, else 1 (also 1 for a non-finite norm, which is left to the caller).
pub fn clip_coef(norm: f64, max_norm: f64) -> f64 {
    let c = max_norm / (norm + 1e-6);
    if norm.is_finite() && c < 1.0 {
        c
    } else {
        1.0
    }
}

/// `torch.nn.utils.clip_grad_norm_`: the global L2 norm over all gradients of `vars`; if
/// `max_norm / (norm + 1e-6) < 1` every gradient is multiplied by that coefficient. Returns the
/// norm before clipping (non-finite norms are returned and nothing is scaled).
pub fn clip_grad_norm(grads: &mut GradStore, vars: &[Var], max_norm: f64) -> Result<f64> {
    let norm = grad_norm(grads, vars)?;
    let coef = clip_coef(norm, max_norm);
    if coef < 1.0 {
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * coef)?);
            }
        }
    }
    Ok(norm)
}

/// Convenience: `(name, var)` pairs to the `Var`s (e.g. for `clip_grad_norm`).
pub fn vars_of(params: &[(String, Var)]) -> Vec<Var> {
    params.iter().map(|(_, v)| v.clone()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn grads_for(pairs: &[(&Var, &Tensor)]) -> Result<GradStore> {
        // Build a GradStore through backward of sum(var * g): d/dvar = g.
        let mut loss: Option<Tensor> = None;
        for (v, g) in pairs {
            let term = (v.as_tensor() * *g)?.sum_all()?;
            loss = Some(match loss {
                None => term,
                Some(l) => (l + term)?,
            });
        }
        loss.expect("at least one pair").backward()
    }

    fn vec_of(v: &Var) -> Vec<f32> {
        v.as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    }

    #[test]
    fn adamw_matches_hand_computed_steps() -> Result<()> {
        // lr 0.1, wd 0.01, betas (0.9, 0.999), eps 1e-8; p0 = [1, -2].
        // Step 1, g = [0.5, -1]: m = 0.1 g, v = 0.001 g^2, m_hat = g, v_hat = g^2, so
        //   p1 = p0 (1 - 0.001) - 0.1 g / (|g| + 1e-8) = [0.999 - 0.099999998, -1.998 + 0.099999999].
        // Steps 2, 3 (g = [0.25, 2], then [-1, 0.5]) evaluated from the same formula in f64.
        let dev = Device::Cpu;
        let expected: [[f64; 2]; 3] = [
            [0.899000002, -1.898000001],
            [0.8048830404754623, -1.9327123534710748],
            [0.824713859842936, -1.9723447607923026],
        ];
        let gs = [[0.5f32, -1.0], [0.25, 2.0], [-1.0, 0.5]];
        for fused in [true, false] {
            let p = Var::from_slice(&[1.0f32, -2.0], 2, &dev)?;
            let cfg = AdamWConfig {
                lr: 0.1,
                weight_decay: 0.01,
                ..Default::default()
            };
            let mut opt = AdamW::new(vec![("p".into(), p.clone())], cfg)?;
            opt.set_fused(fused);
            for (g, want) in gs.iter().zip(expected.iter()) {
                let g = Tensor::from_slice(g, 2, &dev)?;
                opt.step(&grads_for(&[(&p, &g)])?)?;
                let got = vec_of(&p);
                for (a, b) in got.iter().zip(want) {
                    assert!(
                        (*a as f64 - b).abs() < 2e-7,
                        "fused={fused}: {got:?} vs {want:?}"
                    );
                }
            }
            assert_eq!(opt.step_count(), 3);
        }
        Ok(())
    }

    #[test]
    fn bf16_parameters_keep_an_f32_master_copy() -> Result<()> {
        // Weight 1.0 with steps of ~1e-4: below bf16's resolution at 1.0 (2^-7 = 0.0078), so a
        // bf16 weight updated in place would never move; the master copy accumulates them.
        let dev = Device::Cpu;
        let cfg = AdamWConfig {
            lr: 1e-4,
            weight_decay: 0.0,
            ..Default::default()
        };
        let p32 = Var::from_slice(&[1.0f32; 4], 4, &dev)?;
        let p16 = Var::from_tensor(&Tensor::ones(4, DType::BF16, &dev)?)?;
        let mut o32 = AdamW::new(vec![("p".into(), p32.clone())], cfg.clone())?;
        let mut o16 = AdamW::new(vec![("p".into(), p16.clone())], cfg.clone())?;
        let g32 = Tensor::ones(4, DType::F32, &dev)?;
        let g16 = g32.to_dtype(DType::BF16)?;
        for _ in 0..200 {
            o32.step(&grads_for(&[(&p32, &g32)])?)?;
            o16.step(&grads_for(&[(&p16, &g16)])?)?;
        }
        let want = vec_of(&p32)[0]; // ~0.98
        assert!((want - 0.98).abs() < 1e-3, "{want}");
        let got = p16.as_tensor().to_dtype(DType::F32)?.to_vec1::<f32>()?[0];
        assert!((got - want).abs() < 0.004, "bf16 {got} vs f32 {want}");
        // The master copy is part of the resumable state and is restored.
        let st = o16.state()?;
        let master = st["state.p.master"].to_vec1::<f32>()?;
        assert!((master[0] - want).abs() < 1e-5, "{master:?}");
        let mut o2 = AdamW::new(vec![("p".into(), p16.clone())], cfg)?;
        o2.load_state(&st)?;
        assert_eq!(o2.state()?["state.p.master"].to_vec1::<f32>()?, master);
        Ok(())
    }

    #[test]
    fn fused_and_tensor_paths_agree_on_random_problem() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(3);
        // One tensor above PAR_MIN so the parallel chunking is covered too.
        let shapes: [&[usize]; 3] = [&[7, 5], &[13], &[PAR_MIN + 123]];
        let init: Vec<Tensor> = shapes
            .iter()
            .map(|s| rng.randn(*s, DType::F32, &dev))
            .collect::<Result<_>>()?;
        let grads: Vec<Vec<Tensor>> = (0..4)
            .map(|_| {
                shapes
                    .iter()
                    .map(|s| rng.randn(*s, DType::F32, &dev))
                    .collect()
            })
            .collect::<Result<_>>()?;
        let run = |fused: bool| -> Result<Vec<Vec<f32>>> {
            let vars: Vec<Var> = init
                .iter()
                .map(|t| Var::from_tensor(&t.copy()?))
                .collect::<Result<_>>()?;
            let named = vars
                .iter()
                .enumerate()
                .map(|(i, v)| (format!("w{i}"), v.clone()))
                .collect();
            let mut opt = AdamW::new(named, AdamWConfig::default())?;
            opt.set_fused(fused);
            for gstep in &grads {
                let pairs: Vec<(&Var, &Tensor)> = vars.iter().zip(gstep.iter()).collect();
                opt.step(&grads_for(&pairs)?)?;
            }
            Ok(vars.iter().map(vec_of).collect())
        };
        let a = run(true)?;
        let b = run(false)?;
        for (x, y) in a.iter().flatten().zip(b.iter().flatten()) {
            assert!((x - y).abs() <= 1e-6 * (1.0 + y.abs()), "{x} vs {y}");
        }
        Ok(())
    }

    #[test]
    fn groups_use_their_own_lr_and_missing_grads_are_skipped() -> Result<()> {
        let dev = Device::Cpu;
        let a = Var::from_slice(&[0.0f32], 1, &dev)?;
        let b = Var::from_slice(&[0.0f32], 1, &dev)?;
        let c = Var::from_slice(&[0.0f32], 1, &dev)?;
        let cfg = AdamWConfig {
            weight_decay: 0.0,
            ..Default::default()
        };
        let mut opt = AdamW::with_groups(
            vec![
                ParamGroup::new("refine", vec![("a".into(), a.clone())]).with_lr(1e-5),
                ParamGroup::new(
                    "head",
                    vec![("b".into(), b.clone()), ("c".into(), c.clone())],
                )
                .with_lr(5e-6),
            ],
            cfg,
        )?;
        let g = Tensor::from_slice(&[1.0f32], 1, &dev)?;
        opt.step(&grads_for(&[(&a, &g), (&b, &g)])?)?;
        // First Adam step moves by lr * g/(|g| + eps) ~= lr.
        assert!((vec_of(&a)[0] + 1e-5).abs() < 1e-10);
        assert!((vec_of(&b)[0] + 5e-6).abs() < 1e-10);
        assert_eq!(vec_of(&c)[0], 0.0);
        opt.set_lr_scale(0.5);
        assert_eq!(
            opt.group_lrs(),
            vec![("refine".into(), 5e-6), ("head".into(), 2.5e-6)]
        );
        assert!(opt.set_group_lr("nope", 1.0).is_err());
        let st = opt.state()?;
        assert_eq!(st["state.c.step"].to_vec1::<f64>()?, vec![0.0]);
        assert_eq!(st["state.a.step"].to_vec1::<f64>()?, vec![1.0]);
        // Duplicate names are rejected.
        let dup = AdamW::with_groups(
            vec![
                ParamGroup::new("x", vec![("a".into(), a.clone())]),
                ParamGroup::new("y", vec![("a".into(), a.clone())]),
            ],
            AdamWConfig::default(),
        );
        assert!(dup.is_err());
        Ok(())
    }

    #[test]
    fn state_round_trip_resumes_identically() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(11);
        let w0 = rng.randn((4, 3), DType::F32, &dev)?;
        let gs: Vec<Tensor> = (0..5)
            .map(|_| rng.randn((4, 3), DType::F32, &dev))
            .collect::<Result<_>>()?;
        // Straight run of 5 steps.
        let w = Var::from_tensor(&w0.copy()?)?;
        let mut opt = AdamW::new(vec![("w".into(), w.clone())], AdamWConfig::default())?;
        for g in &gs {
            opt.step(&grads_for(&[(&w, g)])?)?;
        }
        let straight = vec_of(&w);
        // 3 steps, save, fresh optimizer, load, 2 more steps.
        let w2 = Var::from_tensor(&w0.copy()?)?;
        let mut opt2 = AdamW::new(vec![("w".into(), w2.clone())], AdamWConfig::default())?;
        for g in &gs[..3] {
            opt2.step(&grads_for(&[(&w2, g)])?)?;
        }
        let saved = opt2.state()?;
        let mut opt3 = AdamW::new(vec![("w".into(), w2.clone())], AdamWConfig::default())?;
        opt3.load_state(&saved)?;
        assert_eq!(opt3.step_count(), 3);
        for g in &gs[3..] {
            opt3.step(&grads_for(&[(&w2, g)])?)?;
        }
        assert_eq!(straight, vec_of(&w2));
        // Missing keys and wrong shapes are named.
        let mut bad = saved.clone();
        bad.remove("state.w.exp_avg_sq");
        let e = opt3.load_state(&bad).unwrap_err().to_string();
        assert!(e.contains("state.w.exp_avg_sq"), "{e}");
        let mut bad = saved;
        bad.insert(
            "state.w.exp_avg".into(),
            Tensor::zeros(5, DType::F32, &dev)?,
        );
        let e = opt3.load_state(&bad).unwrap_err().to_string();
        assert!(e.contains("state.w.exp_avg"), "{e}");
        assert_eq!(opt3.step_count(), 5, "failed load must not change state");
        Ok(())
    }

    #[test]
    fn step_scaled_equals_clipping_then_stepping() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(5);
        let w0 = rng.randn(50, DType::F32, &dev)?;
        let g = (rng.randn(50, DType::F32, &dev)? * 3.0)?;
        let mut outs = vec![];
        for (fused, folded) in [(true, true), (true, false), (false, true)] {
            let w = Var::from_tensor(&w0)?;
            let mut opt = AdamW::new(vec![("w".into(), w.clone())], AdamWConfig::default())?;
            opt.set_fused(fused);
            for _ in 0..2 {
                let mut grads = grads_for(&[(&w, &g)])?;
                if folded {
                    let n = grad_norm(&grads, std::slice::from_ref(&w))?;
                    opt.step_scaled(&grads, clip_coef(n, 1.0))?;
                } else {
                    clip_grad_norm(&mut grads, std::slice::from_ref(&w), 1.0)?;
                    opt.step(&grads)?;
                }
            }
            outs.push(vec_of(&w));
        }
        for o in &outs[1..] {
            for (a, b) in o.iter().zip(&outs[0]) {
                assert!((a - b).abs() < 1e-6, "{a} vs {b}");
            }
        }
        assert_eq!(clip_coef(0.5, 1.0), 1.0);
        assert_eq!(clip_coef(f64::NAN, 1.0), 1.0);
        Ok(())
    }

    #[test]
    fn schedule_values_at_key_steps() {
        let s = LrSchedule::paper_libero(1200);
        assert_eq!(s.lr(0), 0.0);
        assert!((s.lr(100) - 1e-4).abs() < 1e-15);
        assert!((s.lr(200) - 2e-4).abs() < 1e-15);
        // Halfway through the cosine (step 200 + 500): half the peak.
        assert!((s.lr(700) - 1e-4).abs() < 1e-15);
        // A quarter in: peak * (1 + cos(pi/4)) / 2.
        let q = 2e-4 * 0.5 * (1.0 + std::f64::consts::FRAC_1_SQRT_2);
        assert!((s.lr(450) - q).abs() < 1e-15);
        assert!(s.lr(1200).abs() < 1e-15);
        assert!(s.lr(5000).abs() < 1e-15);
        let s = s.with_min_lr(1e-5);
        assert!((s.lr(1200) - 1e-5).abs() < 1e-15);
        assert!((s.lr(700) - (1e-5 + 0.5 * (2e-4 - 1e-5))).abs() < 1e-15);
        assert!((s.factor(200) - 1.0).abs() < 1e-12);
        // serde: min_lr defaults to 0.
        let j: LrSchedule =
            serde_json::from_str(r#"{"peak_lr":0.001,"warmup":10,"total":100}"#).unwrap();
        assert_eq!(j, LrSchedule::new(1e-3, 10, 100));
        // No warm-up: starts at the peak.
        assert_eq!(LrSchedule::new(1.0, 0, 10).lr(0), 1.0);
    }

    #[test]
    fn clip_grad_norm_scales_only_above_max() -> Result<()> {
        let dev = Device::Cpu;
        let a = Var::from_slice(&[0.0f32, 0.0], 2, &dev)?;
        let b = Var::from_slice(&[0.0f32], 1, &dev)?;
        let ga = Tensor::from_slice(&[3.0f32, 0.0], 2, &dev)?;
        let gb = Tensor::from_slice(&[4.0f32], 1, &dev)?;
        let vars = vec![a.clone(), b.clone()];
        let mut grads = grads_for(&[(&a, &ga), (&b, &gb)])?;
        let n = clip_grad_norm(&mut grads, &vars, 1.0)?;
        assert!((n - 5.0).abs() < 1e-9);
        let coef = 1.0 / (5.0 + 1e-6);
        let got_a = grads.get(a.as_tensor()).unwrap().to_vec1::<f32>()?;
        let got_b = grads.get(b.as_tensor()).unwrap().to_vec1::<f32>()?;
        assert!((got_a[0] as f64 - 3.0 * coef).abs() < 1e-6);
        assert!((got_b[0] as f64 - 4.0 * coef).abs() < 1e-6);
        // Now below the max: unchanged (norm returned is the clipped one, ~1).
        let n2 = clip_grad_norm(&mut grads, &vars, 10.0)?;
        assert!((n2 - 5.0 * coef).abs() < 1e-6);
        assert_eq!(grads.get(b.as_tensor()).unwrap().to_vec1::<f32>()?, got_b);
        Ok(())
    }
}
