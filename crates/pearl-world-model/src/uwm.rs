//! `Uwm`: UWM (`models/uwm/uwm.py: UnifiedWorldModel`) used action-free, as PearlVLA's frozen
//! latent world model (paper Sec. 3.3, App. A, App. B.3; post-training Sec. 4.1).
//!
//! State_dict layout (names of the PyTorch module):
//! `obs_encoder.img_encoder.model.*` (ResNet-18 GN), `obs_encoder.vae.{shift,scale}`,
//! `obs_encoder.vae.vae.*` (SDXL AutoencoderKL), `noise_pred_net.*` (DiT).

use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::VarBuilder;
use pearl_nn::rng::Rng;

use crate::config::{CodecConfig, UwmConfig};
use crate::ddim::Ddim;
use crate::dit::DualNoisePredictionNet;
use crate::resnet::{imagenet_normalize, resize_and_crop, ResNetGn};
use crate::vae::{LatentCodec, SdxlVae, SmallVae};

/// The fixed noise of one action-free rollout: the action-channel noise fed at a fixed action
/// timestep and the observation-noise template the 10 DDIM steps start from (paper App. A:
/// `o_k = WM(q_k; eps_o)`, `eps_o` fixed across refinement rounds).
#[derive(Clone, Debug)]
pub struct RolloutNoise {
    /// (B, action_len, action_dim)
    pub action: Tensor,
    /// (B, V, C, F, h, w)
    pub obs: Tensor,
    /// Action timestep (UWM `sample_marginal_next_obs`: 90; 99 selectable).
    pub action_t: usize,
}

impl RolloutNoise {
    /// Draw a template for `batch` rows from `rng` (f32 on `dev`; see [`Self::to_dtype`]).
    pub fn draw(batch: usize, cfg: &UwmConfig, rng: &mut Rng) -> Result<Self> {
        Self::draw_on(batch, cfg, rng, DType::F32, &Device::Cpu)
    }

    pub fn draw_on(
        batch: usize,
        cfg: &UwmConfig,
        rng: &mut Rng,
        dtype: DType,
        dev: &Device,
    ) -> Result<Self> {
        let action = rng.randn((batch, cfg.action_len, cfg.action_dim), dtype, dev)?;
        let [v, c, f, h, w] = cfg.latent_shape();
        let obs = rng.randn(vec![batch, v, c, f, h, w], dtype, dev)?;
        Ok(Self {
            action,
            obs,
            action_t: cfg.rollout_action_t,
        })
    }

    /// Same noise, another action timestep (e.g. 99, UWM's video-only value).
    pub fn with_action_t(mut self, t: usize) -> Self {
        self.action_t = t;
        self
    }

    pub fn batch(&self) -> Result<usize> {
        self.obs.dim(0)
    }

    /// A template of one row repeated for `batch` rows (every row gets the same noise).
    pub fn repeat_rows(&self, batch: usize) -> Result<Self> {
        if self.batch()? != 1 {
            candle_core::bail!(
                "repeat_rows needs a one-row template, got {}",
                self.batch()?
            );
        }
        let rep = |t: &Tensor| -> Result<Tensor> {
            let mut dims = vec![1; t.rank()];
            dims[0] = batch;
            t.repeat(dims)
        };
        Ok(Self {
            action: rep(&self.action)?,
            obs: rep(&self.obs)?,
            action_t: self.action_t,
        })
    }

    pub fn to_dtype(&self, dtype: DType) -> Result<Self> {
        Ok(Self {
            action: self.action.to_dtype(dtype)?,
            obs: self.obs.to_dtype(dtype)?,
            action_t: self.action_t,
        })
    }

    /// Rows `idx` of this template (e.g. to share one template across CRG-PRL branches).
    pub fn select(&self, idx: &[u32]) -> Result<Self> {
        let i = Tensor::new(idx, self.obs.device())?;
        Ok(Self {
            action: self.action.contiguous()?.index_select(&i, 0)?,
            obs: self.obs.contiguous()?.index_select(&i, 0)?,
            action_t: self.action_t,
        })
    }
}

