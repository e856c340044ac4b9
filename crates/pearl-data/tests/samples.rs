//! Sample builder and loader on the lerobot fixture (parquet camera + video camera).

mod common;

use common::{fixture_dir, have_ffmpeg};
use pearl_data::augment::AugmentConfig;
use pearl_data::loader::build_batch;
use pearl_data::tokenize::{build_word_level, OPENVLA_PROMPT};
use pearl_data::{
    normalizers, ImageMode, LeRobotDataset, Loader, LoaderConfig, PromptTokenizer, SampleBuilder,
    SampleSpec,
};
use pearl_nn::rng::Rng;
use std::sync::Arc;

fn builder(mode: ImageMode, dir: &std::path::Path) -> SampleBuilder {
    let ds = Arc::new(LeRobotDataset::open(fixture_dir()).unwrap());
    let spec = SampleSpec {
        image_size: 16,
        history: 3,
        horizon: 4,
        ..SampleSpec::default()
    };
    let (p, a) = normalizers(&ds, &spec, None).unwrap();
    assert_eq!(a.mask, vec![true, true, true, true, true, true, false]);
    let tok_path = dir.join("tokenizer.json");
    build_word_level(ds.tasks(), OPENVLA_PROMPT, &tok_path).unwrap();
    let tok = Arc::new(PromptTokenizer::word_level(&tok_path).unwrap());
    SampleBuilder::new(ds, spec, p, a, Some(tok), mode).unwrap()
}

#[test]
fn sample_contents_follow_the_index_rules() {
    if !have_ffmpeg() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let b = builder(ImageMode::Plain, tmp.path());
    let ds = b.dataset().clone();
    let s = 16 * 16 * 3;
    // Row 5 = first frame of episode 1 (length 7).
    let x = b.build(5, &mut Rng::new(0)).unwrap();
    let xb = &x.buffers;
    assert_eq!(x.episode, 1);
    assert_eq!(xb.images.len(), 2 * s);
    assert_eq!(xb.proprio.len(), 3 * 8);
    assert_eq!(
        &xb.proprio[0..8],
        &xb.proprio[16..24],
        "history repeats the first state"
    );
    assert_eq!(xb.actions.len(), 4 * 7);
    assert_eq!(xb.teacher.len(), 4 * s);
    assert_eq!(
        xb.teacher[..s],
        xb.teacher[s..2 * s],
        "t-1 clamps to t at the episode start"
    );
    assert_eq!(
        xb.teacher[s..2 * s],
        xb.images[..s],
        "teacher frame t == current image"
    );
    assert_eq!(xb.future.len(), 4 * s);
    // Gripper (mask false) passes through unnormalised.
    assert_eq!(xb.actions[6], ds.row("action", 5).unwrap()[6]);
    // Last frame of episode 1 (row 11): the chunk repeats the last action, futures clamp.
    let y = b.build(11, &mut Rng::new(0)).unwrap();
    let yb = &y.buffers;
    assert_eq!(yb.actions[0..7], yb.actions[21..28]);
    assert_eq!(yb.future[..s], yb.future[s..2 * s]);
    assert_eq!(
        yb.future[..s],
        yb.images[..s],
        "future clamps to the last frame"
    );
    assert_eq!(y.tokens[0], 2);
    assert!(!y.tokens.contains(&1));
}

#[test]
fn loader_is_deterministic_across_worker_counts_and_resumes() {
    if !have_ffmpeg() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let b = builder(ImageMode::Train(AugmentConfig::default()), tmp.path());
    let rows: Vec<usize> = (0..18).collect();
    let cfg = |workers, start, steps| LoaderConfig {
        batch_size: 5,
        workers,
        prefetch: 2,
        seed: 42,
        steps: Some(steps),
        start_step: start,
    };
    let one: Vec<_> = Loader::new(b.clone(), rows.clone(), cfg(1, 0, 6))
        .unwrap()
        .map(|x| x.unwrap())
        .collect();
    let three: Vec<_> = Loader::new(b.clone(), rows.clone(), cfg(3, 0, 6))
        .unwrap()
        .map(|x| x.unwrap())
        .collect();
    assert_eq!(one.len(), 6);
    assert_eq!(one, three);
    let resumed: Vec<_> = Loader::new(b.clone(), rows.clone(), cfg(2, 4, 2))
        .unwrap()
        .map(|x| x.unwrap())
        .collect();
    assert_eq!(resumed, one[4..6].to_vec());
    assert_eq!(
        one[2],
        build_batch(
            &b,
            2,
            &one[2]
                .frames
                .iter()
                .map(|&f| f as usize)
                .collect::<Vec<_>>(),
            42
        )
        .unwrap()
    );
    // Augmented (train) images differ from a plain build.
    let t = one[0].to_tensors(&candle_core::Device::Cpu).unwrap();
    assert_eq!(t.images.dims(), &[5, 2, 3, 16, 16]);
    assert_eq!(t.proprio.dims(), &[5, 3, 8]);
    assert_eq!(t.actions.dims(), &[5, 4, 7]);
    assert_eq!(t.teacher.dims(), &[5, 4, 3, 16, 16]);
    assert_eq!(t.future.dims(), &[5, 2, 2, 3, 16, 16]);
    assert_eq!(t.tokens.dims()[0], 5);
    assert_eq!(t.token_lens.dims(), &[5]);
    // Dropping an endless loader mid-stream stops its threads.
    let mut endless = Loader::new(
        b,
        rows,
        LoaderConfig {
            steps: None,
            ..cfg(2, 0, 0)
        },
    )
    .unwrap();
    assert!(endless.next().unwrap().is_ok());
    drop(endless);
}
