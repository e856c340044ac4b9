//! The `pearl` binary end to end: `info`, `act`, and `serve` against the real Python clients.

use std::net::TcpListener;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn pearl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_pearl"))
}

fn json_of(args: &[&str]) -> serde_json::Value {
    let out = pearl().args(args).output().expect("run pearl");
    assert!(
        out.status.success(),
        "pearl {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("JSON on stdout")
}

#[test]
fn info_reports_table_6_buckets_and_schedule() {
    let v = json_of(&["info", "--preset", "openvla-7b", "--json"]);
    for k in [
        "lora",
        "proprio_encoder",
        "visual_projector",
        "plan_projector",
        "future_encoder",
        "refine_net",
        "action_head",
        "meta_queries_and_composer",
        "backbone_frozen",
        "world_model_frozen",
    ] {
        assert!(v["params"][k].as_u64().unwrap_or(0) > 0, "params.{k}");
    }
    let lora = v["params"]["lora"].as_f64().unwrap();
    assert!((lora - 55e6).abs() / 55e6 < 0.10, "{lora}");
    assert!((v["schedule"]["plan_noise_std"].as_f64().unwrap() - 0.089).abs() < 0.004);
    assert_eq!(v["tokens"]["visual"], 4);
    assert_eq!(v["tokens"]["plan"], 8);
    assert_eq!(v["horizon"], 8);
    assert_eq!(v["image_size"], 224);
}

#[test]
fn act_prints_an_h_step_chunk() {
    let v = json_of(&[
        "act",
        "--preset",
        "small",
        "--random-init",
        "--seed",
        "3",
        "--k",
        "2",
        "--synthetic-obs",
        "--json",
    ]);
    let a = v["actions"].as_array().expect("actions");
    assert_eq!(a.len(), 8);
    assert!(a.iter().all(|r| r.as_array().map(|x| x.len()) == Some(7)));
    assert_eq!(v["k"], 2);
    let again = json_of(&[
        "act",
        "--preset",
        "small",
        "--random-init",
        "--seed",
        "3",
        "--k",
        "2",
        "--synthetic-obs",
        "--json",
    ]);
    assert_eq!(v, again, "same seed, same output");
}

struct Server(Child);
impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// openpi-client's `WebsocketClientPolicy` and an OFT json_numpy client against `pearl serve`
/// with a random-init small policy. Needs the simulator venv (`PEARL_PYTHON`, set by `.ci/run`).
#[test]
fn serve_answers_openpi_and_oft_clients() {
    let Ok(python) = std::env::var("PEARL_PYTHON") else {
        eprintln!("SKIPPED: set PEARL_PYTHON to a Python with openpi-client (scripts/setup.sh makes .venv)");
        return;
    };
    let port = free_port();
    let child = pearl()
        .args([
            "serve",
            "--random-init",
            "--preset",
            "small",
            "--port",
            &port.to_string(),
            "--k",
            "2",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("start pearl serve");
    let _server = Server(child);
    let t0 = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "server did not come up"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../../python");
    let out = Command::new(python)
        .args(["-m", "pytest", "-q", "tests/test_server_clients.py"])
        .current_dir(root)
        .env("PEARL_SERVER_URL", format!("127.0.0.1:{port}"))
        .output()
        .expect("run pytest");
    let log = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "client tests failed:\n{log}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(log.contains("passed") && !log.contains("skipped"), "{log}");
}
