//! Helpers of the service tests: a tiny-model server on 127.0.0.1:0, fixture requests with their
//! direct engine outputs, health and metrics probes.
#![allow(dead_code)]

use super::{load_model, Cases};
use makegnn::client::{image_f16, image_f32, proto, Client};
use makegnn::engine::{MatchOptions, MatchOutput, Model, Workspace};
use makegnn::service::{self, Limits, RunningServer, ServeConfig};
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};

pub const MODEL: &str = "tiny_makegnn";

/// Fixture cases small enough for service tests (everything but `large`).
pub fn case_names(cases: &Cases) -> Vec<String> {
    cases
        .names
        .iter()
        .filter(|c| c.as_str() != "large")
        .cloned()
        .collect()
}

/// A config for tests: ephemeral ports, one single-threaded worker, small warm-up.
pub fn test_config() -> ServeConfig {
    ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        metrics_addr: Some("127.0.0.1:0".parse().unwrap()),
        workers: Some(1),
        threads_per_worker: Some(1),
        cores: Some(2),
        spread: true,
        limits: Limits::default(),
        drain_timeout: Duration::from_secs(20),
        max_connection_age: None,
        warmup_keypoints: 32,
        tls: None,
        auth_token: None,
    }
}

/// A config whose queue holds requests until `max_pairs` are queued (or a drain), so tests can
/// fill it deterministically.
pub fn holding_config(max_pairs: usize) -> ServeConfig {
    let mut c = test_config();
    c.limits.max_batch_pairs = max_pairs;
    c.limits.max_queue_delay = Duration::from_secs(600);
    c
}

pub struct TestServer {
    pub server: RunningServer,
    pub model: Arc<Model>,
}

impl TestServer {
    pub async fn start(cfg: ServeConfig) -> TestServer {
        Self::start_model(cfg, MODEL).await
    }

    /// A server on the fixture model `name`.
    pub async fn start_model(cfg: ServeConfig, name: &str) -> TestServer {
        let model = Arc::new(load_model(name));
        let server = service::start(cfg, Arc::clone(&model))
            .await
            .expect("server starts");
        server.wait_ready().await.expect("server warms up");
        TestServer { server, model }
    }

    /// A server whose workers run `wrap(model)` instead of the model (fault injection).
    pub async fn start_with_backend(
        cfg: ServeConfig,
        wrap: impl FnOnce(Arc<Model>) -> Arc<dyn service::Backend>,
    ) -> TestServer {
        let model = Arc::new(load_model(MODEL));
        let backend = wrap(Arc::clone(&model));
        let server = service::start_with_backend(cfg, Arc::clone(&model), backend)
            .await
            .expect("server starts");
        server.wait_ready().await.expect("server warms up");
        TestServer { server, model }
    }

    pub fn uri(&self) -> String {
        format!("http://{}", self.server.addr())
    }

    pub async fn client(&self) -> Client {
        Client::connect(self.uri()).await.expect("client connects")
    }

    pub async fn channel(&self) -> tonic::transport::Channel {
        tonic::transport::Endpoint::from_shared(self.uri())
            .expect("uri")
            .connect()
            .await
            .expect("connects")
    }

    pub async fn health(&self, service: &str) -> Result<ServingStatus, tonic::Status> {
        let mut h = HealthClient::new(self.channel().await);
        let r = h
            .check(HealthCheckRequest {
                service: service.into(),
            })
            .await?;
        Ok(r.into_inner().status())
    }

    pub async fn scrape(&self) -> String {
        http_get(self.server.metrics_addr().expect("metrics on"), "/metrics").await
    }
}

pub async fn http_get(addr: SocketAddr, path: &str) -> String {
    let mut s = tokio::net::TcpStream::connect(addr).await.expect("connect");
    s.write_all(format!("GET {path} HTTP/1.1\r\nHost: test\r\n\r\n").as_bytes())
        .await
        .expect("write");
    let mut out = String::new();
    s.read_to_string(&mut out).await.expect("read");
    out
}

