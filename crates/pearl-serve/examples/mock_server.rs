//! A policy server around a mock policy, for trying clients against the protocols:
//! `cargo run -p pearl-serve --example mock_server -- 127.0.0.1:8000`
//!
//! The mock returns, in every action row, the mean of the current state (column 0), the
//! mean of history row `t % P` (column 1) and the row index (last column).

use std::sync::Arc;

use pearl_serve::{PolicyInput, PolicyRunner, ServerConfig, ServerMetadata};

struct Mock;

impl PolicyRunner for Mock {
    fn metadata(&self) -> ServerMetadata {
        ServerMetadata::libero("mock")
    }

    fn infer_batch(&self, batch: &[PolicyInput]) -> anyhow::Result<Vec<Vec<Vec<f32>>>> {
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len().max(1) as f32;
        Ok(batch
            .iter()
            .map(|x| {
                (0..8)
                    .map(|t| {
                        let mut row = vec![0.0; 7];
                        row[0] = mean(&x.state);
                        row[1] = mean(&x.history[t % x.history.len()]);
                        row[6] = t as f32;
                        row
                    })
                    .collect()
            })
            .collect())
    }
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let addr = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "127.0.0.1:8000".to_string());
    let listener = tokio::net::TcpListener::bind(&addr).await?;
    eprintln!("mock policy server on {addr} (ws://{addr}/, POST http://{addr}/act)");
    pearl_serve::serve_with_shutdown(Arc::new(Mock), ServerConfig::default(), listener, async {
        let _ = tokio::signal::ctrl_c().await;
    })
    .await
}
