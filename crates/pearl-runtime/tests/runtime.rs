//! The policy runtime on checkpoints made here: deterministic acting with the configured chunk
//! shape, errors (not panics) on missing or corrupt checkpoints, and the same pixels as the
//! training data pipeline for frames the server resizes.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use candle_core::{DType, Device};
use pearl_data::tokenize::{build_word_level, openvla_prompt};
use pearl_data::{
    BoundsQ99, DatasetWriter, FeatureInfo, Frame, FrameValue, ImageMode, LeRobotDataset,
    PromptTokenizer, SampleBuilder, SampleSpec, WriterConfig,
};
use pearl_model::checkpoint::{
    self, FrozenSources, Manifest, STATS_FILE, TOKENIZER_FILE, WEIGHTS_FILE,
};
use pearl_model::params::trainable_sft;
use pearl_model::{PearlConfig, PearlPolicy};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use pearl_runtime::{server_metadata, Checkpoint, ImageU8, Policy, Preprocessor, PromptIds};
use pearl_serve::obs::{parse_request, to_input, History, ParseLimits};
use pearl_serve::wire::{Field, NdArray};
use pearl_serve::PolicyRunner;

const ACTION_DIM: usize = 4;
const STATE_DIM: usize = 3;
const TASKS: [&str; 2] = ["pick up the cube", "open the drawer"];

/// A small-preset config (one LLM layer, to keep the test quick) sized to our dims.
fn small_config() -> PearlConfig {
    let mut cfg = PearlConfig::small().with_dims(ACTION_DIM, STATE_DIM);
    cfg.backbone.llm.num_hidden_layers = 1;
    cfg
}

/// Writes a checkpoint as a supervised run leaves it: weights (with the zero-initialised
/// output projections randomised, so actions depend on the inputs and the noise), config,
/// manifest, `tokenizer.json`, `dataset_statistics.json` (non-trivial bounds).
fn make_checkpoint(dir: &Path) -> anyhow::Result<PearlConfig> {
    make_checkpoint_with(dir, None)
}

/// [`make_checkpoint`] with its frozen world model read from `world_model` (a
/// `world_model.safetensors`), as `pearl train --world-model RUN` saves it.
fn make_checkpoint_with(dir: &Path, world_model: Option<&Path>) -> anyhow::Result<PearlConfig> {
    let dev = Device::Cpu;
    std::fs::create_dir_all(dir)?;
    let tok_path = dir.join(TOKENIZER_FILE);
    let tasks = TASKS.map(String::from);
    build_word_level(&tasks, &openvla_prompt("{instruction}"), &tok_path)?;
    let tok = PromptTokenizer::word_level(&tok_path)?;
    let mut cfg = small_config().with_vocab(tok.vocab_size());
    cfg.backbone.llm.bos_token_id = tok.bos_id_or(cfg.backbone.llm.bos_token_id);
    let store = ParamStore::new(5, trainable_sft);
    if let Some(wm) = world_model {
        store.load_safetensors(wm, "", &dev)?;
    }
    let _policy = PearlPolicy::new(&cfg, store.vb(DType::F32, &dev))?;
    let mut rng = Rng::new(1);
    for (name, v) in store.vars() {
        if name.ends_with("out_proj.weight") {
            store.set_var(&name, &rng.randn(v.shape(), DType::F32, &dev)?)?;
        }
    }
    let manifest = Manifest::new(
        3,
        FrozenSources {
            init_seed: 5,
            world_model: world_model.map(Path::to_path_buf),
            ..Default::default()
        },
    );
    checkpoint::save(dir, &cfg, &store, &manifest)?;
    let stats = serde_json::json!({ "pearl": {
        "action": {
            "q01": [-2.0, -1.0, 0.0, 10.0],
            "q99": [2.0, 3.0, 1.0, 20.0],
            "mask": [true, true, true, false],
        },
        "proprio": { "q01": [-1.0, 0.0, -5.0], "q99": [1.0, 2.0, 5.0] },
    }});
    std::fs::write(dir.join(STATS_FILE), serde_json::to_string_pretty(&stats)?)?;
    Ok(cfg)
}

/// A deterministic pseudo-random frame.
fn frame(h: usize, w: usize, seed: usize) -> ImageU8 {
    let data = (0..h * w * 3)
        .map(|i| ((i * 7919 + seed * 104729) % 253) as u8)
        .collect();
    ImageU8::new(h, w, data).unwrap()
}

