//! `pearl serve` flags for the policy server (crate `pearl-serve`).
//!
//! Wiring (integrator): add `pearl-serve.workspace = true` and `tokio.workspace = true` to
//! `pearl-cli`, `pub mod serve_args;` to `cmd/mod.rs`, flatten [`ServeArgs`] into the serve
//! subcommand, then:
//! ```ignore
//! let listener = tokio::net::TcpListener::bind(args.addr()).await?;
//! pearl_serve::serve_with_shutdown(runner, args.server_config()?, listener, async {
//!     let _ = tokio::signal::ctrl_c().await;
//! }).await
//! ```
//! This file is also compiled and tested by `crates/pearl-serve/tests/cli_args.rs`.

use std::time::Duration;

use clap::Args;

#[derive(Args, Clone, Debug)]
pub struct ServeArgs {
    /// Address to bind (use 0.0.0.0 to accept remote robots).
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// Port for everything: websocket `/` (openpi), `POST /act` (OpenVLA-OFT), `/healthz`,
    /// `/stats`, `/metadata`.
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Largest websocket message / HTTP body, in MiB.
    #[arg(long, default_value_t = 8)]
    pub max_request_mib: usize,
    /// Close websockets idle this long; drop HTTP requests whose headers/body stall this long.
    #[arg(long, default_value_t = 120.0)]
    pub idle_timeout_s: f64,
    /// Batching window after the first request of a batch, in milliseconds.
    #[arg(long, default_value_t = 2.0)]
    pub batch_wait_ms: f64,
    /// Most requests per forward pass.
    #[arg(long, default_value_t = 8)]
    pub max_batch: usize,
    /// Requests allowed to wait for the batcher; beyond that clients get "busy".
    #[arg(long, default_value_t = 256)]
    pub max_queue: usize,
    /// Largest image side accepted before resizing to the model's image size.
    #[arg(long, default_value_t = 1024)]
    pub max_image_side: usize,
    /// Concurrent TCP connections.
    #[arg(long, default_value_t = 256)]
    pub max_connections: usize,
    /// Keep a websocket open after an error frame (openpi closes it with 1011).
    #[arg(long)]
    pub ws_keep_open_on_error: bool,
}

fn secs(name: &str, v: f64) -> anyhow::Result<Duration> {
    Duration::try_from_secs_f64(v)
        .map_err(|_| anyhow::anyhow!("--{name}: {v} is not a valid duration"))
}

impl ServeArgs {
    /// `host:port`.
    pub fn addr(&self) -> String {
        format!("{}:{}", self.host, self.port)
    }

    /// The server configuration these flags describe (validated).
    pub fn server_config(&self) -> anyhow::Result<pearl_serve::ServerConfig> {
        let cfg = pearl_serve::ServerConfig {
            max_request_bytes: self
                .max_request_mib
                .checked_mul(1 << 20)
                .ok_or_else(|| anyhow::anyhow!("--max-request-mib is too large"))?,
            idle_timeout: secs("idle-timeout-s", self.idle_timeout_s)?,
            batch_wait: secs("batch-wait-ms", self.batch_wait_ms / 1000.0)?,
            max_batch: self.max_batch,
            max_queue: self.max_queue,
            max_image_side: self.max_image_side,
            max_connections: self.max_connections,
            ws_close_on_error: !self.ws_keep_open_on_error,
            ..pearl_serve::ServerConfig::default()
        };
        cfg.validate()?;
        Ok(cfg)
    }
}
