//! Prometheus metrics: handles registered once on this server's own recorder (no global
//! recorder, so several servers can live in one process), explicit histogram buckets (true
//! Prometheus histograms, aggregatable across pods), and a small `/metrics` HTTP endpoint on its
//! own port that answers 404 for every other path (it is no health endpoint). Atomic mirrors of
//! the key counters feed [`StatsSnapshot`] for tests and logs.
//!
//! The endpoint is ours rather than the exporter's `http-listener` (not compiled in): that one
//! binds its own socket inside `build()` and never reports the bound address, so a server on
//! port 0 (every integration test, any ephemeral deployment) could not say where its metrics
//! are, and it answers every path; here the listener is bound with the gRPC one at start, its
//! errors are start errors, and `RunningServer::metrics_addr` is the real port.

use super::error::RejectReason;
use metrics::{Counter, Gauge, Histogram, Key, Label, Metadata, Recorder};
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;
use tonic::Code;

const DURATION_BUCKETS: &[f64] = &[
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
];
const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 32.0, 64.0];
const KEYPOINT_BUCKETS: &[f64] = &[
    0.0, 64.0, 128.0, 256.0, 512.0, 1024.0, 2048.0, 4096.0, 8192.0, 16384.0,
];

pub const REQUEST_DURATION: &str = "makegnn_request_duration_seconds";
pub const QUEUE_DURATION: &str = "makegnn_queue_duration_seconds";
pub const COMPUTE_DURATION: &str = "makegnn_compute_duration_seconds";
pub const BATCH_SIZE: &str = "makegnn_batch_size";
pub const QUEUE_DEPTH: &str = "makegnn_queue_depth";
pub const IN_FLIGHT: &str = "makegnn_in_flight_requests";
pub const REJECTIONS: &str = "makegnn_rejections_total";
pub const KEYPOINTS: &str = "makegnn_keypoints_per_request";
pub const REQUESTS: &str = "makegnn_requests_total";
pub const SKIPPED: &str = "makegnn_skipped_total";
pub const PAIRS: &str = "makegnn_pairs_computed_total";
pub const BUILD_INFO: &str = "makegnn_build_info";
pub const WORKER_PANICS: &str = "makegnn_worker_panics_total";
pub const SPREAD: &str = "makegnn_spread_forwards_total";
pub const AUTH_FAILURES: &str = "makegnn_auth_failures_total";

/// The gRPC codes counted in `makegnn_requests_total{code}`.
const CODES: [Code; 9] = [
    Code::Ok,
    Code::Cancelled,
    Code::InvalidArgument,
    Code::DeadlineExceeded,
    Code::ResourceExhausted,
    Code::Internal,
    Code::Unavailable,
    Code::OutOfRange,
    Code::Unknown,
];

/// Counters for tests and shutdown logs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StatsSnapshot {
    /// Requests admitted into the queue.
    pub admitted: u64,
    /// Requests refused by admission (any reason).
    pub rejected: u64,
    /// Pairs the engine computed.
    pub computed: u64,
    /// Queued requests dropped without computing because the client went away.
    pub skipped_cancelled: u64,
    /// Queued requests answered DEADLINE_EXCEEDED without computing.
    pub skipped_deadline: u64,
    /// Requests currently queued.
    pub queued: u64,
    /// Unary and stream requests whose handler is still waiting for an answer.
    pub in_flight: u64,
    /// Batches dispatched to workers.
    pub batches: u64,
    /// Engine panics caught by a worker (each failed one request with INTERNAL).
    pub worker_panics: u64,
    /// Pairs that arrived alone and ran on every core (work-conserving parallelism).
    pub spread: u64,
    /// Requests refused UNAUTHENTICATED (missing or wrong bearer token).
    pub auth_failures: u64,
}

#[derive(Default)]
struct Mirror {
    admitted: AtomicU64,
    rejected: AtomicU64,
    computed: AtomicU64,
    skipped_cancelled: AtomicU64,
    skipped_deadline: AtomicU64,
    queued: AtomicU64,
    in_flight: AtomicU64,
    batches: AtomicU64,
    worker_panics: AtomicU64,
    spread: AtomicU64,
    auth_failures: AtomicU64,
}