/// What the policy needs from a frozen latent world model.
pub trait LatentWorldModel {
    /// Width of the condition vector (paper 3072).
    fn cond_dim(&self) -> usize;
    /// Teacher condition `q*` from an observation window (B, V*F | V, F, 3, S, S) in [0, 1].
    fn encode_condition(&self, obs_window: &Tensor, train: bool) -> Result<Tensor>;
    /// Action-free rollout: (B, cond_dim) -> next-observation latent (B, V, C, F, h, w).
    fn imagine(&self, cond: &Tensor, noise: &RolloutNoise, train: bool) -> Result<Tensor>;
    /// `[V, C, F, h, w]`.
    fn latent_shape(&self) -> [usize; 5];
    /// Width of one patch token `C * pf * ph * pw`.
    fn patch_dim(&self) -> usize;
    fn num_patch_tokens(&self) -> usize;
    /// Raw renders (B, V, F, 3, S, S) in [0, 1] -> latents (B, V, C, F, h, w): the world model's
    /// targets (post-training) and the real future of [`LatentWorldModel::imagine`]'s answer.
    fn encode_frames(&self, frames: &Tensor) -> Result<Tensor>;
    /// Latent (B, V, C, F, h, w) -> images (B, V, F, 3, S, S) in [0, 1].
    fn decode_frames(&self, latent: &Tensor) -> Result<Tensor>;
    /// Condition of the next autoregressive call from already decoded imagined frames
    /// `(B, V, F, 3, S, S)` (as [`Self::decode_frames`] returns them).
    fn condition_from_frames(&self, frames: &Tensor) -> Result<Tensor>;
    /// Condition of the next autoregressive call: decode the imagined frames and re-encode them.
    /// (A caller that also needs the frames decodes once and uses [`Self::condition_from_frames`].)
    fn condition_from_future(&self, latent: &Tensor) -> Result<Tensor> {
        self.condition_from_frames(&self.decode_frames(latent)?)
    }
    /// A fresh rollout-noise template for `batch` rows.
    fn rollout_noise(&self, batch: usize, rng: &mut Rng) -> Result<RolloutNoise>;
}

/// A world model that wraps another and answers [`LatentWorldModel::imagine`] itself, everything
/// else being the wrapped model's (the blanket impl below): a rollout counter, a known future.
pub trait ImagineOverride {
    fn inner(&self) -> &dyn LatentWorldModel;
    fn imagine(&self, cond: &Tensor, noise: &RolloutNoise, train: bool) -> Result<Tensor>;
}

impl<T: ImagineOverride> LatentWorldModel for T {
    fn cond_dim(&self) -> usize {
        self.inner().cond_dim()
    }
    fn encode_condition(&self, obs_window: &Tensor, train: bool) -> Result<Tensor> {
        self.inner().encode_condition(obs_window, train)
    }
    fn imagine(&self, cond: &Tensor, noise: &RolloutNoise, train: bool) -> Result<Tensor> {
        ImagineOverride::imagine(self, cond, noise, train)
    }
    fn latent_shape(&self) -> [usize; 5] {
        self.inner().latent_shape()
    }
    fn patch_dim(&self) -> usize {
        self.inner().patch_dim()
    }
    fn num_patch_tokens(&self) -> usize {
        self.inner().num_patch_tokens()
    }
    fn encode_frames(&self, frames: &Tensor) -> Result<Tensor> {
        self.inner().encode_frames(frames)
    }
    fn decode_frames(&self, latent: &Tensor) -> Result<Tensor> {
        self.inner().decode_frames(latent)
    }
    fn condition_from_frames(&self, frames: &Tensor) -> Result<Tensor> {
        self.inner().condition_from_frames(frames)
    }
    fn rollout_noise(&self, batch: usize, rng: &mut Rng) -> Result<RolloutNoise> {
        self.inner().rollout_noise(batch, rng)
    }
}

/// UWM with a codec `C`.
pub struct Uwm<C: LatentCodec> {
    cfg: UwmConfig,
    img_encoder: ResNetGn,
    codec: C,
    net: DualNoisePredictionNet,
    ddim: Ddim,
    dtype: DType,
    device: Device,
}

