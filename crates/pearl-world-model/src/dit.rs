//! UWM's `DualNoisePredictionNet` (`models/uwm/uwm.py`): a DiT over
//! `[action tokens | next-observation patch tokens | registers]` with a learned position
//! embedding and AdaLN-zero blocks driven by `[condition | dual timestep embedding]`.
//! Parameter names are the module's state_dict names below `noise_pred_net.`.

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};
use pearl_nn::adaln::{gated_residual, modulate, AdaLnModulation};
use pearl_nn::attention::{merge_heads, scaled_dot_product};
use pearl_nn::linear::Linear;
use pearl_nn::norm::LayerNorm;

use crate::config::UwmConfig;
use crate::frozen::{frozen_matmul_t, FrozenAwareLinear};
use crate::patch::{patchify, unpatchify};

/// UWM's `init_weights`: Linear weights N(0, 0.02^2), zero bias.
/// Evaluated with [`frozen_matmul_t`]: no weight-gradient matmul when the weights are frozen.
fn lin(d_in: usize, d_out: usize, bias: bool, vb: VarBuilder) -> Result<FrozenAwareLinear> {
    Ok(FrozenAwareLinear(Linear::normal(
        d_in, d_out, bias, 0.02, vb,
    )?))
}

/// Mish `x * tanh(softplus(x))` (PyTorch `nn.Mish`), with a stable softplus
/// `relu(x) + log(1 + exp(-|x|))`; every op records a backward pass.
pub fn mish(x: &Tensor) -> Result<Tensor> {
    let sp = (x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    x * sp.tanh()?
}

/// UWM `SinusoidalPosEmb(dim)`: `[sin(t f_i), cos(t f_i)]`, `f_i = exp(-ln(10000) i / (half - 1))`.
/// (Differs from DiT's `timestep_embedding`, which is `[cos, sin]` with `/ half`.)
pub fn uwm_sinusoidal(t: &[f64], dim: usize, dtype: DType, dev: &Device) -> Result<Tensor> {
    let half = dim / 2;
    let k = (10000f64).ln() / (half.max(2) - 1) as f64;
    let mut v = Vec::with_capacity(t.len() * dim);
    for &ti in t {
        let row: Vec<f64> = (0..half).map(|i| ti * (-k * i as f64).exp()).collect();
        v.extend(row.iter().map(|a| a.sin() as f32));
        v.extend(row.iter().map(|a| a.cos() as f32));
    }
    Tensor::from_vec(v, (t.len(), 2 * half), dev)?.to_dtype(dtype)
}

/// `Sequential(Linear, Mish, Linear)`: weight names `0.*` and `2.*`.
#[derive(Clone, Debug)]
struct MishMlp {
    l0: FrozenAwareLinear,
    l2: FrozenAwareLinear,
}

impl MishMlp {
    fn new(d_in: usize, hidden: usize, d_out: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            l0: lin(d_in, hidden, true, vb.pp("0"))?,
            l2: lin(hidden, d_out, true, vb.pp("2"))?,
        })
    }
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.l2.forward(&mish(&self.l0.forward(x)?)?)
    }
}

/// UWM `Attention` (timm names `qkv`, `proj`), no mask, no rotary embedding.
#[derive(Clone, Debug)]
struct SelfAttention {
    qkv: FrozenAwareLinear,
    proj: FrozenAwareLinear,
    heads: usize,
}

impl SelfAttention {
    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (b, n, d) = x.dims3()?;
        let qkv = self
            .qkv
            .forward(x)?
            .reshape((b, n, 3, self.heads, d / self.heads))?
            .permute((2, 0, 3, 1, 4))?;
        let (q, k, v) = (qkv.get(0)?, qkv.get(1)?, qkv.get(2)?);
        let y = scaled_dot_product(&q, &k, &v, None, train)?;
        self.proj.forward(&merge_heads(&y)?)
    }
}

/// `AdaLNAttentionBlock`: `x += gate_msa * attn(modulate(norm1(x)))`,
/// `x += gate_mlp * mlp(modulate(norm2(x)))`, LayerNorms without affine, eps 1e-6.
#[derive(Clone, Debug)]
struct AdaLnBlock {
    norm: LayerNorm,
    attn: SelfAttention,
    fc1: FrozenAwareLinear,
    fc2: FrozenAwareLinear,
    ada: AdaLnModulation,
}

