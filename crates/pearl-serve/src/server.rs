//! The HTTP/websocket front end and the accept loop.

use std::collections::HashMap;
use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::Context as _;
use axum::body::{Body, Bytes};
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::{header, Request, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use serde::Serialize;
use tokio::net::TcpListener;
use tokio::sync::{mpsc, oneshot, watch};
use tracing::Instrument as _;

use crate::batcher::{Batcher, JobOutput, Stats};
use crate::conn::{ByteBudget, ConnBytes, ConnSlot, Conns, Metered};
use crate::error::{BadRequest, ServeError, CLOSE_GOING_AWAY, CLOSE_NORMAL};
use crate::msgpack::{self, DecodeLimits, Value};
use crate::obs::{self, History, ParseLimits};
use crate::types::{PolicyRunner, ServerMetadata};
use crate::wire::{self, Field};
use crate::ServerConfig;

struct Sessions {
    map: HashMap<String, (History, u64)>,
    clock: u64,
}

struct AppState {
    meta: ServerMetadata,
    /// For [`PolicyRunner::prompt_tokens`] on the request path (the batcher runs the forward).
    runner: Arc<dyn PolicyRunner>,
    cfg: ServerConfig,
    batcher: Batcher,
    stats: Arc<Stats>,
    sessions: Mutex<Sessions>,
    metadata_frame: Bytes,
    /// Open connections (limits, closing idle ones for room) and buffered bytes.
    conns: Arc<Conns>,
    budget: Arc<ByteBudget>,
    shutdown: watch::Receiver<bool>,
    /// Held by every connection / session task (through the state); shutdown waits until
    /// all clones are gone.
    _alive: mpsc::Sender<()>,
}

impl AppState {
    fn limits(&self) -> ParseLimits {
        ParseLimits {
            max_image_side: self.cfg.max_image_side,
        }
    }

    /// `GET /stats`: the batcher's counters and the connection ones.
    fn snapshot(&self) -> crate::StatsSnapshot {
        let mut s = self.stats.snapshot();
        s.idle_evictions = self.conns.evictions.load(Ordering::Relaxed);
        s.buffer_refusals = self.budget.refusals.load(Ordering::Relaxed);
        s.buffered_bytes = self.budget.used() as u64;
        s
    }

    /// The prompt's token count, refused beyond `max_prompt_tokens`.
    fn prompt_tokens(&self, prompt: &str) -> Result<usize, BadRequest> {
        let n = self
            .runner
            .prompt_tokens(prompt)
            .map_err(|e| BadRequest::new(format!("cannot tokenise the prompt: {e:#}")))?;
        let max = self.cfg.max_prompt_tokens;
        if n > max {
            return Err(BadRequest::new(format!(
                "prompt is {n} tokens long, this server accepts at most {max} \
                 (--max-prompt-tokens)"
            )));
        }
        Ok(n)
    }

    /// Runs `f` on the history of HTTP session `id`.
    fn with_session<T>(&self, id: &str, f: impl FnOnce(&mut History) -> T) -> T {
        let mut s = self.sessions.lock().unwrap_or_else(|p| p.into_inner());
        f(s.get(id, self.cfg.max_sessions, self.meta.history))
    }
}

impl Sessions {
    /// The history of session `id`, created on first use; beyond `max` sessions the least
    /// recently used one is forgotten.
    fn get(&mut self, id: &str, max: usize, steps: usize) -> &mut History {
        self.clock += 1;
        let now = self.clock;
        if !self.map.contains_key(id) && self.map.len() >= max {
            if let Some(oldest) = self
                .map
                .iter()
                .min_by_key(|(_, (_, t))| *t)
                .map(|(k, _)| k.clone())
            {
                self.map.remove(&oldest);
            }
        }
        let entry = self
            .map
            .entry(id.to_string())
            .or_insert_with(|| (History::new(steps), now));
        entry.1 = now;
        &mut entry.0
    }
}

/// The metadata frame: the [`ServerMetadata`] fields plus `observation_keys`,
/// `max_request_bytes`, `max_batch`, `max_prompt_tokens` and `protocol`, as a str-keyed map.
#[derive(Serialize)]
struct MetadataFrame<'a> {
    #[serde(flatten)]
    meta: &'a ServerMetadata,
    observation_keys: Vec<String>,
    max_request_bytes: usize,
    max_batch: usize,
    max_prompt_tokens: usize,
    protocol: &'static str,
}

