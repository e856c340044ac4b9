//! Pearl policy server: one process, one port.
//!
//! * `/` — openpi's websocket protocol (works with the unmodified `openpi-client`):
//!   a msgpack metadata frame on connect, then strict request -> reply msgpack frames.
//! * `POST /act` — OpenVLA-OFT's `json_numpy` HTTP endpoint.
//! * `GET /healthz`, `GET /stats`, `GET /metadata`.
//!
//! Requests from all clients are batched into one [`PolicyRunner::infer_batch`] call (requests
//! of similar prompt length together); the proprio history is kept per websocket connection /
//! HTTP `session_id` (a `POST /act` without one is stateless). See
//! `docs/serving.md` for the protocols, keys and limits.

pub mod batcher;
mod conn;
pub mod error;
pub mod msgpack;
pub mod obs;
mod server;
pub mod types;
pub mod wire;

use std::time::Duration;

pub use batcher::StatsSnapshot;
pub use error::{BadRequest, MsgpackError, ServeError};
pub use server::{bind, serve, serve_blocking, serve_with_shutdown, spawn, ServerHandle};
pub use types::{ImageU8, Observation, PolicyInput, PolicyRunner, ServerMetadata};

/// Connections beyond `max_connections` that still get `/healthz` answered (when no idle
/// connection can be closed to make room).
pub const HEALTHZ_SLOTS: usize = 4;

/// Server limits and batching knobs.
#[derive(Clone, Debug, PartialEq)]
pub struct ServerConfig {
    /// Largest websocket message / HTTP body accepted (bytes). Larger ones are refused
    /// (websocket: error text frame + close 1009; HTTP: 413).
    pub max_request_bytes: usize,
    /// A websocket with no message for this long is closed; an HTTP request body that takes
    /// longer to arrive is refused.
    pub idle_timeout: Duration,
    /// A connection must deliver a complete request head within this long of opening, and
    /// again within this long of each answer (so it is also the idle keep-alive timeout).
    /// Capped at `idle_timeout`.
    pub header_read_timeout: Duration,
    /// How long the batcher waits for more requests after the first one of a batch.
    pub batch_wait: Duration,
    /// Most requests in one `infer_batch` call.
    pub max_batch: usize,
    /// Requests waiting for the batcher beyond this are refused as busy (HTTP 503).
    pub max_queue: usize,
    /// Largest accepted image side before the server resizes to `image_size`.
    pub max_image_side: usize,
    /// Concurrent connections, websockets included. At the limit a new connection closes the
    /// oldest idle one (no request being handled, not a websocket: e.g. a socket that never
    /// sent a request head, or keep-alive between requests), so idle and slow sockets cannot
    /// lock clients out. When all are busy a few extra connections ([`HEALTHZ_SLOTS`]) are
    /// served `/healthz` only (everything else 503); more are closed on accept.
    pub max_connections: usize,
    /// Concurrent connections from one peer IP address. At the limit a new one closes that
    /// peer's oldest idle connection; when all of them are busy it is closed on accept.
    pub max_connections_per_peer: usize,
    /// HTTP `session_id` histories kept (least recently used ones are forgotten).
    pub max_sessions: usize,
    /// openpi behaviour: after an error text frame, close the websocket with 1011. With
    /// `false` the connection keeps serving (its history is kept).
    pub ws_close_on_error: bool,
    /// Longest accepted prompt in tokens ([`PolicyRunner::prompt_tokens`]); longer ones are
    /// refused as bad requests (HTTP 400, error frame). A prompt's tokens are what it costs in
    /// the forward, and batches are formed of prompts of similar length (see
    /// [`batcher::prompt_bucket`]) so that a long prompt does not pad short ones.
    pub max_prompt_tokens: usize,
    /// Bytes read from clients and not yet answered, summed over all connections (partial
    /// websocket frames, request heads and bodies, messages being served). A read that would
    /// go beyond it closes that connection (a websocket gets an error text frame and close
    /// 1013 first; an HTTP body read is answered 503). At least `max_request_bytes`.
    pub max_buffered_bytes: usize,
    /// How long shutdown waits for open connections to finish.
    pub shutdown_grace: Duration,
    /// When set, every endpoint but `/healthz` requires this token: `Authorization: Bearer
    /// TOKEN`, `Authorization: Api-Key TOKEN` (openpi-client's `api_key`) or `?token=TOKEN`.
    /// Otherwise 401.
    pub auth_token: Option<String>,
    /// Origins allowed to send requests (exact `Origin` header values). A request carrying an
    /// `Origin` header not in this list gets 403; requests without one (non-browser clients)
    /// are not affected.
    pub allow_origins: Vec<String>,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            max_request_bytes: 8 << 20,
            idle_timeout: Duration::from_secs(120),
            header_read_timeout: Duration::from_secs(5),
            batch_wait: Duration::from_millis(2),
            max_batch: 8,
            max_queue: 256,
            max_image_side: 1024,
            max_connections: 256,
            max_connections_per_peer: 64,
            max_sessions: 1024,
            max_prompt_tokens: 256,
            max_buffered_bytes: 64 << 20,
            ws_close_on_error: true,
            shutdown_grace: Duration::from_secs(5),
            auth_token: None,
            allow_origins: Vec::new(),
        }
    }
}

impl ServerConfig {
    /// Rejects unusable settings.
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.max_request_bytes >= 1024,
            "max_request_bytes must be >= 1024"
        );
        anyhow::ensure!(
            self.max_request_bytes <= u32::MAX as usize,
            "max_request_bytes must fit in 32 bits"
        );
        anyhow::ensure!(!self.idle_timeout.is_zero(), "idle_timeout must be > 0");
        anyhow::ensure!(self.max_batch >= 1, "max_batch must be >= 1");
        anyhow::ensure!(self.max_queue >= 1, "max_queue must be >= 1");
        anyhow::ensure!(self.max_image_side >= 1, "max_image_side must be >= 1");
        anyhow::ensure!(self.max_connections >= 1, "max_connections must be >= 1");
        anyhow::ensure!(
            self.max_connections_per_peer >= 1,
            "max_connections_per_peer must be >= 1"
        );
        anyhow::ensure!(
            !self.header_read_timeout.is_zero(),
            "header_read_timeout must be > 0"
        );
        anyhow::ensure!(self.max_sessions >= 1, "max_sessions must be >= 1");
        anyhow::ensure!(
            self.max_prompt_tokens >= 1,
            "max_prompt_tokens must be >= 1"
        );
        anyhow::ensure!(
            self.max_buffered_bytes >= self.max_request_bytes,
            "max_buffered_bytes ({}) must be >= max_request_bytes ({})",
            self.max_buffered_bytes,
            self.max_request_bytes
        );
        anyhow::ensure!(
            self.auth_token.as_ref().is_none_or(|t| !t.is_empty()),
            "auth_token must not be empty"
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_validation() {
        assert!(ServerConfig::default().validate().is_ok());
        for bad in [
            ServerConfig {
                max_batch: 0,
                ..Default::default()
            },
            ServerConfig {
                max_request_bytes: 10,
                ..Default::default()
            },
            ServerConfig {
                idle_timeout: Duration::ZERO,
                ..Default::default()
            },
            ServerConfig {
                max_queue: 0,
                ..Default::default()
            },
            ServerConfig {
                max_prompt_tokens: 0,
                ..Default::default()
            },
            ServerConfig {
                max_buffered_bytes: 1 << 20,
                ..Default::default()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }
}
