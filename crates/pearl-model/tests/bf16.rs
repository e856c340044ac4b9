//! bf16 (the CUDA training precision): the small policy builds, runs forward and backward in
//! bf16 and agrees with the f32 policy built from the same seed to bf16 accuracy.

use candle_core::{DType, Device};
use pearl_model::params::trainable_sft;
use pearl_model::synthetic::synthetic_input;
use pearl_model::{ForwardOptions, PearlConfig, PearlPolicy, PolicyInput};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;

fn cast(input: &PolicyInput, dt: DType) -> candle_core::Result<PolicyInput> {
    Ok(PolicyInput {
        images: input.images.to_dtype(dt)?,
        proprio: input.proprio.to_dtype(dt)?,
        ..input.clone()
    })
}

#[test]
fn bf16_forward_backward_matches_f32() -> anyhow::Result<()> {
    let cfg = PearlConfig::small().with_dims(4, 4).with_vocab(64);
    let dev = Device::Cpu;
    let input = synthetic_input(&cfg, 2, 5, &mut Rng::new(1), &dev)?;
    let mut out = vec![];
    for dt in [DType::F32, DType::BF16] {
        let store = ParamStore::new(7, trainable_sft);
        let policy = PearlPolicy::new(&cfg, store.vb(dt, &dev))?;
        let o = policy.forward(
            &cast(&input, dt)?,
            ForwardOptions {
                k: 2,
                train: true,
                plan_noise: true,
            },
            &mut Rng::new(3),
        )?;
        // The zero-initialised action head would make the actions trivially equal: compare the
        // refined plan z_K and take the loss on it.
        let a = o.trace.z_final.to_dtype(DType::F32)?;
        let loss = (a.sqr()?.mean_all()? + o.actions.to_dtype(DType::F32)?.sqr()?.mean_all()?)?;
        let grads = loss.backward()?;
        let with_grad = store
            .vars()
            .iter()
            .filter(|(_, v)| grads.get(v.as_tensor()).is_some())
            .count();
        out.push((a, with_grad));
    }
    let (a32, g32) = &out[0];
    let (a16, g16) = &out[1];
    assert_eq!(g32, g16, "the same parameters receive gradients");
    let scale = a32.abs()?.max_all()?.to_scalar::<f32>()?;
    assert!(scale > 0.1, "z_K is not trivially small ({scale})");
    assert!(*g32 > 100, "gradients reach the trainable tensors ({g32})");
    let err = (a32 - a16)?.abs()?.max_all()?.to_scalar::<f32>()? / scale;
    eprintln!("bf16 vs f32 z_K: max relative error {err:.4}");
    assert!(err < 0.1, "bf16 z_K differs from f32 by {err} (relative)");
    Ok(())
}
