//! Hardening: non-finite actions, access control (token, `Origin`), `/act` content type and
//! JSON element budget. Loopback only, each case bounded by the helpers' 5 s timeouts.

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
    // At the cap: /healthz still answers (a reserved slot), other endpoints say 503.
    let t0 = Instant::now();
    let (c, b) = http(srv.addr, "GET", "/healthz", b"").await;
    assert_eq!((c, b.as_str()), (200, "OK\n"));
    assert!(t0.elapsed() < Duration::from_millis(500));
    let (c, b) = http(srv.addr, "GET", "/stats", b"").await;
    assert_eq!(c, 503, "{b}");
    // The idle sockets miss the first-request deadline and are closed; /act gets through.
    let waited = act_eventually(srv.addr, Duration::from_secs(4)).await;
    assert!(waited >= Duration::from_millis(500), "{waited:?}");
    for mut s in idle {
        assert_eq!(
            read_until_closed(&mut s, Duration::from_secs(2))
                .await
                .as_deref(),
            Some("")
        );
    }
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
    let a = TcpStream::connect(srv.addr).await.unwrap();
    let _b = TcpStream::connect(srv.addr).await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    // A third one from 127.0.0.1 is closed without an answer.
    let (c, _) = http(srv.addr, "GET", "/healthz", b"").await;
    assert_eq!(c, 0);
    drop(a);
    act_eventually(srv.addr, Duration::from_secs(3)).await;
    srv.shutdown().await.unwrap();
}
