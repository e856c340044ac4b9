//! CRG-PRL: Causal Refinement-Grouped Process-Reward RL (paper Sec. 3.5, App. B).
//!
//! The pieces are pure tensor functions and small traits, so the training stage (`pearl_train::stages::rl`) wires them to the
//! model (RefineNet / FutureEncoder / frozen WM) without this crate depending on it:
//! - [`mdp`]: the inner MDP's fixed-variance Gaussian policy scale `sigma_k` and the SFT
//!   write-back scale `c_k` (App. B.1);
//! - [`branching`]: same-state local branching (App. B.2);
//! - [`reward`]: the causal process reward, reward-source rule and world-model call count
//!   (App. B.3), plus the [`reward::RewardScorer`] trait;
//! - [`advantage`]: group-relative z-score advantage (App. B.4);
//! - [`objective`]: PPO ratio / clipped loss, KL and edit guardrails, total loss (App. B.5-B.6);
//! - [`robometer`]: a client of Robometer's own eval server; [`learned`]: a small in-project
//!   progress/success scorer (CPU default); [`npy`]: the `.npy` codec Robometer's server reads.
//!
//! `docs/crgprl.md` maps each equation of App. B to a function here.

pub mod advantage;
pub mod branching;
pub mod config;
pub mod learned;
pub mod npy;
pub mod robometer;

pub mod mdp;

pub mod objective;
pub mod reward;

pub use advantage::{group_advantages, GroupAdvantages};
pub use branching::{branch_actions, branch_latents, repeat_branches};
pub use config::RlConfig;
pub use mdp::{sigma_k, sigmas, WriteBackScale};
pub use objective::{
    edit_penalty, edit_rms_diag, kl_guardrail, log_ratio, ppo_clip_loss, total_loss,
};
pub use reward::{
    process_reward, reward_beta_index, wm_calls_per_sample, FrameRgb, FrameScores, RewardScorer,
};

/// The reward scorer a `--scorer` spec names: `learned:RUN_DIR` (a `pearl train-reward` run,
/// loaded frozen on `dev`) or `robometer:http://HOST:PORT` (a Robometer eval server, which
/// must answer `/health`).
pub fn scorer_from_spec(
    spec: &str,
    dev: &candle_core::Device,
) -> anyhow::Result<Box<dyn RewardScorer>> {
    use anyhow::Context as _;
    match spec.split_once(':') {
        Some(("learned", dir)) => Ok(Box::new(learned::LearnedScorer::load(
            std::path::Path::new(dir),
            dev,
        )?)),
        Some(("robometer", url)) => {
            let client = robometer::RobometerClient::new(robometer::RobometerConfig {
                url: url.to_string(),
                ..robometer::RobometerConfig::default()
            })?;
            client
                .health()
                .with_context(|| format!("Robometer server at {url} is not answering /health"))?;
            Ok(Box::new(client))
        }
        _ => anyhow::bail!(
            "--scorer must be `learned:RUN_DIR` or `robometer:http://HOST:PORT`, got `{spec}`"
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(spec: &str) -> String {
        match scorer_from_spec(spec, &candle_core::Device::Cpu) {
            Ok(_) => panic!("`{spec}` was accepted"),
            Err(e) => format!("{e:#}"),
        }
    }

    #[test]
    fn bad_scorer_specs_are_explained() {
        assert!(err("robometer").contains("learned:RUN_DIR"));
        assert!(err("magic:foo").contains("learned:RUN_DIR"));
        assert!(err("learned:/nonexistent/run").contains("scorer_config.json"));
        assert!(err("robometer:ftp://x").contains("http://"));
        // Nothing listens on port 9 of localhost: the health check fails with a clear message.
        assert!(err("robometer:http://127.0.0.1:9").contains("not answering /health"));
    }
}
