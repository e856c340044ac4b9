//! Concurrent clients are batched into shared `infer_batch` calls; nothing is lost or mixed up.

mod common;

use std::sync::atomic::Ordering;
use std::time::Instant;

use common::*;

const CLIENTS: usize = 8;
const REQUESTS: usize = 50;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn eight_clients_fifty_requests_batched() {
    let mock = Mock::new(4);
    let srv = start(mock.clone(), test_config()).await;
    let addr = srv.addr;
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    for c in 0..CLIENTS {
        tasks.push(tokio::spawn(async move {
            let (mut ws, _) = connect(addr).await;
            let mut batch_sizes = Vec::new();
            for r in 0..REQUESTS {
                // Each client's state identifies (client, step): a mix-up would show.
                let x = (c * 1000 + r) as f64;
                let reply = infer(&mut ws, libero_obs(&[x; 8], "go", c as u8, 0)).await;
                let a = actions_of(&reply);
                assert_eq!(a[0][0], x as f32, "client {c} step {r}");
                assert_eq!(a[0][3], c as f32, "client {c} step {r}: wrong image");
                // History: last row is this step, the one before is the previous step.
                let prev = if r == 0 { x } else { x - 1.0 };
                assert_eq!(a[P - 1][1], x as f32);
                assert_eq!(a[P - 2][1], prev as f32);
                let st = get(&reply, "server_timing").unwrap();
                batch_sizes.push(get(st, "batch_size").unwrap().as_u64().unwrap());
            }
            batch_sizes
        }));
    }
    let mut answered = 0;
    let mut seen_max = 0;
    for t in tasks {
        let sizes = t.await.unwrap();
        answered += sizes.len();
        seen_max = seen_max.max(*sizes.iter().max().unwrap());
    }
    let wall = t0.elapsed();
    assert_eq!(answered, CLIENTS * REQUESTS);

    let st = stats(addr).await;
    assert_eq!(st.requests, (CLIENTS * REQUESTS) as u64, "{st:?}");
    assert_eq!(mock.items.load(Ordering::SeqCst), CLIENTS * REQUESTS);
    assert_eq!(st.batches, mock.calls.load(Ordering::SeqCst) as u64);
    assert!(st.max_batch_size > 1, "no batching: {st:?}");
    assert!(st.max_batch_size <= 8);
    assert_eq!(st.max_batch_size, seen_max);
    assert!(st.mean_batch_size > 1.5, "{st:?}");
    assert_eq!(st.policy_errors + st.bad_requests + st.busy_rejections, 0);
    eprintln!(
        "batching: {answered} requests in {:.0} ms, {} batches, mean {:.2}, max {}, \
         mean infer {:.1} ms",
        wall.as_secs_f64() * 1000.0,
        st.batches,
        st.mean_batch_size,
        st.max_batch_size,
        st.mean_infer_ms
    );
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn max_batch_one_disables_batching() {
    let cfg = pearl_serve::ServerConfig {
        max_batch: 1,
        ..test_config()
    };
    let mock = Mock::new(2);
    let srv = start(mock.clone(), cfg).await;
    let addr = srv.addr;
    let mut tasks = Vec::new();
    for c in 0..4 {
        tasks.push(tokio::spawn(async move {
            let (mut ws, _) = connect(addr).await;
            for _ in 0..5 {
                infer(&mut ws, libero_obs(&[c as f64; 8], "go", 0, 0)).await;
            }
        }));
    }
    for t in tasks {
        t.await.unwrap();
    }
    let st = stats(addr).await;
    assert_eq!((st.requests, st.batches, st.max_batch_size), (20, 20, 1));
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn shutdown_closes_websockets() {
    let srv = start(Mock::new(0), test_config()).await;
    let addr = srv.addr;
    let (mut ws, _) = connect(addr).await;
    infer(&mut ws, libero_obs(&[1.0; 8], "go", 0, 0)).await;
    let t0 = Instant::now();
    srv.shutdown().await.unwrap();
    assert!(t0.elapsed().as_secs_f64() < 3.0);
    match recv(&mut ws).await {
        tokio_tungstenite::tungstenite::Message::Close(Some(f)) => {
            assert_eq!(u16::from(f.code), 1001)
        }
        other => panic!("{other:?}"),
    }
    assert!(tokio::net::TcpStream::connect(addr).await.is_err());
}

#[tokio::test]
async fn lone_client_skips_the_batch_wait() {
    // A long batch_wait would cost every request of a single client 300 ms; the batcher
    // flushes as soon as every connected client is in the batch.
    let cfg = pearl_serve::ServerConfig {
        batch_wait: std::time::Duration::from_millis(300),
        ..test_config()
    };
    let srv = start(Mock::new(0), cfg).await;
    let (mut ws, _) = connect(srv.addr).await;
    let t0 = Instant::now();
    for _ in 0..5 {
        infer(&mut ws, libero_obs(&[1.0; 8], "go", 0, 0)).await;
    }
    let ws_ms = t0.elapsed().as_secs_f64() * 1000.0;
    drop(ws);
    // Wait (bounded) until the server has seen the websocket go away.
    for _ in 0..200 {
        if stats(srv.addr).await.ws_active == 0 {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
    let body = serde_json::json!({
        "full_image": jnp_image(16, 0),
        "wrist_image": jnp_image(16, 0),
        "state": jnp("<f4", &[8], &f32_bytes(&[0.0; 8])),
        "instruction": "go",
    })
    .to_string();
    let t0 = Instant::now();
    let (code, _) = http(srv.addr, "POST", "/act", body.as_bytes()).await;
    let http_ms = t0.elapsed().as_secs_f64() * 1000.0;
    assert_eq!(code, 200);
    assert!(
        ws_ms < 5.0 * 300.0 * 0.5,
        "5 ws requests took {ws_ms:.0} ms"
    );
    assert!(http_ms < 250.0, "/act took {http_ms:.0} ms");
    srv.shutdown().await.unwrap();
}

#[tokio::test]
async fn full_queue_answers_busy() {
    let cfg = pearl_serve::ServerConfig {
        max_batch: 1,
        max_queue: 1,
        ..test_config()
    };
    let srv = start(Mock::new(500), cfg).await;
    let addr = srv.addr;
    let body = serde_json::json!({
        "full_image": jnp_image(16, 0),
        "wrist_image": jnp_image(16, 0),
        "state": jnp("<f4", &[8], &f32_bytes(&[0.0; 8])),
        "instruction": "go",
    })
    .to_string();
    let mut tasks = Vec::new();
    for _ in 0..4 {
        let b = body.clone();
        tasks.push(tokio::spawn(async move {
            http(addr, "POST", "/act", b.as_bytes()).await
        }));
    }
    let mut codes = Vec::new();
    for t in tasks {
        let (code, reply) = t.await.unwrap();
        if code == 503 {
            assert!(reply.contains("busy"), "{reply}");
        }
        codes.push(code);
    }
    assert!(codes.contains(&200) && codes.contains(&503), "{codes:?}");
    let st = stats(addr).await;
    assert!(st.busy_rejections >= 1, "{st:?}");
    srv.shutdown().await.unwrap();
}