fn metadata_frame(meta: &ServerMetadata, cfg: &ServerConfig) -> anyhow::Result<Vec<u8>> {
    Ok(msgpack::encode_named(&MetadataFrame {
        meta,
        observation_keys: meta.observation_keys(),
        max_request_bytes: cfg.max_request_bytes,
        max_batch: cfg.max_batch,
        max_prompt_tokens: cfg.max_prompt_tokens,
        protocol: "openpi-websocket",
    })?)
}

/// Encodes one openpi reply: `actions` (H x A `<f4` ndarray), `policy_timing`,
/// `server_timing`.
fn encode_reply(
    out: &JobOutput,
    action_dim: usize,
    server_ms: f64,
    prev_total_ms: Option<f64>,
) -> Vec<u8> {
    let h = out.actions.len();
    let data = out.actions.iter().flatten().flat_map(|v| v.to_le_bytes());
    let mut server_timing = vec![
        ("infer_ms".into(), server_ms.into()),
        ("queue_ms".into(), out.queue_ms.into()),
        ("batch_size".into(), (out.batch_size as u64).into()),
    ];
    if let Some(p) = prev_total_ms {
        server_timing.push(("prev_total_ms".into(), p.into()));
    }
    msgpack::encode(&msgpack::map([
        (
            "actions",
            msgpack::ndarray("<f4", &[h, action_dim], data.collect()),
        ),
        (
            "policy_timing",
            msgpack::map([("infer_ms", out.infer_ms.into())]),
        ),
        ("server_timing", Value::Map(server_timing)),
    ]))
}

fn ack(what: &str) -> Vec<u8> {
    msgpack::encode(&msgpack::map([("__ack__", what.into())]))
}

fn as_map(f: Field) -> Result<Vec<(String, Field)>, BadRequest> {
    match f {
        Field::Map(m) => Ok(m),
        other => Err(BadRequest::new(format!(
            "the request must be a map of observation keys, got a {}",
            other.kind()
        ))),
    }
}

/// One websocket request -> reply bytes.
async fn ws_request(
    st: &AppState,
    bytes: &[u8],
    hist: &mut History,
    t0: Instant,
    prev_total_ms: Option<f64>,
) -> Result<Vec<u8>, ServeError> {
    let v = msgpack::decode(bytes, DecodeLimits::default())?;
    let map = as_map(wire::from_msgpack(v)?)?;
    // Control messages of openpi forks (`episode_start` / `episode_end`): acknowledged; both
    // start a fresh history.
    if let Some((_, ctrl)) = map.iter().find(|(k, _)| k == "__ctrl__") {
        hist.reset();
        let what = match ctrl {
            Field::Str(s) if s == "episode_start" || s == "episode_end" => s.as_str(),
            _ => "ignored",
        };
        return Ok(ack(what));
    }
    let req = obs::parse_request(&map, &st.meta, st.limits())?;
    let tokens = st.prompt_tokens(&req.obs.prompt)?;
    let input = obs::to_input(req, hist);
    let out = st.batcher.submit(input, tokens).await?;
    let server_ms = t0.elapsed().as_secs_f64() * 1000.0;
    Ok(encode_reply(
        &out,
        st.meta.action_dim,
        server_ms,
        prev_total_ms,
    ))
}

/// Resolves once shutdown is signalled (or the signal is gone).
async fn stopped(rx: &mut watch::Receiver<bool>) {
    let _ = rx.wait_for(|s| *s).await;
}

async fn close(socket: &mut WebSocket, code: u16, reason: &str) {
    let _ = socket
        .send(Message::Close(Some(CloseFrame {
            code,
            reason: reason.into(),
        })))
        .await;
}