impl Uwm<SdxlVae> {
    /// Paper preset (SDXL VAE). `vb` at the UWM root.
    pub fn sdxl(cfg: &UwmConfig, vb: VarBuilder) -> anyhow::Result<Self> {
        let CodecConfig::SdxlKl {
            scaling_factor,
            shift,
            scale,
        } = cfg.codec
        else {
            anyhow::bail!(
                "Uwm::sdxl needs codec kind `sdxl_kl`, config has {:?}",
                cfg.codec
            );
        };
        let codec = SdxlVae::new(scaling_factor, shift, scale, vb.pp("obs_encoder").pp("vae"))?;
        Self::with_codec(cfg, codec, vb)
    }
}

impl Uwm<SmallVae> {
    /// Small preset (own VAE at `obs_encoder.vae`). `vb` at the UWM root.
    pub fn small(cfg: &UwmConfig, vb: VarBuilder) -> anyhow::Result<Self> {
        let CodecConfig::Small(vc) = &cfg.codec else {
            anyhow::bail!(
                "Uwm::small needs codec kind `small`, config has {:?}",
                cfg.codec
            );
        };
        let codec = SmallVae::new(vc, vb.pp("obs_encoder").pp("vae"))?;
        Self::with_codec(cfg, codec, vb)
    }
}

impl<C: LatentCodec> Uwm<C> {
    pub fn with_codec(cfg: &UwmConfig, codec: C, vb: VarBuilder) -> anyhow::Result<Self> {
        cfg.validate()?;
        if codec.latent_channels() != cfg.codec.latent_channels()
            || codec.downsample() != cfg.codec.downsample()
        {
            anyhow::bail!("codec does not match config {:?}", cfg.codec);
        }
        let img_encoder = ResNetGn::new(
            &cfg.obs_encoder,
            vb.pp("obs_encoder").pp("img_encoder").pp("model"),
        )?;
        let net = DualNoisePredictionNet::new(cfg, vb.pp("noise_pred_net"))?;
        let ddim = Ddim::new(cfg.ddim.clone())?;
        Ok(Self {
            cfg: cfg.clone(),
            img_encoder,
            codec,
            net,
            ddim,
            dtype: vb.dtype(),
            device: vb.device().clone(),
        })
    }

    pub fn config(&self) -> &UwmConfig {
        &self.cfg
    }
    pub fn codec(&self) -> &C {
        &self.codec
    }
    pub fn net(&self) -> &DualNoisePredictionNet {
        &self.net
    }
    pub fn scheduler(&self) -> &Ddim {
        &self.ddim
    }

    /// Per-image features of ResNet-ready images (N, 3, S', S') in [0, 1] -> (N, embed).
    fn image_features(&self, x: &Tensor) -> Result<Tensor> {
        self.img_encoder
            .forward(&imagenet_normalize(&x.to_dtype(self.dtype)?)?)
    }

    /// Flatten a (B, V*F, 3, S, S) or (B, V, F, 3, S, S) window to (B*V*F, 3, S, S).
    fn flatten_window(&self, obs: &Tensor) -> Result<(usize, Tensor)> {
        let vf = self.cfg.num_views * self.cfg.num_frames;
        let d = obs.dims();
        let ok = match d.len() {
            5 => d[1] == vf && d[2] == 3,
            6 => d[1] == self.cfg.num_views && d[2] == self.cfg.num_frames && d[3] == 3,
            _ => false,
        };
        if !ok {
            candle_core::bail!(
                "observation window must be (B, {vf}, 3, S, S) or (B, {}, {}, 3, S, S), got {d:?}",
                self.cfg.num_views,
                self.cfg.num_frames
            );
        }
        let (s1, s2) = (d[d.len() - 2], d[d.len() - 1]);
        Ok((d[0], obs.reshape((d[0] * vf, 3, s1, s2))?))
    }

    /// Condition from images already at the ResNet's input size (decoded frames).
    pub fn encode_condition_preprocessed(&self, obs: &Tensor) -> Result<Tensor> {
        let (b, x) = self.flatten_window(obs)?;
        let n = self.cfg.obs_encoder.network_size();
        if x.dim(2)? != n || x.dim(3)? != n {
            candle_core::bail!("preprocessed frames must be {n} x {n}, got {:?}", x.dims());
        }
        self.condition(b, &x)
    }

