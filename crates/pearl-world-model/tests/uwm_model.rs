//! Whole-model behaviour on CPU presets: deterministic action-free rollouts, gradients from
//! the imagined latent into the condition (non-zero, finite, finite-difference exact in f64),
//! video-only post-training loss, small-VAE training, autoregressive re-conditioning.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::Optimizer;
use pearl_nn::gradcheck::check_var;
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use pearl_world_model::{LatentWorldModel, RolloutNoise, SmallVae, Uwm, UwmConfig};

/// Tiny variant of the small preset (same structure, narrower) for f64 gradient checks.
fn tiny() -> UwmConfig {
    let mut c = UwmConfig::small(2);
    c.embed_dim = 16;
    c.num_heads = 2;
    c.timestep_embed_dim = 8;
    c.action_len = 2;
    c.num_registers = 2;
    c.obs_encoder.embed_dim = 8;
    c.obs_encoder.widths = vec![16, 16, 16, 16];
    c
}

fn build(cfg: &UwmConfig, seed: u64, dtype: DType) -> anyhow::Result<(ParamStore, Uwm<SmallVae>)> {
    let store = ParamStore::all_frozen(seed);
    let m = Uwm::small(cfg, store.vb(dtype, &Device::Cpu))?;
    Ok((store, m))
}

fn max_abs(t: &Tensor) -> anyhow::Result<f64> {
    Ok(t.abs()?
        .max_all()?
        .to_dtype(DType::F64)?
        .to_scalar::<f64>()?)
}

#[test]
fn rollout_is_deterministic_for_a_fixed_template_and_seed() -> anyhow::Result<()> {
    let cfg = UwmConfig::small(4);
    let (_s, m) = build(&cfg, 11, DType::F32)?;
    let (_s2, m2) = build(&cfg, 11, DType::F32)?;
    let cond = Rng::new(1).randn((3, cfg.cond_dim()), DType::F32, &Device::Cpu)?;
    let noise = RolloutNoise::draw(3, &cfg, &mut Rng::new(5))?;
    let a = m.imagine(&cond, &noise, false)?;
    assert_eq!(a.dims(), &[3, 2, 4, 2, 16, 16]);
    // Same weights seed, same template: bit-identical (also between train and eval paths).
    let b = m2.imagine(
        &cond,
        &RolloutNoise::draw(3, &cfg, &mut Rng::new(5))?,
        false,
    )?;
    assert_eq!(max_abs(&(&a - &b)?)?, 0.0);
    let c = m.imagine(&cond, &noise, true)?;
    assert!(max_abs(&(&a - &c)?)? < 1e-5);
    // The output depends on the condition and on the template, and x0 clipping holds.
    let other = m.imagine(&(cond.clone() + 0.5)?, &noise, false)?;
    assert!(max_abs(&(&a - &other)?)? > 1e-4);
    let n2 = m.imagine(
        &cond,
        &RolloutNoise::draw(3, &cfg, &mut Rng::new(6))?,
        false,
    )?;
    assert!(max_abs(&(&a - &n2)?)? > 1e-4);
    assert!(
        max_abs(&a)? <= 1.0 + 1e-6,
        "the last DDIM step returns the clipped x0"
    );
    // The small preset rolls out at the video-only training timestep 99; UWM's 90 is
    // selectable and changes the rollout.
    assert_eq!(noise.action_t, 99);
    let t90 = m.imagine(&cond, &noise.clone().with_action_t(90), false)?;
    assert!(max_abs(&(&a - &t90)?)? > 0.0);
    // Bad inputs are errors, not panics.
    assert!(m.imagine(&cond.narrow(0, 0, 2)?, &noise, false).is_err());
    assert!(m
        .imagine(&cond.narrow(1, 0, 10)?, &noise.select(&[0, 1, 2])?, false)
        .is_err());
    Ok(())
}

