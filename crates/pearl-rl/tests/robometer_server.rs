//! `RobometerClient` against a small stand-in of Robometer's eval server (axum on 127.0.0.1,
//! random port) that speaks the same API and checks the request strictly, plus its error paths.

use std::collections::HashMap;
use std::sync::mpsc;
use std::time::Duration;

use axum::extract::{Multipart, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use pearl_rl::npy::{self, NpyData};
use pearl_rl::robometer::{RobometerClient, RobometerConfig};
use pearl_rl::{FrameRgb, RewardScorer};
use serde_json::{json, Value};

#[derive(Clone, Copy, Debug)]
enum Mode {
    Ok,
    Status500,
    Malformed,
    WrongLength,
    Slow,
    Unhealthy,
}

/// A running stand-in server; dropping it stops the server.
struct Server {
    url: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
    }
}

fn spawn(mode: Mode) -> Server {
    let (tx, rx) = mpsc::channel();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("runtime");
        rt.block_on(async move {
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
                .await
                .expect("bind");
            tx.send(listener.local_addr().expect("addr").port())
                .expect("port");
            let app = Router::new()
                .route("/health", get(health))
                .route("/evaluate_batch_npy", post(evaluate))
                .with_state(mode);
            let _ = axum::serve(listener, app)
                .with_graceful_shutdown(async {
                    let _ = stop_rx.await;
                })
                .await;
        });
    });
    let port = rx
        .recv_timeout(Duration::from_secs(5))
        .expect("server start");
    Server {
        url: format!("http://127.0.0.1:{port}"),
        stop: Some(stop_tx),
    }
}

async fn health(State(mode): State<Mode>) -> Json<Value> {
    let status = if matches!(mode, Mode::Unhealthy) {
        "loading"
    } else {
        "healthy"
    };
    Json(json!({"status": status, "available_gpus": 1, "total_gpus": 1}))
}

fn bad(msg: String) -> Response {
    (StatusCode::UNPROCESSABLE_ENTITY, msg).into_response()
}

/// Robometer's `parse_npy_form_data` + `reconstruct_payload_from_npy`, then a fake model:
/// progress = mean red value / 255 per frame, success = 0.9 if the task contains "done" else 0.1.
async fn evaluate(State(mode): State<Mode>, mut mp: Multipart) -> Response {
    let mut arrays = HashMap::new();
    let mut fields = HashMap::new();
    loop {
        let field = match mp.next_field().await {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(e) => return bad(format!("bad multipart: {e}")),
        };
        let name = field.name().unwrap_or_default().to_string();
        let is_file = field.file_name().is_some_and(|f| f.ends_with(".npy"));
        let data = match field.bytes().await {
            Ok(d) => d,
            Err(e) => return bad(format!("bad part {name}: {e}")),
        };
        if is_file {
            match npy::decode(&data) {
                Ok(a) => arrays.insert(name, a),
                Err(e) => return bad(format!("bad npy {name}: {e}")),
            };
        } else {
            fields.insert(name, String::from_utf8_lossy(&data).to_string());
        }
    }
    if fields.remove("use_frame_steps").as_deref() != Some("false") {
        return bad("use_frame_steps must be sent as \"false\"".into());
    }
    let mut progress = vec![];
    let mut success = vec![];
    for i in 0..fields.len() {
        let Some(s) = fields.get(&format!("sample_{i}")) else {
            return bad(format!("missing sample_{i}"));
        };
        let s: Value = match serde_json::from_str(s) {
            Ok(v) => v,
            Err(e) => return bad(format!("sample_{i} is not JSON: {e}")),
        };
        let traj = &s["trajectory"];
        if s["sample_type"] != "progress" {
            return bad(format!("sample_{i}: sample_type {}", s["sample_type"]));
        }
        let Some(key) = traj["frames"]["__numpy_file__"].as_str() else {
            return bad(format!("sample_{i}: no frames reference"));
        };
        let Some(arr) = arrays.get(key) else {
            return bad(format!("sample_{i}: no file {key}"));
        };
        let shape: Vec<usize> = traj["frames_shape"]
            .as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|x| x.as_u64().map(|x| x as usize))
                    .collect()
            })
            .unwrap_or_default();
        if shape != arr.shape || shape.len() != 4 || shape[3] != 3 {
            return bad(format!(
                "sample_{i}: frames_shape {shape:?} vs array {:?}",
                arr.shape
            ));
        }
        if traj["metadata"]["subsequence_length"].as_u64() != Some(shape[0] as u64) {
            return bad(format!("sample_{i}: subsequence_length"));
        }
        let NpyData::U8(px) = &arr.data else {
            return bad(format!("sample_{i}: frames must be uint8"));
        };
        let task = traj["task"].as_str().unwrap_or_default();
        let per = shape[1] * shape[2] * 3;
        let mut p: Vec<f64> = px
            .chunks(per)
            .map(|f| f.iter().step_by(3).map(|&r| r as f64).sum::<f64>() / (per / 3) as f64 / 255.0)
            .collect();
        if matches!(mode, Mode::WrongLength) {
            p.pop();
        }
        let q = vec![if task.contains("done") { 0.9 } else { 0.1 }; shape[0]];
        progress.push(p);
        success.push(q);
    }
    match mode {
        Mode::Status500 => {
            return (StatusCode::INTERNAL_SERVER_ERROR, "CUDA out of memory").into_response()
        }
        Mode::Malformed => return (StatusCode::OK, "{\"outputs_progress\": [").into_response(),
        Mode::Slow => tokio::time::sleep(Duration::from_millis(1500)).await,
        _ => {}
    }
    Json(json!({
        "outputs_preference": null,
        "outputs_progress": {"progress_pred": progress},
        "outputs_success": {"success_probs": success},
    }))
    .into_response()
}

