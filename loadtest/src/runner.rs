//! Closed-loop and open-loop drivers over any [`Target`], and the recorder they share.
//!
//! Phases: requests *sent* (closed loop) or *due* (open loop) before `warmup` ends are not
//! recorded. The measured window is then `duration` long, or lasts until `requests` measured
//! requests were sent (whichever comes first); requests of the window still in flight at its end
//! are waited for (up to `drain_timeout`) and recorded.

use crate::pairs::{Correctness, PairSet};
use crate::schedule::{open_loop_latency, Arrival, Schedule};
use hdrhistogram::Histogram;
use makegnn::client::proto;
use std::collections::BTreeMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::Semaphore;

/// The answer to one request.
#[derive(Clone, Debug)]
pub enum Outcome {
    Ok {
        matches0: Vec<i32>,
        timing: Option<proto::Timing>,
    },
    /// A failed request: the gRPC code's name (e.g. `RESOURCE_EXHAUSTED`).
    Err(String),
}

pub type CallFuture = Pin<Box<dyn Future<Output = Outcome> + Send + 'static>>;

/// Something that answers requests for pairs of a [`PairSet`] (the gRPC client, or a fake).
pub trait Target: Send + Sync + 'static {
    fn call(&self, pair: usize, id: String) -> CallFuture;
}

/// Name of a tonic code as in google.rpc.Code (`RESOURCE_EXHAUSTED`): the server's own naming.
pub use makegnn::service::code_name;

/// Recorded when the open loop's bound on outstanding requests was reached at a due time: the
/// request was not sent (counted as an error, never silently skipped).
pub const CLIENT_OVERFLOW: &str = "CLIENT_MAX_OUTSTANDING";

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Mode {
    Closed {
        concurrency: usize,
    },
    Open {
        rate: f64,
        arrival: Arrival,
        max_outstanding: usize,
    },
}

#[derive(Clone, Debug)]
pub struct RunConfig {
    pub mode: Mode,
    pub warmup: Duration,
    pub duration: Option<Duration>,
    pub requests: Option<u64>,
    pub drain_timeout: Duration,
    pub seed: u64,
    /// Print a progress line to stderr every second.
    pub progress: bool,
    /// Scrape this `/metrics` URL at the start and end of the window.
    pub metrics_url: Option<String>,
}

fn hist() -> Histogram<u64> {
    // 1 us .. 1 h, 3 significant digits.
    Histogram::new_with_bounds(1, 3_600_000_000, 3).expect("histogram bounds")
}

fn us(d: Duration) -> u64 {
    (d.as_micros() as u64).clamp(1, 3_600_000_000)
}

/// Everything measured, shared by the request tasks.
pub struct Recorder {
    inner: Mutex<Inner>,
    pub sent: AtomicU64,
    pub done: AtomicU64,
    pub ok: AtomicU64,
    pub failed: AtomicU64,
}

pub struct Inner {
    /// Latency of OK answers (us).
    pub ok: Histogram<u64>,
    /// Latency of failed ones (us).
    pub err: Histogram<u64>,
    pub by_size: BTreeMap<usize, Histogram<u64>>,
    pub errors: BTreeMap<String, u64>,
    pub measured_sent: u64,
    pub measured_ok: u64,
    /// OK answers that arrived inside the window (duration runs' throughput).
    pub ok_in_window: u64,
    pub correctness: Correctness,
    pub checked: u64,
    pub server_queue_us: u64,
    pub server_compute_us: u64,
    pub server_batch: u64,
    pub timed: u64,
    /// How late sends were against their due time (open loop, us).
    pub lag: Histogram<u64>,
    pub last_done: Option<Instant>,
}