#[test]
fn gradient_reaches_the_condition_through_ten_ddim_steps() -> anyhow::Result<()> {
    let cfg = UwmConfig::small(4);
    let (store, m) = build(&cfg, 2, DType::F32)?;
    assert!(store.vars().is_empty(), "the world model is frozen");
    let cond =
        Var::from_tensor(&Rng::new(3).randn((2, cfg.cond_dim()), DType::F32, &Device::Cpu)?)?;
    let noise = RolloutNoise::draw(2, &cfg, &mut Rng::new(4))?;
    let out = m.imagine(cond.as_tensor(), &noise, true)?;
    let g = out.sqr()?.sum_all()?.backward()?;
    let gc = g.get(cond.as_tensor()).expect("gradient at the condition");
    let v = gc.flatten_all()?.to_vec1::<f32>()?;
    assert!(v.iter().all(|x| x.is_finite()));
    let nz = v.iter().filter(|x| **x != 0.0).count();
    assert!(nz > v.len() / 2, "{nz} of {} entries non-zero", v.len());
    Ok(())
}

#[test]
fn condition_gradient_matches_finite_differences_f64() -> anyhow::Result<()> {
    let cfg = tiny();
    let (_s, m) = build(&cfg, 7, DType::F64)?;
    let cond =
        Var::from_tensor(&Rng::new(8).randn((1, cfg.cond_dim()), DType::F64, &Device::Cpu)?)?;
    let noise = RolloutNoise::draw(1, &cfg, &mut Rng::new(9))?.to_dtype(DType::F64)?;
    let w = Rng::new(10).randn(vec![1, 2, 4, 2, 16, 16], DType::F64, &Device::Cpu)?;
    let loss = || {
        m.imagine(cond.as_tensor(), &noise, true)?
            .mul(&w)?
            .sum_all()
    };
    let c = check_var("cond", &cond, 6, 1e-5, &loss)?;
    assert!(c.analytic.iter().any(|a| a.abs() > 1e-8), "{c:?}");
    assert!(c.max_rel_err < 1e-4, "{c:?}");
    Ok(())
}

#[test]
fn video_only_loss_is_finite_and_trains_the_dit() -> anyhow::Result<()> {
    let cfg = tiny();
    let store = ParamStore::new(3, |n| n.starts_with("noise_pred_net."));
    let m = Uwm::small(&cfg, store.vb(DType::F32, &Device::Cpu))?;
    let mut rng = Rng::new(1);
    let b = 4;
    let cond = rng.randn((b, cfg.cond_dim()), DType::F32, &Device::Cpu)?;
    let target = (rng.randn(vec![b, 2, 4, 2, 16, 16], DType::F32, &Device::Cpu)? * 0.5)?;
    let (t, on, an) = m.draw_video_noise(b, &mut rng)?;
    assert!(t.iter().all(|&x| x < 100));
    let vars: Vec<Var> = store.vars().into_iter().map(|(_, v)| v).collect();
    let mut opt = candle_nn::AdamW::new(
        vars,
        candle_nn::ParamsAdamW {
            lr: 3e-3,
            ..Default::default()
        },
    )?;
    let l0 = m.loss_video_only(&cond, &target, &t, &on, &an, true)?;
    let first = l0.to_scalar::<f32>()?;
    assert!(first.is_finite());
    let mut last = first;
    opt.backward_step(&l0)?;
    for _ in 0..8 {
        let l = m.loss_video_only(&cond, &target, &t, &on, &an, true)?;
        last = l.to_scalar::<f32>()?;
        opt.backward_step(&l)?;
    }
    assert!(last < first, "{first} -> {last}");
    assert!(m
        .loss_video_only(&cond, &target, &t[..2], &on, &an, true)
        .is_err());
    Ok(())
}

