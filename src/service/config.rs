//! Server configuration (filled from CLI flags by `main.rs`, or directly by tests) and the
//! resolution of the worker / thread counts against the machine's cores.

use std::net::SocketAddr;
use std::time::Duration;

/// Limits on requests, the queue and batches.
#[derive(Clone, Debug, PartialEq)]
pub struct Limits {
    /// Most keypoints one image may carry.
    pub max_keypoints_per_image: usize,
    /// Admission bound: most cost (`decode::request_cost`: keypoints of both images plus the
    /// Sinkhorn budget's share) admitted and not yet answered (queued or being computed).
    pub max_queued_keypoints: usize,
    /// Admission bound: most requests admitted and not yet answered (queued or being computed).
    pub max_queued_requests: usize,
    /// Most pairs in one batch.
    pub max_batch_pairs: usize,
    /// Most cost in one batch, in the same units (a single larger pair still forms a batch of
    /// its own).
    pub max_batch_cost: usize,
    /// How long the oldest queued request may wait for its batch to fill before the batch is
    /// dispatched anyway. Zero: dispatch whatever is queued as soon as a worker is free.
    pub max_queue_delay: Duration,
    /// Most requests of one MatchStream being processed at once.
    pub stream_window: usize,
    /// Largest gRPC message accepted or sent, bytes (bigger ones get OUT_OF_RANGE).
    pub max_message_bytes: usize,
    /// Longest request id, bytes.
    pub max_id_bytes: usize,
    /// Largest Sinkhorn iteration budget a request may ask for (more: INVALID_ARGUMENT). The
    /// budget is also part of a request's admission cost (`decode::request_cost`).
    pub max_sinkhorn_iterations: usize,
    /// Most references of one MatchOneToMany call (each is one admitted request, so a call
    /// with more than `max_queued_requests` could never be admitted either).
    pub max_references: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_keypoints_per_image: 8192,
            // A few seconds of work on a small machine: overload is refused quickly instead of
            // building a queue whose wait outlives the clients' deadlines.
            max_queued_keypoints: 32_768,
            max_queued_requests: 64,
            // The engine computes every pair on its own (outputs do not depend on the batch), so
            // a batch is only a unit of dispatch: a large one makes its last pair wait behind the
            // others while another worker may take newer requests (the measurement is in
            // docs/architecture.md).
            max_batch_pairs: 2,
            max_batch_cost: 16_384,
            max_queue_delay: Duration::ZERO,
            stream_window: 32,
            max_message_bytes: 32 << 20,
            max_id_bytes: 256,
            // Ten times the default budget: a larger one only lets one request hold a worker
            // longer (with the shipped weights real pairs run the whole default budget).
            max_sinkhorn_iterations: 1000,
            // A retrieval shortlist: localization backends send 5 to 50 references.
            max_references: 32,
        }
    }
}

/// TLS for the gRPC listener: the server's certificate chain and key, and optionally the CA that
/// client certificates must chain to (mutual TLS: clients without a valid certificate are refused
/// during the handshake). PEM contents, not paths; `Debug` never prints the key.
#[derive(Clone)]
pub struct TlsFiles {
    pub cert_pem: Vec<u8>,
    pub key_pem: Vec<u8>,
    pub client_ca_pem: Option<Vec<u8>>,
}

impl std::fmt::Debug for TlsFiles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TlsFiles")
            .field("cert_pem", &format_args!("{} bytes", self.cert_pem.len()))
            .field("key_pem", &"<redacted>")
            .field("mutual", &self.client_ca_pem.is_some())
            .finish()
    }
}

/// A secret string (the bearer token) that `Debug` does not print.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(pub String);

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("<redacted>")
    }
}

/// Everything `serve` needs besides the model.
#[derive(Clone, Debug)]
pub struct ServeConfig {
    /// gRPC listen address (port 0 picks a free port; see `RunningServer::addr`).
    pub addr: SocketAddr,
    /// Prometheus `/metrics` listen address; `None` disables the endpoint.
    pub metrics_addr: Option<SocketAddr>,
    /// Worker threads; `None`: derived from the cores and `threads_per_worker`.
    pub workers: Option<usize>,
    /// Threads of each worker's rayon pool; `None`: derived from the cores and `workers`.
    pub threads_per_worker: Option<usize>,
    /// Cores to plan for; `None`: `std::thread::available_parallelism()`.
    pub cores: Option<usize>,
    /// Work-conserving parallelism: with more than one worker, a pair that arrives alone runs
    /// on all the workers' threads (bit-identical output; `service::worker` explains the rule).
    pub spread: bool,
    pub limits: Limits,
    /// How long a shutdown may take to finish queued and in-flight work.
    pub drain_timeout: Duration,
    /// Server-side maximum connection age (`None`: unlimited); clients reconnect and rebalance.
    pub max_connection_age: Option<Duration>,
    /// Keypoints per image of the warm-up forward each worker runs before the server reports
    /// SERVING (0 skips the forward but still marks readiness after the workers start).
    pub warmup_keypoints: usize,
    /// TLS (and mutual TLS) on the gRPC listener; `None`: plaintext h2c.
    pub tls: Option<TlsFiles>,
    /// When set, every `makegnn.v1.Matcher` call must carry `authorization: Bearer <token>`
    /// (else UNAUTHENTICATED). Health and reflection stay open so that probes and tools work
    /// without the secret; they reveal no data.
    pub auth_token: Option<Secret>,
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig {
            addr: SocketAddr::from(([127, 0, 0, 1], 50051)),
            metrics_addr: Some(SocketAddr::from(([127, 0, 0, 1], 9464))),
            workers: None,
            threads_per_worker: None,
            cores: None,
            spread: true,
            limits: Limits::default(),
            drain_timeout: Duration::from_secs(30),
            max_connection_age: None,
            warmup_keypoints: 256,
            tls: None,
            auth_token: None,
        }
    }
}