impl Default for Recorder {
    fn default() -> Self {
        Recorder {
            inner: Mutex::new(Inner {
                ok: hist(),
                err: hist(),
                by_size: BTreeMap::new(),
                errors: BTreeMap::new(),
                measured_sent: 0,
                measured_ok: 0,
                ok_in_window: 0,
                correctness: Correctness::default(),
                checked: 0,
                server_queue_us: 0,
                server_compute_us: 0,
                server_batch: 0,
                timed: 0,
                lag: hist(),
                last_done: None,
            }),
            sent: AtomicU64::new(0),
            done: AtomicU64::new(0),
            ok: AtomicU64::new(0),
            failed: AtomicU64::new(0),
        }
    }
}

/// Times of a run's phases.
#[derive(Clone, Copy, Debug)]
pub struct Window {
    pub start: Instant,
    pub measure_start: Instant,
    /// End of the window for duration runs.
    pub measure_end: Option<Instant>,
}

impl Recorder {
    pub fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Record one finished request. `latency` is from its send (closed loop) or due time (open).
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &self,
        measured: bool,
        keypoints: usize,
        truth: Option<&[i32]>,
        latency: Duration,
        done: Instant,
        win: &Window,
        outcome: &Outcome,
    ) {
        self.done.fetch_add(1, Ordering::Relaxed);
        let ok = matches!(outcome, Outcome::Ok { .. });
        if ok {
            self.ok.fetch_add(1, Ordering::Relaxed);
        } else {
            self.failed.fetch_add(1, Ordering::Relaxed);
        }
        if !measured {
            return;
        }
        let check = match (outcome, truth) {
            (Outcome::Ok { matches0, .. }, Some(t)) => Some(Correctness::of(matches0, t)),
            _ => None,
        };
        let mut g = self.lock();
        g.last_done = Some(g.last_done.map_or(done, |d| d.max(done)));
        match outcome {
            Outcome::Ok { timing, .. } => {
                g.measured_ok += 1;
                if done >= win.measure_start && win.measure_end.is_none_or(|e| done <= e) {
                    g.ok_in_window += 1;
                }
                let _ = g.ok.record(us(latency));
                let _ = g
                    .by_size
                    .entry(keypoints)
                    .or_insert_with(hist)
                    .record(us(latency));
                if let Some(t) = timing {
                    g.server_queue_us += t.queue_us;
                    g.server_compute_us += t.compute_us;
                    g.server_batch += t.batch_size as u64;
                    g.timed += 1;
                }
                if let Some(c) = check {
                    g.correctness.add(c);
                    g.checked += 1;
                }
            }
            Outcome::Err(code) => {
                let _ = g.err.record(us(latency));
                *g.errors.entry(code.clone()).or_default() += 1;
            }
        }
    }
}

/// What a run measured, before it is turned into a report.
pub struct RunResult {
    pub recorder: Arc<Recorder>,
    pub window: Window,
    /// Window length used for throughput (s).
    pub window_s: f64,
    pub drained: bool,
    pub metrics_before: Option<Result<crate::scrape::Samples, String>>,
    pub metrics_after: Option<Result<crate::scrape::Samples, String>>,
}

struct Shared {
    target: Arc<dyn Target>,
    set: Arc<PairSet>,
    rec: Arc<Recorder>,
    win: Window,
    stop: AtomicBool,
    inflight: AtomicU64,
}

impl Shared {
    fn truth(&self, pair: usize) -> (usize, Option<&[i32]>) {
        let p = &self.set.pairs[pair];
        (p.keypoints(), p.truth.as_deref())
    }
}

