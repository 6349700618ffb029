//! Cheap tests of the load generator's pieces: no server, no model.

use makegnn_loadtest::grpc::is_loopback;
use makegnn_loadtest::pairs::{
    parse_mix, parse_pairs, read_pairs, synthetic_pair, write_pairs, Correctness, PairSet,
    SynthOptions,
};
use makegnn_loadtest::report;
use makegnn_loadtest::runner::{self, CallFuture, Mode, Outcome, RunConfig, Target};
use makegnn_loadtest::schedule::{Arrival, Schedule};
use makegnn_loadtest::scrape::{diff, parse_exposition, server_stats};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

fn tiny_set() -> Arc<PairSet> {
    Arc::new(PairSet::synthetic(
        &[(8, 1)],
        2,
        4,
        7,
        &SynthOptions::default(),
    ))
}

/// Answers at once, except that its first call blocks the calling thread for `stall` before
/// returning (a client-side pause, like a GC or a descheduled load generator).
struct StallOnce {
    stall: Duration,
    stalled: AtomicBool,
    calls: AtomicU64,
}

impl Target for StallOnce {
    fn call(&self, _pair: usize, _id: String) -> CallFuture {
        self.calls.fetch_add(1, Ordering::Relaxed);
        if !self.stalled.swap(true, Ordering::Relaxed) {
            std::thread::sleep(self.stall);
        }
        Box::pin(async {
            Outcome::Ok {
                matches0: vec![],
                timing: None,
            }
        })
    }
}

#[test]
fn open_loop_latency_counts_from_the_due_time() {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let target = Arc::new(StallOnce {
        stall: Duration::from_millis(150),
        stalled: AtomicBool::new(false),
        calls: AtomicU64::new(0),
    });
    let cfg = RunConfig {
        mode: Mode::Open {
            rate: 200.0,
            arrival: Arrival::Uniform,
            max_outstanding: 1000,
        },
        warmup: Duration::ZERO,
        duration: Some(Duration::from_millis(600)),
        requests: None,
        drain_timeout: Duration::from_secs(5),
        seed: 1,
        progress: false,
        metrics_url: None,
    };
    let t: Arc<dyn Target> = target.clone();
    let r = rt.block_on(runner::run(t, tiny_set(), &cfg));
    let rep = report::build(info(), &r, true);
    // 600 ms at 200/s: 120 requests due, none skipped although the client stalled.
    assert!((118..=121).contains(&rep.sent), "sent {}", rep.sent);
    assert_eq!(rep.ok, rep.sent);
    assert_eq!(target.calls.load(Ordering::Relaxed), rep.sent);
    // The ~30 requests due during the stall were sent late: their latency includes the wait
    // (measured from the due time), while answers themselves are instant.
    assert!(rep.latency_ms.max >= 120.0, "max {}", rep.latency_ms.max);
    assert!(rep.latency_ms.p90 >= 20.0, "p90 {}", rep.latency_ms.p90);
    assert!(rep.latency_ms.p50 < 20.0, "p50 {}", rep.latency_ms.p50);
    assert!(rep.send_lag_ms.unwrap().max >= 120.0);
}

