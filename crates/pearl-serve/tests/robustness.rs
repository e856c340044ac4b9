//! A few hundred malformed requests of every kind; afterwards valid requests are still
//! answered correctly and nothing was answered with actions by mistake.

mod common;

use common::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rmpv::Value;
use tokio_tungstenite::tungstenite::Message;

const STATE: [f64; 8] = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0];

fn valid() -> Vec<(Value, Value)> {
    libero_obs(&STATE, "pick", 3, 4)
}

fn with(key: &str, v: Value) -> Value {
    let mut o = valid();
    o.retain(|(k, _)| k.as_str() != Some(key));
    o.push((s(key), v));
    Value::Map(o)
}

fn without(key: &str) -> Value {
    let mut o = valid();
    o.retain(|(k, _)| k.as_str() != Some(key));
    Value::Map(o)
}

/// An `__ndarray__` map with the given (bin) keys.
fn ndmap(entries: Vec<(&str, Value)>) -> Value {
    let mut m = vec![(Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true))];
    m.extend(
        entries
            .into_iter()
            .map(|(k, v)| (Value::Binary(k.as_bytes().to_vec()), v)),
    );
    Value::Map(m)
}

/// Malformed websocket frames that must each get an error (never actions).
fn bad_frames(rng: &mut ChaCha8Rng) -> Vec<(String, Message)> {
    let mut v: Vec<(String, Message)> = Vec::new();
    let bin = |x: Vec<u8>| Message::Binary(x.into());
    for i in 0..60 {
        let n = rng.random_range(0..300);
        let bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
        v.push((format!("random bytes #{i} ({n} B)"), bin(bytes)));
    }
    let full = pack(&Value::Map(valid()));
    for i in 0..60 {
        let cut = rng.random_range(0..full.len());
        v.push((
            format!("truncated #{i} at {cut}"),
            bin(full[..cut].to_vec()),
        ));
    }
    let st = |x: &[f64]| nd("<f8", &[x.len()], f64_bytes(x));
    let wrong: Vec<(&str, Value)> = vec![
        ("not a map", Value::Array(vec![Value::from(1)])),
        ("nil", Value::Nil),
        ("image is a str", with("observation/image", s("pixels"))),
        (
            "image is float",
            with("observation/image", nd("<f4", &[4, 4, 3], vec![0; 192])),
        ),
        (
            "image CHW",
            with("observation/image", nd("|u1", &[3, 4, 4], vec![0; 48])),
        ),
        (
            "image 2-D",
            with("observation/image", nd("|u1", &[4, 12], vec![0; 48])),
        ),
        (
            "image empty",
            with("observation/image", nd("|u1", &[0, 4, 3], vec![])),
        ),
        (
            "image too wide",
            with("observation/image", nd("|u1", &[1, 600, 3], vec![0; 1800])),
        ),
        (
            "image data short",
            with("observation/image", nd("|u1", &[4, 4, 3], vec![0; 47])),
        ),
        (
            "image huge shape",
            with(
                "observation/image",
                nd("|u1", &[1 << 40, 1 << 40, 3], vec![0; 12]),
            ),
        ),
        (
            "image shape overflow",
            with(
                "observation/image",
                nd("|u1", &[usize::MAX, 2, 3], vec![0; 6]),
            ),
        ),
        (
            "image too many dims",
            with("observation/image", nd("|u1", &[1; 12], vec![0; 1])),
        ),
        (
            "image bad dtype",
            with("observation/image", nd("<c8", &[1, 1, 3], vec![0; 24])),
        ),
        (
            "image object dtype",
            with("observation/image", nd("|O", &[1, 1, 3], vec![0; 24])),
        ),
        ("missing image", without("observation/image")),
        ("missing wrist", without("observation/wrist_image")),
        ("missing state", without("observation/state")),
        ("missing prompt", without("prompt")),
        ("state is a str", with("observation/state", s("1,2,3"))),
        (
            "state bool",
            with("observation/state", nd("|b1", &[8], vec![1; 8])),
        ),
        ("state wrong dim", with("observation/state", st(&[1.0; 7]))),
        (
            "state 2-D",
            with(
                "observation/state",
                nd("<f8", &[2, 8], f64_bytes(&[0.0; 16])),
            ),
        ),
        (
            "state NaN",
            with(
                "observation/state",
                st(&[1.0, f64::NAN, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]),
            ),
        ),
        (
            "state +inf",
            with("observation/state", st(&[f64::INFINITY; 8])),
        ),
        (
            "state -inf",
            with(
                "observation/state",
                st(&[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, f64::NEG_INFINITY]),
            ),
        ),
        (
            "state f64 overflows f32",
            with("observation/state", st(&[1e300; 8])),
        ),
        (
            "state list with str",
            with("observation/state", Value::Array(vec![s("a"); 8])),
        ),
        (
            "state list NaN",
            with(
                "observation/state",
                Value::Array(vec![Value::F64(f64::NAN); 8]),
            ),
        ),
        (
            "history wrong rows",
            with(
                "observation/state_history",
                nd("<f8", &[3, 8], f64_bytes(&[0.0; 24])),
            ),
        ),
        (
            "history mismatched state",
            with(
                "observation/state_history",
                nd("<f8", &[4, 8], f64_bytes(&[0.0; 32])),
            ),
        ),
        (
            "history ragged list",
            with(
                "observation/state_history",
                Value::Array(vec![
                    Value::Array(vec![Value::from(1.0)]),
                    Value::Array(vec![]),
                ]),
            ),
        ),
        ("prompt int", with("prompt", Value::from(5))),
        ("prompt huge", with("prompt", s(&"x".repeat(10_000)))),
        ("reset not bool", with("reset", s("yes"))),
        (
            "ndarray data not bytes",
            with(
                "observation/image",
                ndmap(vec![
                    ("data", Value::from(3)),
                    ("dtype", s("|u1")),
                    ("shape", Value::Array(vec![])),
                ]),
            ),
        ),
        (
            "ndarray no shape",
            with(
                "observation/image",
                ndmap(vec![("data", Value::Binary(vec![])), ("dtype", s("|u1"))]),
            ),
        ),
        (
            "ndarray negative shape",
            with(
                "observation/image",
                ndmap(vec![
                    ("data", Value::Binary(vec![])),
                    ("dtype", s("|u1")),
                    ("shape", Value::Array(vec![Value::from(-1)])),
                ]),
            ),
        ),
        (
            "ndarray dtype not str",
            with(
                "observation/image",
                ndmap(vec![
                    ("data", Value::Binary(vec![0; 3])),
                    ("dtype", Value::from(1)),
                    ("shape", Value::Array(vec![Value::from(3)])),
                ]),
            ),
        ),
        ("ext value", with("prompt", Value::Ext(5, vec![1, 2]))),
        (
            "int map key",
            Value::Map(vec![(Value::from(1), Value::from(2))]),
        ),
    ];
    for (name, val) in wrong {
        v.push((name.to_string(), bin(pack(&val))));
    }
    // Hostile structure.
    v.push(("nested 100k deep".into(), bin(vec![0x91; 100_000])));
    let mut many = vec![0xdd, 0x00, 0x08, 0x00, 0x00];
    many.extend(std::iter::repeat_n(0xc0u8, 512 * 1024));
    v.push(("512k nils".into(), bin(many)));
    v.push((
        "array32 claims 4G".into(),
        bin(vec![0xdd, 0xff, 0xff, 0xff, 0xff]),
    ));
    v.push((
        "bin32 claims 4G".into(),
        bin(vec![0xc6, 0xff, 0xff, 0xff, 0xff, 0x00]),
    ));
    let mut trailing = full.clone();
    trailing.push(0xc0);
    v.push(("trailing byte".into(), bin(trailing)));
    v.push((
        "text frame".into(),
        Message::Text("{\"prompt\": \"x\"}".into()),
    ));
    v.push(("empty binary".into(), bin(vec![])));
    v
}