async fn ws_session(mut socket: WebSocket, st: Arc<AppState>, bytes: Option<Arc<ConnBytes>>) {
    st.stats.ws_connections.fetch_add(1, Ordering::Relaxed);
    let _active = WsActive::new(&st.stats);
    tracing::debug!("websocket opened");
    let why = ws_loop(&mut socket, &st, bytes.as_deref()).await;
    tracing::debug!(reason = why, "websocket closed");
}

/// Why the server stopped reading a transport error: the message was too large, the
/// server-wide buffer limit was reached, or another websocket failure.
fn transport_error(e: axum::Error, max_request_bytes: usize) -> ServeError {
    let e = e.into_inner();
    if let Some(full) = crate::conn::buffer_full(&*e) {
        return ServeError::Busy(full.to_string());
    }
    match e.downcast_ref::<tungstenite::Error>() {
        Some(tungstenite::Error::Capacity(c)) => ServeError::TooLarge(format!(
            "messages are limited to {max_request_bytes} bytes ({c})"
        )),
        _ => ServeError::Websocket(e.to_string()),
    }
}

/// Logs a failed request and counts it when the client is at fault.
fn count_error(st: &AppState, e: &ServeError) {
    if e.is_bad_request() {
        st.stats.bad_requests.fetch_add(1, Ordering::Relaxed);
        tracing::warn!(error = %e, "bad request");
    } else if matches!(e, ServeError::Websocket(_)) {
        tracing::debug!(error = %e, "websocket error");
    } else {
        tracing::warn!(error = %e, "request failed");
    }
}

/// Serves one websocket until it ends; returns why. `bytes` (the connection's share of
/// `max_buffered_bytes`) is released after each served message.
async fn ws_loop(socket: &mut WebSocket, st: &AppState, bytes: Option<&ConnBytes>) -> &'static str {
    let release = || {
        if let Some(b) = bytes {
            b.release();
        }
    };
    if socket
        .send(Message::Binary(st.metadata_frame.clone()))
        .await
        .is_err()
    {
        return "client gone before the metadata frame";
    }
    // The handshake is answered.
    release();
    let mut hist = History::new(st.meta.history);
    let mut shutdown = st.shutdown.clone();
    let mut prev_total_ms = None;
    loop {
        let next = tokio::select! {
            r = tokio::time::timeout(st.cfg.idle_timeout, socket.recv()) => r,
            _ = stopped(&mut shutdown) => {
                close(socket, CLOSE_GOING_AWAY, "server shutting down").await;
                return "server shutting down";
            }
        };
        let msg = match next {
            Err(_) => {
                close(socket, CLOSE_NORMAL, "idle timeout").await;
                return "idle timeout";
            }
            Ok(None) => return "client gone",
            Ok(Some(Err(e))) => {
                // Oversized frames/messages, protocol violations and reads beyond
                // `max_buffered_bytes` land here.
                let e = transport_error(e, st.cfg.max_request_bytes);
                count_error(st, &e);
                let _ = socket.send(Message::Text(e.to_string().into())).await;
                close(
                    socket,
                    e.ws_close_code(),
                    "error, message included in previous frame",
                )
                .await;
                return "transport error";
            }
            Ok(Some(Ok(m))) => m,
        };
        let t0 = Instant::now();
        let result = match msg {
            Message::Binary(b) => ws_request(st, &b, &mut hist, t0, prev_total_ms).await,
            Message::Text(_) => Err(ServeError::Bad(BadRequest::new(
                "expected a binary msgpack frame, got a text frame".to_string(),
            ))),
            // Not a release point: tungstenite answers pings while a fragmented message may
            // still be buffered.
            Message::Ping(_) | Message::Pong(_) => continue,
            Message::Close(_) => return "closed by the client",
        };
        // The message is decoded (or refused); what it buffered is answered below.
        release();
        match result {
            Ok(reply) => {
                if socket.send(Message::Binary(reply.into())).await.is_err() {
                    return "client gone before the reply";
                }
                prev_total_ms = Some(t0.elapsed().as_secs_f64() * 1000.0);
            }
            Err(e) => {
                count_error(st, &e);
                if socket
                    .send(Message::Text(e.to_string().into()))
                    .await
                    .is_err()
                {
                    return "client gone before the error";
                }
                if st.cfg.ws_close_on_error {
                    close(
                        socket,
                        e.ws_close_code(),
                        "error, message included in previous frame",
                    )
                    .await;
                    return "closed after an error";
                }
            }
        }
    }
}

