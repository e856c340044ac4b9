//! The world-model controls of the ablation study (`RefineConfig::future_control`): what the
//! FutureEncoder reads is the imagined future, another sample's, or zeros.

use candle_core::{DType, Device, Tensor};
use pearl_model::params::trainable_sft;
use pearl_model::refine::FutureControl;
use pearl_model::synthetic::{synthetic_input, tiny_config, tiny_policy};
use pearl_model::{ForwardOptions, PearlConfig, PearlPolicy, PolicyInput};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;

fn policy(control: FutureControl) -> anyhow::Result<(PearlConfig, PearlPolicy)> {
    let mut cfg = tiny_config();
    cfg.refine.future_control = control;
    let p = tiny_policy(&cfg)?;
    Ok((cfg, p))
}

fn futures(p: &PearlPolicy, x: &PolicyInput, train: bool) -> anyhow::Result<Vec<Tensor>> {
    let opts = ForwardOptions {
        k: 2,
        train,
        plan_noise: true,
    };
    let out = p.forward(x, opts, &mut Rng::new(7))?;
    Ok(out.trace.rounds.iter().map(|r| r.o.clone()).collect())
}

fn diff(a: &Tensor, b: &Tensor) -> anyhow::Result<f32> {
    Ok((a - b)?.abs()?.max_all()?.to_scalar::<f32>()?)
}

#[test]
fn zeros_replace_the_future() -> anyhow::Result<()> {
    let (cfg, p) = policy(FutureControl::Zeros)?;
    let x = synthetic_input(&cfg, 2, 5, &mut Rng::new(1), &Device::Cpu)?;
    for o in futures(&p, &x, true)? {
        assert_eq!(o.abs()?.max_all()?.to_scalar::<f32>()?, 0.0);
        assert_eq!(o.dims()[0], 2);
    }
    Ok(())
}

#[test]
fn shuffled_reads_the_other_samples_imagined_future() -> anyhow::Result<()> {
    let (cfg, imagined) = policy(FutureControl::Imagined)?;
    let (_, shuffled) = policy(FutureControl::Shuffled)?;
    let x = synthetic_input(&cfg, 2, 5, &mut Rng::new(1), &Device::Cpu)?;
    // Round 0's queries are the same in both policies (same weights, same plan noise).
    let real = &futures(&imagined, &x, true)?[0];
    let swapped = &futures(&shuffled, &x, true)?[0];
    assert!(
        diff(&real.get(0)?, &real.get(1)?)? > 1e-4,
        "the two samples imagine different futures"
    );
    assert!(diff(&swapped.get(0)?, &real.get(1)?)? < 1e-6);
    assert!(diff(&swapped.get(1)?, &real.get(0)?)? < 1e-6);
    Ok(())
}

#[test]
fn a_lone_shuffled_query_reads_an_earlier_querys_future() -> anyhow::Result<()> {
    let (cfg, imagined) = policy(FutureControl::Imagined)?;
    let (_, shuffled) = policy(FutureControl::Shuffled)?;
    let a = synthetic_input(&cfg, 1, 5, &mut Rng::new(1), &Device::Cpu)?;
    let b = synthetic_input(&cfg, 1, 5, &mut Rng::new(2), &Device::Cpu)?;
    let first = futures(&shuffled, &a, false)?;
    assert_eq!(
        first[0].abs()?.max_all()?.to_scalar::<f32>()?,
        0.0,
        "nothing banked yet"
    );
    // The second query (another observation) reads the first one's imagined future.
    let second = futures(&shuffled, &b, false)?;
    let a_real = futures(&imagined, &a, false)?;
    assert!(diff(&second[0], &a_real[0])? < 1e-6);
    Ok(())
}

fn bits(t: &Tensor) -> anyhow::Result<Vec<u32>> {
    Ok(t.flatten_all()?
        .to_vec1::<f32>()?
        .into_iter()
        .map(f32::to_bits)
        .collect())
}