fn progress_task(shared: Arc<Shared>, requests: Option<u64>) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs(1));
        tick.tick().await;
        let mut last_ok = 0u64;
        loop {
            tick.tick().await;
            let r = &shared.rec;
            let ok = r.ok.load(Ordering::Relaxed);
            let (p50, p99, measured) = {
                let g = r.lock();
                (
                    g.ok.value_at_quantile(0.5) as f64 / 1e3,
                    g.ok.value_at_quantile(0.99) as f64 / 1e3,
                    g.measured_sent,
                )
            };
            let now = Instant::now();
            let phase = if now < shared.win.measure_start {
                "warm-up"
            } else {
                "measure"
            };
            let goal = requests.map_or(String::new(), |n| format!("/{n}"));
            eprintln!(
                "[{:6.1}s {phase}] sent {} ok {} err {} in flight {} | {:.1} ok/s | measured {measured}{goal}: p50 {p50:.1} ms p99 {p99:.1} ms",
                now.duration_since(shared.win.start).as_secs_f64(),
                r.sent.load(Ordering::Relaxed),
                ok,
                r.failed.load(Ordering::Relaxed),
                shared.inflight.load(Ordering::Relaxed),
                (ok - last_ok) as f64,
            );
            last_ok = ok;
        }
    })
}

fn scrape_at(
    url: Option<String>,
    at: Instant,
) -> Option<tokio::task::JoinHandle<Result<crate::scrape::Samples, String>>> {
    url.map(|u| {
        tokio::spawn(async move {
            tokio::time::sleep_until(at.into()).await;
            crate::scrape::scrape(&u).await
        })
    })
}

/// Run a load against `target`.
pub async fn run(target: Arc<dyn Target>, set: Arc<PairSet>, cfg: &RunConfig) -> RunResult {
    let start = Instant::now();
    let measure_start = start + cfg.warmup;
    let duration = match (cfg.duration, cfg.requests) {
        (None, None) => Some(Duration::from_secs(10)),
        (d, _) => d,
    };
    let win = Window {
        start,
        measure_start,
        measure_end: duration.map(|d| measure_start + d),
    };
    let rec = Arc::new(Recorder::default());
    let shared = Arc::new(Shared {
        target,
        set,
        rec: Arc::clone(&rec),
        win,
        stop: AtomicBool::new(false),
        inflight: AtomicU64::new(0),
    });
    let progress = cfg
        .progress
        .then(|| progress_task(Arc::clone(&shared), cfg.requests));
    let before = scrape_at(cfg.metrics_url.clone(), measure_start);
    let measured = Arc::new(AtomicU64::new(0));
    let drained = match cfg.mode {
        Mode::Closed { concurrency } => closed(&shared, cfg, concurrency, &measured).await,
        Mode::Open {
            rate,
            arrival,
            max_outstanding,
        } => open(&shared, cfg, rate, arrival, max_outstanding, &measured).await,
    };
    if let Some(p) = progress {
        p.abort();
    }
    let metrics_before = match before {
        Some(h) => Some(h.await.unwrap_or_else(|e| Err(e.to_string()))),
        None => None,
    };
    let metrics_after = match &cfg.metrics_url {
        Some(u) => Some(crate::scrape::scrape(u).await),
        None => None,
    };
    let end = match win.measure_end {
        Some(e) => e,
        None => rec.lock().last_done.unwrap_or_else(Instant::now),
    };
    let window_s = end.saturating_duration_since(measure_start).as_secs_f64();
    RunResult {
        recorder: rec,
        window: win,
        window_s,
        drained,
        metrics_before,
        metrics_after,
    }
}

/// Is the measured budget used up? Counts this send when it is measured.
fn admit_send(shared: &Shared, cfg: &RunConfig, at: Instant, measured: &AtomicU64) -> bool {
    if shared.stop.load(Ordering::Acquire) {
        return false;
    }
    if win_over(&shared.win, at) {
        shared.stop.store(true, Ordering::Release);
        return false;
    }
    if at >= shared.win.measure_start {
        let m = measured.fetch_add(1, Ordering::AcqRel);
        if cfg.requests.is_some_and(|n| m >= n) {
            shared.stop.store(true, Ordering::Release);
            return false;
        }
        shared.rec.lock().measured_sent += 1;
    }
    true
}

fn win_over(w: &Window, at: Instant) -> bool {
    w.measure_end.is_some_and(|e| at >= e)
}