async fn ws_route(
    State(st): State<Arc<AppState>>,
    slot: Option<axum::Extension<Arc<ConnSlot>>>,
    ws: Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>,
) -> Response {
    match ws {
        Ok(ws) => {
            let max = st.cfg.max_request_bytes;
            // The session task runs in the connection's span (peer address), and holds the
            // connection's slot in the limits until it ends.
            let span = tracing::Span::current();
            let slot = slot.map(|s| s.0);
            // A websocket is never closed to make room, and its bytes are released per
            // message.
            let busy = slot.as_ref().map(|s| s.info.busy());
            let bytes = slot.as_ref().map(|s| s.bytes.clone());
            if let Some(b) = &bytes {
                b.release_explicitly();
            }
            ws.max_message_size(max)
                .max_frame_size(max)
                .on_upgrade(move |socket| {
                    async move {
                        let _slot = slot;
                        let _busy = busy;
                        ws_session(socket, st, bytes).await
                    }
                    .instrument(span)
                })
        }
        Err(_) => json_error(
            StatusCode::BAD_REQUEST,
            "this is a policy server: connect a websocket to / (openpi protocol) or POST /act \
             (OpenVLA-OFT json_numpy)",
        ),
    }
}

fn json_error(status: StatusCode, msg: &str) -> Response {
    (
        status,
        [(header::CONTENT_TYPE, "application/json")],
        serde_json::json!({ "error": msg }).to_string(),
    )
        .into_response()
}

fn serve_error(st: &AppState, e: &ServeError) -> Response {
    count_error(st, e);
    let status = StatusCode::from_u16(e.http_status()).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
    json_error(status, &e.to_string())
}

async fn read_body(st: &AppState, req: Request<Body>) -> Result<Bytes, ServeError> {
    let max = st.cfg.max_request_bytes;
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > max as u64) {
        return Err(ServeError::TooLarge(format!(
            "body is limited to {max} bytes"
        )));
    }
    match tokio::time::timeout(
        st.cfg.idle_timeout,
        axum::body::to_bytes(req.into_body(), max),
    )
    .await
    {
        Err(_) => Err(ServeError::Bad(BadRequest::new(
            "timed out reading the request body".to_string(),
        ))),
        Ok(Err(e)) => {
            if let Some(full) = crate::conn::buffer_full(&e) {
                return Err(ServeError::Busy(full.to_string()));
            }
            let mut src: Option<&(dyn std::error::Error + 'static)> = Some(&e);
            while let Some(s) = src {
                if s.is::<http_body_util::LengthLimitError>() {
                    return Err(ServeError::TooLarge(format!(
                        "body is limited to {max} bytes"
                    )));
                }
                src = s.source();
            }
            Err(ServeError::Bad(BadRequest::new(format!(
                "could not read the body: {e}"
            ))))
        }
        Ok(Ok(b)) => Ok(b),
    }
}

/// OpenVLA-OFT `POST /act`.
async fn act_route(State(st): State<Arc<AppState>>, req: Request<Body>) -> Response {
    let _inflight = Inflight::new(&st.stats);
    match act(&st, req).await {
        Ok(r) => r,
        Err(e) => serve_error(&st, &e),
    }
}

/// Counts an open websocket session (also when its task is dropped midway).
struct WsActive<'a>(&'a Stats);

impl<'a> WsActive<'a> {
    fn new(s: &'a Stats) -> Self {
        s.ws_active.fetch_add(1, Ordering::Relaxed);
        Self(s)
    }
}

impl Drop for WsActive<'_> {
    fn drop(&mut self) {
        self.0.ws_active.fetch_sub(1, Ordering::Relaxed);
    }
}

/// Counts a `POST /act` in flight, also when the request future is dropped midway.
struct Inflight<'a>(&'a Stats);