/// The controls change only what the FutureEncoder reads: with the same weights and plan noise,
/// everything computed before the first future (visual tokens, initial plan, anchor and first
/// query) is bit-identical, the actions of a K > 0 forward change, and at K = 0 (no future
/// read at all) the actions are bit-identical.
#[test]
fn controls_change_the_actions_and_nothing_before_the_future() -> anyhow::Result<()> {
    let run = |control: FutureControl, k: usize| -> anyhow::Result<pearl_model::PolicyOutput> {
        let mut cfg = PearlConfig::small().with_dims(4, 4).with_vocab(64);
        cfg.backbone.llm.num_hidden_layers = 1;
        cfg.refine.future_control = control;
        let store = ParamStore::new(0, trainable_sft);
        // A first build creates the parameters; the policy is built again after the edit below
        // (layers may keep their own copies of a weight).
        PearlPolicy::new(&cfg, store.vb(DType::F32, &Device::Cpu))?;
        // RefineNet and the action head start at the near-identity (zero output projections);
        // give every zero-initialised weight values so that the future reaches the actions.
        let mut rng = Rng::new(3);
        for (_, v) in store.vars() {
            if v.abs()?.max_all()?.to_scalar::<f32>()? != 0.0 {
                continue;
            }
            let t = Tensor::new(rng.normal_vec(v.elem_count()), &Device::Cpu)?
                .reshape(v.shape())?
                .affine(0.1, 0.0)?;
            v.set(&t)?;
        }
        let p = PearlPolicy::new(&cfg, store.vb(DType::F32, &Device::Cpu))?;
        let x = synthetic_input(&cfg, 2, 5, &mut Rng::new(1), &Device::Cpu)?;
        let opts = ForwardOptions {
            k,
            train: false,
            plan_noise: true,
        };
        Ok(p.forward(&x, opts, &mut Rng::new(7))?)
    };
    let real = run(FutureControl::Imagined, 2)?;
    for control in [FutureControl::Zeros, FutureControl::Shuffled] {
        let c = run(control, 2)?;
        let (a, b) = (&real.trace, &c.trace);
        assert_eq!(bits(&a.z_vis)?, bits(&b.z_vis)?, "{control:?}");
        assert_eq!(bits(&a.z_tilde0)?, bits(&b.z_tilde0)?, "{control:?}");
        assert_eq!(bits(&a.q_anchor)?, bits(&b.q_anchor)?, "{control:?}");
        assert_eq!(bits(&a.rounds[0].z)?, bits(&b.rounds[0].z)?, "{control:?}");
        assert_eq!(bits(&a.rounds[0].q)?, bits(&b.rounds[0].q)?, "{control:?}");
        assert!(
            diff(&real.actions, &c.actions)? > 1e-6,
            "{control:?} must change the actions"
        );
        let k0 = run(control, 0)?;
        assert_eq!(
            bits(&run(FutureControl::Imagined, 0)?.actions)?,
            bits(&k0.actions)?,
            "{control:?} at K = 0"
        );
    }
    Ok(())
}

