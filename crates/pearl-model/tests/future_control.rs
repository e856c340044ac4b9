//! The world-model controls of the ablation study (`RefineConfig::future_control`): what the
//! FutureEncoder reads is the imagined future, another sample's, or zeros.

use candle_core::{DType, Device, Tensor};
use pearl_model::params::trainable_sft;
use pearl_model::refine::FutureControl;
use pearl_model::synthetic::synthetic_input;
use pearl_model::{ForwardOptions, PearlConfig, PearlPolicy, PolicyInput};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;

fn policy(control: FutureControl) -> anyhow::Result<(PearlConfig, PearlPolicy)> {
    let mut cfg = PearlConfig::small().with_dims(4, 4).with_vocab(64);
    cfg.backbone.llm.num_hidden_layers = 1;
    cfg.refine.future_control = control;
    let store = ParamStore::new(0, trainable_sft);
    let p = PearlPolicy::new(&cfg, store.vb(DType::F32, &Device::Cpu))?;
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
