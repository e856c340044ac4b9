//! `pearl serve`: the policy behind openpi's websocket protocol and OFT's `POST /act`.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use clap::Args;
use pearl_model::refine::FutureControl;
use pearl_model::PearlConfig;
use pearl_runtime::Policy;
use pearl_serve::ServerConfig;

use super::args::DeviceArg;

/// The policy of `serve`, `eval` and `act`: a checkpoint's, or freshly initialised weights.
#[derive(Args, Clone)]
pub struct PolicyArgs {
    /// A Pearl checkpoint directory (a run's `checkpoint/`, or the run directory itself).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Preset of the freshly initialised weights (`--random-init`).
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Freshly initialised (seeded) `--preset` weights (tests, protocol checks).
    #[arg(long)]
    pub random_init: bool,
    /// Seed of the weights of `--random-init` and of the plan noise and rollout template (the
    /// same observation gives the same chunk).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Refinement rounds K (default: the checkpoint's or the preset's).
    #[arg(long)]
    pub k: Option<usize>,
    /// What the FutureEncoder reads at inference, overriding the checkpoint's: `imagined`,
    /// `shuffled` (an earlier query's imagined future at batch 1) or `zeros` (an ablation);
    /// `real` needs recorded futures and is refused here.
    #[arg(long, value_name = "CONTROL")]
    pub future_control: Option<String>,
    #[command(flatten)]
    pub device: DeviceArg,
}

impl PolicyArgs {
    /// `--checkpoint`'s policy with `--seed` and `--k`.
    pub fn checkpoint_policy(&self, dir: &std::path::Path) -> anyhow::Result<Policy> {
        self.with_seed_and_k(Policy::from_checkpoint(dir, &self.device.device()?)?)
    }

    fn with_seed_and_k(&self, policy: Policy) -> anyhow::Result<Policy> {
        let mut policy = policy.with_seed(self.seed);
        if let Some(c) = &self.future_control {
            policy =
                policy.with_future_control(FutureControl::parse(c).context("--future-control")?);
        }
        let policy = match self.k {
            Some(k) => policy.with_k(k).context("--k")?,
            None => policy,
        };
        if policy.k() > 0 && policy.config().refine.future_control == FutureControl::Real {
            anyhow::bail!(
                "this policy reads the recorded future (future control `real`, an oracle of \
                 training and validation), which no simulator or client sends; act with \
                 `--future-control imagined` (or `zeros`), or with `--k 0`"
            );
        }
        Ok(policy)
    }
}

#[derive(Args, Clone)]
pub struct ServeArgs {
    #[command(flatten)]
    pub policy: PolicyArgs,
    /// Action dimension for `--random-init` (LIBERO 7, Meta-World 4).
    #[arg(long)]
    pub action_dim: Option<usize>,
    /// State dimension for `--random-init` (LIBERO 8, Meta-World 4).
    #[arg(long)]
    pub state_dim: Option<usize>,
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Longest wait for more requests to batch, in milliseconds.
    #[arg(long, default_value_t = 2)]
    pub batch_wait_ms: u64,
    #[arg(long, default_value_t = 8)]
    pub max_batch: usize,
    /// Largest request in bytes.
    #[arg(long, default_value_t = 8 << 20)]
    pub max_request_bytes: usize,
    /// Idle connection timeout in seconds.
    #[arg(long, default_value_t = 120)]
    pub idle_timeout_s: u64,
    /// Seconds a connection has to send a request head, after opening and after each answer
    /// (the idle keep-alive timeout too; capped at --idle-timeout-s).
    #[arg(long, default_value_t = 5)]
    pub header_read_timeout_s: u64,
    /// Concurrent connections, websockets included (a few more get `/healthz` only).
    #[arg(long, default_value_t = 256)]
    pub max_connections: usize,
    /// Concurrent connections from one IP address.
    #[arg(long, default_value_t = 64)]
    pub max_connections_per_peer: usize,
    /// Longest accepted prompt in tokens (the policy's tokenizer, template included); longer
    /// prompts are refused (HTTP 400 / error frame).
    #[arg(long, default_value_t = 256)]
    pub max_prompt_tokens: usize,
    /// Bytes read from clients and not yet answered, over all connections (partial websocket
    /// frames, request bodies); a read beyond it closes that connection. At least
    /// --max-request-bytes.
    #[arg(long, default_value_t = 64 << 20)]
    pub max_buffered_bytes: usize,
    /// Require this token on every endpoint but `/healthz` (`Authorization: Bearer TOKEN`,
    /// `Authorization: Api-Key TOKEN` or `?token=TOKEN`). Default: env `PEARL_AUTH_TOKEN`.
    #[arg(long)]
    pub auth_token: Option<String>,
    /// A browser `Origin` allowed to connect (repeatable). Requests with any other `Origin`
    /// header get 403; clients that send none are not affected.
    #[arg(long = "allow-origin")]
    pub allow_origin: Vec<String>,
}

impl ServeArgs {
    /// The policy these flags name (`pearl_runtime::Policy`).
    pub fn policy(&self) -> anyhow::Result<Policy> {
        let p = &self.policy;
        if let Some(dir) = &p.checkpoint {
            return p.checkpoint_policy(dir);
        }
        anyhow::ensure!(p.random_init, "give --checkpoint DIR or --random-init");
        let cfg = PearlConfig::preset(&p.preset)?;
        let (ad, sd) = (cfg.action_head.action_dim, cfg.proprio.state_dim);
        let cfg = cfg.with_dims(self.action_dim.unwrap_or(ad), self.state_dim.unwrap_or(sd));
        p.with_seed_and_k(Policy::random_init(cfg, p.seed, &p.device.device()?)?)
    }

    /// The batching and limits these flags set.
    fn server_config(&self) -> ServerConfig {
        ServerConfig {
            batch_wait: std::time::Duration::from_millis(self.batch_wait_ms),
            max_batch: self.max_batch,
            max_request_bytes: self.max_request_bytes,
            idle_timeout: std::time::Duration::from_secs(self.idle_timeout_s),
            header_read_timeout: std::time::Duration::from_secs(self.header_read_timeout_s),
            max_connections: self.max_connections,
            max_connections_per_peer: self.max_connections_per_peer,
            max_prompt_tokens: self.max_prompt_tokens,
            max_buffered_bytes: self.max_buffered_bytes,
            auth_token: self
                .auth_token
                .clone()
                .or_else(|| std::env::var("PEARL_AUTH_TOKEN").ok())
                .filter(|t| !t.is_empty()),
            allow_origins: self.allow_origin.clone(),
            ..ServerConfig::default()
        }
    }
}

pub fn run(a: ServeArgs) -> anyhow::Result<()> {
    let runner = Arc::new(a.policy()?);
    let k = runner.k();
    pearl_serve::serve_blocking(runner, a.server_config(), &a.host, a.port, |addr| {
        eprintln!("pearl serve: listening on {addr} (K = {k})")
    })
}