/// Worker layout after resolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Threads {
    pub workers: usize,
    pub threads_per_worker: usize,
    /// Set when the request was reduced to fit the cores; a human-readable reason.
    pub clamped: Option<&'static str>,
}

/// Resolve workers x threads-per-worker against `cores` so the product never exceeds the cores.
/// Unset values default to fill the cores (workers = cores, 1 thread each, when neither is set:
/// single-threaded forwards in parallel are the fastest layout on few cores). A request that
/// would oversubscribe is clamped (and `clamped` says so; the caller logs a warning).
pub fn resolve_threads(cores: usize, workers: Option<usize>, tpw: Option<usize>) -> Threads {
    let cores = cores.max(1);
    let (mut w, mut t) = match (workers, tpw) {
        (None, None) => (cores, 1),
        (Some(w), None) => {
            let w = w.max(1);
            (w, (cores / w).max(1))
        }
        (None, Some(t)) => {
            let t = t.max(1);
            ((cores / t).max(1), t)
        }
        (Some(w), Some(t)) => (w.max(1), t.max(1)),
    };
    let mut clamped = None;
    if t > cores {
        t = cores;
        clamped = Some("threads per worker exceeded the cores");
    }
    if w * t > cores {
        w = (cores / t).max(1);
        clamped = Some("workers x threads per worker exceeded the cores");
    }
    Threads {
        workers: w,
        threads_per_worker: t,
        clamped,
    }
}

/// Parse a duration with its unit: "250us", "20ms", "1.5s", "2m". A bare number is refused
/// (milliseconds or seconds would both be a guess), except "0".
pub fn parse_duration(s: &str) -> Result<Duration, String> {
    let s = s.trim();
    let split = s
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(s.len());
    let (num, unit) = s.split_at(split);
    let v: f64 = num
        .parse()
        .map_err(|_| format!("`{s}` is not a duration (e.g. 500us, 20ms, 1.5s, 2m)"))?;
    let secs = match unit.trim() {
        "" if v == 0.0 => 0.0,
        "" => return Err(format!("`{s}` needs a unit: us, ms, s or m")),
        "us" | "µs" => v * 1e-6,
        "ms" => v * 1e-3,
        "s" => v,
        "m" | "min" => v * 60.0,
        u => return Err(format!("unknown unit `{u}` in `{s}` (use us, ms, s or m)")),
    };
    Duration::try_from_secs_f64(secs).map_err(|e| format!("`{s}`: {e}"))
}

/// Check the limits for consistency; the message names the offending setting.
pub fn check_limits(l: &Limits) -> Result<(), String> {
    let positive = [
        ("max_keypoints_per_image", l.max_keypoints_per_image),
        ("max_queued_requests", l.max_queued_requests),
        ("max_batch_pairs", l.max_batch_pairs),
        ("max_batch_cost", l.max_batch_cost),
        ("stream_window", l.stream_window),
        ("max_message_bytes", l.max_message_bytes),
        ("max_references", l.max_references),
    ];
    for (name, v) in positive {
        if v == 0 {
            return Err(format!("{name} must be at least 1"));
        }
    }
    let default_iters = crate::engine::MatchOptions::default().sinkhorn_iters;
    let largest = super::decode::request_cost(
        l.max_keypoints_per_image,
        l.max_keypoints_per_image,
        default_iters,
    );
    if l.max_queued_keypoints < largest {
        return Err(format!(
            "max_queued_keypoints ({}) must admit at least one pair of the largest images \
             ({} keypoints each, {default_iters} Sinkhorn iterations: cost {largest})",
            l.max_queued_keypoints, l.max_keypoints_per_image
        ));
    }
    if !(1..=crate::engine::MAX_SINKHORN_ITERATIONS).contains(&l.max_sinkhorn_iterations) {
        return Err(format!(
            "max_sinkhorn_iterations ({}) must lie in 1..={}",
            l.max_sinkhorn_iterations,
            crate::engine::MAX_SINKHORN_ITERATIONS
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_need_a_unit() {
        assert_eq!(parse_duration("20ms"), Ok(Duration::from_millis(20)));
        assert_eq!(parse_duration("1.5s"), Ok(Duration::from_millis(1500)));
        assert_eq!(parse_duration("250us"), Ok(Duration::from_micros(250)));
        assert_eq!(parse_duration("2m"), Ok(Duration::from_secs(120)));
        assert_eq!(parse_duration("0"), Ok(Duration::ZERO));
        assert!(parse_duration("7").unwrap_err().contains("unit"));
        assert!(parse_duration("fast").is_err());
        assert!(parse_duration("3h").is_err());
    }

    #[test]
    fn threads_never_oversubscribe() {
        for cores in 1..=16 {
            for w in [None, Some(0), Some(1), Some(2), Some(3), Some(64)] {
                for t in [None, Some(0), Some(1), Some(2), Some(5), Some(64)] {
                    let r = resolve_threads(cores, w, t);
                    assert!(r.workers >= 1 && r.threads_per_worker >= 1);
                    assert!(
                        r.workers * r.threads_per_worker <= cores,
                        "{cores} {w:?} {t:?}"
                    );
                }
            }
        }
        let r = resolve_threads(2, None, None);
        assert_eq!((r.workers, r.threads_per_worker, r.clamped), (2, 1, None));
        let r = resolve_threads(4, Some(2), None);
        assert_eq!((r.workers, r.threads_per_worker), (2, 2));
        assert!(resolve_threads(2, Some(2), Some(2)).clamped.is_some());
    }
}