pub struct Metrics {
    handle: PrometheusHandle,
    request_duration: Histogram,
    queue_duration: Histogram,
    compute_duration: Histogram,
    batch_size: Histogram,
    keypoints: Histogram,
    queue_depth: Gauge,
    in_flight: Gauge,
    rejections: Vec<(RejectReason, Counter)>,
    requests: Vec<(Code, Counter)>,
    skipped_cancelled: Counter,
    skipped_deadline: Counter,
    pairs: Counter,
    worker_panics: Counter,
    spread: Counter,
    auth_failures: Counter,
    mirror: Mirror,
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Metrics")
            .field("stats", &self.snapshot())
            .finish()
    }
}

static META: Metadata<'static> = Metadata::new("makegnn", metrics::Level::INFO, None);

impl Metrics {
    pub fn new() -> Metrics {
        let mut b = PrometheusBuilder::new();
        for (name, buckets) in [
            (REQUEST_DURATION, DURATION_BUCKETS),
            (QUEUE_DURATION, DURATION_BUCKETS),
            (COMPUTE_DURATION, DURATION_BUCKETS),
            (BATCH_SIZE, BATCH_BUCKETS),
            (KEYPOINTS, KEYPOINT_BUCKETS),
        ] {
            // Only fails on empty buckets, which these are not.
            b = match b.set_buckets_for_metric(Matcher::Full(name.to_string()), buckets) {
                Ok(b) => b,
                Err(_) => PrometheusBuilder::new(),
            };
        }
        let recorder = b.build_recorder();
        let handle = recorder.handle();
        let describe = |name: &'static str, unit: Option<metrics::Unit>, what: &'static str| {
            // Each kind has its own describe call; the exporter keeps one description per name.
            recorder.describe_histogram(name.into(), unit, what.into());
        };
        describe(
            REQUEST_DURATION,
            Some(metrics::Unit::Seconds),
            "Match / MatchStream request time from receipt to answer",
        );
        describe(
            QUEUE_DURATION,
            Some(metrics::Unit::Seconds),
            "time from admission until a worker starts the pair",
        );
        describe(
            COMPUTE_DURATION,
            Some(metrics::Unit::Seconds),
            "engine time per pair",
        );
        describe(BATCH_SIZE, None, "pairs per dispatched batch");
        describe(KEYPOINTS, None, "keypoints per request (both images)");
        recorder.describe_gauge(
            QUEUE_DEPTH.into(),
            None,
            "requests waiting in the queue".into(),
        );
        recorder.describe_gauge(
            IN_FLIGHT.into(),
            None,
            "requests received and not yet answered".into(),
        );
        recorder.describe_counter(
            REJECTIONS.into(),
            None,
            "requests refused before the engine, by reason".into(),
        );
        recorder.describe_counter(
            REQUESTS.into(),
            None,
            "answered requests by gRPC code".into(),
        );
        recorder.describe_counter(
            SKIPPED.into(),
            None,
            "queued requests dropped without computing, by reason".into(),
        );
        recorder.describe_counter(PAIRS.into(), None, "pairs computed by the engine".into());
        recorder.describe_gauge(BUILD_INFO.into(), None, "build information".into());
        recorder.describe_counter(
            WORKER_PANICS.into(),
            None,
            "engine panics caught by a worker (the request got INTERNAL)".into(),
        );
        recorder.describe_counter(
            SPREAD.into(),
            None,
            "pairs that arrived alone and ran on every core of the worker layout".into(),
        );
        recorder.describe_counter(
            AUTH_FAILURES.into(),
            None,
            "requests refused UNAUTHENTICATED (missing or wrong bearer token)".into(),
        );

        let h = |name: &'static str| recorder.register_histogram(&Key::from_name(name), &META);
        let labeled = |name: &'static str, k: &'static str, v: &'static str| {
            Key::from_parts(name, vec![Label::new(k, v)])
        };
        let build = recorder.register_gauge(
            &labeled(BUILD_INFO, "version", env!("CARGO_PKG_VERSION")),
            &META,
        );
        build.set(1.0);
        let rejections = RejectReason::ALL
            .iter()
            .map(|&r| {
                let c =
                    recorder.register_counter(&labeled(REJECTIONS, "reason", r.as_str()), &META);
                c.absolute(0);
                (r, c)
            })
            .collect();
        let requests = CODES
            .iter()
            .map(|&code| {
                let c = recorder.register_counter(
                    &labeled(REQUESTS, "code", super::error::code_name(code)),
                    &META,
                );
                c.absolute(0);
                (code, c)
            })
            .collect();
        let skipped_cancelled =
            recorder.register_counter(&labeled(SKIPPED, "reason", "cancelled"), &META);
        let skipped_deadline =
            recorder.register_counter(&labeled(SKIPPED, "reason", "deadline"), &META);
        skipped_cancelled.absolute(0);
        skipped_deadline.absolute(0);
        let pairs = recorder.register_counter(&Key::from_name(PAIRS), &META);
        pairs.absolute(0);
        let worker_panics = recorder.register_counter(&Key::from_name(WORKER_PANICS), &META);
        worker_panics.absolute(0);
        let spread = recorder.register_counter(&Key::from_name(SPREAD), &META);
        spread.absolute(0);
        let auth_failures = recorder.register_counter(&Key::from_name(AUTH_FAILURES), &META);
        auth_failures.absolute(0);
        let queue_depth = recorder.register_gauge(&Key::from_name(QUEUE_DEPTH), &META);
        let in_flight = recorder.register_gauge(&Key::from_name(IN_FLIGHT), &META);
        queue_depth.set(0.0);
        in_flight.set(0.0);
        Metrics {
            request_duration: h(REQUEST_DURATION),
            queue_duration: h(QUEUE_DURATION),
            compute_duration: h(COMPUTE_DURATION),
            batch_size: h(BATCH_SIZE),
            keypoints: h(KEYPOINTS),
            queue_depth,
            in_flight,
            rejections,
            requests,
            skipped_cancelled,
            skipped_deadline,
            pairs,
            worker_panics,
            spread,
            auth_failures,
            handle,
            mirror: Mirror::default(),
        }
    }

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        self.handle.render()
    }

    /// Drop stale histogram samples; run every few seconds.
    pub fn upkeep(&self) {
        self.handle.run_upkeep();
    }

    pub fn snapshot(&self) -> StatsSnapshot {
        let m = &self.mirror;
        let g = |a: &AtomicU64| a.load(Ordering::Acquire);
        StatsSnapshot {
            admitted: g(&m.admitted),
            rejected: g(&m.rejected),
            computed: g(&m.computed),
            skipped_cancelled: g(&m.skipped_cancelled),
            skipped_deadline: g(&m.skipped_deadline),
            queued: g(&m.queued),
            in_flight: g(&m.in_flight),
            batches: g(&m.batches),
            worker_panics: g(&m.worker_panics),
            spread: g(&m.spread),
            auth_failures: g(&m.auth_failures),
        }
    }

    pub fn on_rejected(&self, reason: RejectReason) {
        self.mirror.rejected.fetch_add(1, Ordering::AcqRel);
        if let Some((_, c)) = self.rejections.iter().find(|(r, _)| *r == reason) {
            c.increment(1);
        }
    }

    pub fn on_admitted(&self, keypoints: usize) {
        self.mirror.admitted.fetch_add(1, Ordering::AcqRel);
        let q = self.mirror.queued.fetch_add(1, Ordering::AcqRel) + 1;
        self.queue_depth.set(q as f64);
        self.keypoints.record(keypoints as f64);
    }

    /// A request left the queue (taken by a worker, skipped, or flushed).
    pub fn on_dequeued(&self, n: usize) {
        let q = self
            .mirror
            .queued
            .fetch_sub(n as u64, Ordering::AcqRel)
            .saturating_sub(n as u64);
        self.queue_depth.set(q as f64);
    }

    pub fn on_batch(&self, size: usize) {
        self.mirror.batches.fetch_add(1, Ordering::AcqRel);
        self.batch_size.record(size as f64);
    }

    pub fn on_spread(&self) {
        self.mirror.spread.fetch_add(1, Ordering::AcqRel);
        self.spread.increment(1);
    }

    pub fn on_worker_panic(&self) {
        self.mirror.worker_panics.fetch_add(1, Ordering::AcqRel);
        self.worker_panics.increment(1);
    }

    pub fn on_auth_failure(&self) {
        self.mirror.auth_failures.fetch_add(1, Ordering::AcqRel);
        self.auth_failures.increment(1);
    }

    pub fn on_skipped_cancelled(&self) {
        self.mirror.skipped_cancelled.fetch_add(1, Ordering::AcqRel);
        self.skipped_cancelled.increment(1);
    }

    pub fn on_skipped_deadline(&self) {
        self.mirror.skipped_deadline.fetch_add(1, Ordering::AcqRel);
        self.skipped_deadline.increment(1);
        self.on_rejected(RejectReason::Deadline);
    }

    pub fn on_computed(&self, queue: Duration, compute: Duration) {
        self.mirror.computed.fetch_add(1, Ordering::AcqRel);
        self.pairs.increment(1);
        self.queue_duration.record(queue.as_secs_f64());
        self.compute_duration.record(compute.as_secs_f64());
    }

    pub fn on_answered(&self, code: Code, elapsed: Duration) {
        self.request_duration.record(elapsed.as_secs_f64());
        let c = self
            .requests
            .iter()
            .find(|(k, _)| *k == code)
            .or_else(|| self.requests.iter().find(|(k, _)| *k == Code::Unknown));
        if let Some((_, c)) = c {
            c.increment(1);
        }
    }

    pub fn in_flight_inc(&self) {
        let v = self.mirror.in_flight.fetch_add(1, Ordering::AcqRel) + 1;
        self.in_flight.set(v as f64);
    }

    pub fn in_flight_dec(&self) {
        let v = self
            .mirror
            .in_flight
            .fetch_sub(1, Ordering::AcqRel)
            .saturating_sub(1);
        self.in_flight.set(v as f64);
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics::new()
    }
}

