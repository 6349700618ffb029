//! Bounded work per request: a forward whose answer nobody waits for any more gives its worker
//! back at once. Real servers (in process on 127.0.0.1:0, and the binary) with the tiny fixture
//! model, real tonic clients, pairs of 4096 keypoints with a 10000-iteration Sinkhorn budget and
//! no early stop: minutes of work each if they ran to the end.
#![cfg(feature = "server")]

mod common;
#[path = "common/server.rs"]
mod server;

#[allow(unused_imports)] // the server helpers reach them through the crate root
use common::{fixture_dir, load_model, sigterm_and_wait, spawn_on_port_0, Cases};
use makegnn::client::{image_f32, proto, Client};
use server::*;
use std::process::Command;
use std::time::{Duration, Instant};
use tonic::Code;

/// The two tests that keep every core busy with unbounded forwards run one at a time: on a
/// 2-core machine, side by side, each would time the other's work.
static HEAVY: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// A forward of 10 000 Sinkhorn iterations on 4096 keypoints takes minutes; these bounds tell a
/// worker freed at its deadline from one that computed on, with room for a loaded machine.
const FREED_WITHIN: Duration = Duration::from_secs(15);

const DIM: usize = 32;

/// `n` keypoints on a 640 x 480 image with signed unit descriptors, from the project's generator.
fn image(n: usize, seed: u64) -> proto::Image {
    let mut rng = makegnn::engine::Rng::new(seed);
    let mut next = move || rng.next_f32();
    let kp: Vec<f32> = (0..n)
        .flat_map(|_| [next() * 640.0, next() * 480.0])
        .collect();
    let mut desc = Vec::with_capacity(n * DIM);
    for _ in 0..n {
        let row: Vec<f32> = (0..DIM).map(|_| next() - 0.5).collect();
        let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        desc.extend(row.iter().map(|v| v / norm));
    }
    image_f32(&kp, &desc, None, 640.0, 480.0)
}

fn request(id: &str, n: usize, iterations: Option<u32>) -> proto::MatchRequest {
    proto::MatchRequest {
        id: id.into(),
        image0: Some(image(n, 1)),
        image1: Some(image(n, 2)),
        options: iterations.map(|i| proto::MatchOptions {
            sinkhorn_iterations: Some(i),
            sinkhorn_tolerance: Some(0.0),
            ..Default::default()
        }),
    }
}

fn heavy_config() -> makegnn::service::ServeConfig {
    let mut cfg = test_config();
    cfg.workers = Some(2);
    cfg.limits.max_sinkhorn_iterations = 10_000;
    cfg.limits.max_queued_keypoints = 1 << 20;
    cfg
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn expired_forwards_free_their_workers() {
    let _one_at_a_time = HEAVY.lock().await;
    let t = TestServer::start(heavy_config()).await;
    let t0 = Instant::now();
    let mut heavy = Vec::new();
    for i in 0..2 {
        let mut c = t.client().await;
        heavy.push(tokio::spawn(async move {
            let r = c
                .match_pair_with_timeout(
                    request(&format!("heavy{i}"), 4096, Some(10_000)),
                    Duration::from_secs(3),
                )
                .await;
            (r, t0.elapsed())
        }));
    }
    tokio::time::sleep(Duration::from_secs(1)).await;
    let mut c = t.client().await;
    let sent = Instant::now();
    let small = c
        .match_pair_with_timeout(request("small", 64, None), Duration::from_secs(60))
        .await
        .expect("small request answered");
    let small_latency = sent.elapsed();
    assert_eq!(small.matches0.len(), 64);
    for h in heavy {
        let (r, took) = h.await.unwrap();
        let err = r.expect_err("a 10000-iteration 4096-keypoint pair does not finish in 3 s");
        assert_eq!(err.code(), Code::DeadlineExceeded, "{err:?}");
        assert!(took < FREED_WITHIN, "heavy request ended after {took:?}");
    }
    assert!(
        small_latency < FREED_WITHIN,
        "small request took {small_latency:?}"
    );
    // The handlers answered at the deadline; the workers count each interrupted forward as
    // they give it up.
    wait_until("both heavy forwards given up", || {
        t.server.stats().skipped_deadline == 2
    })
    .await;
    assert!(
        t0.elapsed() < FREED_WITHIN + Duration::from_secs(5),
        "workers freed after {:?}",
        t0.elapsed()
    );
    let s = t.server.stats();
    assert_eq!((s.computed, s.skipped_cancelled), (1, 0), "{s:?}");
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_over_the_iteration_cap_or_the_capacity_is_invalid() {
    let mut cfg = test_config();
    // The least the config check allows: one pair of 8192-keypoint images at 100 iterations.
    cfg.limits.max_queued_keypoints = 20_000;
    let t = TestServer::start(cfg).await;
    let mut c = t.client().await;
    let err = c
        .match_pair(request("over", 16, Some(1001)))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    assert!(
        err.message().contains("options.sinkhorn_iterations"),
        "{}",
        err.message()
    );
    // 8192 + 8192 keypoints with 1000 iterations cost 2 x 16384 units: never admissible here,
    // so INVALID_ARGUMENT, not a RESOURCE_EXHAUSTED worth retrying.
    let r = c.match_pair(request("fits", 64, Some(1000))).await;
    assert!(r.is_ok(), "{r:?}");
    let info = c.model_info().await.unwrap();
    assert_eq!(info.limits.unwrap().max_sinkhorn_iterations, 1000);
    let mut big = request("big", 0, Some(1000));
    big.image0 = Some(image(8192, 3));
    big.image1 = Some(image(8192, 4));
    let err = c.match_pair(big).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    assert!(
        err.message().contains("more than this server ever admits"),
        "{}",
        err.message()
    );
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_under_unbounded_work_exits_within_the_drain_timeout() {
    let _one_at_a_time = HEAVY.lock().await;
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_makegnn"));
    cmd.args([
        "serve",
        "--metrics-addr",
        "off",
        "--workers",
        "2",
        "--threads-per-worker",
        "1",
    ])
    .args([
        "--drain-timeout",
        "5s",
        "--max-sinkhorn-iterations",
        "10000",
    ])
    .args([
        "--max-queued-keypoints",
        "1048576",
        "--warmup-keypoints",
        "32",
        "--weights",
    ])
    .arg(fixture_dir().join("tiny_makegnn.safetensors"));
    let (mut child, addr) = spawn_on_port_0(&mut cmd, Duration::from_secs(30));
    let uri = format!("http://{addr}");
    let t0 = Instant::now();
    let mut c = loop {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "server never answered"
        );
        if let Ok(mut c) = Client::connect(uri.clone()).await {
            if c.match_pair(request("ready", 8, None)).await.is_ok() {
                break c;
            }
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let mut heavy = Vec::new();
    for i in 0..2 {
        let mut c = c.clone();
        heavy.push(tokio::spawn(async move {
            c.match_pair(request(&format!("heavy{i}"), 4096, Some(10_000)))
                .await
        }));
    }
    // Let both reach a worker, then ask the server to stop.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let _ = c.model_info().await;
    // --drain-timeout 5s: the exit must follow within seconds (the work would take minutes).
    let status = sigterm_and_wait(&mut child, Duration::from_secs(20)).await;
    assert!(status.success(), "{status:?}");
    for h in heavy {
        let err = h.await.unwrap().expect_err("interrupted by the shutdown");
        assert!(
            matches!(
                err.code(),
                Code::Unavailable | Code::Cancelled | Code::Unknown
            ),
            "{err:?}"
        );
    }
}
