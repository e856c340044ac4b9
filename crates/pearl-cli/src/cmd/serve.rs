//! `pearl serve`: the policy behind openpi's websocket protocol and OFT's `POST /act`.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use candle_core::Device;
use clap::Args;
use pearl_model::PearlConfig;
use pearl_runtime::Policy;
use pearl_serve::ServerConfig;

#[derive(Args, Clone)]
pub struct ServeArgs {
    /// A Pearl checkpoint directory (a run's `checkpoint/`, or the run directory itself).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Preset for `--random-init`.
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Serve freshly initialised weights (tests, protocol checks).
    #[arg(long)]
    pub random_init: bool,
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
    /// Refinement rounds K (default: the checkpoint's).
    #[arg(long)]
    pub k: Option<usize>,
    /// Seed of the plan noise and rollout template (the same observation gives the same chunk).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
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
}

impl ServeArgs {
    /// The policy these flags name (`pearl_runtime::Policy`, on the CPU).
    pub fn policy(&self) -> anyhow::Result<Policy> {
        let device = Device::Cpu;
        let policy = if let Some(dir) = &self.checkpoint {
            Policy::from_checkpoint(dir, &device)?
        } else if self.random_init {
            let cfg = PearlConfig::preset(&self.preset)?;
            let (ad, sd) = (cfg.action_head.action_dim, cfg.proprio.state_dim);
            let cfg = cfg.with_dims(self.action_dim.unwrap_or(ad), self.state_dim.unwrap_or(sd));
            Policy::random_init(cfg, self.seed, &device)?
        } else {
            anyhow::bail!("give --checkpoint DIR or --random-init");
        };
        let policy = policy.with_seed(self.seed);
        match self.k {
            Some(k) => policy.with_k(k).context("--k"),
            None => Ok(policy),
        }
    }
}

pub fn run(a: ServeArgs) -> anyhow::Result<()> {
    let runner = Arc::new(a.policy()?);
    let cfg = ServerConfig {
        batch_wait: std::time::Duration::from_millis(a.batch_wait_ms),
        max_batch: a.max_batch.max(1),
        max_request_bytes: a.max_request_bytes,
        idle_timeout: std::time::Duration::from_secs(a.idle_timeout_s.max(1)),
        ..ServerConfig::default()
    };
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind((a.host.as_str(), a.port))
            .await
            .with_context(|| format!("cannot listen on {}:{}", a.host, a.port))?;
        eprintln!(
            "pearl serve: listening on {} (K = {})",
            listener.local_addr()?,
            runner.k()
        );
        pearl_serve::serve(runner, cfg, listener).await
    })
}
