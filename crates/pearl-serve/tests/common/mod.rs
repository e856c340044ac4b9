//! Shared test helpers: a mock policy whose actions expose what it was given, an openpi-style
//! client (msgpack built with `rmpv`, independent of the server's encoder) and a raw HTTP
//! client.
#![allow(dead_code)]

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use pearl_serve::{PolicyInput, PolicyRunner, ServerConfig, ServerHandle, ServerMetadata};
use rmpv::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;

pub const H: usize = 8;
pub const A: usize = 7;
pub const P: usize = 4;
pub const STATE_DIM: usize = 8;
pub const IMG: usize = 16;

/// Every action row `t` of an item is
/// `[mean(state), mean(history[t % P]), n_images, mean(image0), mean(image1), prompt.len(), t]`.
/// Prompt `"panic"` panics, `"fail"` returns an error; `sleep` is added per batch.
pub struct Mock {
    pub sleep: Duration,
    pub calls: AtomicUsize,
    pub items: AtomicUsize,
    pub max_batch: AtomicUsize,
}

impl Mock {
    pub fn new(sleep_ms: u64) -> Arc<Self> {
        Arc::new(Self {
            sleep: Duration::from_millis(sleep_ms),
            calls: AtomicUsize::new(0),
            items: AtomicUsize::new(0),
            max_batch: AtomicUsize::new(0),
        })
    }
}

pub fn mean(v: &[f32]) -> f32 {
    v.iter().sum::<f32>() / v.len() as f32
}

pub fn mean_u8(v: &[u8]) -> f32 {
    v.iter().map(|&x| x as f64).sum::<f64>() as f32 / v.len() as f32
}

pub fn metadata() -> ServerMetadata {
    ServerMetadata {
        action_horizon: H,
        action_dim: A,
        k: 2,
        state_dim: STATE_DIM,
        history: P,
        image_size: IMG,
        cameras: vec!["image".into(), "wrist_image".into()],
        model: "mock".into(),
    }
}

impl PolicyRunner for Mock {
    fn metadata(&self) -> ServerMetadata {
        metadata()
    }

    fn infer_batch(&self, batch: &[PolicyInput]) -> anyhow::Result<Vec<Vec<Vec<f32>>>> {
        self.calls.fetch_add(1, Ordering::SeqCst);
        self.items.fetch_add(batch.len(), Ordering::SeqCst);
        self.max_batch.fetch_max(batch.len(), Ordering::SeqCst);
        if !self.sleep.is_zero() {
            std::thread::sleep(self.sleep);
        }
        let mut out = Vec::new();
        for x in batch {
            if x.prompt == "panic" {
                panic!("mock policy panics on request");
            }
            if x.prompt == "fail" {
                anyhow::bail!("mock policy refuses");
            }
            assert_eq!(x.history.len(), P);
            assert_eq!(x.history[P - 1], x.state);
            for im in &x.images {
                assert_eq!(
                    (im.height, im.width, im.data.len()),
                    (IMG, IMG, IMG * IMG * 3)
                );
            }
            out.push(
                (0..H)
                    .map(|t| {
                        vec![
                            mean(&x.state),
                            mean(&x.history[t % P]),
                            x.images.len() as f32,
                            mean_u8(&x.images[0].data),
                            mean_u8(&x.images[1].data),
                            x.prompt.len() as f32,
                            t as f32,
                        ]
                    })
                    .collect(),
            );
        }
        Ok(out)
    }
}

pub fn test_config() -> ServerConfig {
    ServerConfig {
        max_request_bytes: 1 << 20,
        idle_timeout: Duration::from_secs(5),
        batch_wait: Duration::from_millis(2),
        max_batch: 8,
        max_image_side: 512,
        ..ServerConfig::default()
    }
}

pub async fn start(runner: Arc<dyn PolicyRunner>, cfg: ServerConfig) -> ServerHandle {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    pearl_serve::spawn(runner, cfg, listener).unwrap()
}

// ---------- msgpack (openpi msgpack_numpy layout, built with rmpv) ----------

pub fn s(x: &str) -> Value {
    Value::String(x.into())
}

/// `msgpack_numpy.pack_array`: bin keys, str dtype, array shape.
pub fn nd(dtype: &str, shape: &[usize], data: Vec<u8>) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), s(dtype)),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

pub fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

pub fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

pub fn image(side: usize, value: u8) -> Value {
    nd("|u1", &[side, side, 3], vec![value; side * side * 3])
}

/// The observation openpi's LIBERO example sends (224 px images, float64 state).
pub fn libero_obs(state: &[f64], prompt: &str, img: u8, wrist: u8) -> Vec<(Value, Value)> {
    vec![
        (s("observation/image"), image(224, img)),
        (s("observation/wrist_image"), image(224, wrist)),
        (
            s("observation/state"),
            nd("<f8", &[state.len()], f64_bytes(state)),
        ),
        (s("prompt"), s(prompt)),
    ]
}

pub fn pack(v: &Value) -> Vec<u8> {
    let mut buf = Vec::new();
    rmpv::encode::write_value(&mut buf, v).unwrap();
    buf
}

pub fn unpack(b: &[u8]) -> Value {
    let mut r = b;
    let v = rmpv::decode::read_value(&mut r).unwrap();
    assert!(r.is_empty(), "trailing bytes");
    v
}

pub fn get<'a>(v: &'a Value, key: &str) -> Option<&'a Value> {
    v.as_map()?.iter().find_map(|(k, x)| {
        let kk = match k {
            Value::String(s) => s.as_str(),
            Value::Binary(b) => std::str::from_utf8(b).ok(),
            _ => None,
        };
        (kk == Some(key)).then_some(x)
    })
}