/// The edit spread (`refine::diagnostics::EditSpread`): with a non-zero RefineNet output the
/// rounds edit the plan; reading the imagined future, the edit changes with the rollout template;
/// reading zeros, it does not change at all.
#[test]
fn edit_spread_separates_template_noise_from_the_edit() -> anyhow::Result<()> {
    let spread = |control: FutureControl| -> anyhow::Result<_> {
        let (mut cfg, _) = policy(control)?;
        cfg.refine.zero_out_proj = false;
        let p = tiny_policy(&cfg)?;
        let x = synthetic_input(&cfg, 2, 5, &mut Rng::new(1), &Device::Cpu)?;
        Ok(p.edit_spread(&x, 2, &mut Rng::new(3))?)
    };
    let imagined = spread(FutureControl::Imagined)?;
    assert!(imagined.edit_rms > 1e-3, "{imagined:?}");
    assert!(imagined.template_rms > 1e-6, "{imagined:?}");
    assert!(imagined.noise_ratio > 0.0 && imagined.noise_ratio < 1.5);
    // The template moves the imagined future and, through the FutureEncoder, the summary.
    assert!(imagined.future_template_rms > 1e-4, "{imagined:?}");
    assert!(imagined.summary_template_rms > 1e-6, "{imagined:?}");
    assert!(imagined.summary_rms > imagined.summary_template_rms);
    assert!(imagined.zero_future_rms > 1e-6 && imagined.future_share > 0.0);
    let zeros = spread(FutureControl::Zeros)?;
    assert!(zeros.edit_rms > 1e-3, "{zeros:?}");
    assert_eq!(zeros.template_rms, 0.0);
    assert_eq!(zeros.noise_ratio, 0.0);
    assert_eq!(zeros.future_template_rms, 0.0);
    assert_eq!(zeros.summary_template_rms, 0.0);
    assert_eq!((zeros.zero_future_rms, zeros.future_share), (0.0, 0.0));
    // Without rounds there is no edit.
    let (cfg, p) = policy(FutureControl::Imagined)?;
    let x = synthetic_input(&cfg, 2, 5, &mut Rng::new(1), &Device::Cpu)?;
    let none = p.edit_spread(&x, 0, &mut Rng::new(3))?;
    assert_eq!((none.edit_rms, none.noise_ratio), (0.0, 0.0));
    assert_eq!((none.future_template_rms, none.summary_rms), (0.0, 0.0));
    Ok(())
}

/// `RefineConfig::fixed_rollout_template`: every forward and row rolls out from the same noise,
/// so the imagined future depends on the query alone; by default each forward draws its own.
#[test]
fn a_fixed_rollout_template_makes_the_future_deterministic() -> anyhow::Result<()> {
    let imagine = |fixed: bool, seed: u64| -> anyhow::Result<Tensor> {
        let (mut cfg, _) = policy(FutureControl::Imagined)?;
        cfg.refine.fixed_rollout_template = fixed;
        let p = tiny_policy(&cfg)?;
        let x = synthetic_input(&cfg, 2, 5, &mut Rng::new(1), &Device::Cpu)?;
        let opts = ForwardOptions {
            k: 1,
            train: false,
            plan_noise: false,
        };
        Ok(p.forward(&x, opts, &mut Rng::new(seed))?.trace.rounds[0]
            .o
            .clone())
    };
    assert!(diff(&imagine(false, 7)?, &imagine(false, 8)?)? > 1e-4);
    assert_eq!(diff(&imagine(true, 7)?, &imagine(true, 8)?)?, 0.0);
    // The rows share the template (a fresh one differs per row), and the two rows' different
    // queries still imagine different futures from it.
    let rows = |fixed: bool| -> anyhow::Result<f32> {
        let mut cfg = tiny_config();
        cfg.refine.fixed_rollout_template = fixed;
        let n = tiny_policy(&cfg)?.rollout_noise(2, &mut Rng::new(5), DType::F32)?;
        Ok(diff(&n.obs.get(0)?, &n.obs.get(1)?)? + diff(&n.action.get(0)?, &n.action.get(1)?)?)
    };
    assert_eq!(rows(true)?, 0.0);
    assert!(rows(false)? > 1e-3);
    let f = imagine(true, 7)?;
    assert!(diff(&f.get(0)?, &f.get(1)?)? > 1e-6);
    let mut v = serde_json::to_value(PearlConfig::small().refine)?;
    v.as_object_mut()
        .ok_or_else(|| anyhow::anyhow!("RefineConfig is not a JSON object"))?
        .remove("fixed_rollout_template");
    let cfg: pearl_model::refine::RefineConfig = serde_json::from_value(v)?;
    assert!(!cfg.fixed_rollout_template);
    Ok(())
}