fn client(url: &str, timeout_s: f64) -> RobometerClient {
    RobometerClient::new(RobometerConfig {
        url: url.to_string(),
        timeout_s,
        connect_timeout_s: 1.0,
        use_frame_steps: false,
    })
    .expect("client")
}

fn frame(red: u8) -> FrameRgb {
    let mut d = vec![0u8; 4 * 3 * 3];
    for px in d.chunks_mut(3) {
        px[0] = red;
        px[1] = 200;
    }
    FrameRgb::new(4, 3, d).expect("frame")
}

fn batch() -> (Vec<Vec<FrameRgb>>, Vec<String>) {
    (
        vec![
            vec![frame(0), frame(51), frame(255)],
            vec![frame(102), frame(102), frame(204)],
        ],
        vec![
            "put the bowl on the plate".into(),
            "done: close the drawer".into(),
        ],
    )
}

#[test]
fn scores_a_batch_through_the_npy_endpoint() -> anyhow::Result<()> {
    let srv = spawn(Mode::Ok);
    let c = client(&srv.url, 5.0);
    assert_eq!(c.health()?.status, "healthy");
    let (frames, instr) = batch();
    let s = c.score(&frames, &instr)?;
    assert_eq!(s.len(), 2);
    let want = [[0.0, 0.2, 1.0], [0.4, 0.4, 0.8]];
    for (b, w) in want.iter().enumerate() {
        for (got, want) in s[b].progress.iter().zip(w) {
            assert!((got - want).abs() < 1e-6, "{s:?}");
        }
    }
    assert_eq!(s[0].success, vec![0.1; 3]);
    assert_eq!(s[1].success, vec![0.9; 3]);
    let r = pearl_rl::reward::process_rewards(&s, 3, 0.2)?;
    assert!(
        (r[0] - 1.02).abs() < 1e-6 && (r[1] - 0.98).abs() < 1e-6,
        "{r:?}"
    );
    assert!(c.score(&[], &[])?.is_empty());
    assert!(c.score(&frames, &instr[..1]).is_err());
    Ok(())
}

#[test]
fn server_errors_are_reported_clearly() -> anyhow::Result<()> {
    let (frames, instr) = batch();
    let cases = [
        (Mode::Status500, "HTTP 500"),
        (Mode::Malformed, "malformed JSON"),
        (Mode::WrongLength, "has 2 frames, sent 3"),
    ];
    for (mode, want) in cases {
        let srv = spawn(mode);
        let err = client(&srv.url, 5.0)
            .score(&frames, &instr)
            .unwrap_err()
            .to_string();
        assert!(err.contains(want), "{mode:?}: {err}");
    }
    let srv = spawn(Mode::Unhealthy);
    let err = client(&srv.url, 5.0).health().unwrap_err().to_string();
    assert!(err.contains("loading"), "{err}");
    // A wrong path: the status code is named.
    let srv = spawn(Mode::Ok);
    let err = client(&format!("{}/nope", srv.url), 5.0)
        .health()
        .unwrap_err()
        .to_string();
    assert!(err.contains("HTTP 404"), "{err}");
    Ok(())
}

#[test]
fn timeout_and_connection_refused() -> anyhow::Result<()> {
    let (frames, instr) = batch();
    let srv = spawn(Mode::Slow);
    let t0 = std::time::Instant::now();
    let err = client(&srv.url, 0.3)
        .score(&frames, &instr)
        .unwrap_err()
        .to_string();
    assert!(err.contains("timed out"), "{err}");
    assert!(
        t0.elapsed() < Duration::from_millis(1400),
        "gave up at the timeout"
    );
    // A port nobody listens on.
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let err = client(&format!("http://127.0.0.1:{port}"), 1.0)
        .health()
        .unwrap_err()
        .to_string();
    assert!(err.contains("cannot connect"), "{err}");
    Ok(())
}