async fn closed(
    shared: &Arc<Shared>,
    cfg: &RunConfig,
    concurrency: usize,
    measured: &Arc<AtomicU64>,
) -> bool {
    let seq = Arc::new(AtomicU64::new(0));
    let mut tasks = Vec::new();
    for _ in 0..concurrency.max(1) {
        let (shared, seq, measured, cfg) = (
            Arc::clone(shared),
            Arc::clone(&seq),
            Arc::clone(measured),
            cfg.clone(),
        );
        tasks.push(tokio::spawn(async move {
            loop {
                let sent_at = Instant::now();
                if !admit_send(&shared, &cfg, sent_at, &measured) {
                    break;
                }
                let s = seq.fetch_add(1, Ordering::Relaxed);
                let pair = shared.set.pick(s);
                shared.rec.sent.fetch_add(1, Ordering::Relaxed);
                shared.inflight.fetch_add(1, Ordering::Relaxed);
                let out = shared.target.call(pair, format!("lt-{s}")).await;
                shared.inflight.fetch_sub(1, Ordering::Relaxed);
                let done = Instant::now();
                let (kp, truth) = shared.truth(pair);
                shared.rec.record(
                    sent_at >= shared.win.measure_start,
                    kp,
                    truth,
                    done - sent_at,
                    done,
                    &shared.win,
                    &out,
                );
            }
        }));
    }
    let all = async {
        for t in tasks {
            let _ = t.await;
        }
    };
    // Each task stops sending at the end of the window; allow the drain on top.
    let limit = shared
        .win
        .measure_end
        .map(|e| e.saturating_duration_since(Instant::now()) + cfg.drain_timeout);
    match limit {
        Some(l) => tokio::time::timeout(l, all).await.is_ok(),
        None => {
            all.await;
            true
        }
    }
}

async fn open(
    shared: &Arc<Shared>,
    cfg: &RunConfig,
    rate: f64,
    arrival: Arrival,
    max_outstanding: usize,
    measured: &Arc<AtomicU64>,
) -> bool {
    let mut sched = Schedule::new(rate, arrival, cfg.seed);
    let permits = max_outstanding.max(1);
    let sem = Arc::new(Semaphore::new(permits));
    let mut s = 0u64;
    loop {
        let due = shared.win.start + sched.next_offset();
        if !admit_send(shared, cfg, due, measured) {
            break;
        }
        tokio::time::sleep_until(due.into()).await;
        let is_measured = due >= shared.win.measure_start;
        let pair = shared.set.pick(s);
        let id = format!("lt-{s}");
        s += 1;
        let now = Instant::now();
        if is_measured {
            let _ = shared
                .rec
                .lock()
                .lag
                .record(us(now.saturating_duration_since(due)));
        }
        let Ok(permit) = Arc::clone(&sem).try_acquire_owned() else {
            let (kp, truth) = shared.truth(pair);
            shared.rec.record(
                is_measured,
                kp,
                truth,
                Duration::ZERO,
                now,
                &shared.win,
                &Outcome::Err(CLIENT_OVERFLOW.into()),
            );
            continue;
        };
        shared.rec.sent.fetch_add(1, Ordering::Relaxed);
        shared.inflight.fetch_add(1, Ordering::Relaxed);
        // Start the call now (a Target may do work before its first await), then hand it off.
        let fut = shared.target.call(pair, id);
        let shared = Arc::clone(shared);
        tokio::spawn(async move {
            let out = fut.await;
            let done = Instant::now();
            shared.inflight.fetch_sub(1, Ordering::Relaxed);
            let (kp, truth) = shared.truth(pair);
            shared.rec.record(
                is_measured,
                kp,
                truth,
                open_loop_latency(due, done),
                done,
                &shared.win,
                &out,
            );
            drop(permit);
        });
    }
    let drained = tokio::time::timeout(cfg.drain_timeout, sem.acquire_many(permits as u32))
        .await
        .is_ok();
    drained
}