#[test]
fn small_vae_reconstruction_loss_decreases() -> anyhow::Result<()> {
    let cfg = UwmConfig::small(4);
    let pearl_world_model::CodecConfig::Small(mut vc) = cfg.codec.clone() else {
        unreachable!()
    };
    // Narrower than the preset (same 3 stride-2 stages) to keep the test short on 2 cores.
    vc.widths = vec![8, 16, 16, 16];
    let vc = &vc;
    let store = ParamStore::all_trainable(4);
    let vae = SmallVae::new(vc, store.vb(DType::F32, &Device::Cpu))?;
    // Smooth synthetic images in [0, 1].
    let dev = Device::Cpu;
    let yy = Tensor::arange(0f32, 64., &dev)?
        .reshape((1, 1, 64, 1))?
        .broadcast_as((2, 3, 64, 64))?;
    let xx = Tensor::arange(0f32, 64., &dev)?
        .reshape((1, 1, 1, 64))?
        .broadcast_as((2, 3, 64, 64))?;
    let phase = Rng::new(2).rand((2, 3, 1, 1), 0.0, 6.0, DType::F32, &dev)?;
    let imgs = ((((yy * 0.1)? + (xx * 0.07)?)?.broadcast_add(&phase)?.sin()? * 0.4)? + 0.5)?;
    let vars: Vec<Var> = store.vars().into_iter().map(|(_, v)| v).collect();
    let mut opt = candle_nn::AdamW::new(
        vars,
        candle_nn::ParamsAdamW {
            lr: 2e-3,
            ..Default::default()
        },
    )?;
    let mut rng = Rng::new(7);
    let mut recon = vec![];
    for _ in 0..8 {
        let l = vae.loss(&imgs, &mut rng)?;
        recon.push(l.recon);
        assert!(l.kl.is_finite());
        opt.backward_step(&l.total)?;
    }
    assert!(recon[7] < 0.7 * recon[0], "{recon:?}");
    // Seeded: same seed, same loss.
    let a = vae.loss(&imgs, &mut Rng::new(1))?.recon;
    let b = vae.loss(&imgs, &mut Rng::new(1))?.recon;
    assert_eq!(a, b);
    Ok(())
}

/// `latent_condition`: the condition's latent block is the codec's posterior mean of each
/// view's last window frame; the zero-initialised branch leaves the rollout unchanged until it
/// is trained, and then the rollout follows the current frame.
#[test]
fn latent_condition_is_the_last_frame_latent_and_steers_the_rollout() -> anyhow::Result<()> {
    let cfg = UwmConfig::small(4);
    let dev = Device::Cpu;
    let store = ParamStore::all_trainable(5);
    let m = Uwm::small(&cfg, store.vb(DType::F32, &dev))?;
    let obs = Rng::new(1).rand((2, 2, 2, 3, 64, 64), 0.0, 1.0, DType::F32, &dev)?;
    let q = m.encode_condition(&obs, false)?;
    let g = cfg.global_cond_dim();
    let last = obs.narrow(2, 1, 1)?.reshape((4, 3, 64, 64))?;
    let z = pearl_world_model::LatentCodec::encode(m.codec(), &last)?.reshape((2, 2048))?;
    assert!(max_abs(&(q.narrow(1, g, 2048)? - &z)?)? < 1e-6);
    // Only the latent block changes: the rollout follows it; with the branch zeroed it does not.
    let q_other = Tensor::cat(&[q.narrow(1, 0, g)?, (q.narrow(1, g, 2048)? + 1.0)?], 1)?;
    let noise = m.rollout_noise(2, &mut Rng::new(2))?;
    let diff = || -> anyhow::Result<f64> {
        max_abs(&(m.imagine(&q, &noise, false)? - m.imagine(&q_other, &noise, false)?)?)
    };
    assert!(diff()? > 1e-4);
    let w = "noise_pred_net.obs_patchifier.cond_encoder.weight";
    store.set_var(w, &Tensor::zeros((128, 128), DType::F32, &dev)?)?;
    assert_eq!(diff()?, 0.0);
    // The paper preset has no latent block.
    assert_eq!(UwmConfig::paper().cond_dim(), 3072);
    Ok(())
}