#[test]
fn acts_deterministically_with_the_configured_chunk_shape() -> anyhow::Result<()> {
    let tmp = tempfile::tempdir()?;
    // A run directory holding `checkpoint/`, as training leaves it.
    let cfg = make_checkpoint(&tmp.path().join("checkpoint"))?;
    let dev = Device::Cpu;
    let policy = Policy::from_checkpoint(tmp.path(), &dev)?;
    assert_eq!(policy.k(), cfg.refine.k);
    assert_eq!(
        policy.prompt_ids(),
        PromptIds {
            bos: cfg.backbone.llm.bos_token_id,
            pad: 0
        }
    );
    let meta = policy.metadata();
    meta.validate()?;
    assert_eq!(
        (meta.action_horizon, meta.action_dim, meta.state_dim),
        (cfg.action_head.horizon, ACTION_DIM, STATE_DIM)
    );
    assert_eq!(meta.cameras, ["image", "wrist_image"]);

    // Off-size frames (the runtime resizes them as the training pipeline does).
    let images = vec![frame(50, 70, 0), frame(96, 80, 1)];
    let obs = policy.observation(images.clone(), vec![0.3, 1.2, -2.0], TASKS[0]);
    assert_eq!(obs.history.len(), cfg.proprio.history);
    let a = policy.act(&obs)?;
    assert_eq!(a.len(), cfg.action_head.horizon);
    assert!(a.iter().all(|r| r.len() == ACTION_DIM));
    assert!(a.iter().flatten().all(|x| x.is_finite()));
    assert!(
        a.iter().any(|r| r != &a[0]),
        "chunk rows should differ: {a:?}"
    );
    // Un-normalisation with the checkpoint's bounds: 0 -> the midpoint of [q01, q99]; the
    // masked-out dimension (gripper) passes through.
    let zeros = candle_core::Tensor::zeros((1, 2, ACTION_DIM), DType::F32, &dev)?;
    let mid = policy.postprocessor().process(&zeros)?;
    assert_eq!(mid, vec![vec![vec![0.0, 1.0, 0.5, 0.0]; 2]]);

    // Same observation, same seed: the same chunk, also from a second load and from the
    // server's entry point.
    assert_eq!(policy.act(&obs)?, a);
    let again = Policy::from_checkpoint(tmp.path().join("checkpoint"), &dev)?;
    assert_eq!(again.act(&obs)?, a);
    assert_eq!(
        PolicyRunner::infer_batch(&policy, std::slice::from_ref(&obs))?,
        vec![a.clone()]
    );
    // Another seed draws other plan noise; another prompt or state is another input.
    let other_seed = Policy::from_checkpoint(tmp.path(), &dev)?.with_seed(7);
    assert_ne!(other_seed.act(&obs)?, a);
    let other = policy.observation(images, vec![0.3, 1.2, -2.0], TASKS[1]);
    assert_ne!(policy.act(&other)?, a);
    // A batch gives one chunk per observation.
    let chunks = policy.act_batch(&[obs.clone(), other])?;
    assert_eq!(chunks.len(), 2);
    assert!(chunks.iter().all(|c| c.len() == cfg.action_head.horizon));

    // K = 0 decodes the initial plan; more rounds than residual timesteps is an error.
    let k0 = Policy::from_checkpoint(tmp.path(), &dev)?.with_k(0)?;
    assert_eq!(k0.act(&obs)?.len(), cfg.action_head.horizon);
    let too_many = cfg.refine.timesteps.len() + 1;
    assert!(Policy::from_checkpoint(tmp.path(), &dev)?
        .with_k(too_many)
        .is_err());

    // Malformed observations are errors.
    let mut bad = obs.clone();
    bad.images.pop();
    assert!(policy.act(&bad).is_err());
    let mut bad = obs.clone();
    bad.history.pop();
    assert!(policy.act(&bad).is_err());
    let mut bad = obs.clone();
    bad.images[0].data.pop();
    assert!(policy.act(&bad).is_err());
    let mut bad = obs;
    bad.history[0].push(0.0);
    assert!(policy.act(&bad).is_err());
    Ok(())
}

/// A `train-wm`-like run directory for the config of [`make_checkpoint`]: a world model
/// initialised from another seed than the policy's (so that it is not what the policy's own
/// seed would give), `checkpoint/world_model.safetensors` + `checkpoint/config.json`.
fn make_world_model_run(run: &Path) -> anyhow::Result<std::path::PathBuf> {
    let dir = run.join("checkpoint");
    std::fs::create_dir_all(&dir)?;
    let tok_dir = tempfile::tempdir()?;
    let tok_path = tok_dir.path().join(TOKENIZER_FILE);
    build_word_level(
        &TASKS.map(String::from),
        &openvla_prompt("{instruction}"),
        &tok_path,
    )?;
    let tok = PromptTokenizer::word_level(&tok_path)?;
    let cfg = small_config().with_vocab(tok.vocab_size());
    let store = ParamStore::new(99, trainable_sft);
    let _policy = PearlPolicy::new(&cfg, store.vb(DType::F32, &Device::Cpu))?;
    let wm: std::collections::HashMap<_, _> = store
        .frozen()
        .into_iter()
        .filter(|(n, _)| n.starts_with("world_model."))
        .collect();
    assert!(!wm.is_empty());
    let file = dir.join("world_model.safetensors");
    candle_core::safetensors::save(&wm, &file)?;
    std::fs::write(dir.join("config.json"), cfg.to_json()?)?;
    Ok(file)
}