impl AdaLnBlock {
    fn new(cfg: &UwmConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.embed_dim;
        let hidden = d * cfg.mlp_ratio;
        let init = if cfg.adaln_zero_init { 0.0 } else { 0.02 };
        Ok(Self {
            norm: LayerNorm::no_affine(1e-6),
            attn: SelfAttention {
                qkv: lin(d, 3 * d, cfg.qkv_bias, vb.pp("attn").pp("qkv"))?,
                proj: lin(d, d, true, vb.pp("attn").pp("proj"))?,
                heads: cfg.num_heads,
            },
            fc1: lin(d, hidden, true, vb.pp("mlp").pp("fc1"))?,
            fc2: lin(hidden, d, true, vb.pp("mlp").pp("fc2"))?,
            ada: AdaLnModulation::new(cfg.adaln_dim(), d, 6, init, vb)?,
        })
    }

    fn forward(&self, x: &Tensor, cond: &Tensor, train: bool) -> Result<Tensor> {
        let m = self.ada.forward(cond)?;
        let h = modulate(&self.norm.forward_t(x, train)?, &m[0], &m[1])?;
        let x = gated_residual(x, &self.attn.forward(&h, train)?, &m[2])?;
        let h = modulate(&self.norm.forward_t(&x, train)?, &m[3], &m[4])?;
        let h = self
            .fc2
            .forward(&pearl_nn::fused::gelu_erf(&self.fc1.forward(&h)?)?)?;
        gated_residual(&x, &h, &m[5])
    }
}

/// The noise-prediction DiT. Build with `vb` at `noise_pred_net`.
#[derive(Clone, Debug)]
pub struct DualNoisePredictionNet {
    cfg: UwmConfig,
    patch_w: Tensor, // Conv3d weight (D, C, pf, ph, pw)
    patch_b: Tensor,
    patch_decoder: FrozenAwareLinear,
    /// `latent_condition` only: the current-frame latent's patch embedding.
    cond_patch: Option<FrozenAwareLinear>,
    action_encoder: MishMlp,
    action_decoder: MishMlp,
    timestep_proj: MishMlp,
    registers: Tensor,
    pos_embed: Tensor,
    blocks: Vec<AdaLnBlock>,
    head_ada: AdaLnModulation,
    head_linear: FrozenAwareLinear,
}

