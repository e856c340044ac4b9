//! Write a small synthetic LeRobot v3 dataset with the Rust writer (for demos and for checking
//! that the real lerobot reads it): `cargo run -p pearl-data --example write_demo -- DIR [SIZE]`.
//! 4 episodes of 6..9 frames, a PNG camera in the parquet, an AV1 video wrist camera, 8-D state,
//! 7-D action, two tasks.

use pearl_data::{DatasetWriter, FeatureInfo, Frame, FrameValue, WriterConfig};
use pearl_nn::rng::Rng;
use std::collections::BTreeMap;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = args
        .next()
        .ok_or_else(|| anyhow::anyhow!("usage: write_demo DIR [SIZE]"))?;
    let size: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(64);
    let mut feats = BTreeMap::new();
    feats.insert(
        "observation.images.image".to_string(),
        FeatureInfo::new("image", &[size, size, 3]),
    );
    feats.insert(
        "observation.images.wrist_image".to_string(),
        FeatureInfo::new("video", &[size, size, 3]),
    );
    feats.insert(
        "observation.state".to_string(),
        FeatureInfo::new("float32", &[8]),
    );
    feats.insert("action".to_string(), FeatureInfo::new("float32", &[7]));
    let mut cfg = WriterConfig::new(10, feats);
    cfg.episodes_per_file = 2;
    let mut w = DatasetWriter::create(&dir, cfg)?;
    let mut rng = Rng::new(0);
    for ep in 0..4usize {
        let n = 6 + ep;
        for t in 0..n {
            let mk = |cam: u32| {
                image::RgbImage::from_fn(size as u32, size as u32, |x, y| {
                    image::Rgb([
                        ((x * 4 + t as u32 * 9 + cam * 70) % 256) as u8,
                        ((y * 4 + ep as u32 * 30) % 256) as u8,
                        ((x + y) % 256) as u8,
                    ])
                })
            };
            let mut f = Frame::new();
            f.insert("observation.images.image".into(), FrameValue::Image(mk(0)));
            f.insert(
                "observation.images.wrist_image".into(),
                FrameValue::Image(mk(1)),
            );
            f.insert(
                "observation.state".into(),
                FrameValue::Numeric(rng.normal_vec(8)),
            );
            let mut a = rng.uniform_vec(7, -1.0, 1.0);
            a[6] = if t % 2 == 0 { 0.0 } else { 1.0 };
            f.insert("action".into(), FrameValue::Numeric(a));
            w.add_frame(f)?;
        }
        w.save_episode(if ep % 2 == 0 {
            "Pick up the cube"
        } else {
            "open the drawer"
        })?;
    }
    w.finalize()?;
    println!("wrote {dir}");
    Ok(())
}