    /// The condition `[ResNet features | current-frame latents]` of (B*V*F, 3, n, n) images at
    /// the ResNet's input size (the latent block only with `latent_condition`: the codec's
    /// posterior mean of each view's last frame, ordered (view, C, h, w)).
    fn condition(&self, b: usize, x: &Tensor) -> Result<Tensor> {
        let global = self
            .image_features(x)?
            .reshape((b, self.cfg.global_cond_dim()))?;
        if !self.cfg.latent_condition {
            return Ok(global);
        }
        let (v, f) = (self.cfg.num_views, self.cfg.num_frames);
        let (n1, n2) = (x.dim(2)?, x.dim(3)?);
        let last = x
            .reshape(vec![b, v, f, 3, n1, n2])?
            .narrow(2, f - 1, 1)?
            .reshape((b * v, 3, n1, n2))?;
        let z = self.codec.encode(&last.to_dtype(self.dtype)?)?;
        let latent = z.reshape((b, self.cfg.latent_cond_dim()))?;
        Tensor::cat(&[&global, &latent], 1)
    }

    /// UWM's eval transform (resize, centre crop) on (N, 3, S, S) renders.
    fn transform(&self, x: &Tensor) -> Result<Tensor> {
        let oe = &self.cfg.obs_encoder;
        let x = resize_and_crop(x, oe.resize, oe.crop)?;
        let n = oe.network_size();
        if x.dim(2)? != n || x.dim(3)? != n {
            candle_core::bail!(
                "images of {:?} do not give {n} x {n} after resize/crop",
                x.dims()
            );
        }
        Ok(x)
    }

    fn frames_to_latent(&self, b: usize, z: &Tensor) -> Result<Tensor> {
        let (_, c, h, w) = z.dims4()?;
        z.reshape(vec![b, self.cfg.num_views, self.cfg.num_frames, c, h, w])?
            .permute(vec![0, 1, 3, 2, 4, 5])?
            .contiguous()
    }

    /// One denoiser output (noise, x0 or v per `prediction_type`) for the observation latent,
    /// the action tokens and the split condition (`global`, current-frame tokens) given.
    #[allow(clippy::too_many_arguments)]
    fn denoise_obs(
        &self,
        global: &Tensor,
        cond_tok: Option<&Tensor>,
        action_tok: &Tensor,
        x: &Tensor,
        t_a: usize,
        t_o: usize,
        train: bool,
    ) -> Result<Tensor> {
        let b = global.dim(0)?;
        let temb = self.net.timestep_embedding(
            &vec![t_a as f64; b],
            &vec![t_o as f64; b],
            self.dtype,
            &self.device,
        )?;
        let c = Tensor::cat(&[global, &temb], D::Minus1)?;
        let obs_tok = self.net.embed_obs_with(x, cond_tok)?;
        let out = self.net.transformer(action_tok, &obs_tok, &c, train)?;
        self.net.decode_obs(&out)
    }

    fn check_cond(&self, cond: &Tensor) -> Result<usize> {
        let (b, d) = cond.dims2()?;
        if d != self.cfg.cond_dim() {
            candle_core::bail!("condition width {d} != cond_dim {}", self.cfg.cond_dim());
        }
        Ok(b)
    }

    /// Paper Sec. 4.1 / UWM post-training on action-free video (`t_a -> T`): the denoiser's MSE
    /// (against noise, UWM's epsilon, or the target of the scheduler's `prediction_type`) on
    /// next-observation latents with the action timestep fixed at `T - 1` (UWM's value
    /// for samples without actions, `action_t[~action_mask] = num_train_steps - 1`; the action
    /// input is `add_noise(0, action_noise, T - 1)` as UWM's video datasets give zero actions),
    /// independent per-sample observation timesteps `t_obs`.
    pub fn loss_video_only(
        &self,
        cond: &Tensor,
        next_obs_latent: &Tensor,
        t_obs: &[usize],
        obs_noise: &Tensor,
        action_noise: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        Ok(self
            .video_only_losses(cond, next_obs_latent, t_obs, obs_noise, action_noise, train)?
            .0)
    }