#[test]
fn condition_window_decode_and_autoregressive_reconditioning() -> anyhow::Result<()> {
    let cfg = UwmConfig::small(4);
    let (_s, m) = build(&cfg, 5, DType::F32)?;
    let dev = Device::Cpu;
    let obs = Rng::new(1).rand((2, 4, 3, 64, 64), 0.0, 1.0, DType::F32, &dev)?;
    let q = m.encode_condition(&obs, false)?;
    assert_eq!(q.dims(), &[2, 256 + 2048]);
    let q6 = m.encode_condition(&obs.reshape(vec![2, 2, 2, 3, 64, 64])?, false)?;
    assert_eq!(max_abs(&(&q - &q6)?)?, 0.0);
    // Features are ordered (view, frame): swapping the frames of view 0 permutes chunks 0 and 1.
    let swapped = Tensor::cat(
        &[
            obs.narrow(1, 1, 1)?,
            obs.narrow(1, 0, 1)?,
            obs.narrow(1, 2, 2)?,
        ],
        1,
    )?;
    let qs = m.encode_condition(&swapped, false)?;
    assert!(max_abs(&(qs.narrow(1, 0, 64)? - q.narrow(1, 64, 64)?)?)? < 1e-5);
    assert!(m.encode_condition(&obs.narrow(1, 0, 3)?, false).is_err());

    let lat = m.imagine(&q, &m.rollout_noise(2, &mut Rng::new(2))?, false)?;
    let frames = m.decode_frames(&lat)?;
    assert_eq!(frames.dims(), &[2, 2, 2, 3, 64, 64]);
    assert!(
        frames.min_all()?.to_scalar::<f32>()? >= 0.0
            && frames.max_all()?.to_scalar::<f32>()? <= 1.0
    );
    let q2 = m.condition_from_future(&lat)?;
    assert_eq!(q2.dims(), &[2, m.cond_dim()]);
    assert!(q2
        .flatten_all()?
        .to_vec1::<f32>()?
        .iter()
        .all(|x| x.is_finite()));
    // Encoding frames gives latents of the rollout's shape.
    let z = m.encode_frames(&obs)?;
    assert_eq!(z.dims(), &[2, 2, 4, 2, 16, 16]);
    assert_eq!(m.num_patch_tokens(), 32);
    assert_eq!(m.patch_dim(), 128);
    Ok(())
}

/// The sampler sanity check of `pearl wm-eval`: a model trained (video-only objective) on one
/// future latent, started by `denoise_from` from that latent noised to t = 50, must land close
/// to it, much closer than the same model before training does. A sampler bug (wrong alphas,
/// timestep order, clipping) fails this even for a well-trained model.
#[test]
fn denoise_from_a_noised_real_future_returns_it_after_training() -> anyhow::Result<()> {
    let mut cfg = tiny();
    if let pearl_world_model::CodecConfig::Small(c) = &mut cfg.codec {
        c.widths = vec![16, 16, 16, 16]; // 8 x 8 latents: quick to memorise
    }
    // Tokens at least as wide as a patch (4 x 2 x 2 x 2 = 32), or the DiT cannot even pass its
    // input through.
    cfg.patch = [2, 2, 2];
    cfg.embed_dim = 64;
    let dev = Device::Cpu;
    let store = ParamStore::new(3, |n| n.starts_with("noise_pred_net."));
    let m = Uwm::small(&cfg, store.vb(DType::F32, &dev))?;
    let mut rng = Rng::new(9);
    let cond = rng.randn((1, cfg.cond_dim()), DType::F32, &dev)?;
    let [v, c, f, h, w] = cfg.latent_shape();
    let x0 = (rng.randn(vec![1, v, c, f, h, w], DType::F32, &dev)? * 0.3)?;
    let noise = RolloutNoise::draw(1, &cfg, &mut Rng::new(4))?;
    let err = |m: &Uwm<SmallVae>| -> anyhow::Result<f64> {
        let d = m.denoise_from(&cond, &x0, 50, &noise)?;
        Ok((d - &x0)?.sqr()?.mean_all()?.to_scalar::<f32>()? as f64)
    };
    let before = err(&m)?;
    let mut opt = pearl_nn::optim::AdamW::new(
        store.vars(),
        pearl_nn::optim::AdamWConfig {
            lr: 3e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    for _ in 0..600 {
        let (t, on, an) = m.draw_video_noise(4, &mut rng)?;
        let cond4 = cond.repeat((4, 1))?;
        let x04 = x0.repeat((4, 1, 1, 1, 1, 1))?;
        let loss = m.loss_video_only(&cond4, &x04, &t, &on, &an, true)?;
        opt.step(&loss.backward()?)?;
    }
    let after = err(&m)?;
    assert!(
        after < 0.25 * before && after < 0.02,
        "before {before}, after {after}"
    );
    assert!(
        m.denoise_from(&cond, &x0, 55, &noise).is_err(),
        "not an inference timestep"
    );
    Ok(())
}