/// New checkpoints carry their frozen world model: moved to another directory, with the
/// world-model run deleted, one loads and acts as before; a checkpoint written before (the
/// manifest holding the absolute path of the run's file) still loads while that file exists,
/// and a missing frozen file is an error that names it.
#[test]
fn checkpoints_carry_their_frozen_world_model() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let tmp = tempfile::tempdir()?;
    let wm_run = tmp.path().join("wm_run");
    let wm_file = make_world_model_run(&wm_run)?;
    let run = tmp.path().join("sft");
    make_checkpoint_with(&run.join("checkpoint"), Some(&wm_file))?;
    let ckpt = run.join("checkpoint");
    let embedded = ckpt.join("world_model").join("world_model.safetensors");
    assert!(embedded.is_file());
    assert!(ckpt.join("world_model").join("config.json").is_file());
    let manifest = checkpoint::read_manifest(&ckpt)?;
    assert_eq!(manifest.format, checkpoint::MANIFEST_FORMAT);
    assert_eq!(
        manifest.frozen.world_model.as_deref(),
        Some(Path::new("world_model/world_model.safetensors")),
        "the manifest names the embedded file relative to the checkpoint"
    );
    let act = |dir: &Path| -> anyhow::Result<Vec<Vec<f32>>> {
        let p = Policy::from_checkpoint(dir, &dev)?;
        let m = p.metadata();
        let obs = p.observation(
            vec![frame(64, 64, 3); m.cameras.len()],
            vec![0.5, -0.2, 1.0],
            TASKS[0],
        );
        p.act(&obs)
    };
    let before = act(&run)?;
    // The frozen world model is the run's, not what the policy's seed would initialise.
    let seed_only = tmp.path().join("seed_only");
    make_checkpoint(&seed_only)?;
    assert_ne!(
        act(&seed_only)?,
        before,
        "the embedded world model is not used"
    );

    // Move the run elsewhere and delete the world-model run.
    let moved = tmp.path().join("elsewhere").join("sft_moved");
    std::fs::create_dir_all(moved.parent().unwrap())?;
    std::fs::rename(&run, &moved)?;
    std::fs::remove_dir_all(&wm_run)?;
    assert_eq!(act(&moved)?, before, "a moved checkpoint acts differently");

    // Saving it again (as CRG-PRL does from a loaded checkpoint) embeds it again.
    let loaded = checkpoint::load(&moved.join("checkpoint"), None, |_| false, DType::F32, &dev)?;
    let resaved = tmp.path().join("resaved");
    checkpoint::save_weights(
        &resaved,
        &loaded.cfg,
        &checkpoint::policy_weights(&loaded.store, &loaded.cfg),
        &loaded.manifest,
    )?;
    for f in [STATS_FILE, TOKENIZER_FILE] {
        std::fs::copy(moved.join("checkpoint").join(f), resaved.join(f))?;
    }
    assert_eq!(act(&resaved)?, before);

    // An old checkpoint: the manifest points at the run's file by absolute path.
    let old = tmp.path().join("old");
    copy_dir(&moved.join("checkpoint"), &old)?;
    let old_wm = tmp
        .path()
        .join("old_wm_run")
        .join("world_model.safetensors");
    std::fs::create_dir_all(old_wm.parent().unwrap())?;
    std::fs::copy(embedded_of(&moved), &old_wm)?;
    let mut m = checkpoint::read_manifest(&old)?;
    m.format = "pearl-checkpoint-v1".into();
    m.frozen.world_model = Some(old_wm.clone());
    std::fs::write(
        old.join(checkpoint::MANIFEST_FILE),
        serde_json::to_string_pretty(&m)?,
    )?;
    assert_eq!(act(&old)?, before, "an old checkpoint loads as before");
    std::fs::remove_file(&old_wm)?;
    let e = err_of(&old);
    assert!(e.contains(&old_wm.display().to_string()), "{e}");

    // A new checkpoint whose embedded file went missing names it.
    std::fs::remove_file(embedded_of(&moved))?;
    let e = err_of(&moved);
    assert!(e.contains("world_model/world_model.safetensors"), "{e}");
    Ok(())
}