#[tokio::test]
async fn fuzz_websocket_and_http() {
    let srv = start(Mock::new(0), test_config()).await;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (mut good, _) = connect(srv.addr).await;
    let want = actions_of(&infer(&mut good, valid()).await);

    let frames = bad_frames(&mut rng);
    let n_ws = frames.len();
    for (name, msg) in frames {
        let (mut ws, _) = connect(srv.addr).await;
        match send_raw(&mut ws, msg).await {
            Outcome::Error { text, close } => {
                assert!(!text.is_empty(), "{name}");
                assert_eq!(close, Some(1011), "{name}: {text}");
            }
            other => panic!("{name}: expected an error, got {other:?}"),
        }
    }
    // Oversized frames (limit 1 MiB): error text + 1009.
    for len in [(1 << 20) + 1, 3 << 20] {
        let (mut ws, _) = connect(srv.addr).await;
        match send_raw(&mut ws, Message::Binary(vec![0x80; len].into())).await {
            Outcome::Error { close, .. } => assert_eq!(close, Some(1009)),
            other => panic!("oversized {len}: {other:?}"),
        }
    }
    // Bit flips of a valid message (one connection kept open with ws_close_on_error on:
    // reconnect after each error). The answer is either a correct-shaped reply or an error.
    // Small images (4x4, upscaled by the server) so that most flips hit structure.
    let small = vec![
        (s("observation/image"), image(4, 3)),
        (s("observation/wrist_image"), image(4, 4)),
        (s("observation/state"), nd("<f8", &[8], f64_bytes(&STATE))),
        (s("prompt"), s("pick")),
    ];
    let full = pack(&Value::Map(small));
    let (mut ws, _) = connect(srv.addr).await;
    let mut flips_answered = 0;
    for _ in 0..100 {
        let mut b = full.clone();
        let at = rng.random_range(0..b.len());
        b[at] ^= 1 << rng.random_range(0..8);
        match send_raw(&mut ws, Message::Binary(b.into())).await {
            Outcome::Reply(r) => {
                assert_eq!(actions_of(&r).len(), H);
                flips_answered += 1;
            }
            Outcome::Error { .. } | Outcome::Closed(_) => {
                ws = connect(srv.addr).await.0;
            }
        }
    }

    // HTTP: every malformed body gets a 4xx with a JSON error.
    let valid_json = serde_json::json!({
        "full_image": jnp_image(32, 3),
        "wrist_image": jnp_image(32, 4),
        "state": jnp("<f8", &[8], &f64_bytes(&STATE)),
        "instruction": "pick",
    });
    let text = valid_json.to_string();
    let mut bodies: Vec<(String, Vec<u8>)> = Vec::new();
    for i in 0..40 {
        let n = rng.random_range(0..200);
        bodies.push((
            format!("random #{i}"),
            (0..n).map(|_| rng.random()).collect(),
        ));
    }
    for i in 0..40 {
        let cut = rng.random_range(0..text.len());
        bodies.push((
            format!("truncated json #{i}"),
            text.as_bytes()[..cut].to_vec(),
        ));
    }
    let mutate = |f: &dyn Fn(&mut serde_json::Value)| {
        let mut v = valid_json.clone();
        f(&mut v);
        v.to_string().into_bytes()
    };
    bodies.push((
        "state NaN".into(),
        mutate(&|v| v["state"] = jnp("<f4", &[8], &f32_bytes(&[f32::NAN; 8]))),
    ));
    bodies.push((
        "state dim".into(),
        mutate(&|v| v["state"] = jnp("<f4", &[3], &f32_bytes(&[0.0; 3]))),
    ));
    bodies.push((
        "state list".into(),
        mutate(&|v| v["state"] = serde_json::json!([1, 2, "x"])),
    ));
    bodies.push((
        "image dtype".into(),
        mutate(&|v| v["full_image"]["dtype"] = "<f8".into()),
    ));
    bodies.push((
        "image shape".into(),
        mutate(&|v| v["full_image"]["shape"] = serde_json::json!([-1, 3])),
    ));
    bodies.push((
        "huge shape".into(),
        mutate(&|v| v["full_image"]["shape"] = serde_json::json!([u64::MAX, 3, 3])),
    ));
    bodies.push((
        "numpy not str".into(),
        mutate(&|v| v["full_image"]["__numpy__"] = 5.into()),
    ));
    bodies.push((
        "no instruction".into(),
        mutate(&|v| {
            v.as_object_mut().unwrap().remove("instruction");
        }),
    ));
    bodies.push((
        "encoded garbage".into(),
        br#"{"encoded": "{nope"}"#.to_vec(),
    ));
    bodies.push(("deep json".into(), "[".repeat(100_000).into_bytes()));
    bodies.push(("empty".into(), vec![]));
    let n_http = bodies.len();
    for (name, body) in bodies {
        let (code, reply) = http(srv.addr, "POST", "/act", &body).await;
        assert!((400..500).contains(&code), "{name}: {code} {reply}");
        let v: serde_json::Value =
            serde_json::from_str(&reply).unwrap_or_else(|e| panic!("{name}: {e} {reply}"));
        assert!(v["error"].is_string(), "{name}: {reply}");
    }

    // The long-lived connection and fresh ones still get correct answers.
    assert_eq!(
        actions_of(&infer(&mut good, valid()).await)[0][0],
        want[0][0]
    );
    let (mut fresh, _) = connect(srv.addr).await;
    assert_eq!(actions_of(&infer(&mut fresh, valid()).await), want);
    let (code, reply) = http(srv.addr, "POST", "/act", text.as_bytes()).await;
    assert_eq!(code, 200, "{reply}");
    assert_eq!(oft_actions(&reply)[0][0], want[0][0]);

    let st = stats(srv.addr).await;
    assert!(st.bad_requests >= (n_ws + n_http + 2) as u64, "{st:?}");
    assert_eq!(st.policy_errors, 0);
    eprintln!(
        "fuzz: {n_ws} bad ws frames, {n_http} bad bodies, {flips_answered}/100 bit flips still valid; {st:?}"
    );
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn panicking_policy_in_a_batch_only_fails_its_own_request() {
    let srv = start(Mock::new(20), test_config()).await;
    let addr = srv.addr;
    // Three clients send at once; one of them triggers a panic inside infer_batch.
    let mut tasks = Vec::new();
    for (i, prompt) in ["ok1", "panic", "ok2"].into_iter().enumerate() {
        tasks.push(tokio::spawn(async move {
            let (mut ws, _) = connect(addr).await;
            let msg =
                Message::Binary(pack(&Value::Map(libero_obs(&[i as f64; 8], prompt, 0, 0))).into());
            (prompt, send_raw(&mut ws, msg).await)
        }));
    }
    for t in tasks {
        let (prompt, out) = t.await.unwrap();
        match (prompt, out) {
            ("panic", Outcome::Error { text, .. }) => assert!(text.contains("panicked"), "{text}"),
            (p, Outcome::Reply(r)) if p != "panic" => assert_eq!(actions_of(&r)[0][5], 3.0),
            (p, o) => panic!("{p}: {o:?}"),
        }
    }
    let st = stats(addr).await;
    assert_eq!(st.policy_errors, 1, "{st:?}");
    srv.shutdown().await.unwrap();
}
