use candle_core::{DType, Device};
use clap::Args;
use pearl_model::params::trainable_sft;
use pearl_model::synthetic::synthetic_input;
use pearl_model::{ForwardOptions, PearlConfig, PearlPolicy};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;

#[derive(Args)]
pub struct ActArgs {
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Use freshly initialised weights (seeded) instead of a checkpoint.
    #[arg(long)]
    pub random_init: bool,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Refinement rounds K (default: the config's).
    #[arg(long)]
    pub k: Option<usize>,
    /// Run on a generated observation.
    #[arg(long)]
    pub synthetic_obs: bool,
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: ActArgs) -> anyhow::Result<()> {
    if !a.random_init {
        anyhow::bail!(
            "`pearl act` needs --random-init (checkpoint loading: use `pearl serve --checkpoint`)"
        );
    }
    if !a.synthetic_obs {
        anyhow::bail!("`pearl act` reads a generated observation only: pass --synthetic-obs");
    }
    let cfg = PearlConfig::preset(&a.preset)?;
    let dev = Device::Cpu;
    let store = ParamStore::new(a.seed, trainable_sft);
    let policy = PearlPolicy::new(&cfg, store.vb(DType::F32, &dev))?;
    let k = a.k.unwrap_or(cfg.refine.k);
    let mut rng = Rng::new(a.seed);
    let input = synthetic_input(&cfg, 1, 12, &mut rng, &dev)?;
    let out = policy.forward(
        &input,
        ForwardOptions {
            k,
            train: false,
            plan_noise: true,
        },
        &mut rng,
    )?;
    let actions = out.actions.squeeze(0)?.to_vec2::<f32>()?;
    if a.json {
        println!("{}", serde_json::json!({ "actions": actions, "k": k }));
    } else {
        for (i, row) in actions.iter().enumerate() {
            println!("t+{i}: {row:?}");
        }
    }
    Ok(())
}