#[test]
fn closed_loop_keeps_concurrency_and_stops_at_the_request_count() {
    struct Slow(AtomicU64, AtomicU64);
    struct SlowTarget(Arc<Slow>);
    impl Target for SlowTarget {
        fn call(&self, _pair: usize, _id: String) -> CallFuture {
            let me = Arc::clone(&self.0);
            Box::pin(async move {
                let now = me.0.fetch_add(1, Ordering::SeqCst) + 1;
                me.1.fetch_max(now, Ordering::SeqCst);
                tokio::time::sleep(Duration::from_millis(5)).await;
                me.0.fetch_sub(1, Ordering::SeqCst);
                Outcome::Err("RESOURCE_EXHAUSTED".into())
            })
        }
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let slow = Arc::new(Slow(AtomicU64::new(0), AtomicU64::new(0)));
    let cfg = RunConfig {
        mode: Mode::Closed { concurrency: 3 },
        warmup: Duration::ZERO,
        duration: None,
        requests: Some(30),
        drain_timeout: Duration::from_secs(5),
        seed: 1,
        progress: false,
        metrics_url: None,
    };
    let t: Arc<dyn Target> = Arc::new(SlowTarget(Arc::clone(&slow)));
    let r = rt.block_on(runner::run(t, tiny_set(), &cfg));
    let rep = report::build(info(), &r, false);
    assert_eq!(rep.sent, 30);
    assert_eq!(rep.ok, 0);
    assert_eq!(rep.errors.get("RESOURCE_EXHAUSTED"), Some(&30));
    assert_eq!(slow.1.load(Ordering::SeqCst), 3);
    assert!(rep.error_latency_ms.p50 >= 5.0);
}

fn info() -> report::RunInfo {
    report::RunInfo {
        label: None,
        target: "fake".into(),
        mode: "open".into(),
        api: "unary".into(),
        concurrency: None,
        rate: None,
        arrival: None,
        max_outstanding: None,
        keypoints: "8".into(),
        features: "synthetic".into(),
        distinct_pairs: 2,
        descriptor_dim: 4,
        f16: false,
        warmup_s: 0.0,
        duration_s: None,
        requests: None,
        connections: 1,
        streams: None,
        model: None,
        server_limits: None,
    }
}

#[test]
fn schedules() {
    let mut u = Schedule::new(4.0, Arrival::Uniform, 1);
    let v: Vec<f64> = (0..5).map(|_| u.next_offset().as_secs_f64()).collect();
    assert_eq!(v, vec![0.0, 0.25, 0.5, 0.75, 1.0]);
    let mut p = Schedule::new(100.0, Arrival::Poisson, 3);
    let last = (0..20_000).map(|_| p.next_offset()).last().unwrap();
    // 20k arrivals at 100/s take about 200 s.
    assert!((last.as_secs_f64() - 200.0).abs() < 6.0, "{last:?}");
}

const SAMPLE: &str = r#"# HELP makegnn_batch_size pairs per dispatched batch
# TYPE makegnn_batch_size histogram
makegnn_batch_size_bucket{le="1"} 3
makegnn_batch_size_bucket{le="+Inf"} 5
makegnn_batch_size_sum 10
makegnn_batch_size_count 5
# TYPE makegnn_queue_duration_seconds histogram
makegnn_queue_duration_seconds_sum 0.5
makegnn_queue_duration_seconds_count 10
makegnn_compute_duration_seconds_sum 2
makegnn_compute_duration_seconds_count 10
makegnn_requests_total{code="OK"} 10
makegnn_requests_total{code="RESOURCE_EXHAUSTED"} 0
makegnn_rejections_total{reason="queue_requests"} 1
makegnn_pairs_computed_total 10
makegnn_build_info{version="0.1.0"} 1
"#;

#[test]
fn metrics_scrape_parses_and_diffs() {
    let before = parse_exposition(SAMPLE);
    assert_eq!(before["makegnn_batch_size_bucket{le=\"+Inf\"}"], 5.0);
    assert_eq!(before["makegnn_requests_total{code=\"OK\"}"], 10.0);
    let after = parse_exposition(
        &SAMPLE
            .replace("makegnn_batch_size_sum 10", "makegnn_batch_size_sum 40")
            .replace("makegnn_batch_size_count 5", "makegnn_batch_size_count 15")
            .replace("seconds_sum 0.5", "seconds_sum 1.5")
            .replace("seconds_count 10", "seconds_count 30")
            .replace(
                "makegnn_compute_duration_seconds_sum 2",
                "makegnn_compute_duration_seconds_sum 6",
            )
            .replace(
                "makegnn_compute_duration_seconds_count 10",
                "makegnn_compute_duration_seconds_count 30",
            )
            .replace("{code=\"OK\"} 10", "{code=\"OK\"} 30")
            .replace(
                "{code=\"RESOURCE_EXHAUSTED\"} 0",
                "{code=\"RESOURCE_EXHAUSTED\"} 7",
            )
            .replace(
                "makegnn_pairs_computed_total 10",
                "makegnn_pairs_computed_total 30",
            ),
    );
    let s = server_stats(&diff(&before, &after));
    assert_eq!(s.pairs_computed, 20.0);
    assert_eq!(s.batches, 10.0);
    assert_eq!(s.mean_batch_size, Some(3.0));
    assert_eq!(s.mean_queue_ms, Some(50.0));
    assert_eq!(s.mean_compute_ms, Some(200.0));
    assert_eq!(s.requests_by_code["OK"], 20.0);
    assert_eq!(s.requests_by_code["RESOURCE_EXHAUSTED"], 7.0);
    assert!(s.rejections_by_reason.is_empty());
}

#[test]
fn pairs_file_round_trip_and_truth() {
    let o = SynthOptions::default();
    let mut a = synthetic_pair(50, 16, 3, &o);
    a.images[0].scores = Some((0..50).map(|i| i as f32 / 50.0).collect());
    let b = synthetic_pair(20, 16, 4, &o);
    let dir = std::env::temp_dir().join(format!("mkgp-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("p.mkgp");
    write_pairs(&path, 16, &[a.clone(), b.clone()]).unwrap();
    let (dim, back) = read_pairs(&path).unwrap();
    assert_eq!(dim, 16);
    assert_eq!(back, vec![a.clone(), b]);
    let bytes = std::fs::read(&path).unwrap();
    assert!(parse_pairs(&bytes[..bytes.len() - 4]).is_err());
    let _ = std::fs::remove_dir_all(dir);

    // 80% of image 0 reappears in image 1; the truth is a partial permutation.
    let t = a.truth.as_ref().unwrap();
    assert_eq!(t.iter().filter(|&&x| x >= 0).count(), 40);
    let c = Correctness::of(t, t);
    assert_eq!((c.matched, c.correct, c.truth), (40, 40, 40));
    assert_eq!(c.precision(), Some(1.0));
    // Descriptors are RootSIFT-like: non-negative, unit L2 norm.
    let d = &a.images[1].descriptors[..16];
    assert!(d.iter().all(|&v| v >= 0.0));
    assert!((d.iter().map(|v| v * v).sum::<f32>() - 1.0).abs() < 1e-4);
}

#[test]
fn mix_and_pick() {
    assert_eq!(
        parse_mix("512:1, 1024:2,2048").unwrap(),
        vec![(512, 1), (1024, 2), (2048, 1)]
    );
    assert!(parse_mix("abc").is_err());
    assert!(parse_mix("512:0").is_err());
    let set = PairSet::synthetic(&[(8, 1), (16, 3)], 2, 4, 1, &SynthOptions::default());
    let picks: Vec<usize> = (0..4000).map(|s| set.pick(s)).collect();
    assert_eq!(picks, (0..4000).map(|s| set.pick(s)).collect::<Vec<_>>());
    let big = picks
        .iter()
        .filter(|&&i| set.pairs[i].keypoints() == 16)
        .count();
    assert!((2800..3200).contains(&big), "{big} of 4000 should be ~3000");
    // Every pair gets used.
    for i in 0..set.pairs.len() {
        assert!(picks.contains(&i));
    }
}

#[test]
fn loopback_targets() {
    assert!(is_loopback("http://127.0.0.1:50051"));
    assert!(is_loopback("http://localhost:50051"));
    assert!(is_loopback("http://[::1]:50051"));
    assert!(is_loopback("http://127.0.0.2:1/metrics"));
    assert!(!is_loopback("http://10.0.0.1:50051"));
    assert!(!is_loopback("http://example.com:50051"));
}
