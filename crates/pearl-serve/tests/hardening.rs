//! Hardening: non-finite actions, access control (token, `Origin`), `/act` content type and
//! JSON element budget, connection limits, prompt cost (token cap, length buckets), stateless
//! anonymous `/act`, the buffered-bytes bound. Loopback only, each case bounded by the
//! helpers' 5 s timeouts.

mod common;

use std::sync::Arc;
use std::time::{Duration, Instant};

use common::*;
use pearl_serve::{PolicyInput, PolicyRunner, ServerConfig, ServerMetadata};
use serde_json::json;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;

/// [`Mock`], except that prompt `"nan"` / `"inf"` puts a NaN / +Inf into the chunk.
struct NonFinite(Arc<Mock>);

impl PolicyRunner for NonFinite {
    fn metadata(&self) -> ServerMetadata {
        self.0.metadata()
    }

    fn infer_batch(&self, batch: &[PolicyInput]) -> anyhow::Result<Vec<Vec<Vec<f32>>>> {
        let mut out = self.0.infer_batch(batch)?;
        for (x, chunk) in batch.iter().zip(&mut out) {
            match x.prompt.as_str() {
                "nan" => chunk[H - 1][A - 1] = f32::NAN,
                "inf" => chunk[0][2] = f32::INFINITY,
                _ => {}
            }
        }
        Ok(out)
    }
}

fn oft_body(instruction: &str) -> serde_json::Value {
    let state = [0.5f32; STATE_DIM];
    json!({
        "full_image": jnp_image(224, 10),
        "wrist_image": jnp_image(224, 20),
        "state": jnp("<f4", &[STATE_DIM], &f32_bytes(&state)),
        "instruction": instruction,
    })
}