fn embedded_of(run: &Path) -> std::path::PathBuf {
    run.join("checkpoint")
        .join("world_model")
        .join("world_model.safetensors")
}

#[test]
fn random_init_acts_with_the_configured_shape() -> anyhow::Result<()> {
    let cfg = small_config();
    let policy = Policy::random_init(cfg.clone(), 3, &Device::Cpu)?.with_k(1)?;
    assert_eq!(policy.seed(), 3);
    let meta = policy.metadata();
    let obs = policy.observation(
        vec![frame(8, 8, 2); meta.cameras.len()],
        vec![0.0; meta.state_dim],
        "push the puck to the goal",
    );
    let a = policy.act(&obs)?;
    assert_eq!((a.len(), a[0].len()), (cfg.action_head.horizon, ACTION_DIM));
    assert_eq!(policy.act(&obs)?, a);
    Ok(())
}

fn err_of(dir: &Path) -> String {
    match Policy::from_checkpoint(dir, &Device::Cpu) {
        Ok(_) => panic!("{} loaded", dir.display()),
        Err(e) => format!("{e:#}"),
    }
}

fn copy_dir(src: &Path, dst: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dst)?;
    for e in std::fs::read_dir(src)? {
        let e = e?;
        if e.file_type()?.is_dir() {
            continue; // the embedded frozen world model, where there is one
        }
        std::fs::copy(e.path(), dst.join(e.file_name()))?;
    }
    Ok(())
}

#[test]
fn missing_or_corrupt_checkpoints_are_errors() -> anyhow::Result<()> {
    let tmp = tempfile::tempdir()?;
    let good = tmp.path().join("good");
    make_checkpoint(&good)?;
    assert!(Checkpoint::open(&good).is_ok());

    let missing = tmp.path().join("nope");
    assert!(err_of(&missing).contains("nope"));
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty)?;
    assert!(err_of(&empty).contains("not a Pearl checkpoint"));

    // Each case: a copy of the good checkpoint with one file removed or damaged.
    let case = |name: &str, f: &dyn Fn(&Path) -> std::io::Result<()>| -> anyhow::Result<String> {
        let d = tmp.path().join(name);
        copy_dir(&good, &d)?;
        f(&d)?;
        Ok(err_of(&d))
    };
    let e = case("no_tokenizer", &|d| {
        std::fs::remove_file(d.join(TOKENIZER_FILE))
    })?;
    assert!(e.contains(TOKENIZER_FILE), "{e}");
    let e = case("no_stats", &|d| std::fs::remove_file(d.join(STATS_FILE)))?;
    assert!(e.contains(STATS_FILE), "{e}");
    let e = case("bad_config", &|d| {
        std::fs::write(d.join("config.json"), "{ not json")
    })?;
    assert!(e.contains("config.json"), "{e}");
    let e = case("bad_stats", &|d| {
        std::fs::write(d.join(STATS_FILE), r#"{"pearl": {"action": {}}}"#)
    })?;
    assert!(e.contains(STATS_FILE), "{e}");
    let e = case("wrong_stats_dims", &|d| {
        let s = serde_json::json!({"pearl": {
            "action": {"q01": [0.0], "q99": [1.0]},
            "proprio": {"q01": [0.0], "q99": [1.0]},
        }});
        std::fs::write(d.join(STATS_FILE), s.to_string())
    })?;
    assert!(e.contains("statistics"), "{e}");
    let e = case("no_weights", &|d| {
        std::fs::remove_file(d.join(WEIGHTS_FILE))
    })?;
    assert!(e.contains(WEIGHTS_FILE), "{e}");
    let e = case("truncated_weights", &|d| {
        let p = d.join(WEIGHTS_FILE);
        let bytes = std::fs::read(&p)?;
        std::fs::write(&p, &bytes[..bytes.len() / 2])
    })?;
    assert!(e.contains("loading the weights"), "{e}");
    let e = case("garbage_weights", &|d| {
        std::fs::write(d.join(WEIGHTS_FILE), b"garbage")
    })?;
    assert!(e.contains("loading the weights"), "{e}");
    Ok(())
}

