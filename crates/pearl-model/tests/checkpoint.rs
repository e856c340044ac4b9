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
    checkpoint::record_hash(dir.path(), checkpoint::WEIGHTS_FILE)?;
    let err = checkpoint::load(dir.path(), None, trainable_sft, DType::F32, &dev)
        .err()
        .expect("must refuse");
    assert!(
        err.to_string().contains("refine_net.out_proj.weight"),
        "{err}"
    );
    Ok(())
}

fn saved_checkpoint(dir: &std::path::Path) -> anyhow::Result<PearlConfig> {
    let dev = Device::Cpu;
    let mut cfg = PearlConfig::small().with_dims(4, 4).with_vocab(64);
    cfg.backbone.llm.num_hidden_layers = 2;
    let store = ParamStore::new(5, trainable_sft);
    PearlPolicy::new(&cfg, store.vb(DType::F32, &dev))?;
    let manifest = Manifest::new(
        3,
        FrozenSources {
            init_seed: 5,
            ..Default::default()
        },
    );
    checkpoint::save(dir, &cfg, &store, &manifest)?;
    Ok(cfg)
}

fn load_err(dir: &std::path::Path) -> String {
    match checkpoint::load(dir, None, trainable_sft, DType::F32, &Device::Cpu) {
        Ok(_) => panic!("must refuse {}", dir.display()),
        Err(e) => format!("{e:#}"),
    }
}

#[test]
fn corrupted_or_non_finite_weights_are_refused_by_name() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    saved_checkpoint(dir.path())?;
    let m = checkpoint::read_manifest(dir.path())?;
    assert!(m.hashes.contains_key(checkpoint::WEIGHTS_FILE), "{m:?}");
    checkpoint::load(dir.path(), None, trainable_sft, DType::F32, &Device::Cpu)?;

    // Loading verifies the files it reads, not other recorded ones (a trainer's optimizer state).
    let other = dir.path().join("optimizer.safetensors");
    std::fs::write(&other, b"state")?;
    checkpoint::record_hash(dir.path(), "optimizer.safetensors")?;
    std::fs::write(&other, b"changed")?;
    checkpoint::load(dir.path(), None, trainable_sft, DType::F32, &Device::Cpu)?;
    assert!(
        checkpoint::verify_hashes(dir.path(), &checkpoint::read_manifest(dir.path())?).is_err()
    );

    // Flip bytes inside the tensor data (past the header): the hash names the file.
    let w = dir.path().join(checkpoint::WEIGHTS_FILE);
    let clean = std::fs::read(&w)?;
    let mut bytes = clean.clone();
    let n = bytes.len();
    for b in &mut bytes[n - 16..n - 8] {
        *b ^= 0x5a;
    }
    std::fs::write(&w, &bytes)?;
    let e = load_err(dir.path());
    assert!(
        e.contains("model.safetensors") && e.contains("does not match its recorded hash"),
        "{e}"
    );

    // A NaN with a recomputed hash: the finiteness check names the tensor and the file.
    std::fs::write(&w, &clean)?;
    let mut t = candle_core::safetensors::load(&w, &Device::Cpu)?;
    let name = "refine_net.out_proj.weight".to_string();
    let shape = t[&name].shape().clone();
    let mut v = vec![0f32; shape.elem_count()];
    v[0] = f32::NAN;
    t.insert(
        name.clone(),
        candle_core::Tensor::from_vec(v, shape, &Device::Cpu)?,
    );
    candle_core::safetensors::save(&t, &w)?;
    checkpoint::record_hash(dir.path(), checkpoint::WEIGHTS_FILE)?;
    let e = load_err(dir.path());
    assert!(
        e.contains(&name) && e.contains("model.safetensors") && e.contains("NaN"),
        "{e}"
    );

    // A manifest without hashes (written before they were recorded) loads unchecked.
    std::fs::write(&w, &bytes)?;
    let mut m = checkpoint::read_manifest(dir.path())?;
    m.hashes.clear();
    std::fs::write(
        dir.path().join(checkpoint::MANIFEST_FILE),
        serde_json::to_string_pretty(&m)?,
    )?;
    assert!(
        !std::fs::read_to_string(dir.path().join(checkpoint::MANIFEST_FILE))?.contains("hashes")
    );
    std::fs::write(&w, &clean)?;
    checkpoint::load(dir.path(), None, trainable_sft, DType::F32, &Device::Cpu)?;
    Ok(())
}

#[test]
fn manifest_paths_stay_inside_the_checkpoint() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let ck = dir.path().join("ck");
    saved_checkpoint(&ck)?;
    let outside = dir.path().join("wm.safetensors");
    std::fs::write(&outside, b"not read")?;
    let write = |m: &Manifest| -> anyhow::Result<()> {
        std::fs::write(
            ck.join(checkpoint::MANIFEST_FILE),
            serde_json::to_string_pretty(m)?,
        )?;
        Ok(())
    };
    let base = checkpoint::read_manifest(&ck)?;

    let mut m = base.clone();
    m.frozen.world_model = Some("../wm.safetensors".into());
    write(&m)?;
    let e = load_err(&ck);
    assert!(e.contains("leaves the checkpoint directory"), "{e}");

    let mut m = base.clone();
    m.frozen.world_model = Some(outside.clone());
    write(&m)?;
    let e = load_err(&ck);
    assert!(e.contains("absolute path"), "{e}");

    #[cfg(unix)]
    {
        let mut m = base.clone();
        m.format = checkpoint::MANIFEST_FORMAT_V1.into();
        m.frozen.world_model = Some("/dev/zero".into());
        write(&m)?;
        let e = load_err(&ck);
        assert!(
            e.contains("/dev/zero") && e.contains("not a regular file"),
            "{e}"
        );
    }
    Ok(())
}
