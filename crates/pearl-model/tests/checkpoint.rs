//! Save -> load gives the same actions; a mismatched config or a missing tensor is refused by name.

use candle_core::{DType, Device};
use pearl_model::checkpoint::{self, FrozenSources, Manifest};
use pearl_model::params::trainable_sft;
use pearl_model::synthetic::synthetic_input;
use pearl_model::{ForwardOptions, PearlConfig, PearlPolicy};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;

#[test]
fn round_trip_and_refusals() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let mut cfg = PearlConfig::small().with_dims(4, 4).with_vocab(64);
    cfg.backbone.llm.num_hidden_layers = 2;
    let store = ParamStore::new(5, trainable_sft);
    let policy = PearlPolicy::new(&cfg, store.vb(DType::F32, &dev))?;
    let mut rng = Rng::new(1);
    for (name, v) in store.vars() {
        if name.ends_with("out_proj.weight") {
            store.set_var(&name, &rng.randn(v.shape(), DType::F32, &dev)?)?;
        }
    }
    let x = synthetic_input(&cfg, 1, 5, &mut Rng::new(2), &dev)?;
    let opts = ForwardOptions {
        k: 2,
        train: false,
        plan_noise: true,
    };
    let a = policy
        .forward(&x, opts, &mut Rng::new(3))?
        .actions
        .flatten_all()?
        .to_vec1::<f32>()?;

    let dir = tempfile::tempdir()?;
    let manifest = Manifest::new(
        7,
        FrozenSources {
            init_seed: 5,
            ..Default::default()
        },
    );
    checkpoint::save(dir.path(), &cfg, &store, &manifest)?;
    let loaded = checkpoint::load(dir.path(), Some(&cfg), trainable_sft, DType::F32, &dev)?;
    assert_eq!(loaded.manifest.step, 7);
    let b = loaded
        .policy
        .forward(&x, opts, &mut Rng::new(3))?
        .actions
        .flatten_all()?
        .to_vec1::<f32>()?;
    assert_eq!(a, b);

    let mut other = cfg.clone();
    other.refine.k = 2;
    let err = checkpoint::load(dir.path(), Some(&other), trainable_sft, DType::F32, &dev)
        .err()
        .expect("must refuse");
    assert!(err.to_string().contains("refine.k"), "{err}");

    // Drop one tensor from model.safetensors: the error names it.
    let w = dir.path().join(checkpoint::WEIGHTS_FILE);
    let mut t = candle_core::safetensors::load(&w, &dev)?;
    t.remove("refine_net.out_proj.weight");
    candle_core::safetensors::save(&t, &w)?;
    let err = checkpoint::load(dir.path(), None, trainable_sft, DType::F32, &dev)
        .err()
        .expect("must refuse");
    assert!(
        err.to_string().contains("refine_net.out_proj.weight"),
        "{err}"
    );
    Ok(())
}