impl<'a> Inflight<'a> {
    fn new(s: &'a Stats) -> Self {
        s.http_inflight.fetch_add(1, Ordering::Relaxed);
        Self(s)
    }
}

impl Drop for Inflight<'_> {
    fn drop(&mut self) {
        self.0.http_inflight.fetch_sub(1, Ordering::Relaxed);
    }
}

async fn act(st: &AppState, req: Request<Body>) -> Result<Response, ServeError> {
    let json_ct = json_content_type(req.headers());
    // The body is read (bounded) first so that an oversized one is a 413 either way.
    let body = read_body(st, req).await?;
    if !json_ct {
        return Err(ServeError::UnsupportedMediaType(
            "POST /act needs Content-Type: application/json".into(),
        ));
    }
    json_budget(&body)?;
    let mut json: serde_json::Value = serde_json::from_slice(&body)
        .map_err(|e| BadRequest::new(format!("body is not valid JSON: {e}")))?;
    // OFT's "double-encoded" form: {"encoded": "<json_numpy string>"}, answered the same way.
    let double = match &json {
        serde_json::Value::Object(o) if o.len() == 1 && o.contains_key("encoded") => {
            match &o["encoded"] {
                serde_json::Value::String(s) => {
                    json_budget(s.as_bytes())?;
                    let inner = serde_json::from_str(s).map_err(|e| {
                        BadRequest::new(format!("`encoded` is not valid JSON: {e}"))
                    })?;
                    json = inner;
                    true
                }
                _ => return Err(BadRequest::new("`encoded` must be a string".into()).into()),
            }
        }
        _ => false,
    };
    let map = as_map(wire::from_json(json)?)?;
    let req = obs::parse_request(&map, &st.meta, st.limits())?;
    let tokens = st.prompt_tokens(&req.obs.prompt)?;
    // A request without `session_id` is stateless: its history is its own state (or the
    // explicit history it sent), so anonymous clients cannot advance each other's window.
    let input = match req.session_id.clone() {
        Some(sid) => st.with_session(&sid, |h| obs::to_input(req, h)),
        None => obs::to_input(req, &mut History::new(st.meta.history)),
    };
    let out = st.batcher.submit(input, tokens).await?;
    let a = st.meta.action_dim;
    let list: Vec<serde_json::Value> = out
        .actions
        .iter()
        .map(|row| wire::json_numpy_f32(row, &[a]))
        .collect();
    let list = serde_json::Value::Array(list);
    let body = if double {
        serde_json::Value::String(list.to_string()).to_string()
    } else {
        list.to_string()
    };
    Ok((
        StatusCode::OK,
        [(header::CONTENT_TYPE, "application/json")],
        body,
    )
        .into_response())
}

fn router(st: Arc<AppState>) -> Router {
    Router::new()
        .route("/", get(ws_route))
        .route("/act", post(act_route))
        .route(
            "/stats",
            get(|State(st): State<Arc<AppState>>| async move { axum::Json(st.snapshot()) }),
        )
        .route(
            "/metadata",
            get(|State(st): State<Arc<AppState>>| async move { axum::Json(st.meta.clone()) }),
        )
        // Everything above needs the token (when one is set) and an allowed `Origin` (when
        // the request carries one); `/healthz` below stays open.
        .route_layer(axum::middleware::from_fn_with_state(st.clone(), guard))
        .route("/healthz", get(|| async { "OK\n" }))
        .fallback(|| async { json_error(StatusCode::NOT_FOUND, "no such endpoint") })
        .with_state(st)
        .layer(axum::middleware::from_fn(mark_busy))
}

/// Marks the connection busy while a request is handled: it is not closed to make room.
async fn mark_busy(
    slot: Option<axum::Extension<Arc<ConnSlot>>>,
    req: Request<Body>,
    next: axum::middleware::Next,
) -> Response {
    let _busy = slot.as_ref().map(|s| s.0.info.busy());
    next.run(req).await
}

