#![allow(dead_code)]

use pearl_data::{FeatureInfo, Frame, FrameValue, WriterConfig};
use pearl_nn::rng::Rng;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tools/lerobot_fixture/data/tiny")
}

pub fn have_ffmpeg() -> bool {
    let ok = std::process::Command::new(pearl_data::video::ffmpeg_bin())
        .arg("-version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        eprintln!("SKIPPED: ffmpeg is not installed (apt-get install -y ffmpeg)");
    }
    ok
}

pub fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        let d = dst.join(e.file_name());
        if p.is_dir() {
            copy_dir(&p, &d);
        } else {
            std::fs::copy(&p, &d).unwrap();
        }
    }
}

/// A smooth test picture that changes with (episode, t, cam).
pub fn picture(size: u32, ep: usize, t: usize, cam: usize) -> image::RgbImage {
    image::RgbImage::from_fn(size, size, |x, y| {
        image::Rgb([
            ((x * 6 + t as u32 * 17 + ep as u32 * 40) % 256) as u8,
            ((y * 6 + cam as u32 * 80) % 256) as u8,
            (((x + y) * 3 + t as u32 * 5) % 256) as u8,
        ])
    })
}

pub struct Synth {
    pub lengths: Vec<usize>,
    pub tasks: Vec<String>,
    pub states: Vec<Vec<f32>>,
    pub actions: Vec<Vec<f32>>,
}

/// Write a synthetic dataset: `image` camera in the parquet, optional `video` wrist camera,
/// 8-D state, `action_dim` actions.
pub fn write_synthetic(
    dir: &Path,
    lengths: &[usize],
    size: u32,
    with_video: bool,
    action_dim: usize,
    episodes_per_file: usize,
    seed: u64,
) -> Synth {
    let mut feats = BTreeMap::new();
    let s = size as usize;
    feats.insert(
        "observation.images.image".to_string(),
        FeatureInfo::new("image", &[s, s, 3]),
    );
    feats.insert(
        "observation.images.wrist_image".to_string(),
        FeatureInfo::new(if with_video { "video" } else { "image" }, &[s, s, 3]),
    );
    feats.insert(
        "observation.state".to_string(),
        FeatureInfo::new("float32", &[8]),
    );
    feats.insert(
        "action".to_string(),
        FeatureInfo::new("float32", &[action_dim]),
    );
    let mut cfg = WriterConfig::new(10, feats);
    cfg.episodes_per_file = episodes_per_file;
    let mut w = pearl_data::DatasetWriter::create(dir, cfg).unwrap();
    let mut rng = Rng::new(seed);
    let mut out = Synth {
        lengths: lengths.to_vec(),
        tasks: Vec::new(),
        states: Vec::new(),
        actions: Vec::new(),
    };
    for (ep, &n) in lengths.iter().enumerate() {
        for t in 0..n {
            let state = rng.normal_vec(8);
            let action = rng.uniform_vec(action_dim, -1.0, 1.0);
            let mut f = Frame::new();
            f.insert(
                "observation.images.image".into(),
                FrameValue::Image(picture(size, ep, t, 0)),
            );
            f.insert(
                "observation.images.wrist_image".into(),
                FrameValue::Image(picture(size, ep, t, 1)),
            );
            f.insert(
                "observation.state".into(),
                FrameValue::Numeric(state.clone()),
            );
            f.insert("action".into(), FrameValue::Numeric(action.clone()));
            w.add_frame(f).unwrap();
            out.states.push(state);
            out.actions.push(action);
        }
        let task = if ep % 2 == 0 {
            "Push the button"
        } else {
            "close the door"
        };
        w.save_episode(task).unwrap();
        out.tasks.push(task.to_string());
    }
    w.finalize().unwrap();
    out
}
