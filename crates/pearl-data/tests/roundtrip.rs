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