    /// `(dynamics_loss, action_loss)` of a video-only batch. UWM's `forward` returns their sum
    /// (it does not mask the action loss of action-free samples: the target is then the action
    /// noise at `T - 1`); [`Self::loss_video_only`] is the dynamics term alone.
    pub fn video_only_losses(
        &self,
        cond: &Tensor,
        next_obs_latent: &Tensor,
        t_obs: &[usize],
        obs_noise: &Tensor,
        action_noise: &Tensor,
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
        let b = self.check_cond(cond)?;
        let ta = vec![self.cfg.ddim.num_train_steps - 1; b];
        let noisy_action = self
            .ddim
            .add_noise(&action_noise.zeros_like()?, action_noise, &ta)?;
        let noisy_obs = self.ddim.add_noise(next_obs_latent, obs_noise, t_obs)?;
        let taf: Vec<f64> = ta.iter().map(|&t| t as f64).collect();
        let tof: Vec<f64> = t_obs.iter().map(|&t| t as f64).collect();
        let (a_pred, o_pred) =
            self.net
                .forward(cond, &noisy_action, &taf, &noisy_obs, &tof, train)?;
        let o_target = self
            .ddim
            .training_target(next_obs_latent, obs_noise, t_obs)?;
        let a_target = self
            .ddim
            .training_target(&action_noise.zeros_like()?, action_noise, &ta)?;
        let dynamics = (o_pred - o_target)?.sqr()?.mean_all()?;
        let action = (a_pred - a_target)?.sqr()?.mean_all()?;
        Ok((dynamics, action))
    }

    /// The observation rollout started part-way: `x_t = add_noise(x0, noise.obs, t_start)`, then
    /// the DDIM steps `t_start, t_start - 10, ..., 0` with the action channel as in
    /// [`LatentWorldModel::imagine`]. With the real future latent as `x0` a trained model must
    /// return something close to it: this separates a sampler bug from an under-trained model.
    /// `t_start` must be one of the scheduler's inference timesteps.
    pub fn denoise_from(
        &self,
        cond: &Tensor,
        x0: &Tensor,
        t_start: usize,
        noise: &RolloutNoise,
    ) -> Result<Tensor> {
        let b = self.check_cond(cond)?;
        if !self.ddim.timesteps().contains(&t_start) {
            candle_core::bail!(
                "t_start {t_start} is not an inference timestep {:?}",
                self.ddim.timesteps()
            );
        }
        let eps0 = noise.obs.to_device(&self.device)?.to_dtype(self.dtype)?;
        let x = self
            .ddim
            .add_noise(&x0.to_dtype(self.dtype)?, &eps0, &vec![t_start; b])?;
        self.ddim_steps(cond, noise, x, t_start, false)
    }

    /// The DDIM steps `t <= t_max` of the action-free rollout from `x` (action channel: the
    /// template's action noise at `noise.action_t`, as in `sample_marginal_next_obs`).
    fn ddim_steps(
        &self,
        cond: &Tensor,
        noise: &RolloutNoise,
        mut x: Tensor,
        t_max: usize,
        train: bool,
    ) -> Result<Tensor> {
        let (global, cond_tok) = self.net.split_condition(&cond.to_dtype(self.dtype)?)?;
        let action = noise.action.to_device(&self.device)?.to_dtype(self.dtype)?;
        let action_tok = self.net.embed_action(&action)?;
        for &t in self.ddim.timesteps().iter().filter(|&&t| t <= t_max) {
            let out = self.denoise_obs(
                &global,
                cond_tok.as_ref(),
                &action_tok,
                &x,
                noise.action_t,
                t,
                train,
            )?;
            x = self.ddim.step(&out, t, &x)?;
        }
        Ok(x)
    }