/// Decodes an openpi `actions` ndarray (`<f4`, H x A).
pub fn actions_of(reply: &Value) -> Vec<Vec<f32>> {
    let a = get(reply, "actions").expect("actions");
    assert_eq!(get(a, "dtype").and_then(|d| d.as_str()), Some("<f4"));
    let shape: Vec<u64> = get(a, "shape")
        .and_then(|s| s.as_array())
        .unwrap()
        .iter()
        .map(|d| d.as_u64().unwrap())
        .collect();
    assert_eq!(shape, vec![H as u64, A as u64]);
    let data = match get(a, "data") {
        Some(Value::Binary(b)) => b.clone(),
        other => panic!("data not bin: {other:?}"),
    };
    data.chunks(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect::<Vec<_>>()
        .chunks(A)
        .map(|r| r.to_vec())
        .collect()
}

// ---------- websocket client ----------

pub type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<TcpStream>>;

/// Connects and returns the socket and the decoded metadata frame.
pub async fn connect(addr: std::net::SocketAddr) -> (Ws, Value) {
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}/"))
        .await
        .unwrap();
    let meta = match recv(&mut ws).await {
        Message::Binary(b) => unpack(&b),
        other => panic!("expected a binary metadata frame, got {other:?}"),
    };
    (ws, meta)
}

pub async fn recv(ws: &mut Ws) -> Message {
    tokio::time::timeout(Duration::from_secs(5), ws.next())
        .await
        .expect("no reply within 5 s")
        .expect("stream ended")
        .expect("websocket error")
}

/// Sends one request and returns the decoded reply (panics on an error frame).
pub async fn infer(ws: &mut Ws, obs: Vec<(Value, Value)>) -> Value {
    ws.send(Message::Binary(pack(&Value::Map(obs)).into()))
        .await
        .unwrap();
    match recv(ws).await {
        Message::Binary(b) => unpack(&b),
        other => panic!("expected a binary reply, got {other:?}"),
    }
}

/// What the server answered to one frame: a reply, an error text (and whether a close
/// followed, with its code), or a close without text.
#[derive(Debug)]
pub enum Outcome {
    Reply(Value),
    Error { text: String, close: Option<u16> },
    Closed(Option<u16>),
}

pub async fn send_raw(ws: &mut Ws, msg: Message) -> Outcome {
    if ws.send(msg).await.is_err() {
        return Outcome::Closed(None);
    }
    let first = tokio::time::timeout(Duration::from_secs(5), ws.next())
        .await
        .expect("no answer within 5 s");
    match first {
        Some(Ok(Message::Binary(b))) => Outcome::Reply(unpack(&b)),
        Some(Ok(Message::Text(t))) => {
            // With the default config a close follows; peek briefly.
            let close = match tokio::time::timeout(Duration::from_millis(500), ws.next()).await {
                Ok(Some(Ok(Message::Close(Some(f))))) => Some(u16::from(f.code)),
                Ok(Some(Ok(Message::Close(None)))) => Some(1005),
                _ => None,
            };
            Outcome::Error {
                text: t.to_string(),
                close,
            }
        }
        Some(Ok(Message::Close(f))) => Outcome::Closed(f.map(|f| u16::from(f.code))),
        Some(Ok(other)) => panic!("unexpected frame {other:?}"),
        Some(Err(_)) | None => Outcome::Closed(None),
    }
}

// ---------- raw HTTP/1.1 client ----------

/// One request over a fresh connection; returns (status, body).
pub async fn http(
    addr: std::net::SocketAddr,
    method: &str,
    path: &str,
    body: &[u8],
) -> (u16, String) {
    let head = format!(
        "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n\
         Content-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    http_raw(addr, &[head.as_bytes(), body].concat()).await
}

pub async fn http_raw(addr: std::net::SocketAddr, bytes: &[u8]) -> (u16, String) {
    let mut sock = TcpStream::connect(addr).await.unwrap();
    // The server may answer (e.g. 413) and close before reading everything we send.
    let _ = sock.write_all(bytes).await;
    let mut out = Vec::new();
    let _ = tokio::time::timeout(Duration::from_secs(5), sock.read_to_end(&mut out))
        .await
        .expect("no HTTP answer within 5 s");
    let text = String::from_utf8_lossy(&out).to_string();
    let status = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = text
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_string())
        .unwrap_or_default();
    (status, body)
}

pub async fn stats(addr: std::net::SocketAddr) -> pearl_serve::StatsSnapshot {
    let (code, body) = http(addr, "GET", "/stats", b"").await;
    assert_eq!(code, 200, "{body}");
    serde_json::from_str(&body).unwrap()
}

// ---------- json_numpy ----------

pub fn jnp(dtype: &str, shape: &[usize], data: &[u8]) -> serde_json::Value {
    use base64::Engine as _;
    serde_json::json!({
        "__numpy__": base64::engine::general_purpose::STANDARD.encode(data),
        "dtype": dtype,
        "shape": shape,
    })
}

pub fn jnp_image(side: usize, value: u8) -> serde_json::Value {
    jnp("|u1", &[side, side, 3], &vec![value; side * side * 3])
}

/// Decodes OFT's reply: a JSON list of H json_numpy arrays of A floats.
pub fn oft_actions(body: &str) -> Vec<Vec<f32>> {
    use base64::Engine as _;
    let v: serde_json::Value = serde_json::from_str(body).unwrap();
    v.as_array()
        .expect("a list")
        .iter()
        .map(|a| {
            assert_eq!(a["dtype"], "<f4");
            assert_eq!(a["shape"], serde_json::json!([A]));
            let b = base64::engine::general_purpose::STANDARD
                .decode(a["__numpy__"].as_str().unwrap())
                .unwrap();
            b.chunks(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        })
        .collect()
}