/// Serve `GET /metrics` on `listener` until `shutdown` resolves. Any other path is 404.
pub async fn serve_http(
    listener: TcpListener,
    metrics: std::sync::Arc<Metrics>,
    shutdown: impl std::future::Future<Output = ()>,
) {
    tokio::pin!(shutdown);
    loop {
        let conn = tokio::select! {
            _ = &mut shutdown => return,
            c = listener.accept() => c,
        };
        let Ok((mut sock, _)) = conn else { continue };
        let metrics = std::sync::Arc::clone(&metrics);
        tokio::spawn(async move {
            let mut buf = Vec::with_capacity(1024);
            let mut chunk = [0u8; 1024];
            // Read the request head (bounded), with a timeout against idle connections.
            let read = tokio::time::timeout(Duration::from_secs(5), async {
                while !buf.windows(4).any(|w| w == b"\r\n\r\n") && buf.len() < 8192 {
                    match sock.read(&mut chunk).await {
                        Ok(0) | Err(_) => break,
                        Ok(n) => buf.extend_from_slice(&chunk[..n]),
                    }
                }
            })
            .await;
            if read.is_err() {
                return;
            }
            let head = String::from_utf8_lossy(&buf);
            let mut parts = head.split_whitespace();
            let (method, path) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
            let path = path.split('?').next().unwrap_or("");
            let (status, ctype, body) = if method == "GET" && path == "/metrics" {
                ("200 OK", "text/plain; version=0.0.4", metrics.render())
            } else {
                (
                    "404 Not Found",
                    "text/plain",
                    "only /metrics is served here\n".into(),
                )
            };
            let resp = format!(
                "HTTP/1.1 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                body.len()
            );
            let _ = sock.write_all(resp.as_bytes()).await;
            let _ = sock.shutdown().await;
        });
    }
}