impl DualNoisePredictionNet {
    pub fn new(cfg: &UwmConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.embed_dim;
        let c = cfg.codec.latent_channels();
        let [pf, ph, pw] = cfg.patch;
        let n02 = Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        };
        let vpe = vb.pp("obs_patchifier");
        let patch_w = vpe
            .pp("patch_encoder")
            .get_with_hints((d, c, pf, ph, pw), "weight", n02)?;
        let patch_b = vpe
            .pp("patch_encoder")
            .get_with_hints(d, "bias", Init::Const(0.0))?;
        let patch_decoder = lin(d, cfg.patch_dim(), true, vpe.pp("patch_decoder"))?;
        // Initialised like the adaLN modulations: zero under `adaln_zero_init` (the untrained
        // branch then leaves the DiT as it was, as ControlNet's zero convolutions do),
        // N(0, 0.02^2) otherwise.
        let cond_patch = match (cfg.latent_condition, cfg.adaln_zero_init) {
            (false, _) => None,
            (true, true) => Some(FrozenAwareLinear(Linear::zeros(
                cfg.patch_dim(),
                d,
                false,
                vpe.pp("cond_encoder"),
            )?)),
            (true, false) => Some(lin(cfg.patch_dim(), d, false, vpe.pp("cond_encoder"))?),
        };
        let hidden = cfg.action_dim.max(d) * cfg.mlp_ratio;
        let action_encoder = MishMlp::new(cfg.action_dim, hidden, d, vb.pp("action_encoder"))?;
        let action_decoder = MishMlp::new(d, hidden, cfg.action_dim, vb.pp("action_decoder"))?;
        let te = cfg.timestep_embed_dim;
        let timestep_proj = MishMlp::new(
            2 * te,
            te * cfg.mlp_ratio,
            te,
            vb.pp("timestep_embedding").pp("proj"),
        )?;
        let registers = vb.get_with_hints((1, cfg.num_registers, d), "registers", n02)?;
        let pos_embed = vb.get_with_hints((1, cfg.seq_len(), d), "pos_embed", n02)?;
        let blocks = (0..cfg.depth)
            .map(|i| AdaLnBlock::new(cfg, vb.pp("blocks").pp(i.to_string())))
            .collect::<Result<Vec<_>>>()?;
        let init = if cfg.adaln_zero_init { 0.0 } else { 0.02 };
        let vh = vb.pp("head");
        let head_ada = AdaLnModulation::new(cfg.adaln_dim(), d, 2, init, vh.clone())?;
        let head_linear = if cfg.adaln_zero_init {
            FrozenAwareLinear(Linear::zeros(d, d, true, vh.pp("linear"))?)
        } else {
            lin(d, d, true, vh.pp("linear"))?
        };
        Ok(Self {
            cfg: cfg.clone(),
            patch_w,
            patch_b,
            patch_decoder,
            cond_patch,
            action_encoder,
            action_decoder,
            timestep_proj,
            registers,
            pos_embed,
            blocks,
            head_ada,
            head_linear,
        })
    }

    /// `DualTimestepEncoder(t_action, t_obs)` -> (B, timestep_embed_dim).
    pub fn timestep_embedding(
        &self,
        t_action: &[f64],
        t_obs: &[f64],
        dtype: DType,
        dev: &Device,
    ) -> Result<Tensor> {
        let te = self.cfg.timestep_embed_dim;
        let e = Tensor::cat(
            &[
                uwm_sinusoidal(t_action, te, dtype, dev)?,
                uwm_sinusoidal(t_obs, te, dtype, dev)?,
            ],
            1,
        )?;
        self.timestep_proj.forward(&e)
    }

    /// Action tokens `action_encoder(action)`: (B, L, A) -> (B, L, D).
    pub fn embed_action(&self, action: &Tensor) -> Result<Tensor> {
        self.action_encoder.forward(action)
    }

    /// `obs_patchifier.patchify`: Conv3d with kernel = stride = patch, as a matmul on patches.
    pub fn embed_obs(&self, next_obs: &Tensor) -> Result<Tensor> {
        let p = patchify(next_obs, self.cfg.patch)?;
        let w = self
            .patch_w
            .reshape((self.cfg.embed_dim, self.cfg.patch_dim()))?;
        frozen_matmul_t(&p, &w)?.broadcast_add(&self.patch_b)
    }

    /// Observation tokens plus the current-frame tokens of [`Self::split_condition`], if any.
    pub fn embed_obs_with(&self, next_obs: &Tensor, cond_tok: Option<&Tensor>) -> Result<Tensor> {
        let tok = self.embed_obs(next_obs)?;
        match cond_tok {
            Some(t) => tok + t,
            None => Ok(tok),
        }
    }

    /// Split a condition `[global | latent]` (B, cond_dim) into the AdaLN part (B,
    /// global_cond_dim) and the current-frame tokens to add to the observation tokens
    /// (B, N_obs, D; `None` unless `latent_condition`).
    pub fn split_condition(&self, cond: &Tensor) -> Result<(Tensor, Option<Tensor>)> {
        let g = self.cfg.global_cond_dim();
        let (b, width) = cond.dims2()?;
        if width != self.cfg.cond_dim() {
            candle_core::bail!(
                "condition width {width} != cond_dim {}",
                self.cfg.cond_dim()
            );
        }
        let Some(cond_patch) = &self.cond_patch else {
            return Ok((cond.clone(), None));
        };
        let [v, c, f, h, w] = self.cfg.latent_shape();
        let lat = cond
            .narrow(1, g, self.cfg.latent_cond_dim())?
            .reshape(vec![b, v, c, 1, h, w])?;
        // The one current frame stands for every future frame of its patch column.
        let lat = Tensor::cat(&vec![lat; f], 3)?;
        let tokens = cond_patch.forward(&patchify(&lat, self.cfg.patch)?)?;
        Ok((cond.narrow(1, 0, g)?, Some(tokens)))
    }

    /// Run the transformer on embedded action and observation tokens; `cond` is the full AdaLN
    /// input `[global_cond | temb]` (B, adaln_dim). Returns the head output for all tokens.
    pub fn transformer(
        &self,
        action_tok: &Tensor,
        obs_tok: &Tensor,
        cond: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let b = obs_tok.dim(0)?;
        let regs = self
            .registers
            .broadcast_as((b, self.cfg.num_registers, self.cfg.embed_dim))?;
        let x = Tensor::cat(&[action_tok, obs_tok, &regs.contiguous()?], 1)?;
        let mut x = x.broadcast_add(&self.pos_embed)?;
        for blk in &self.blocks {
            x = blk.forward(&x, cond, train)?;
        }
        let m = self.head_ada.forward(cond)?;
        self.head_linear
            .forward(&modulate(&self.norm_final(&x, train)?, &m[0], &m[1])?)
    }

    fn norm_final(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        LayerNorm::no_affine(1e-6).forward_t(x, train)
    }

    /// Observation noise prediction from head outputs: (B, N_obs, D) -> (B, V, C, F, h, w).
    pub fn decode_obs(&self, head_out: &Tensor) -> Result<Tensor> {
        let (a, n) = (self.cfg.action_len, self.cfg.num_patch_tokens());
        let t = self.patch_decoder.forward(&head_out.narrow(1, a, n)?)?;
        unpatchify(&t, self.cfg.latent_shape(), self.cfg.patch)
    }

    /// Action noise prediction from head outputs: (B, L, A).
    pub fn decode_action(&self, head_out: &Tensor) -> Result<Tensor> {
        self.action_decoder
            .forward(&head_out.narrow(1, 0, self.cfg.action_len)?)
    }

    /// Full UWM `forward(global_cond, action, action_t, next_obs, next_obs_t)` ->
    /// `(action_noise_pred, next_obs_noise_pred)`; `global_cond` is the whole condition
    /// `[global | latent]` (see [`Self::split_condition`]).
    pub fn forward(
        &self,
        global_cond: &Tensor,
        action: &Tensor,
        action_t: &[f64],
        next_obs: &Tensor,
        next_obs_t: &[f64],
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
        let temb = self.timestep_embedding(
            action_t,
            next_obs_t,
            global_cond.dtype(),
            global_cond.device(),
        )?;
        let (global, cond_tok) = self.split_condition(global_cond)?;
        let cond = Tensor::cat(&[&global, &temb], D::Minus1)?;
        let obs_tok = self.embed_obs_with(next_obs, cond_tok.as_ref())?;
        let out = self.transformer(&self.embed_action(action)?, &obs_tok, &cond, train)?;
        Ok((self.decode_action(&out)?, self.decode_obs(&out)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uwm_sinusoidal_is_sin_then_cos() -> anyhow::Result<()> {
        let e = uwm_sinusoidal(&[0.0, 2.0], 8, DType::F64, &Device::Cpu)?.to_vec2::<f64>()?;
        assert_eq!(&e[0][..4], &[0.0; 4]);
        assert_eq!(&e[0][4..], &[1.0; 4]);
        // f_1 = exp(-ln(1e4) / 3)
        let f1 = (-(1e4f64).ln() / 3.0).exp();
        assert!((e[1][1] - (2.0 * f1).sin()).abs() < 1e-7);
        assert!((e[1][4] - 2f64.cos()).abs() < 1e-7);
        Ok(())
    }

    #[test]
    fn mish_values() -> anyhow::Result<()> {
        let x = Tensor::new(&[-30.0f64, -1.0, 0.0, 1.0, 30.0], &Device::Cpu)?;
        let y = mish(&x)?.to_vec1::<f64>()?;
        let r = |v: f64| v * (v.exp().ln_1p()).tanh();
        for (i, v) in [-1.0f64, 0.0, 1.0].iter().enumerate() {
            assert!((y[i + 1] - r(*v)).abs() < 1e-12);
        }
        assert!(y[0].abs() < 1e-10 && (y[4] - 30.0).abs() < 1e-10);
        Ok(())
    }
}