/// Compares without an early exit on the first differing byte.
fn same_secret(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The token a request presents: `Authorization: Bearer T` / `Api-Key T`, or `?token=T`.
fn presented_token<B>(req: &Request<B>) -> Option<String> {
    if let Some(v) = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
    {
        let v = v.trim();
        if let Some((scheme, tok)) = v.split_once(' ') {
            if scheme.eq_ignore_ascii_case("bearer") || scheme.eq_ignore_ascii_case("api-key") {
                return Some(tok.trim().to_string());
            }
        }
    }
    req.uri().query().and_then(|q| {
        q.split('&')
            .find_map(|kv| kv.strip_prefix("token="))
            .map(str::to_string)
    })
}

/// Access control in front of every endpoint but `/healthz`: the `Origin` allow-list, then
/// the token.
async fn guard(
    State(st): State<Arc<AppState>>,
    req: Request<Body>,
    next: axum::middleware::Next,
) -> Response {
    if let Some(origin) = req.headers().get(header::ORIGIN) {
        let ok = origin
            .to_str()
            .is_ok_and(|o| st.cfg.allow_origins.iter().any(|a| a == o));
        if !ok {
            tracing::warn!(?origin, path = %req.uri().path(), "refused a request from a disallowed origin");
            return json_error(StatusCode::FORBIDDEN, "origin not allowed");
        }
    }
    if let Some(want) = &st.cfg.auth_token {
        let ok = presented_token(&req).is_some_and(|t| same_secret(t.as_bytes(), want.as_bytes()));
        if !ok {
            tracing::warn!(path = %req.uri().path(), "refused a request without a valid token");
            return (
                StatusCode::UNAUTHORIZED,
                [
                    (header::CONTENT_TYPE, "application/json"),
                    (header::WWW_AUTHENTICATE, "Bearer"),
                ],
                serde_json::json!({ "error": "missing or wrong auth token" }).to_string(),
            )
                .into_response();
        }
    }
    next.run(req).await
}

/// Depth and value limits of `POST /act` bodies (the msgpack path's [`DecodeLimits`]).
const JSON_MAX_DEPTH: usize = 32;
const JSON_MAX_VALUES: usize = 262_144;

/// Refuses JSON nested deeper than [`JSON_MAX_DEPTH`] or with more than
/// [`JSON_MAX_VALUES`] values (containers + separators, an upper bound) before any of it is
/// parsed. Syntax is left to the parser.
fn json_budget(b: &[u8]) -> Result<(), BadRequest> {
    let (mut depth, mut values, mut in_str, mut esc) = (0usize, 1usize, false, false);
    for &c in b {
        if in_str {
            match (esc, c) {
                (true, _) => esc = false,
                (false, b'\\') => esc = true,
                (false, b'"') => in_str = false,
                _ => {}
            }
            continue;
        }
        match c {
            b'"' => in_str = true,
            b'[' | b'{' => {
                depth += 1;
                values += 1;
                if depth > JSON_MAX_DEPTH {
                    return Err(BadRequest::new(format!(
                        "JSON nesting deeper than {JSON_MAX_DEPTH}"
                    )));
                }
            }
            b']' | b'}' => depth = depth.saturating_sub(1),
            b',' => values += 1,
            _ => {}
        }
        if values > JSON_MAX_VALUES {
            return Err(BadRequest::new(format!(
                "JSON body has more than {JSON_MAX_VALUES} values"
            )));
        }
    }
    Ok(())
}

/// `POST /act` needs `Content-Type: application/json` (parameters such as a charset allowed).
fn json_content_type(headers: &axum::http::HeaderMap) -> bool {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split(';').next())
        .is_some_and(|m| m.trim().eq_ignore_ascii_case("application/json"))
}

/// A listener on `host:port` (port 0: any free port); the error names the address.
pub async fn bind(host: &str, port: u16) -> anyhow::Result<TcpListener> {
    TcpListener::bind((host, port))
        .await
        .with_context(|| format!("cannot listen on {host}:{port}"))
}

/// [`serve`] on `host:port` from synchronous code, on a tokio runtime of its own;
/// `on_listening` is told the bound address before the first connection is accepted.
pub fn serve_blocking(
    runner: Arc<dyn PolicyRunner>,
    cfg: ServerConfig,
    host: &str,
    port: u16,
    on_listening: impl FnOnce(SocketAddr),
) -> anyhow::Result<()> {
    tokio::runtime::Runtime::new()?.block_on(async move {
        let listener = bind(host, port).await?;
        on_listening(listener.local_addr()?);
        serve(runner, cfg, listener).await
    })
}

