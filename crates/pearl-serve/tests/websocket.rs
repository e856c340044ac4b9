//! openpi websocket protocol: metadata frame, request/reply layout, history, errors.

mod common;

use common::*;
use futures_util::SinkExt;
use rmpv::Value;
use tokio_tungstenite::tungstenite::Message;

const STATE: [f64; 8] = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8];

#[tokio::test]
async fn metadata_and_reply_layout() {
    let srv = start(Mock::new(0), test_config()).await;
    let (mut ws, meta) = connect(srv.addr).await;
    let num = |k: &str| get(&meta, k).and_then(|v| v.as_u64());
    assert_eq!(num("action_horizon"), Some(H as u64));
    assert_eq!(num("action_dim"), Some(A as u64));
    assert_eq!(num("k"), Some(2));
    assert_eq!(num("state_dim"), Some(STATE_DIM as u64));
    assert_eq!(num("history"), Some(P as u64));
    assert_eq!(num("image_size"), Some(IMG as u64));
    let keys: Vec<&str> = get(&meta, "observation_keys")
        .and_then(|v| v.as_array())
        .unwrap()
        .iter()
        .map(|k| k.as_str().unwrap())
        .collect();
    assert_eq!(
        keys,
        [
            "observation/image",
            "observation/wrist_image",
            "observation/state",
            "prompt"
        ]
    );
    // Metadata keys are msgpack str (openpi metadata dicts are plain str-keyed).
    assert!(meta
        .as_map()
        .unwrap()
        .iter()
        .all(|(k, _)| matches!(k, Value::String(_))));

    let prompt = "put the bowl on the plate";
    ws.send(Message::Binary(
        pack(&Value::Map(libero_obs(&STATE, prompt, 10, 200))).into(),
    ))
    .await
    .unwrap();
    let bytes = match recv(&mut ws).await {
        Message::Binary(b) => b.to_vec(),
        other => panic!("{other:?}"),
    };

    // Expected actions from the mock: state mean, history (all = state), 2 images of
    // constant 10 and 200 (resized 224 -> 16 stays constant), prompt length, t.
    let sm = common::mean(&STATE.map(|x| x as f32));
    let mut data = Vec::new();
    for t in 0..H {
        for v in [sm, sm, 2.0, 10.0, 200.0, prompt.len() as f32, t as f32] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    // Exact bytes msgpack-python writes for packb({"actions": arr, ...}, default=pack_array):
    // fixmap(3), "actions", fixmap(4) with bin keys __ndarray__/data/dtype/shape, data as
    // bin8 (224 bytes), dtype as str "<f4", shape as array [8, 7].
    let mut want = vec![0x83, 0xa7];
    want.extend_from_slice(b"actions");
    want.extend_from_slice(&[0x84, 0xc4, 0x0b]);
    want.extend_from_slice(b"__ndarray__");
    want.extend_from_slice(&[0xc3, 0xc4, 0x04]);
    want.extend_from_slice(b"data");
    want.extend_from_slice(&[0xc4, 224]);
    want.extend_from_slice(&data);
    want.extend_from_slice(&[0xc4, 0x05]);
    want.extend_from_slice(b"dtype");
    want.extend_from_slice(&[0xa3]);
    want.extend_from_slice(b"<f4");
    want.extend_from_slice(&[0xc4, 0x05]);
    want.extend_from_slice(b"shape");
    want.extend_from_slice(&[0x92, 0x08, 0x07]);
    // then "policy_timing": {"infer_ms": float64}
    want.extend_from_slice(&[0xad]);
    want.extend_from_slice(b"policy_timing");
    want.extend_from_slice(&[0x81, 0xa8]);
    want.extend_from_slice(b"infer_ms");
    want.push(0xcb);
    assert_eq!(&bytes[..want.len()], &want[..]);

    // The rest decodes (independent decoder) to the openpi timing maps.
    let reply = unpack(&bytes);
    assert_eq!(actions_of(&reply).len(), H);
    let pt = get(&reply, "policy_timing").unwrap();
    assert!(get(pt, "infer_ms").unwrap().as_f64().unwrap() >= 0.0);
    let st = get(&reply, "server_timing").unwrap();
    assert!(get(st, "infer_ms").unwrap().as_f64().unwrap() >= 0.0);
    assert_eq!(get(st, "batch_size").unwrap().as_u64(), Some(1));
    assert!(get(st, "prev_total_ms").is_none());

    // Second request: server_timing carries prev_total_ms like openpi's server.
    let reply = infer(&mut ws, libero_obs(&STATE, prompt, 10, 200)).await;
    let st = get(&reply, "server_timing").unwrap();
    assert!(get(st, "prev_total_ms").unwrap().as_f64().unwrap() > 0.0);

    let (code, body) = http(srv.addr, "GET", "/healthz", b"").await;
    assert_eq!((code, body.as_str()), (200, "OK\n"));
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn alternative_keys_and_scalars() {
    let srv = start(Mock::new(0), test_config()).await;
    let (mut ws, _) = connect(srv.addr).await;
    // LeRobot-style keys, float32 state as (1, D), str-keyed ndarray maps, a non-square
    // image that the server resizes, `instruction` for the prompt.
    let st32: Vec<f32> = STATE.iter().map(|&x| x as f32).collect();
    let str_nd = |dtype: &str, shape: &[usize], data: Vec<u8>| {
        Value::Map(vec![
            (s("__ndarray__"), Value::Boolean(true)),
            (s("data"), Value::Binary(data)),
            (s("dtype"), s(dtype)),
            (
                s("shape"),
                Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
            ),
        ])
    };
    let obs = vec![
        (
            s("observation.images.image"),
            nd("|u1", &[40, 30, 3], vec![50; 40 * 30 * 3]),
        ),
        (s("observation.images.wrist_image"), image(8, 60)),
        (
            s("observation.state"),
            str_nd("<f4", &[1, STATE_DIM], f32_bytes(&st32)),
        ),
        (s("instruction"), s("abc")),
    ];
    let a = actions_of(&infer(&mut ws, obs).await);
    assert!((a[0][0] - common::mean(&st32)).abs() < 1e-6);
    assert_eq!((a[0][3], a[0][4], a[0][5]), (50.0, 60.0, 3.0));

    // openpi __ctrl__ messages are acknowledged.
    let ctrl = Value::Map(vec![(s("__ctrl__"), s("episode_start"))]);
    match send_raw(&mut ws, Message::Binary(pack(&ctrl).into())).await {
        Outcome::Reply(v) => {
            assert_eq!(get(&v, "__ack__").unwrap().as_str(), Some("episode_start"))
        }
        other => panic!("{other:?}"),
    }
    srv.shutdown().await.unwrap();
}

/// Column 1 of row t is mean(history[t % P]); rows 0..P show the whole window.
fn window(a: &[Vec<f32>]) -> Vec<f32> {
    (0..P).map(|t| a[t][1]).collect()
}

fn state_of(x: f64) -> Vec<f64> {
    vec![x; STATE_DIM]
}

#[tokio::test]
async fn history_per_connection_and_reset() {
    let srv = start(Mock::new(0), test_config()).await;
    let (mut a, _) = connect(srv.addr).await;
    let (mut b, _) = connect(srv.addr).await;
    let q = |x: f64| libero_obs(&state_of(x), "go", 0, 0);

    assert_eq!(window(&actions_of(&infer(&mut a, q(1.0)).await)), [1.0; 4]);
    assert_eq!(window(&actions_of(&infer(&mut b, q(7.0)).await)), [7.0; 4]);
    assert_eq!(
        window(&actions_of(&infer(&mut a, q(2.0)).await)),
        [1.0, 1.0, 1.0, 2.0]
    );
    assert_eq!(
        window(&actions_of(&infer(&mut a, q(3.0)).await)),
        [1.0, 1.0, 2.0, 3.0]
    );
    assert_eq!(
        window(&actions_of(&infer(&mut b, q(8.0)).await)),
        [7.0, 7.0, 7.0, 8.0]
    );
    for x in [4.0, 5.0] {
        infer(&mut a, q(x)).await;
    }
    assert_eq!(
        window(&actions_of(&infer(&mut a, q(6.0)).await)),
        [3.0, 4.0, 5.0, 6.0]
    );

    // reset: true starts a new episode.
    let mut r = q(9.0);
    r.push((s("reset"), Value::Boolean(true)));
    assert_eq!(window(&actions_of(&infer(&mut a, r).await)), [9.0; 4]);
    assert_eq!(
        window(&actions_of(&infer(&mut a, q(10.0)).await)),
        [9.0, 9.0, 9.0, 10.0]
    );

    // An explicit history replaces the window (state optional; last row is the state).
    let hist: Vec<f64> = [20.0, 21.0, 22.0, 23.0]
        .iter()
        .flat_map(|&x| state_of(x))
        .collect();
    let mut e = libero_obs(&state_of(0.0), "go", 0, 0);
    e.retain(|(k, _)| k.as_str() != Some("observation/state"));
    e.push((
        s("observation/state_history"),
        nd("<f8", &[P, STATE_DIM], f64_bytes(&hist)),
    ));
    let got = actions_of(&infer(&mut a, e).await);
    assert_eq!(window(&got), [20.0, 21.0, 22.0, 23.0]);
    assert_eq!(got[0][0], 23.0);
    assert_eq!(
        window(&actions_of(&infer(&mut a, q(24.0)).await)),
        [21.0, 22.0, 23.0, 24.0]
    );

    // A new connection starts fresh.
    drop(a);
    let (mut a2, _) = connect(srv.addr).await;
    assert_eq!(window(&actions_of(&infer(&mut a2, q(5.0)).await)), [5.0; 4]);
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn errors_close_1011_and_others_keep_working() {
    let srv = start(Mock::new(0), test_config()).await;
    let (mut good, _) = connect(srv.addr).await;
    infer(&mut good, libero_obs(&STATE, "x", 1, 2)).await;

    // Missing key: text frame naming the key, then close 1011 (openpi behaviour).
    let (mut bad, _) = connect(srv.addr).await;
    let mut obs = libero_obs(&STATE, "x", 1, 2);
    obs.retain(|(k, _)| k.as_str() != Some("observation/wrist_image"));
    match send_raw(&mut bad, Message::Binary(pack(&Value::Map(obs)).into())).await {
        Outcome::Error { text, close } => {
            assert!(text.contains("wrist_image"), "{text}");
            assert_eq!(close, Some(1011));
        }
        other => panic!("{other:?}"),
    }

    // Wrong state dim.
    let (mut bad, _) = connect(srv.addr).await;
    let o = libero_obs(&[1.0, 2.0, 3.0], "x", 1, 2);
    match send_raw(&mut bad, Message::Binary(pack(&Value::Map(o)).into())).await {
        Outcome::Error { text, .. } => assert!(text.contains("state_dim"), "{text}"),
        other => panic!("{other:?}"),
    }

    // A panicking policy: error to that client, the server lives on.
    let (mut bad, _) = connect(srv.addr).await;
    let o = libero_obs(&STATE, "panic", 1, 2);
    match send_raw(&mut bad, Message::Binary(pack(&Value::Map(o)).into())).await {
        Outcome::Error { text, close } => {
            assert!(text.contains("panicked"), "{text}");
            assert_eq!(close, Some(1011));
        }
        other => panic!("{other:?}"),
    }
    // Oversized message (limit 1 MiB): an error text frame, then close 1009.
    let (mut bad, _) = connect(srv.addr).await;
    match send_raw(&mut bad, Message::Binary(vec![0u8; 2 << 20].into())).await {
        Outcome::Error { text, close } => {
            assert!(text.contains("too large"), "{text}");
            assert_eq!(close, Some(1009));
        }
        other => panic!("{other:?}"),
    }

    let a = actions_of(&infer(&mut good, libero_obs(&STATE, "x", 1, 2)).await);
    assert_eq!(a[0][2], 2.0);
    let st = stats(srv.addr).await;
    assert!(st.bad_requests >= 3, "{st:?}");
    assert_eq!(st.policy_errors, 1);
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn keep_serving_after_error_when_configured() {
    let cfg = pearl_serve::ServerConfig {
        ws_close_on_error: false,
        ..test_config()
    };
    let srv = start(Mock::new(0), cfg).await;
    let (mut ws, _) = connect(srv.addr).await;
    let q = |x: f64| libero_obs(&state_of(x), "go", 0, 0);
    infer(&mut ws, q(1.0)).await;
    match send_raw(&mut ws, Message::Binary(vec![0xc1].into())).await {
        Outcome::Error { text, close } => {
            assert!(text.contains("msgpack"), "{text}");
            assert_eq!(close, None);
        }
        other => panic!("{other:?}"),
    }
    match send_raw(&mut ws, Message::Text("hello".into())).await {
        Outcome::Error { text, .. } => assert!(text.contains("binary"), "{text}"),
        other => panic!("{other:?}"),
    }
    // Same connection, history kept across the errors.
    assert_eq!(
        window(&actions_of(&infer(&mut ws, q(2.0)).await)),
        [1.0, 1.0, 1.0, 2.0]
    );
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn idle_websocket_is_closed() {
    let cfg = pearl_serve::ServerConfig {
        idle_timeout: std::time::Duration::from_millis(300),
        ..test_config()
    };
    let srv = start(Mock::new(0), cfg).await;
    let (mut ws, _) = connect(srv.addr).await;
    match recv(&mut ws).await {
        Message::Close(Some(f)) => {
            assert_eq!(u16::from(f.code), 1000);
            assert!(f.reason.contains("idle"));
        }
        other => panic!("{other:?}"),
    }
    srv.shutdown().await.unwrap();
}