/// `FutureControl::Real`: every round reads the recorded future encoded by the world model's
/// codec, whatever the query and the rollout template; an input without recorded frames (a
/// simulator's, a client's) is refused with an error.
#[test]
fn real_reads_the_recorded_future_and_refuses_inputs_without_one() -> anyhow::Result<()> {
    let (cfg, p) = policy(FutureControl::Real)?;
    let x = synthetic_input(&cfg, 2, 5, &mut Rng::new(1), &Device::Cpu)?;
    let err = futures(&p, &x, true).unwrap_err().to_string();
    assert!(err.contains("recorded future"), "{err}");
    let wm = &cfg.world_model;
    let s = wm.obs_encoder.image_size;
    let recorded = |seed: u64| -> anyhow::Result<Tensor> {
        let n = 2 * wm.num_views * wm.num_frames * 3 * s * s;
        let v = Rng::new(seed).uniform_vec(n, 0.0, 1.0);
        Ok(Tensor::from_vec(
            v,
            (2, wm.num_views, wm.num_frames, 3, s, s),
            &Device::Cpu,
        )?)
    };
    let frames = recorded(4)?;
    let want = p.world_model().encode_frames(&frames)?;
    let x = PolicyInput {
        future: Some(frames),
        ..x
    };
    let opts = ForwardOptions {
        k: 2,
        train: true,
        plan_noise: true,
    };
    for seed in [7, 8] {
        let out = p.forward(&x, opts, &mut Rng::new(seed))?;
        assert_eq!(out.trace.rounds.len(), 2);
        for r in &out.trace.rounds {
            assert_eq!(diff(&r.o, &want)?, 0.0, "seed {seed}, round {}", r.k);
        }
    }
    let other = PolicyInput {
        future: Some(recorded(5)?),
        ..x.clone()
    };
    assert!(diff(&futures(&p, &other, false)?[0], &want)? > 1e-4);
    // `forward_under` is the same forward under another control (`pearl wm-eval --policy`).
    let (_, imagined) = policy(FutureControl::Imagined)?;
    let under = imagined.forward_under(FutureControl::Real, &x, opts, &mut Rng::new(7))?;
    let own = p.forward(&x, opts, &mut Rng::new(7))?;
    assert_eq!(bits(&under.actions)?, bits(&own.actions)?);
    // At K = 0 nothing reads the future, so no recorded frames are needed.
    let bare = PolicyInput { future: None, ..x };
    let k0 = ForwardOptions { k: 0, ..opts };
    assert!(p.forward(&bare, k0, &mut Rng::new(7)).is_ok());
    Ok(())
}

/// `RefineConfig::future_patch`: the FutureEncoder reads the future in finer patches (more
/// position embeddings, narrower input projection) and the policy still runs; a patch that does
/// not divide the latent is an error at construction.
#[test]
fn a_finer_future_patch_gives_more_tokens() -> anyhow::Result<()> {
    let mut cfg = tiny_config();
    let wm = cfg.world_model.clone();
    let (dim, tokens) = wm.patch_layout(wm.patch)?;
    assert_eq!((dim, tokens), (wm.patch_dim(), wm.num_patch_tokens()));
    let fine = [wm.patch[0], wm.patch[1] / 2, wm.patch[2] / 2];
    let (fdim, ftokens) = wm.patch_layout(fine)?;
    assert_eq!((fdim * 4, ftokens), (dim, tokens * 4));
    cfg.refine.future_patch = Some(fine);
    let p = tiny_policy(&cfg)?;
    let x = synthetic_input(&cfg, 2, 5, &mut Rng::new(1), &Device::Cpu)?;
    let out = p.forward(
        &x,
        ForwardOptions {
            k: 2,
            train: false,
            plan_noise: true,
        },
        &mut Rng::new(7),
    )?;
    assert_eq!(out.trace.rounds.len(), 2);
    cfg.refine.future_patch = Some([wm.patch[0], 3, 3]);
    let err = tiny_policy(&cfg)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(err.contains("does not divide"), "{err}");
    Ok(())
}