/// Serves until the process ends. See [`serve_with_shutdown`].
pub async fn serve(
    runner: Arc<dyn PolicyRunner>,
    cfg: ServerConfig,
    listener: TcpListener,
) -> anyhow::Result<()> {
    serve_with_shutdown(runner, cfg, listener, std::future::pending()).await
}

/// Serves until `shutdown` completes, then stops accepting, closes websockets with 1001,
/// lets in-flight HTTP requests finish and returns (after at most `cfg.shutdown_grace`).
pub async fn serve_with_shutdown<F>(
    runner: Arc<dyn PolicyRunner>,
    cfg: ServerConfig,
    listener: TcpListener,
    shutdown: F,
) -> anyhow::Result<()>
where
    F: Future<Output = ()> + Send,
{
    cfg.validate()?;
    let meta = runner.metadata();
    meta.validate()?;
    let stats = Arc::new(Stats::default());
    let batcher = Batcher::spawn(
        runner.clone(),
        meta.clone(),
        stats.clone(),
        cfg.batch_wait,
        cfg.max_batch,
        cfg.max_queue,
    );
    let (sd_tx, sd_rx) = watch::channel(false);
    let (alive_tx, mut alive_rx) = mpsc::channel::<()>(1);
    let st = Arc::new(AppState {
        metadata_frame: metadata_frame(&meta, &cfg)?.into(),
        meta,
        runner,
        cfg: cfg.clone(),
        batcher,
        stats: stats.clone(),
        sessions: Mutex::new(Sessions {
            map: HashMap::new(),
            clock: 0,
        }),
        conns: Arc::new(Conns::default()),
        budget: ByteBudget::new(cfg.max_buffered_bytes),
        shutdown: sd_rx.clone(),
        _alive: alive_tx,
    });
    let app = router(st.clone());
    let conns = st.conns.clone();
    let budget = st.budget.clone();
    drop(st);
    let healthz_only = Router::new()
        .route("/healthz", get(|| async { "OK\n" }))
        .fallback(|| async {
            json_error(
                StatusCode::SERVICE_UNAVAILABLE,
                "connection limit reached, try again later",
            )
        });
    tracing::info!(addr = ?listener.local_addr().ok(), "pearl-serve listening");
    if cfg.auth_token.is_none() && listener.local_addr().is_ok_and(|a| !a.ip().is_loopback()) {
        tracing::warn!(
            "listening on a non-loopback address without an auth token: anyone who can reach \
             it can drive the robot policy (set --auth-token or PEARL_AUTH_TOKEN)"
        );
    }
    tokio::pin!(shutdown);
    loop {
        let (stream, peer) = tokio::select! {
            _ = &mut shutdown => break,
            acc = listener.accept() => match acc {
                Ok(x) => x,
                Err(e) => {
                    // Out of file descriptors and the like: back off instead of spinning.
                    tracing::warn!("accept failed: {e}");
                    tokio::time::sleep(std::time::Duration::from_millis(20)).await;
                    continue;
                }
            },
        };
        let Some(slot) = conns.admit(&cfg, &budget, peer) else {
            continue;
        };
        let full = slot.healthz_only();
        let slot = Arc::new(slot);
        stats.http_connections.fetch_add(1, Ordering::Relaxed);
        let _ = stream.set_nodelay(true);
        let stream = Metered::new(stream, slot.bytes.clone());
        // The slot travels with each request so that a websocket keeps it until it ends.
        let router = if full { &healthz_only } else { &app };
        let svc = TowerToHyperService::new(tower_layer::Layer::layer(
            &axum::Extension(slot.clone()),
            router.clone(),
        ));
        let mut sd = sd_rx.clone();
        let head_timeout = cfg.header_read_timeout.min(cfg.idle_timeout);
        let grace = cfg.shutdown_grace;
        let span = tracing::debug_span!("conn", %peer);
        tokio::spawn(
            async move {
                let info = slot.info.clone();
                let _slot = slot;
                tracing::debug!("connection opened");
                let mut b = hyper::server::conn::http1::Builder::new();
                // hyper starts this timer when the connection opens and again after each
                // answer: it bounds the first request and idle keep-alive alike.
                b.timer(TokioTimer::new())
                    .header_read_timeout(head_timeout)
                    .keep_alive(!full);
                let conn = b
                    .serve_connection(TokioIo::new(stream), svc)
                    .with_upgrades();
                tokio::pin!(conn);
                let r = tokio::select! {
                    r = conn.as_mut() => r,
                    // Idle, and its place is needed by a new connection: closed (dropped).
                    _ = info.evict.notified() => {
                        tracing::debug!("idle connection closed to make room");
                        Ok(())
                    }
                    _ = stopped(&mut sd) => {
                        conn.as_mut().graceful_shutdown();
                        tokio::time::timeout(grace, conn).await.unwrap_or(Ok(()))
                    }
                };
                match r {
                    Ok(()) => tracing::debug!("connection closed or upgraded"),
                    Err(e) => tracing::debug!(error = %e, "connection error"),
                }
            }
            .instrument(span),
        );
    }
    let _ = sd_tx.send(true);
    drop(app);
    let _ = tokio::time::timeout(cfg.shutdown_grace, alive_rx.recv()).await;
    Ok(())
}

