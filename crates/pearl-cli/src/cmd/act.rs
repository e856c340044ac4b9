//! `pearl act`: one policy forward on a generated observation (a smoke test of a preset or a
//! checkpoint; `pearl_runtime::smoke`).

use clap::Args;
use pearl_model::PearlConfig;
use pearl_runtime::smoke::{random_init_chunk, synthetic_chunk};

use super::serve::PolicyArgs;

#[derive(Args)]
#[command(mut_arg("checkpoint", |a| a.conflicts_with_all(["random_init", "preset"])))]
pub struct ActArgs {
    // With `--checkpoint`: acts through `pearl_runtime::Policy` (its preprocessing and
    // un-normalised actions); otherwise on freshly initialised `--preset` weights (the default).
    #[command(flatten)]
    pub policy: PolicyArgs,
    /// Act on a generated observation: the only kind `pearl act` reads (accepted for old
    /// command lines).
    #[arg(long)]
    pub synthetic_obs: bool,
    /// Instruction of the generated observation (with `--checkpoint`).
    #[arg(long, default_value = "pick up the object")]
    pub prompt: String,
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: ActArgs) -> anyhow::Result<()> {
    let p = &a.policy;
    let (actions, k) = match &p.checkpoint {
        Some(dir) => {
            let policy = p.checkpoint_policy(dir)?;
            (synthetic_chunk(&policy, p.seed, &a.prompt)?, policy.k())
        }
        None => {
            let cfg = PearlConfig::preset(&p.preset)?;
            random_init_chunk(&cfg, p.seed, p.k, &p.device.device()?)?
        }
    };
    if a.json {
        println!("{}", serde_json::json!({ "actions": actions, "k": k }));
    } else {
        for (i, row) in actions.iter().enumerate() {
            println!("t+{i}: {row:?}");
        }
    }
    Ok(())
}
