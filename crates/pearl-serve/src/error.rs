//! Error types: what a client did wrong vs. what went wrong on the server, and how each kind
//! is answered (HTTP status, websocket close code).

use thiserror::Error;

/// Websocket close codes (RFC 6455).
pub const CLOSE_NORMAL: u16 = 1000;
pub const CLOSE_GOING_AWAY: u16 = 1001;
pub const CLOSE_TOO_BIG: u16 = 1009;
pub const CLOSE_INTERNAL: u16 = 1011;
pub const CLOSE_TRY_AGAIN_LATER: u16 = 1013;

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

/// Why a msgpack message was refused before any of it was interpreted.
#[derive(Clone, Debug, Error, PartialEq, Eq)]
pub enum MsgpackError {
    #[error("msgpack: truncated input (needed {needed} more bytes at offset {offset})")]
    Truncated { offset: usize, needed: usize },
    #[error("msgpack: reserved marker byte 0xc1 at offset {0}")]
    Reserved(usize),
    #[error("msgpack: invalid UTF-8 in str at offset {0}")]
    Utf8(usize),
    #[error("msgpack: {0} trailing bytes after the first value")]
    Trailing(usize),
    /// Anything else the decoder refused.
    #[error("msgpack: {0}")]
    Malformed(String),
    /// Containers nested deeper than the limit.
    #[error("msgpack: nesting deeper than {0}")]
    TooDeep(usize),
    /// More values (scalars and containers) than the limit.
    #[error("msgpack: more than {0} values")]
    TooMany(usize),
}

/// Why a request got no actions.
#[derive(Clone, Debug, Error, PartialEq, Eq)]
pub enum ServeError {
    /// Not a valid msgpack message, or one beyond the depth / value limits (HTTP 400, close 1011).
    #[error("bad request: not a valid msgpack message: {0}")]
    Msgpack(#[from] MsgpackError),
    /// A well-formed message that is not a usable observation (HTTP 400, close 1011).
    #[error("bad request: {0}")]
    Bad(#[from] BadRequest),
    /// The request body or message exceeds `max_request_bytes` (HTTP 413, close 1009).
    #[error("request too large: {0}")]
    TooLarge(String),
    /// A websocket protocol or transport failure (close 1011; never an HTTP answer).
    #[error("websocket error: {0}")]
    Websocket(String),
    /// `POST /act` without a JSON content type (HTTP 415).
    #[error("unsupported media type: {0}")]
    UnsupportedMediaType(String),
    /// The batcher queue is full, or the server-wide `max_buffered_bytes` is reached (HTTP
    /// 503, close 1013).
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
            ServeError::Msgpack(_) | ServeError::Bad(_) => 400,
            ServeError::TooLarge(_) => 413,
            ServeError::UnsupportedMediaType(_) => 415,
            ServeError::Busy(_) | ServeError::ShuttingDown => 503,
            ServeError::Websocket(_) | ServeError::Policy(_) => 500,
        }
    }

    /// The code the websocket is closed with after the error text frame.
    pub fn ws_close_code(&self) -> u16 {
        match self {
            ServeError::TooLarge(_) => CLOSE_TOO_BIG,
            ServeError::Busy(_) => CLOSE_TRY_AGAIN_LATER,
            _ => CLOSE_INTERNAL,
        }
    }

    /// The client sent something unusable (counted in `StatsSnapshot::bad_requests`).
    pub fn is_bad_request(&self) -> bool {
        matches!(
            self,
            ServeError::Msgpack(_)
                | ServeError::Bad(_)
                | ServeError::TooLarge(_)
                | ServeError::UnsupportedMediaType(_)
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn status_and_close_codes() {
        let cases = [
            (ServeError::from(MsgpackError::TooDeep(32)), 400, 1011, true),
            (BadRequest::new("x".into()).into(), 400, 1011, true),
            (ServeError::TooLarge("x".into()), 413, 1009, true),
            (
                ServeError::UnsupportedMediaType("x".into()),
                415,
                1011,
                true,
            ),
            (ServeError::Websocket("x".into()), 500, 1011, false),
            (ServeError::Busy("x".into()), 503, 1013, false),
            (ServeError::Policy("x".into()), 500, 1011, false),
            (ServeError::ShuttingDown, 503, 1011, false),
        ];
        for (e, status, close, bad) in cases {
            assert_eq!(
                (e.http_status(), e.ws_close_code(), e.is_bad_request()),
                (status, close, bad),
                "{e}"
            );
        }
        assert_eq!(
            ServeError::from(MsgpackError::Reserved(0)).to_string(),
            "bad request: not a valid msgpack message: msgpack: reserved marker byte 0xc1 at offset 0"
        );
    }
}
