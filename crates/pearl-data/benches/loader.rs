//! Loader throughput at batch 32: `cargo bench -p pearl-data --bench loader`.
//! Writes a synthetic Meta-World-like dataset (64 x 64 PNG cameras in the parquet, 8-D state,
//! 4-D actions; optionally the wrist camera as AV1 video) and times the prefetching loader with
//! OFT augmentation, P = 1, H = 8. Prints samples/s.

use pearl_data::augment::AugmentConfig;
use pearl_data::{
    normalizers, FeatureInfo, Frame, FrameValue, ImageMode, LeRobotDataset, Loader, LoaderConfig,
    SampleBuilder, SampleSpec, WriterConfig,
};
use pearl_nn::rng::Rng;
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

fn write(
    dir: &std::path::Path,
    video: bool,
    episodes: usize,
    len: usize,
    size: usize,
) -> anyhow::Result<()> {
    let mut feats = BTreeMap::new();
    feats.insert(
        "observation.images.image".to_string(),
        FeatureInfo::new("image", &[size, size, 3]),
    );
    feats.insert(
        "observation.images.wrist_image".to_string(),
        FeatureInfo::new(if video { "video" } else { "image" }, &[size, size, 3]),
    );
    feats.insert(
        "observation.state".to_string(),
        FeatureInfo::new("float32", &[8]),
    );
    feats.insert("action".to_string(), FeatureInfo::new("float32", &[4]));
    let mut w = pearl_data::DatasetWriter::create(dir, WriterConfig::new(10, feats))?;
    let mut rng = Rng::new(0);
    for ep in 0..episodes {
        for t in 0..len {
            let noise = rng.uniform_vec(size * size * 3, 0.0, 40.0);
            let mk = |cam: usize| {
                image::RgbImage::from_fn(size as u32, size as u32, |x, y| {
                    let n = noise[(y as usize * size + x as usize) * 3] as u32;
                    image::Rgb([
                        ((x * 3 + t as u32 * 4 + n) % 256) as u8,
                        ((y * 3 + cam as u32 * 50 + n) % 256) as u8,
                        ((x + y + ep as u32 * 9) % 256) as u8,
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
            f.insert(
                "action".into(),
                FrameValue::Numeric(rng.uniform_vec(4, -1.0, 1.0)),
            );
            w.add_frame(f)?;
        }
        w.save_episode(&format!("task {}", ep % 5))?;
    }
    w.finalize()
}

fn bench(name: &str, video: bool, workers: usize, cache: usize) -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let root = dir.path().join("ds");
    write(&root, video, 20, 50, 64)?;
    let mut ds = LeRobotDataset::open(&root)?;
    // One episode of one 64 x 64 camera is 50 * 64 * 64 * 3 bytes.
    ds.set_video_cache_bytes(cache * 50 * 64 * 64 * 3);
    let ds = Arc::new(ds);
    let spec = SampleSpec {
        image_size: 64,
        history: 1,
        horizon: 8,
        ..SampleSpec::default()
    };
    let (p, a) = normalizers(&ds, &spec, None)?;
    let b = SampleBuilder::new(
        ds.clone(),
        spec,
        p,
        a,
        None,
        ImageMode::Train(AugmentConfig::default()),
    )?;
    let rows: Vec<usize> = (0..ds.num_frames()).collect();
    let steps = 20u64;
    let cfg = LoaderConfig {
        batch_size: 32,
        workers,
        prefetch: 4,
        seed: 0,
        steps: Some(steps + 2),
        start_step: 0,
    };
    let mut loader = Loader::new(b, rows, cfg)?;
    // Warm-up (first video decodes, thread start).
    loader.next().transpose()?;
    loader.next().transpose()?;
    let t0 = Instant::now();
    let mut n = 0usize;
    for batch in loader {
        n += batch?.batch_size;
    }
    let dt = t0.elapsed().as_secs_f64();
    println!(
        "{name}: workers={workers} batch=32 S=64 -> {:.0} samples/s ({n} samples in {dt:.2} s)",
        n as f64 / dt
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let workers = std::env::var("PEARL_BENCH_WORKERS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    bench("png-in-parquet x2 cameras", false, workers, 32)?;
    if std::process::Command::new("ffmpeg")
        .arg("-version")
        .output()
        .is_ok()
    {
        bench(
            "png camera + AV1 video camera, all 20 episodes cached",
            true,
            workers,
            32,
        )?;
        bench(
            "png camera + AV1 video camera, cache of 2 episodes (cold decodes)",
            true,
            workers,
            2,
        )?;
    }
    Ok(())
}