    /// Draw the noise of one video-only training step: per-sample timesteps in `0..T`,
    /// observation noise and action noise.
    pub fn draw_video_noise(
        &self,
        batch: usize,
        rng: &mut Rng,
    ) -> Result<(Vec<usize>, Tensor, Tensor)> {
        let t: Vec<usize> = (0..batch)
            .map(|_| rng.below(self.cfg.ddim.num_train_steps))
            .collect();
        let n = RolloutNoise::draw_on(batch, &self.cfg, rng, self.dtype, &self.device)?;
        Ok((t, n.obs, n.action))
    }
}

impl<C: LatentCodec> LatentWorldModel for Uwm<C> {
    fn cond_dim(&self) -> usize {
        self.cfg.cond_dim()
    }

    /// UWM `encode_curr_obs` (eval transform: resize, centre crop, ImageNet norm, ResNet):
    /// features ordered (view, frame, channel). All ops record a backward (`train` is kept
    /// for the trait; random crop / colour jitter of UWM's training transform are not applied).
    fn encode_condition(&self, obs_window: &Tensor, _train: bool) -> Result<Tensor> {
        let (b, x) = self.flatten_window(obs_window)?;
        self.condition(b, &self.transform(&x)?)
    }

    /// UWM `sample_marginal_next_obs` with a fixed noise template: the action input is the
    /// template's action noise at `noise.action_t` for every step, the observation latent is
    /// denoised by the 10-step DDIM (90, ..., 0) from `noise.obs`. Differentiable in `cond`.
    fn imagine(&self, cond: &Tensor, noise: &RolloutNoise, train: bool) -> Result<Tensor> {
        let b = self.check_cond(cond)?;
        if noise.batch()? != b {
            candle_core::bail!(
                "rollout noise has batch {} but condition has {b}",
                noise.batch()?
            );
        }
        let [v, c, f, h, w] = self.cfg.latent_shape();
        if noise.obs.dims() != [b, v, c, f, h, w] {
            candle_core::bail!(
                "observation noise {:?} != (B, {v}, {c}, {f}, {h}, {w})",
                noise.obs.dims()
            );
        }
        let x = noise.obs.to_device(&self.device)?.to_dtype(self.dtype)?;
        self.ddim_steps(cond, noise, x, usize::MAX, train)
    }

    /// Same transform as the condition path (UWM applies one transform to current and next
    /// observations); the posterior mean.
    fn encode_frames(&self, images: &Tensor) -> Result<Tensor> {
        let (b, x) = self.flatten_window(images)?;
        let z = self
            .codec
            .encode(&self.transform(&x)?.to_dtype(self.dtype)?)?;
        self.frames_to_latent(b, &z)
    }

    fn latent_shape(&self) -> [usize; 5] {
        self.cfg.latent_shape()
    }
    fn patch_dim(&self) -> usize {
        self.cfg.patch_dim()
    }
    fn num_patch_tokens(&self) -> usize {
        self.cfg.num_patch_tokens()
    }

    fn decode_frames(&self, latent: &Tensor) -> Result<Tensor> {
        let [v, c, f, h, w] = self.cfg.latent_shape();
        let d = latent.dims();
        if d.len() != 6 || d[1..] != [v, c, f, h, w] {
            candle_core::bail!("latent must be (B, {v}, {c}, {f}, {h}, {w}), got {d:?}");
        }
        let b = d[0];
        let z = latent
            .permute(vec![0, 1, 3, 2, 4, 5])?
            .contiguous()?
            .reshape((b * v * f, c, h, w))?;
        let img = self.codec.decode(&z)?;
        let (_, _, s1, s2) = img.dims4()?;
        img.reshape(vec![b, v, f, 3, s1, s2])
    }

    /// CRG-PRL autoregressive extension (paper App. B.3): the 2 imagined frames of each view
    /// become the next observation window (decoded, re-encoded; no resize/crop, the decoded
    /// frames are already at the ResNet's input size).
    fn condition_from_frames(&self, frames: &Tensor) -> Result<Tensor> {
        self.encode_condition_preprocessed(frames)
    }

    fn rollout_noise(&self, batch: usize, rng: &mut Rng) -> Result<RolloutNoise> {
        RolloutNoise::draw_on(batch, &self.cfg, rng, self.dtype, &self.device)
    }
}
