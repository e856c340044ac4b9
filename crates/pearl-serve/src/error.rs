//! Error types: what a client did wrong vs. what went wrong on the server.

use thiserror::Error;

/// The client's request is malformed; the message is sent back verbatim.
#[derive(Clone, Debug, Error, PartialEq, Eq)]
#[error("{msg}")]
pub struct BadRequest {
    pub msg: String,
}

impl BadRequest {
    pub fn new(msg: String) -> Self {
        Self { msg }
    }
}

/// Why a request got no actions.
#[derive(Clone, Debug, Error, PartialEq, Eq)]
pub enum ServeError {
    /// Malformed input (HTTP 400).
    #[error("bad request: {0}")]
    Bad(#[from] BadRequest),
    /// The request body or frame exceeds `max_request_bytes` (HTTP 413).
    #[error("request too large: {0}")]
    TooLarge(String),
    /// The batcher queue is full (HTTP 503).
    #[error("server busy: {0}")]
    Busy(String),
    /// The policy failed or panicked (HTTP 500).
    #[error("policy error: {0}")]
    Policy(String),
    /// The server is shutting down (HTTP 503).
    #[error("server shutting down")]
    ShuttingDown,
}

impl ServeError {
    pub fn http_status(&self) -> u16 {
        match self {
            ServeError::Bad(_) => 400,
            ServeError::TooLarge(_) => 413,
            ServeError::Busy(_) | ServeError::ShuttingDown => 503,
            ServeError::Policy(_) => 500,
        }
    }
}
