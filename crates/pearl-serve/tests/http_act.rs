//! OpenVLA-OFT `POST /act` with json_numpy bodies, sessions, and HTTP error handling.

mod common;

use common::*;
use serde_json::json;

fn oft_body(state: &[f32], instruction: &str, img: u8, wrist: u8) -> serde_json::Value {
    json!({
        "full_image": jnp_image(224, img),
        "wrist_image": jnp_image(224, wrist),
        "state": jnp("<f4", &[state.len()], &f32_bytes(state)),
        "instruction": instruction,
    })
}

#[tokio::test]
async fn act_json_numpy() {
    let srv = start(Mock::new(0), test_config()).await;
    let state = [0.5f32, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0];
    let body = oft_body(&state, "open the drawer", 30, 40).to_string();
    let (code, reply) = http(srv.addr, "POST", "/act", body.as_bytes()).await;
    assert_eq!(code, 200, "{reply}");
    let a = oft_actions(&reply);
    assert_eq!(a.len(), H);
    for (t, row) in a.iter().enumerate() {
        assert_eq!(
            row,
            &vec![2.25, 2.25, 2.0, 30.0, 40.0, 15.0, t as f32],
            "row {t}"
        );
    }
    // The exact reply encoding: a list of json_numpy dicts, keys in json_numpy's order.
    assert!(reply.starts_with("[{\"__numpy__\":\""), "{reply}");
    assert!(
        reply.contains("\"dtype\":\"<f4\",\"shape\":[7]}"),
        "{reply}"
    );

    // Any key containing "wrist" is the wrist camera (OFT convention); float64 state works.
    let body = json!({
        "full_image": jnp_image(64, 1),
        "left_wrist_cam": jnp_image(32, 2),
        "state": jnp("<f8", &[8], &f64_bytes(&[1.0; 8])),
        "instruction": "x",
    });
    let (code, reply) = http(srv.addr, "POST", "/act", body.to_string().as_bytes()).await;
    assert_eq!(code, 200, "{reply}");
    let a = oft_actions(&reply);
    assert_eq!((a[0][0], a[0][3], a[0][4]), (1.0, 1.0, 2.0));

    // Double-encoded form: {"encoded": "<json string>"} answered with a JSON string.
    let inner = oft_body(&state, "open the drawer", 30, 40).to_string();
    let body = json!({ "encoded": inner }).to_string();
    let (code, reply) = http(srv.addr, "POST", "/act", body.as_bytes()).await;
    assert_eq!(code, 200, "{reply}");
    let s: String = serde_json::from_str(&reply).unwrap();
    assert_eq!(oft_actions(&s)[0][0], 2.25);
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn act_sessions_keep_history() {
    let srv = start(Mock::new(0), test_config()).await;
    let call = |x: f32, sid: Option<&str>, reset: bool| {
        let mut b = oft_body(&[x; 8], "go", 0, 0);
        if let Some(sid) = sid {
            b["session_id"] = json!(sid);
        }
        if reset {
            b["reset"] = json!(true);
        }
        let addr = srv.addr;
        async move {
            let (code, reply) = http(addr, "POST", "/act", b.to_string().as_bytes()).await;
            assert_eq!(code, 200, "{reply}");
            let a = oft_actions(&reply);
            (0..P).map(|t| a[t][1]).collect::<Vec<f32>>()
        }
    };
    assert_eq!(call(1.0, Some("robot-a"), false).await, [1.0; 4]);
    assert_eq!(
        call(2.0, Some("robot-a"), false).await,
        [1.0, 1.0, 1.0, 2.0]
    );
    assert_eq!(call(5.0, Some("robot-b"), false).await, [5.0; 4]);
    assert_eq!(
        call(3.0, Some("robot-a"), false).await,
        [1.0, 1.0, 2.0, 3.0]
    );
    assert_eq!(
        call(6.0, Some("robot-b"), false).await,
        [5.0, 5.0, 5.0, 6.0]
    );
    assert_eq!(call(9.0, Some("robot-a"), true).await, [9.0; 4]);
    // Without a session id a request is stateless (see tests/hardening.rs).
    assert_eq!(call(7.0, None, false).await, [7.0; 4]);
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn act_errors_are_json_4xx() {
    let srv = start(Mock::new(0), test_config()).await;
    let state = [1.0f32; 8];
    let check = |code: u16, body: &str, want_code: u16, needle: &str| {
        assert_eq!(code, want_code, "{body}");
        let v: serde_json::Value = serde_json::from_str(body).expect("JSON error body");
        let msg = v["error"].as_str().expect("error field");
        assert!(msg.contains(needle), "{msg:?} lacks {needle:?}");
    };

    let (c, b) = http(srv.addr, "POST", "/act", b"{not json").await;
    check(c, &b, 400, "JSON");
    let (c, b) = http(srv.addr, "POST", "/act", b"[1, 2]").await;
    check(c, &b, 400, "map");
    let mut body = oft_body(&state, "x", 0, 0);
    body.as_object_mut().unwrap().remove("full_image");
    let (c, b) = http(srv.addr, "POST", "/act", body.to_string().as_bytes()).await;
    check(c, &b, 400, "camera `image`");
    let mut body = oft_body(&state, "x", 0, 0);
    body["state"] = jnp(
        "<f4",
        &[8],
        &f32_bytes(&[1.0, 1.0, f32::NAN, 1.0, 1.0, 1.0, 1.0, 1.0]),
    );
    let (c, b) = http(srv.addr, "POST", "/act", body.to_string().as_bytes()).await;
    check(c, &b, 400, "not finite");
    let mut body = oft_body(&state, "x", 0, 0);
    body["full_image"] = jnp("<f4", &[4, 4, 3], &[0u8; 192]);
    let (c, b) = http(srv.addr, "POST", "/act", body.to_string().as_bytes()).await;
    check(c, &b, 400, "uint8");
    let mut body = oft_body(&state, "x", 0, 0);
    body["full_image"]["shape"] = json!([1u64 << 40, 1u64 << 40, 3]);
    let (c, b) = http(srv.addr, "POST", "/act", body.to_string().as_bytes()).await;
    check(c, &b, 400, "does not match");
    let mut body = oft_body(&state, "x", 0, 0);
    body["full_image"]["__numpy__"] = json!("***");
    let (c, b) = http(srv.addr, "POST", "/act", body.to_string().as_bytes()).await;
    check(c, &b, 400, "base64");
    let mut body = oft_body(&state, "x", 0, 0);
    body["full_image"] = jnp("|u1", &[513, 2, 3], &[0u8; 513 * 6]); // above max_image_side
    let (c, b) = http(srv.addr, "POST", "/act", body.to_string().as_bytes()).await;
    check(c, &b, 400, "1..=512");
    let body = oft_body(&state, "fail", 0, 0);
    let (c, b) = http(srv.addr, "POST", "/act", body.to_string().as_bytes()).await;
    check(c, &b, 500, "refuses");

    // Oversized body (limit 1 MiB): 413 from the declared length, nothing read.
    let head = format!(
        "POST /act HTTP/1.1\r\nHost: x\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        4 << 20
    );
    let (c, b) = http_raw(srv.addr, head.as_bytes()).await;
    check(c, &b, 413, "limited");
    // Chunked body over the limit: 413 too.
    let mut raw =
        b"POST /act HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\nConnection: close\r\n\r\n"
            .to_vec();
    for _ in 0..20 {
        raw.extend_from_slice(format!("{:x}\r\n", 100_000).as_bytes());
        raw.extend(std::iter::repeat_n(b' ', 100_000));
        raw.extend_from_slice(b"\r\n");
    }
    raw.extend_from_slice(b"0\r\n\r\n");
    let (c, b) = http_raw(srv.addr, &raw).await;
    check(c, &b, 413, "limited");

    let (c, b) = http(srv.addr, "GET", "/nope", b"").await;
    check(c, &b, 404, "no such endpoint");
    let (c, _) = http(srv.addr, "GET", "/act", b"").await;
    assert_eq!(c, 405);
    let (c, b) = http(srv.addr, "GET", "/", b"").await;
    check(c, &b, 400, "websocket");
    let (c, b) = http(srv.addr, "GET", "/metadata", b"").await;
    assert_eq!(c, 200);
    let m: serde_json::Value = serde_json::from_str(&b).unwrap();
    assert_eq!(m["action_horizon"], H);

    // Still serving.
    let body = oft_body(&state, "x", 0, 0);
    let (c, b) = http(srv.addr, "POST", "/act", body.to_string().as_bytes()).await;
    assert_eq!(c, 200, "{b}");
    let st = stats(srv.addr).await;
    assert!(st.bad_requests >= 10, "{st:?}");
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn slow_headers_are_dropped() {
    let cfg = pearl_serve::ServerConfig {
        idle_timeout: std::time::Duration::from_millis(300),
        ..test_config()
    };
    let srv = start(Mock::new(0), cfg).await;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut sock = tokio::net::TcpStream::connect(srv.addr).await.unwrap();
    sock.write_all(b"POST /act HTTP/1.1\r\nHost: x\r\n")
        .await
        .unwrap();
    let t0 = std::time::Instant::now();
    let mut buf = Vec::new();
    let r = tokio::time::timeout(
        std::time::Duration::from_secs(5),
        sock.read_to_end(&mut buf),
    )
    .await;
    assert!(r.is_ok(), "connection not closed");
    assert!(t0.elapsed() < std::time::Duration::from_secs(3));
    srv.shutdown().await.unwrap();
}