/// A frame the server receives at another size, parsed by the server and preprocessed by the
/// runtime, is bit-identical to the training pipeline's evaluation sample of the same frame
/// (`SampleBuilder` with `ImageMode::Eval`, reading a LeRobot dataset).
#[test]
fn serving_sees_the_training_pixels() -> anyhow::Result<()> {
    let cfg = small_config();
    let s = cfg.image_size;
    // Camera 0 is upscaled (50x70), camera 1 downscaled (96x80) to the policy's 64.
    let sizes = [(50usize, 70usize), (96, 80)];
    let tmp = tempfile::tempdir()?;
    let data_dir = tmp.path().join("data");
    let mut feats = BTreeMap::new();
    for (key, &(h, w)) in cfg.cameras.iter().zip(&sizes) {
        feats.insert(key.clone(), FeatureInfo::new("image", &[h, w, 3]));
    }
    feats.insert(
        "observation.state".into(),
        FeatureInfo::new("float32", &[STATE_DIM]),
    );
    feats.insert("action".into(), FeatureInfo::new("float32", &[ACTION_DIM]));
    let mut w = DatasetWriter::create(&data_dir, WriterConfig::new(10, feats))?;
    for t in 0..3 {
        let mut f = Frame::new();
        for (c, (key, &(h, wd))) in cfg.cameras.iter().zip(&sizes).enumerate() {
            let im = frame(h, wd, 10 * t + c);
            let rgb = image::RgbImage::from_raw(wd as u32, h as u32, im.data).unwrap();
            f.insert(key.clone(), FrameValue::Image(rgb));
        }
        f.insert(
            "observation.state".into(),
            FrameValue::Numeric(vec![t as f32; STATE_DIM]),
        );
        f.insert(
            "action".into(),
            FrameValue::Numeric(vec![0.1 * t as f32; ACTION_DIM]),
        );
        w.add_frame(f)?;
    }
    w.save_episode(TASKS[0])?;
    w.finalize()?;

    let ds = Arc::new(LeRobotDataset::open(&data_dir)?);
    let spec = SampleSpec {
        image_size: s,
        cameras: cfg.cameras.clone(),
        history: cfg.proprio.history,
        horizon: cfg.action_head.horizon,
        ..SampleSpec::default()
    };
    let id = |d: usize| BoundsQ99::new(vec![-1.0; d], vec![1.0; d], vec![true; d]);
    let builder = SampleBuilder::new(
        ds.clone(),
        spec,
        id(STATE_DIM)?,
        id(ACTION_DIM)?,
        None,
        ImageMode::Eval,
    )?;

    let tok_path = tmp.path().join(TOKENIZER_FILE);
    build_word_level(
        &TASKS.map(String::from),
        &openvla_prompt("{instruction}"),
        &tok_path,
    )?;
    let tok = PromptTokenizer::word_level(&tok_path)?;
    let ids = PromptIds::of(&tok, &cfg);
    let pre = Preprocessor::new(&cfg, tok, id(STATE_DIM)?, ids, &Device::Cpu);
    let meta = server_metadata(&cfg, 1);
    let lim = ParseLimits {
        max_image_side: 1024,
    };
    for row in 0..3 {
        let trained = builder.build(row, &mut Rng::new(0))?.buffers.images;
        // The request a client sends: the raw frames, the state, the prompt.
        let mut map = vec![];
        for (key, name) in cfg.cameras.iter().zip(&meta.cameras) {
            let rgb = ds.image(key, row)?;
            let (w, h) = rgb.dimensions();
            let arr = NdArray::new("|u1", vec![h as usize, w as usize, 3], rgb.into_raw())?;
            map.push((format!("observation/{name}"), Field::Array(arr)));
        }
        map.push((
            "observation/state".into(),
            Field::List(vec![Field::Num(row as f64); STATE_DIM]),
        ));
        map.push(("prompt".into(), Field::Str(TASKS[0].into())));
        let req = parse_request(&map, &meta, lim)?;
        let input = to_input(req, &mut History::new(meta.history));
        assert!(input
            .images
            .iter()
            .all(|im| (im.height, im.width) == (s, s)));
        let served = pre
            .images(std::slice::from_ref(&input))?
            .flatten_all()?
            .to_vec1::<f32>()?;
        assert_eq!(
            served, trained,
            "row {row}: served pixels differ from training"
        );
        // The runtime alone (no server resize in front) gives the same pixels too.
        let mut raw = input;
        raw.images = cfg
            .cameras
            .iter()
            .map(|k| {
                let rgb = ds.image(k, row).unwrap();
                let (w, h) = rgb.dimensions();
                ImageU8::new(h as usize, w as usize, rgb.into_raw()).unwrap()
            })
            .collect();
        let direct = pre.images(&[raw])?.flatten_all()?.to_vec1::<f32>()?;
        assert_eq!(
            direct, trained,
            "row {row}: runtime pixels differ from training"
        );
    }
    Ok(())
}