/// The value of one metric line (`name{labels}` exactly as rendered), or None.
pub fn metric(text: &str, series: &str) -> Option<f64> {
    text.lines().find_map(|l| {
        l.strip_prefix(series)?
            .strip_prefix(' ')?
            .trim()
            .parse()
            .ok()
    })
}

/// Poll until `f` holds (fails the test after 20 s; never used as a timing assertion).
pub async fn wait_until(what: &str, mut f: impl FnMut() -> bool) {
    let t0 = std::time::Instant::now();
    while !f() {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "timed out waiting: {what}"
        );
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
}

/// A fixture case as a request (f32 or f16 descriptors) plus the engine's direct output on the
/// same (for f16: rounded) inputs.
pub struct Case {
    pub name: String,
    pub request: proto::MatchRequest,
    pub expected: MatchOutput,
}

fn round_f16(v: &[f32]) -> Vec<f32> {
    v.iter().map(|&x| half::f16::from_f32(x).to_f32()).collect()
}

pub fn case(model: &Model, cases: &Cases, name: &str, id: &str, f16: bool) -> Case {
    let mut imgs = [cases.input(name, 0), cases.input(name, 1)];
    if f16 {
        for im in &mut imgs {
            im.descriptors = round_f16(&im.descriptors);
        }
    }
    let opts: MatchOptions = MatchOptions {
        return_indices: true,
        ..cases.options(name)
    };
    let (a, b) = (imgs[0].as_input(), imgs[1].as_input());
    let expected = model
        .forward(&mut Workspace::default(), &a, &b, &opts)
        .expect("fixture is valid");
    let img = if f16 { image_f16 } else { image_f32 };
    let request = proto::MatchRequest {
        id: id.into(),
        image0: Some(img(a.keypoints, a.descriptors, a.scores, a.width, a.height)),
        image1: Some(img(b.keypoints, b.descriptors, b.scores, b.width, b.height)),
        options: Some(proto::MatchOptions {
            threshold: Some(opts.threshold),
            sinkhorn_iterations: Some(opts.sinkhorn_iters as u32),
            sampling_ratio: Some(opts.ratio),
            k: opts.k.map(|k| k as u32),
            return_sampled_indices: true,
            sinkhorn_tolerance: None,
            prune_threshold: (opts.prune_threshold > 0.0).then_some(opts.prune_threshold),
            exit_confidence: (opts.exit_confidence > 0.0).then_some(opts.exit_confidence),
            rescore: opts.rescore,
        }),
    };
    Case {
        name: name.into(),
        request,
        expected,
    }
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The response equals the direct engine output bit for bit.
pub fn assert_same(tag: &str, got: &proto::MatchResponse, want: &MatchOutput) {
    assert_eq!(got.matches0, want.matches0, "{tag}: matches0");
    assert_eq!(got.matches1, want.matches1, "{tag}: matches1");
    assert_eq!(bits(&got.scores0), bits(&want.scores0), "{tag}: scores0");
    assert_eq!(bits(&got.scores1), bits(&want.scores1), "{tag}: scores1");
    assert_eq!(
        bits(&got.matchability0),
        bits(&want.matchability0),
        "{tag}: matchability0"
    );
    assert_eq!(
        bits(&got.matchability1),
        bits(&want.matchability1),
        "{tag}: matchability1"
    );
    let sampled: Vec<[Vec<u32>; 2]> = got
        .sampled
        .iter()
        .map(|s| [s.indices0.clone(), s.indices1.clone()])
        .collect();
    assert_eq!(sampled, want.sampled, "{tag}: sampled indices");
    assert_eq!(
        got.sinkhorn_iterations as usize, want.sinkhorn_iterations,
        "{tag}: sinkhorn iterations"
    );
    assert_eq!(got.rescored, want.rescored, "{tag}: rescored");
}
