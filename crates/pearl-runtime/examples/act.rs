//! Load a Pearl checkpoint and act on one observation:
//!
//! ```text
//! cargo run -p pearl-runtime --example act -- runs/sft          # a run dir or its checkpoint/
//! cargo run -p pearl-runtime --example act                      # random small-preset weights
//! ```
use candle_core::Device;
use pearl_runtime::{ImageU8, PearlConfig, Policy};

fn main() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let policy = match std::env::args().nth(1) {
        Some(dir) => Policy::from_checkpoint(dir, &dev)?,
        None => Policy::random_init(PearlConfig::small(), 0, &dev)?,
    };
    let meta = policy.metadata();
    // A grey 224 x 224 frame per camera (any size: the runtime resizes as training did).
    let frame = ImageU8::new(224, 224, vec![128; 224 * 224 * 3])?;
    let state = vec![0.0; meta.state_dim];
    let obs = policy.observation(vec![frame; meta.cameras.len()], state, "pick up the cube");
    for (t, action) in policy.act(&obs)?.iter().enumerate() {
        println!("t+{t}: {action:?}");
    }
    Ok(())
}
