//! The JSON report of a run and its human-readable table.

use crate::pairs::Correctness;
use crate::runner::RunResult;
use crate::scrape::{diff, server_stats, ServerStats};
use hdrhistogram::Histogram;
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;

/// Latency percentiles in milliseconds.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct Latency {
    pub count: u64,
    pub mean: f64,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
}

impl Latency {
    pub fn of(h: &Histogram<u64>) -> Latency {
        if h.is_empty() {
            return Latency::default();
        }
        let ms = |v: u64| v as f64 / 1e3;
        Latency {
            count: h.len(),
            mean: h.mean() / 1e3,
            p50: ms(h.value_at_quantile(0.50)),
            p90: ms(h.value_at_quantile(0.90)),
            p99: ms(h.value_at_quantile(0.99)),
            p999: ms(h.value_at_quantile(0.999)),
            max: ms(h.max()),
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct Accuracy {
    #[serde(flatten)]
    pub counts: Correctness,
    /// Answers checked against the truth.
    pub pairs: u64,
    /// Fraction of returned matches that are correct.
    pub precision: Option<f64>,
    /// Fraction of true correspondences returned.
    pub recall: Option<f64>,
}

impl Accuracy {
    pub fn new(counts: Correctness, pairs: u64) -> Accuracy {
        Accuracy {
            counts,
            pairs,
            precision: counts.precision(),
            recall: counts.recall(),
        }
    }
}

/// Means of the per-response `timing` the server returns (ms; batch in pairs).
#[derive(Clone, Debug, Serialize)]
pub struct ResponseTiming {
    pub mean_queue_ms: f64,
    pub mean_compute_ms: f64,
    pub mean_batch_size: f64,
}

/// The settings of a run, echoed into the report.
#[derive(Clone, Debug, Serialize)]
pub struct RunInfo {
    pub label: Option<String>,
    pub target: String,
    /// "closed" or "open".
    pub mode: String,
    /// "unary" or "stream".
    pub api: String,
    pub concurrency: Option<usize>,
    pub rate: Option<f64>,
    pub arrival: Option<String>,
    pub max_outstanding: Option<usize>,
    pub keypoints: String,
    pub features: String,
    pub distinct_pairs: usize,
    pub descriptor_dim: usize,
    pub f16: bool,
    pub warmup_s: f64,
    pub duration_s: Option<f64>,
    pub requests: Option<u64>,
    pub connections: usize,
    pub streams: Option<usize>,
    pub model: Option<String>,
    pub server_limits: Option<serde_json::Value>,
}

#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub run: RunInfo,
    /// Length of the measured window (s).
    pub window_s: f64,
    /// Requests sent (closed loop) or due (open loop) in the window.
    pub sent: u64,
    pub ok: u64,
    /// OK answers per second over the window.
    pub throughput: f64,
    /// Requests per second offered (sent or due) over the window.
    pub offered: f64,
    /// Latency of OK answers, from the send (closed loop) or the due time (open loop).
    pub latency_ms: Latency,
    /// Latency of failed requests.
    pub error_latency_ms: Latency,
    /// OK latency per keypoint count (image 0).
    pub latency_by_keypoints_ms: BTreeMap<usize, Latency>,
    /// Failed requests by gRPC code (plus client-side CLIENT_MAX_OUTSTANDING).
    pub errors: BTreeMap<String, u64>,
    pub error_rate: f64,
    /// Open loop: how late sends left against their due time.
    pub send_lag_ms: Option<Latency>,
    pub accuracy: Option<Accuracy>,
    pub response_timing: Option<ResponseTiming>,
    /// From the server's /metrics, diffed over the window.
    pub server: Option<ServerStats>,
    pub server_metrics_error: Option<String>,
    /// In-flight requests were all answered before the drain timeout.
    pub drained: bool,
}

pub fn build(info: RunInfo, r: &RunResult, open_loop: bool) -> Report {
    let g = r.recorder.lock();
    let window_s = r.window_s.max(1e-9);
    let errors_total: u64 = g.errors.values().sum();
    let sent = g.measured_sent;
    let ok_for_tp = if r.window.measure_end.is_some() {
        g.ok_in_window
    } else {
        g.measured_ok
    };
    let (server, server_metrics_error) = match (&r.metrics_before, &r.metrics_after) {
        (Some(Ok(b)), Some(Ok(a))) => (Some(server_stats(&diff(b, a))), None),
        (Some(Err(e)), _) | (_, Some(Err(e))) => (None, Some(e.clone())),
        _ => (None, None),
    };
    Report {
        run: info,
        window_s,
        sent,
        ok: g.measured_ok,
        throughput: ok_for_tp as f64 / window_s,
        offered: sent as f64 / window_s,
        latency_ms: Latency::of(&g.ok),
        error_latency_ms: Latency::of(&g.err),
        latency_by_keypoints_ms: g
            .by_size
            .iter()
            .map(|(k, h)| (*k, Latency::of(h)))
            .collect(),
        errors: g.errors.clone(),
        error_rate: if sent > 0 {
            errors_total as f64 / sent as f64
        } else {
            0.0
        },
        send_lag_ms: open_loop.then(|| Latency::of(&g.lag)),
        accuracy: (g.checked > 0).then(|| Accuracy::new(g.correctness, g.checked)),
        response_timing: (g.timed > 0).then(|| ResponseTiming {
            mean_queue_ms: g.server_queue_us as f64 / g.timed as f64 / 1e3,
            mean_compute_ms: g.server_compute_us as f64 / g.timed as f64 / 1e3,
            mean_batch_size: g.server_batch as f64 / g.timed as f64,
        }),
        server,
        server_metrics_error,
        drained: r.drained,
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".into(), |v| format!("{v:.digits$}"))
}

/// The human table.
pub fn table(r: &Report) -> String {
    let mut s = String::new();
    let i = &r.run;
    let load = match (i.concurrency, i.rate) {
        (Some(c), _) => format!("closed loop, concurrency {c}"),
        (_, Some(rate)) => format!(
            "open loop, {rate:.2} req/s {}",
            i.arrival.as_deref().unwrap_or("")
        ),
        _ => String::new(),
    };
    let _ = writeln!(
        s,
        "makegnn-loadtest: {} {load}, {} keypoints ({} features, {} distinct pairs, D={}{}) -> {}",
        i.api,
        i.keypoints,
        i.features,
        i.distinct_pairs,
        i.descriptor_dim,
        if i.f16 { ", f16" } else { "" },
        i.target
    );
    let _ = writeln!(
        s,
        "  window {:.2} s (after {:.1} s warm-up); sent {} ok {}; drained: {}",
        r.window_s, i.warmup_s, r.sent, r.ok, r.drained
    );
    let _ = writeln!(
        s,
        "  {:<28} {:>10}",
        "throughput (pairs/s)",
        format!("{:.2}", r.throughput)
    );
    let _ = writeln!(
        s,
        "  {:<28} {:>10}",
        "offered (req/s)",
        format!("{:.2}", r.offered)
    );
    let l = &r.latency_ms;
    let _ = writeln!(
        s,
        "  {:<28} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "latency ms (OK)", "mean", "p50", "p90", "p99", "p99.9", "max"
    );
    let row = |s: &mut String, name: &str, l: &Latency| {
        let _ = writeln!(
            s,
            "  {:<28} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2}",
            name, l.mean, l.p50, l.p90, l.p99, l.p999, l.max
        );
    };
    row(&mut s, "  all", l);
    if r.latency_by_keypoints_ms.len() > 1 {
        for (k, l) in &r.latency_by_keypoints_ms {
            row(&mut s, &format!("  {k} keypoints"), l);
        }
    }
    if r.error_latency_ms.count > 0 {
        row(&mut s, "  failed requests", &r.error_latency_ms);
    }
    if let Some(lag) = &r.send_lag_ms {
        row(&mut s, "  send lag vs schedule", lag);
    }
    if r.errors.is_empty() {
        let _ = writeln!(s, "  errors                       none");
    } else {
        let _ = writeln!(
            s,
            "  errors ({:.2}% of sent)       {}",
            100.0 * r.error_rate,
            r.errors
                .iter()
                .map(|(k, v)| format!("{k}={v}"))
                .collect::<Vec<_>>()
                .join(" ")
        );
    }
    if let Some(a) = &r.accuracy {
        let _ = writeln!(
            s,
            "  correct matches              precision {} recall {} ({} correct of {} matched, {} true, {} pairs)",
            opt(a.precision, 3),
            opt(a.recall, 3),
            a.counts.correct,
            a.counts.matched,
            a.counts.truth,
            a.pairs
        );
    }
    if let Some(t) = &r.response_timing {
        let _ = writeln!(
            s,
            "  per response (timing field)  queue {:.2} ms, compute {:.2} ms, batch {:.2}",
            t.mean_queue_ms, t.mean_compute_ms, t.mean_batch_size
        );
    }
    match (&r.server, &r.server_metrics_error) {
        (Some(m), _) => {
            let _ = writeln!(
                s,
                "  server /metrics (diff)       {} pairs in {} batches, mean batch {}, queue {} ms vs compute {} ms (mean), request {} ms",
                m.pairs_computed,
                m.batches,
                opt(m.mean_batch_size, 2),
                opt(m.mean_queue_ms, 2),
                opt(m.mean_compute_ms, 2),
                opt(m.mean_request_ms, 2)
            );
            if !m.requests_by_code.is_empty() || !m.rejections_by_reason.is_empty() {
                let _ = writeln!(
                    s,
                    "  server codes / rejections    {} / {}",
                    fmt_map(&m.requests_by_code),
                    fmt_map(&m.rejections_by_reason)
                );
            }
        }
        (None, Some(e)) => {
            let _ = writeln!(s, "  server /metrics              unavailable: {e}");
        }
        _ => {}
    }
    s
}

fn fmt_map(m: &BTreeMap<String, f64>) -> String {
    if m.is_empty() {
        return "none".into();
    }
    m.iter()
        .map(|(k, v)| format!("{k}={v}"))
        .collect::<Vec<_>>()
        .join(" ")
}
