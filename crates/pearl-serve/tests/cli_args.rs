//! Compiles and checks the `pearl serve` flags kept in pearl-cli (they map onto ServerConfig).

#[path = "../../pearl-cli/src/cmd/serve_args.rs"]
mod serve_args;

use clap::Parser;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    serve: serve_args::ServeArgs,
}

#[test]
fn defaults_match_server_config() {
    let cli = Cli::try_parse_from(["pearl"]).unwrap();
    assert_eq!(cli.serve.addr(), "127.0.0.1:8000");
    assert_eq!(
        cli.serve.server_config().unwrap(),
        pearl_serve::ServerConfig::default()
    );
}

#[test]
fn flags_map_and_validate() {
    let cli = Cli::try_parse_from([
        "pearl",
        "--port",
        "8777",
        "--batch-wait-ms",
        "5",
        "--max-batch",
        "16",
        "--ws-keep-open-on-error",
    ])
    .unwrap();
    let cfg = cli.serve.server_config().unwrap();
    assert_eq!(cfg.batch_wait, std::time::Duration::from_millis(5));
    assert_eq!(cfg.max_batch, 16);
    assert!(!cfg.ws_close_on_error);
    let bad = Cli::try_parse_from(["pearl", "--max-batch", "0"]).unwrap();
    assert!(bad.serve.server_config().is_err());
    let bad = Cli::try_parse_from(["pearl", "--idle-timeout-s=-1"]).unwrap();
    assert!(bad.serve.server_config().is_err());
}
