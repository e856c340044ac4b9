//! What the Rust writer writes, the reader (and `pearl data stats`) reads back identically.

mod common;

use common::{have_ffmpeg, picture, write_synthetic};
use pearl_data::{compute_dataset_stats, summary_json, LeRobotDataset, QuantileMode};

#[test]
fn writer_reader_round_trip_with_image_and_video() {
    if !have_ffmpeg() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let lengths = [4usize, 6, 3];
    let synth = write_synthetic(&root, &lengths, 24, true, 7, 2, 1);
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(ds.num_episodes(), 3);
    assert_eq!(ds.num_frames(), 13);
    assert_eq!(ds.tasks(), &["Push the button", "close the door"]);
    // Two episodes per file: episode 2 is in file-001, with its video starting at t = 0.
    assert_eq!(ds.episodes()[2].data_file, 1);
    assert!(root.join("data/chunk-000/file-001.parquet").is_file());
    assert!(root
        .join("videos/observation.images.wrist_image/chunk-000/file-001.mp4")
        .is_file());
    assert_eq!(
        ds.episodes()[1].videos["observation.images.wrist_image"].from_timestamp,
        0.4
    );
    let (sd, states) = ds.numeric("observation.state").unwrap();
    assert_eq!(sd, 8);
    assert_eq!(states, synth.states.concat().as_slice());
    assert_eq!(
        ds.numeric("action").unwrap().1,
        synth.actions.concat().as_slice()
    );
    let mut row = 0;
    for (ep, &n) in lengths.iter().enumerate() {
        for t in 0..n {
            assert_eq!(
                ds.image("observation.images.image", row).unwrap(),
                picture(24, ep, t, 0)
            );
            let v = ds.image("observation.images.wrist_image", row).unwrap();
            let want = picture(24, ep, t, 1);
            let mad: f64 = v
                .as_raw()
                .iter()
                .zip(want.as_raw())
                .map(|(a, b)| (*a as f64 - *b as f64).abs())
                .sum::<f64>()
                / want.as_raw().len() as f64;
            assert!(mad < 12.0, "video row {row}: mean abs error {mad}");
            assert_eq!(ds.task(row), synth.tasks[ep]);
            row += 1;
        }
    }
    // stats.json written by the writer == statistics the reader computes, for every feature
    // that is stored losslessly.
    let stored = ds.stored_stats().unwrap().unwrap();
    let computed = compute_dataset_stats(&ds, None, QuantileMode::LerobotEpisodes).unwrap();
    for (k, s) in &stored {
        if k == "observation.images.wrist_image" {
            continue;
        }
        let c = &computed[k];
        for stat in [
            "min", "max", "mean", "std", "q01", "q10", "q50", "q90", "q99",
        ] {
            for (a, b) in s.get(stat).unwrap().iter().zip(c.get(stat).unwrap()) {
                assert!((a - b).abs() < 1e-9, "{k}.{stat}: {a} vs {b}");
            }
        }
        assert_eq!(s.count, c.count);
    }
    // `pearl data stats --json` sees the same dataset.
    let j = summary_json(&ds, QuantileMode::LerobotEpisodes).unwrap();
    assert_eq!(j["episodes"], 3);
    assert_eq!(j["frames"], 13);
    assert_eq!(j["fps"], 10);
    assert_eq!(j["features"]["action"]["shape"][0], 7);
    assert_eq!(
        j["features"]["observation.images.wrist_image"]["dtype"],
        "video"
    );
    let amin = j["stats"]["action"]["min"][0].as_f64().unwrap();
    let want = synth.actions.iter().map(|a| a[0]).fold(f32::MAX, f32::min) as f64;
    assert_eq!(amin, want);
}

#[test]
fn image_only_round_trip_is_exact_and_summary_is_stable() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let synth = write_synthetic(&root, &[3, 5], 16, false, 4, 1000, 2);
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(
        ds.numeric("action").unwrap().1,
        synth.actions.concat().as_slice()
    );
    let a = summary_json(&ds, QuantileMode::LerobotEpisodes).unwrap();
    let b = summary_json(
        &LeRobotDataset::open(&root).unwrap(),
        QuantileMode::LerobotEpisodes,
    )
    .unwrap();
    assert_eq!(a, b);
    let stored = ds.stored_stats().unwrap().unwrap();
    let img = &stored["observation.images.image"];
    assert_eq!(img.count, 8, "image count is in frames, as lerobot");
    assert!(
        img.max.iter().all(|&m| m <= 1.0),
        "image stats on a 0-1 scale"
    );
}

/// OFT's `dataset_statistics.json` read back gives the normalisers it was written from.
#[test]
fn oft_statistics_file_reads_back_into_the_same_normalisers() -> anyhow::Result<()> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tools/lerobot_fixture/data/tiny");
    let ds = pearl_data::LeRobotDataset::open(&root)?;
    let spec = pearl_data::SampleSpec::default();
    let (p, a) = pearl_data::normalizers(&ds, &spec, None)?;
    let v = pearl_data::oft_statistics_json(&ds, "tiny", &spec.action_key, &spec.state_key, None)?;
    let dir = tempfile::tempdir()?;
    let f = dir.path().join("dataset_statistics.json");
    std::fs::write(&f, serde_json::to_string(&v)?)?;
    let (p2, a2) = pearl_data::stats::normalizers_from_oft_file(&f)?;
    // The file holds the f64 statistics; both sides round them to f32 (within one f32 ulp).
    let close = |x: &[f32], y: &[f32]| {
        x.len() == y.len()
            && x.iter()
                .zip(y)
                .all(|(u, v)| (u - v).abs() <= 1e-6 * v.abs().max(1.0))
    };
    assert!(
        close(&p2.q01, &p.q01) && close(&p2.q99, &p.q99),
        "{p2:?} vs {p:?}"
    );
    assert!(
        close(&a2.q01, &a.q01) && close(&a2.q99, &a.q99),
        "{a2:?} vs {a:?}"
    );
    assert_eq!(a2.mask, a.mask);
    assert_eq!(
        a.mask,
        vec![true, true, true, true, true, true, false],
        "7-D actions: gripper unmasked"
    );
    std::fs::write(&f, "{\"x\": {\"action\": {}}}")?;
    let err = pearl_data::stats::normalizers_from_oft_file(&f)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("q01") && err.contains("dataset_statistics.json"),
        "{err}"
    );
    Ok(())
}
