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
    // `--random-init` and `--synthetic-obs` are the defaults.
    let again = json_of(&[
        "act", "--preset", "small", "--seed", "3", "--k", "2", "--json",
    ]);
    assert_eq!(v, again, "same seed, same output");
}

/// A small checkpoint as a supervised run leaves it (config, weights, manifest, tokenizer,
/// statistics), 4-D actions and 3-D state.
fn make_checkpoint(dir: &std::path::Path) -> anyhow::Result<()> {
    use candle_core::{DType, Device};
    use pearl_model::checkpoint::{self, FrozenSources, Manifest, STATS_FILE, TOKENIZER_FILE};
    std::fs::create_dir_all(dir)?;
    let tok_path = dir.join(TOKENIZER_FILE);
    let tasks = ["pick up the object".to_string()];
    pearl_data::tokenize::build_word_level(
        &tasks,
        &pearl_data::tokenize::openvla_prompt("{instruction}"),
        &tok_path,
    )?;
    let tok = pearl_data::PromptTokenizer::word_level(&tok_path)?;
    let mut cfg = pearl_model::PearlConfig::small()
        .with_dims(4, 3)
        .with_vocab(tok.vocab_size());
    cfg.backbone.llm.num_hidden_layers = 1;
    cfg.backbone.llm.bos_token_id = tok.bos_id_or(cfg.backbone.llm.bos_token_id);
    let store = pearl_nn::store::ParamStore::new(5, pearl_model::params::trainable_sft);
    let _policy = pearl_model::PearlPolicy::new(&cfg, store.vb(DType::F32, &Device::Cpu))?;
    let manifest = Manifest::new(
        3,
        FrozenSources {
            init_seed: 5,
            ..Default::default()
        },
    );
    checkpoint::save(dir, &cfg, &store, &manifest)?;
    let stats = serde_json::json!({ "pearl": {
        "action": { "q01": [-1.0, -1.0, -1.0, -1.0], "q99": [1.0, 1.0, 1.0, 1.0] },
        "proprio": { "q01": [-1.0, -1.0, -1.0], "q99": [1.0, 1.0, 1.0] },
    }});
    std::fs::write(dir.join(STATS_FILE), stats.to_string())?;
    Ok(())
}

#[test]
fn info_and_act_read_a_checkpoint() -> anyhow::Result<()> {
    let tmp = tempfile::tempdir()?;
    make_checkpoint(&tmp.path().join("checkpoint"))?;
    let run = tmp.path().to_str().unwrap();
    let v = json_of(&["info", "--checkpoint", run, "--json"]);
    assert_eq!(v["checkpoint"]["step"], 3);
    assert_eq!(v["action_dim"], 4);
    assert_eq!(v["proprio_dim"], 3);
    assert_eq!(v["preset"], "small");
    let a = json_of(&["act", "--checkpoint", run, "--k", "1", "--json"]);
    let rows = a["actions"].as_array().expect("actions");
    assert_eq!(rows.len(), 8);
    assert!(rows
        .iter()
        .all(|r| r.as_array().map(|x| x.len()) == Some(4)));
    assert_eq!(a["k"], 1);
    assert_eq!(
        a,
        json_of(&["act", "--checkpoint", run, "--k", "1", "--json"])
    );
    // A directory that is no checkpoint is an error, not a panic.
    let out = pearl()
        .args([
            "info",
            "--checkpoint",
            tmp.path().join("nope").to_str().unwrap(),
        ])
        .output()?;
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nope"));
    Ok(())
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