fn post_act(token_header: &str, content_type: &str, body: &[u8]) -> Vec<u8> {
    let head = format!(
        "POST /act HTTP/1.1\r\nHost: 127.0.0.1\r\n{token_header}{content_type}\
         Content-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    [head.as_bytes(), body].concat()
}

/// A websocket handshake with extra headers; `Err(status)` when refused.
async fn ws_with(
    addr: std::net::SocketAddr,
    path: &str,
    headers: &[(&str, &str)],
) -> Result<Ws, u16> {
    let mut req = format!("ws://{addr}{path}").into_client_request().unwrap();
    for (k, v) in headers {
        use tokio_tungstenite::tungstenite::http::{HeaderName, HeaderValue};
        req.headers_mut().insert(
            HeaderName::from_bytes(k.as_bytes()).unwrap(),
            HeaderValue::from_str(v).unwrap(),
        );
    }
    let r = tokio::time::timeout(
        Duration::from_secs(5),
        tokio_tungstenite::connect_async(req),
    )
    .await
    .expect("no handshake answer within 5 s");
    match r {
        Ok((mut ws, _)) => {
            // The metadata frame.
            assert!(matches!(recv(&mut ws).await, Message::Binary(_)));
            Ok(ws)
        }
        Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => Err(resp.status().as_u16()),
        Err(e) => panic!("handshake failed: {e}"),
    }
}

#[tokio::test]
async fn non_finite_actions_are_refused() {
    let srv = start(Arc::new(NonFinite(Mock::new(0))), test_config()).await;
    // Websocket: an error text frame, then close 1011 (the policy-error mapping).
    for prompt in ["nan", "inf"] {
        let (mut ws, _) = connect(srv.addr).await;
        let state = [0.5; STATE_DIM];
        let msg = Message::Binary(pack(&rmpv::Value::Map(libero_obs(&state, prompt, 1, 2))).into());
        match send_raw(&mut ws, msg).await {
            Outcome::Error { text, close } => {
                assert!(text.contains("non-finite"), "{text}");
                assert_eq!(close, Some(1011));
            }
            other => panic!("{prompt}: expected an error frame, got {other:?}"),
        }
    }
    // HTTP: 500 for the bad chunk; a finite one still answers.
    let (c, b) = http(
        srv.addr,
        "POST",
        "/act",
        oft_body("nan").to_string().as_bytes(),
    )
    .await;
    assert_eq!(c, 500, "{b}");
    assert!(b.contains("non-finite"), "{b}");
    let (c, b) = http(
        srv.addr,
        "POST",
        "/act",
        oft_body("ok").to_string().as_bytes(),
    )
    .await;
    assert_eq!(c, 200, "{b}");
    assert!(oft_actions(&b).iter().flatten().all(|v| v.is_finite()));
    assert_eq!(stats(srv.addr).await.policy_errors, 3);
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn auth_token_is_required_except_for_healthz() {
    let cfg = ServerConfig {
        auth_token: Some("s3cret".into()),
        ..test_config()
    };
    let srv = start(Mock::new(0), cfg).await;
    let body = oft_body("go").to_string();
    let ct = "Content-Type: application/json\r\n";

    let (c, _) = http(srv.addr, "GET", "/healthz", b"").await;
    assert_eq!(c, 200);
    for path in ["/stats", "/metadata"] {
        let (c, b) = http(srv.addr, "GET", path, b"").await;
        assert_eq!(c, 401, "{path}: {b}");
    }
    for auth in [
        "",
        "Authorization: Bearer nope\r\n",
        "Authorization: s3cret\r\n",
    ] {
        let (c, b) = http_raw(srv.addr, &post_act(auth, ct, body.as_bytes())).await;
        assert_eq!(c, 401, "{auth:?}: {b}");
    }
    for auth in [
        "Authorization: Bearer s3cret\r\n",
        "Authorization: Api-Key s3cret\r\n",
    ] {
        let (c, b) = http_raw(srv.addr, &post_act(auth, ct, body.as_bytes())).await;
        assert_eq!(c, 200, "{auth:?}: {b}");
    }
    let (c, b) = http_raw(
        srv.addr,
        b"GET /stats?token=s3cret HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
    )
    .await;
    assert_eq!(c, 200, "{b}");

    // Websocket upgrade: refused without (or with a wrong) token.
    assert_eq!(ws_with(srv.addr, "/", &[]).await.err(), Some(401));
    assert_eq!(ws_with(srv.addr, "/?token=x", &[]).await.err(), Some(401));
    // openpi-client's api_key form, a bearer token, and the query form all work.
    let state = [0.5; STATE_DIM];
    for (path, hdr) in [
        ("/", Some("Api-Key s3cret")),
        ("/", Some("Bearer s3cret")),
        ("/?token=s3cret", None),
    ] {
        let h: Vec<(&str, &str)> = hdr.map(|v| ("authorization", v)).into_iter().collect();
        let mut ws = ws_with(srv.addr, path, &h)
            .await
            .expect("authorised handshake");
        let reply = infer(&mut ws, libero_obs(&state, "go", 1, 2)).await;
        assert_eq!(actions_of(&reply).len(), H);
    }
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn disallowed_origin_gets_403() {
    let cfg = ServerConfig {
        allow_origins: vec!["http://robot.lab".into()],
        ..test_config()
    };
    let srv = start(Mock::new(0), cfg).await;
    assert_eq!(
        ws_with(srv.addr, "/", &[("origin", "http://evil.example")])
            .await
            .err(),
        Some(403)
    );
    assert!(ws_with(srv.addr, "/", &[("origin", "http://robot.lab")])
        .await
        .is_ok());
    // Non-browser clients send no Origin.
    assert!(ws_with(srv.addr, "/", &[]).await.is_ok());
    // Same for HTTP; /healthz stays open.
    let body = oft_body("go").to_string();
    let raw = post_act(
        "Origin: http://evil.example\r\n",
        "Content-Type: application/json\r\n",
        body.as_bytes(),
    );
    let (c, b) = http_raw(srv.addr, &raw).await;
    assert_eq!(c, 403, "{b}");
    let (c, _) = http_raw(
        srv.addr,
        b"GET /healthz HTTP/1.1\r\nHost: x\r\nOrigin: http://evil.example\r\nConnection: close\r\n\r\n",
    )
    .await;
    assert_eq!(c, 200);
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn act_needs_a_json_content_type() {
    let srv = start(Mock::new(0), test_config()).await;
    let body = oft_body("go").to_string();
    for ct in [
        "",
        "Content-Type: text/plain\r\n",
        "Content-Type: application/msgpack\r\n",
    ] {
        let (c, b) = http_raw(srv.addr, &post_act("", ct, body.as_bytes())).await;
        assert_eq!(c, 415, "{ct:?}: {b}");
    }
    for ct in [
        "Content-Type: application/json\r\n",
        "Content-Type: application/json; charset=utf-8\r\n",
        "Content-Type: Application/JSON;charset=UTF-8\r\n",
    ] {
        let (c, b) = http_raw(srv.addr, &post_act("", ct, body.as_bytes())).await;
        assert_eq!(c, 200, "{ct:?}: {b}");
    }
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn act_json_element_budget() {
    let cfg = ServerConfig {
        max_request_bytes: 16 << 20,
        ..test_config()
    };
    let srv = start(Mock::new(0), cfg).await;
    // 4M zeros (8 MB, within the byte limit): refused by the pre-scan, nothing built.
    let mut zeros = Vec::with_capacity(8 << 20);
    zeros.push(b'[');
    for i in 0..(4usize << 20) {
        if i > 0 {
            zeros.push(b',');
        }
        zeros.push(b'0');
    }
    zeros.push(b']');
    let t0 = Instant::now();
    let (c, b) = http(srv.addr, "POST", "/act", &zeros).await;
    assert_eq!(c, 400, "{b}");
    assert!(b.contains("262144 values"), "{b}");
    assert!(t0.elapsed() < Duration::from_secs(5));
    // Too deep, plain and double-encoded.
    let deep = format!("{}{}", "[".repeat(33), "]".repeat(33));
    let (c, b) = http(srv.addr, "POST", "/act", deep.as_bytes()).await;
    assert_eq!(c, 400, "{b}");
    assert!(b.contains("deeper than 32"), "{b}");
    let wrapped = json!({ "encoded": deep }).to_string();
    let (c, b) = http(srv.addr, "POST", "/act", wrapped.as_bytes()).await;
    assert_eq!(c, 400, "{b}");
    assert!(b.contains("deeper than 32"), "{b}");
    // Brackets and commas inside strings do not count.
    let mut ok = oft_body("[[[[,,,,]]]] \\\" [[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[");
    ok["note"] = json!(",".repeat(300_000));
    let (c, b) = http(srv.addr, "POST", "/act", ok.to_string().as_bytes()).await;
    assert_eq!(c, 200, "{b}");
    srv.shutdown().await.unwrap();
}

// ---------- connections ----------

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// Reads until the server closes the connection; `None` if it is still open after `within`.
async fn read_until_closed(sock: &mut TcpStream, within: Duration) -> Option<String> {
    let mut out = Vec::new();
    match tokio::time::timeout(within, sock.read_to_end(&mut out)).await {
        Ok(_) => Some(String::from_utf8_lossy(&out).to_string()),
        Err(_) => None,
    }
}

/// Retries `POST /act` (fresh connections) until it is answered 200; panics after `within`.
async fn act_eventually(addr: std::net::SocketAddr, within: Duration) -> Duration {
    let t0 = Instant::now();
    let body = oft_body("go").to_string();
    loop {
        let (c, _) = http(addr, "POST", "/act", body.as_bytes()).await;
        if c == 200 {
            return t0.elapsed();
        }
        assert!(
            t0.elapsed() < within,
            "no /act answer within {within:?} (last {c})"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test]
async fn idle_sockets_at_the_cap_do_not_lock_out_clients() {
    let cfg = ServerConfig {
        max_connections: 4,
        header_read_timeout: Duration::from_secs(1),
        ..test_config()
    };
    let srv = start(Mock::new(0), cfg).await;
    let mut idle = Vec::new();
    for _ in 0..4 {
        idle.push(TcpStream::connect(srv.addr).await.unwrap());
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    // At the cap, every new connection closes the oldest idle one (no request in progress):
    // everything answers at once, not after the idle sockets' deadline.
    let t0 = Instant::now();
    let (c, b) = http(srv.addr, "GET", "/healthz", b"").await;
    assert_eq!((c, b.as_str()), (200, "OK\n"));
    let (c, b) = http(srv.addr, "GET", "/stats", b"").await;
    assert_eq!(c, 200, "{b}");
    let waited = act_eventually(srv.addr, Duration::from_secs(4)).await;
    assert!(waited < Duration::from_millis(500), "{waited:?}");
    assert!(
        t0.elapsed() < Duration::from_millis(900),
        "{:?}",
        t0.elapsed()
    );
    // The oldest idle socket made room (the others were closed at the first-request deadline
    // or made room too).
    for mut s in idle {
        assert_eq!(
            read_until_closed(&mut s, Duration::from_secs(2))
                .await
                .as_deref(),
            Some("")
        );
    }
    assert!(stats(srv.addr).await.idle_evictions >= 1);
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn idle_keep_alive_connections_are_closed() {
    let cfg = ServerConfig {
        header_read_timeout: Duration::from_secs(1),
        ..test_config()
    };
    let srv = start(Mock::new(0), cfg).await;
    let mut sock = TcpStream::connect(srv.addr).await.unwrap();
    sock.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .unwrap();
    let t0 = Instant::now();
    let got = read_until_closed(&mut sock, Duration::from_secs(3))
        .await
        .expect("keep-alive connection still open after 3 s");
    assert!(got.starts_with("HTTP/1.1 200"), "{got}");
    assert!(
        t0.elapsed() >= Duration::from_millis(900),
        "{:?}",
        t0.elapsed()
    );
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn websockets_count_toward_the_connection_cap() {
    let cfg = ServerConfig {
        max_connections: 2,
        ..test_config()
    };
    let srv = start(Mock::new(0), cfg).await;
    let (ws1, _) = connect(srv.addr).await;
    let (mut ws2, _) = connect(srv.addr).await;
    tokio::time::sleep(Duration::from_millis(100)).await;
    let (c, _) = http(srv.addr, "GET", "/healthz", b"").await;
    assert_eq!(c, 200);
    let body = oft_body("go").to_string();
    let (c, b) = http(srv.addr, "POST", "/act", body.as_bytes()).await;
    assert_eq!(c, 503, "{b}");
    // The open websockets still work; closing one frees its slot.
    let state = [0.5; STATE_DIM];
    assert_eq!(
        actions_of(&infer(&mut ws2, libero_obs(&state, "go", 1, 2)).await).len(),
        H
    );
    drop(ws1);
    act_eventually(srv.addr, Duration::from_secs(3)).await;
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn per_peer_connection_limit() {
    let cfg = ServerConfig {
        max_connections_per_peer: 2,
        ..test_config()
    };
    let srv = start(Mock::new(0), cfg).await;
    // Two websockets (never closed for room) from 127.0.0.1: a third connection is closed
    // without an answer.
    let (ws1, _) = connect(srv.addr).await;
    let (_ws2, _) = connect(srv.addr).await;
    tokio::time::sleep(Duration::from_millis(100)).await;
    let (c, _) = http(srv.addr, "GET", "/healthz", b"").await;
    assert_eq!(c, 0);
    drop(ws1);
    act_eventually(srv.addr, Duration::from_secs(3)).await;
    // Idle connections of that peer make room for its new ones.
    let _a = TcpStream::connect(srv.addr).await.unwrap();
    tokio::time::sleep(Duration::from_millis(50)).await;
    let (c, b) = http(srv.addr, "GET", "/healthz", b"").await;
    assert_eq!(c, 200, "{b}");
    srv.shutdown().await.unwrap();
}

// ---------- prompt cost ----------

/// [`Mock`], counting one token per whitespace-separated word, and recording the prompts of
/// every batch.
struct Words {
    mock: Arc<Mock>,
    batches: std::sync::Mutex<Vec<Vec<String>>>,
}

impl Words {
    fn new() -> Arc<Self> {
        Arc::new(Self {
            mock: Mock::new(0),
            batches: Default::default(),
        })
    }
}

impl PolicyRunner for Words {
    fn metadata(&self) -> ServerMetadata {
        self.mock.metadata()
    }

    fn infer_batch(&self, batch: &[PolicyInput]) -> anyhow::Result<Vec<Vec<Vec<f32>>>> {
        self.batches
            .lock()
            .unwrap()
            .push(batch.iter().map(|x| x.prompt.clone()).collect());
        self.mock.infer_batch(batch)
    }

    fn prompt_tokens(&self, prompt: &str) -> anyhow::Result<usize> {
        Ok(prompt.split_whitespace().count())
    }
}

#[tokio::test]
async fn prompts_over_max_prompt_tokens_are_refused() {
    let cfg = ServerConfig {
        max_prompt_tokens: 8,
        ..test_config()
    };
    // The runner's count decides: 9 short words (17 bytes) are 9 tokens.
    let srv = start(Words::new(), cfg.clone()).await;
    let state = [0.5; STATE_DIM];
    let long = "a b c d e f g h i";
    let (mut ws, meta) = connect(srv.addr).await;
    assert_eq!(
        get(&meta, "max_prompt_tokens").and_then(|v| v.as_u64()),
        Some(8)
    );
    let msg = Message::Binary(pack(&rmpv::Value::Map(libero_obs(&state, long, 1, 2))).into());
    match send_raw(&mut ws, msg).await {
        Outcome::Error { text, close } => {
            assert!(
                text.contains("9 tokens") && text.contains("--max-prompt-tokens"),
                "{text}"
            );
            assert_eq!(close, Some(1011));
        }
        other => panic!("expected an error frame, got {other:?}"),
    }
    let (c, b) = http(
        srv.addr,
        "POST",
        "/act",
        oft_body(long).to_string().as_bytes(),
    )
    .await;
    assert_eq!(c, 400, "{b}");
    assert!(b.contains("at most 8"), "{b}");
    let ok = "a b c d e f g h";
    let (c, b) = http(
        srv.addr,
        "POST",
        "/act",
        oft_body(ok).to_string().as_bytes(),
    )
    .await;
    assert_eq!(c, 200, "{b}");
    srv.shutdown().await.unwrap();

    // Runners without a tokenizer: one token per 4 bytes (40 bytes: 10 tokens).
    let srv = start(Mock::new(0), cfg).await;
    let (c, b) = http(
        srv.addr,
        "POST",
        "/act",
        oft_body(&"x".repeat(40)).to_string().as_bytes(),
    )
    .await;
    assert_eq!(c, 400, "{b}");
    assert!(b.contains("10 tokens"), "{b}");
    let (c, b) = http(
        srv.addr,
        "POST",
        "/act",
        oft_body(&"x".repeat(32)).to_string().as_bytes(),
    )
    .await;
    assert_eq!(c, 200, "{b}");
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_long_prompt_does_not_pad_short_ones() {
    let cfg = ServerConfig {
        batch_wait: Duration::from_millis(300),
        ..test_config()
    };
    let runner = Words::new();
    let srv = start(runner.clone(), cfg).await;
    // 200 words: bucket 2; "go": bucket 0.
    let long = vec!["word"; 200].join(" ");
    let prompts = [long.as_str(), "go", "go", "go"];
    let mut sockets = Vec::new();
    for _ in &prompts {
        sockets.push(connect(srv.addr).await.0);
    }
    tokio::time::sleep(Duration::from_millis(50)).await;
    let state = [0.5; STATE_DIM];
    let replies =
        futures_util::future::join_all(sockets.iter_mut().zip(prompts).map(|(ws, p)| async move {
            actions_of(&infer(ws, libero_obs(&state, p, 1, 2)).await)
        }))
        .await;
    for (p, a) in prompts.iter().zip(&replies) {
        assert_eq!(a[0][5], p.len() as f32);
    }
    let batches = runner.batches.lock().unwrap().clone();
    let lens: Vec<Vec<usize>> = batches
        .iter()
        .map(|b| b.iter().map(|p| p.len()).collect())
        .collect();
    // Never mixed; the short ones still batch together.
    for b in &lens {
        assert!(b.iter().all(|&l| l == b[0]), "a mixed batch: {lens:?}");
    }
    assert!(lens.contains(&vec![2, 2, 2]), "{lens:?}");
    srv.shutdown().await.unwrap();
}

#[test]
fn prompt_buckets_double() {
    use pearl_serve::batcher::prompt_bucket;
    let b: Vec<u32> = [0, 1, 64, 65, 128, 129, 256, 257, 4096]
        .into_iter()
        .map(prompt_bucket)
        .collect();
    assert_eq!(b, [0, 0, 0, 1, 1, 2, 2, 3, 6]);
}

// ---------- anonymous /act ----------

#[tokio::test]
async fn act_without_session_id_is_stateless() {
    let srv = start(Mock::new(0), test_config()).await;
    let call = |x: f32| {
        let b = json!({
            "full_image": jnp_image(224, 10),
            "wrist_image": jnp_image(224, 20),
            "state": jnp("<f4", &[STATE_DIM], &f32_bytes(&[x; STATE_DIM])),
            "instruction": "go",
        });
        let addr = srv.addr;
        async move {
            let (code, reply) = http(addr, "POST", "/act", b.to_string().as_bytes()).await;
            assert_eq!(code, 200, "{reply}");
            let a = oft_actions(&reply);
            (0..P).map(|t| a[t][1]).collect::<Vec<f32>>()
        }
    };
    // Two anonymous robots interleaved: each window is the request's own state only.
    assert_eq!(call(1.0).await, [1.0; P]);
    assert_eq!(call(2.0).await, [2.0; P]);
    assert_eq!(call(3.0).await, [3.0; P]);
    srv.shutdown().await.unwrap();
}

// ---------- buffered bytes ----------

/// A raw websocket handshake on a fresh connection; returns the socket after the 101 head
/// and the metadata frame were read.
async fn raw_ws(addr: std::net::SocketAddr) -> TcpStream {
    let mut sock = TcpStream::connect(addr).await.unwrap();
    sock.write_all(
        b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
          Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n",
    )
    .await
    .unwrap();
    // Head, then the metadata frame (a binary frame with a 16-bit length).
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    let t0 = Instant::now();
    loop {
        let n = tokio::time::timeout(Duration::from_secs(5), sock.read(&mut buf))
            .await
            .expect("no handshake answer")
            .unwrap();
        assert!(n > 0, "closed during the handshake");
        got.extend_from_slice(&buf[..n]);
        if let Some(i) = got.windows(4).position(|w| w == b"\r\n\r\n") {
            assert!(
                got.starts_with(b"HTTP/1.1 101"),
                "{}",
                String::from_utf8_lossy(&got)
            );
            let f = &got[i + 4..];
            if f.len() >= 4 {
                let len = match f[1] {
                    126 => u16::from_be_bytes([f[2], f[3]]) as usize + 4,
                    l => l as usize + 2,
                };
                if f.len() >= len {
                    return sock;
                }
            }
        }
        assert!(t0.elapsed() < Duration::from_secs(5));
    }
}

/// The head of a masked binary frame of `len` payload bytes (64-bit length).
fn frame_head(len: u64) -> Vec<u8> {
    let mut h = vec![0x82, 0x80 | 127];
    h.extend_from_slice(&len.to_be_bytes());
    h.extend_from_slice(&[1, 2, 3, 4]);
    h
}

#[tokio::test]
async fn buffered_bytes_are_bounded_across_connections() {
    let cfg = ServerConfig {
        max_buffered_bytes: 1 << 20,
        ..test_config()
    };
    let srv = start(Mock::new(0), cfg).await;
    // A holds 700 kB of a 900 kB frame.
    let mut a = raw_ws(srv.addr).await;
    a.write_all(&frame_head(900_000)).await.unwrap();
    a.write_all(&vec![0u8; 700_000]).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let st = stats(srv.addr).await;
    assert!(st.buffered_bytes >= 700_000, "{st:?}");
    // B's partial frame would pass 1 MiB in all: B is closed (an error frame first).
    let mut b = raw_ws(srv.addr).await;
    b.write_all(&frame_head(900_000)).await.unwrap();
    let _ = b.write_all(&vec![0u8; 400_000]).await;
    let got = read_until_closed(&mut b, Duration::from_secs(3))
        .await
        .expect("B still open: the buffered bytes are not bounded");
    // (A reset can swallow the frame; on loopback it arrives.)
    if !got.is_empty() {
        assert!(got.contains("--max-buffered-bytes"), "{got}");
    }
    assert!(stats(srv.addr).await.buffer_refusals >= 1);
    // A is untouched; once it is gone its bytes are free again.
    let mut one = [0u8; 1];
    assert!(
        tokio::time::timeout(Duration::from_millis(200), a.read(&mut one))
            .await
            .is_err(),
        "A was closed"
    );
    drop(a);
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (mut ws, _) = connect(srv.addr).await;
    let state = [0.5; STATE_DIM];
    assert_eq!(
        actions_of(&infer(&mut ws, libero_obs(&state, "go", 1, 2)).await).len(),
        H
    );
    drop(ws);
    tokio::time::sleep(Duration::from_millis(100)).await;
    let st = stats(srv.addr).await;
    assert!(st.buffered_bytes < 4096, "{st:?}");
    srv.shutdown().await.unwrap();
}