/// A server running on a background task (handy for tests and for embedding).
pub struct ServerHandle {
    pub addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    join: tokio::task::JoinHandle<anyhow::Result<()>>,
}

impl ServerHandle {
    /// Stops the server and waits for it to finish.
    pub async fn shutdown(mut self) -> anyhow::Result<()> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        (&mut self.join).await?
    }
}

/// Starts [`serve_with_shutdown`] on a background task; stop it with
/// [`ServerHandle::shutdown`] (dropping the handle also stops it).
pub fn spawn(
    runner: Arc<dyn PolicyRunner>,
    cfg: ServerConfig,
    listener: TcpListener,
) -> anyhow::Result<ServerHandle> {
    cfg.validate()?;
    runner.metadata().validate()?;
    let addr = listener.local_addr()?;
    let (tx, rx) = oneshot::channel::<()>();
    let join = tokio::spawn(serve_with_shutdown(runner, cfg, listener, async move {
        let _ = rx.await;
    }));
    Ok(ServerHandle {
        addr,
        stop: Some(tx),
        join,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sessions_evict_least_recently_used() {
        let mut s = Sessions {
            map: HashMap::new(),
            clock: 0,
        };
        s.get("a", 2, 3).step(&[1.0], None);
        s.get("b", 2, 3).step(&[2.0], None);
        s.get("a", 2, 3); // touch a: b is now the oldest
        s.get("c", 2, 3).step(&[3.0], None);
        assert_eq!(s.map.len(), 2);
        assert!(s.map.contains_key("a") && s.map.contains_key("c"));
        assert_eq!(s.get("a", 2, 3).len(), 3);
        assert!(s.get("b", 2, 3).is_empty());
    }

    #[test]
    fn metadata_frame_decodes() {
        let meta = ServerMetadata::libero("m");
        let b = metadata_frame(&meta, &ServerConfig::default()).unwrap();
        let Value::Map(m) = msgpack::decode(&b, DecodeLimits::default()).unwrap() else {
            panic!("not a map")
        };
        assert_eq!(m.len(), 13);
        assert!(m.iter().all(|(k, _)| matches!(k, Value::String(_))));
        let get = |k: &str| &m.iter().find(|(x, _)| x.as_str() == Some(k)).unwrap().1;
        assert_eq!(get("image_size").as_u64(), Some(224));
        assert_eq!(get("model").as_str(), Some("m"));
        assert_eq!(get("protocol").as_str(), Some("openpi-websocket"));
        assert_eq!(get("max_prompt_tokens").as_u64(), Some(256));
        assert_eq!(get("observation_keys").as_array().map(|a| a.len()), Some(4));
    }
}
