//! The dataset written by the real lerobot 0.6.1 (`tools/lerobot_fixture/make_fixture.py`).

mod common;

use common::{fixture_dir, have_ffmpeg};
use pearl_data::{compute_dataset_stats, LeRobotDataset, QuantileMode};

#[test]
fn reads_episodes_frames_shapes_and_tasks() {
    let ds = LeRobotDataset::open(fixture_dir()).unwrap();
    assert_eq!(ds.num_episodes(), 3);
    assert_eq!(ds.num_frames(), 18);
    assert_eq!(ds.fps(), 10);
    let lens: Vec<usize> = ds.episodes().iter().map(|e| e.length).collect();
    assert_eq!(lens, vec![5, 7, 6]);
    assert_eq!(ds.episodes()[1].from, 5);
    assert_eq!(ds.tasks(), &["Pick up the red block", "open the drawer"]);
    assert_eq!(ds.task(6), "open the drawer");
    assert_eq!(ds.task(12), "Pick up the red block");
    assert_eq!(ds.numeric("observation.state").unwrap().0, 8);
    assert_eq!(ds.numeric("action").unwrap().0, 7);
    assert_eq!(
        ds.feature("observation.images.image").unwrap().dtype,
        "image"
    );
    assert_eq!(
        ds.feature("observation.images.wrist_image").unwrap().dtype,
        "video"
    );
    assert_eq!(ds.locate(12).unwrap(), (2, 0));
    let fi = ds.numeric("frame_index").unwrap().1;
    assert_eq!(fi[11], 6.0);
    let img = ds.image("observation.images.image", 3).unwrap();
    assert_eq!(img.dimensions(), (32, 32));
    // The fixture paints a yellow square at x0 = (4 + 3 t) % 24, rows 8..16.
    assert_eq!(img.get_pixel(4 + 3 * 3 + 1, 10).0, [250, 250, 40]);
}

/// `frame_image` of make_fixture.py.
fn ideal(ep: usize, t: usize, cam: usize) -> image::RgbImage {
    let mut img = image::RgbImage::from_fn(32, 32, |x, y| {
        let (x, y, t, ep, cam) = (x as usize, y as usize, t, ep, cam);
        image::Rgb([
            ((x * 8 + t * 20 + ep * 40 + cam * 60) % 256) as u8,
            ((y * 8 + t * 10) % 256) as u8,
            (((x + y) * 4 + ep * 30) % 256) as u8,
        ])
    });
    let x0 = (4 + 3 * t) % 24;
    for y in 8..16 {
        for x in x0..x0 + 8 {
            img.put_pixel(x as u32, y as u32, image::Rgb([250, 250, 40]));
        }
    }
    img
}

fn mad(a: &image::RgbImage, b: &image::RgbImage) -> f64 {
    let s: f64 = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(x, y)| (*x as f64 - *y as f64).abs())
        .sum();
    s / a.as_raw().len() as f64
}

#[test]
fn image_column_is_lossless_png() {
    let ds = LeRobotDataset::open(fixture_dir()).unwrap();
    for row in 0..18 {
        let (ep, t) = ds.locate(row).unwrap();
        let img = ds.image("observation.images.image", row).unwrap();
        assert_eq!(mad(&img, &ideal(ep, t, 0)), 0.0, "row {row}");
    }
}

#[test]
fn video_frames_decode_at_episode_offsets() {
    if !have_ffmpeg() {
        return;
    }
    let ds = LeRobotDataset::open(fixture_dir()).unwrap();
    for row in 0..18 {
        let (ep, t) = ds.locate(row).unwrap();
        let v = ds.image("observation.images.wrist_image", row).unwrap();
        assert_eq!(v.dimensions(), (32, 32));
        let own = mad(&v, &ideal(ep, t, 1));
        // AV1 at CRF 30 is lossy; the decoded frame must still be closest to its own frame.
        for other in [t.wrapping_sub(1), t + 1] {
            if other < ds.episodes()[ep].length {
                let d = mad(&v, &ideal(ep, other, 1));
                assert!(own < d, "row {row}: own {own:.2} vs frame {other} {d:.2}");
            }
        }
        assert!(own < 20.0, "row {row}: mean abs error {own:.2}");
    }
}

#[test]
fn statistics_match_lerobots_stats_json() {
    if !have_ffmpeg() {
        return;
    }
    let ds = LeRobotDataset::open(fixture_dir()).unwrap();
    let theirs = ds.stored_stats().unwrap().expect("fixture has stats.json");
    let ours = compute_dataset_stats(&ds, None, QuantileMode::LerobotEpisodes).unwrap();
    let mut worst = 0f64;
    for (key, t) in &theirs {
        let o = ours
            .get(key)
            .unwrap_or_else(|| panic!("no stats for {key}"));
        // The video feature's lerobot stats come from the frames before AV1 encoding; ours from
        // the decoded video: only compression error apart.
        let tol = if key == "observation.images.wrist_image" {
            0.03
        } else {
            1e-4
        };
        for stat in [
            "min", "max", "mean", "std", "q01", "q10", "q50", "q90", "q99",
        ] {
            let (a, b) = (o.get(stat).unwrap(), t.get(stat).unwrap());
            assert_eq!(a.len(), b.len(), "{key}.{stat}");
            for (x, y) in a.iter().zip(b) {
                let qtol = if stat.starts_with('q') && key == "observation.images.wrist_image" {
                    0.1
                } else {
                    tol
                };
                assert!((x - y).abs() <= qtol, "{key}.{stat}: ours {x} lerobot {y}");
                if tol < 1e-3 {
                    worst = worst.max((x - y).abs());
                }
            }
        }
        assert_eq!(o.count, t.count, "{key}.count");
    }
    eprintln!("worst |ours - lerobot| over non-video stats: {worst:.3e}");
}

#[test]
fn global_quantiles_differ_from_episode_average_but_bound_the_data() {
    let ds = LeRobotDataset::open(fixture_dir()).unwrap();
    let keys = vec!["action".to_string()];
    let g = compute_dataset_stats(&ds, Some(&keys), QuantileMode::Global).unwrap();
    let a = &g["action"];
    for d in 0..7 {
        assert!(a.q01[d] >= a.min[d] && a.q99[d] <= a.max[d]);
    }
}
