//! Engine-only baseline: the same pairs, in the same order, through `makegnn::engine::Model`
//! with the server's worker layout (W OS threads, each with its own Workspace and a rayon pool of
//! T threads, running forwards one after another), no gRPC, no queue.

use crate::pairs::{Correctness, PairSet};
use crate::report::{Accuracy, Latency};
use hdrhistogram::Histogram;
use makegnn::engine::{Model, Workspace};
use serde::Serialize;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Barrier, Mutex};
use std::time::{Duration, Instant};

#[derive(Clone, Debug, Serialize)]
pub struct EngineReport {
    pub weights: String,
    pub model: String,
    pub keypoints: String,
    pub features: String,
    pub distinct_pairs: usize,
    pub workers: usize,
    pub threads_per_worker: usize,
    pub warmup_s: f64,
    pub window_s: f64,
    /// Forwards finished inside the window.
    pub pairs: u64,
    pub throughput: f64,
    pub latency_ms: Latency,
    /// Single pass over every distinct pair (on one worker) against the truth.
    pub accuracy: Option<Accuracy>,
}

/// Matches of every distinct pair (written for the PyTorch comparison).
#[derive(Clone, Debug, Serialize)]
pub struct PairMatches {
    pub id: String,
    pub matches0: Vec<i32>,
}

pub struct EngineRun {
    pub report: EngineReport,
    pub matches: Vec<PairMatches>,
}

pub struct EngineConfig {
    pub workers: usize,
    pub threads_per_worker: usize,
    pub warmup: Duration,
    pub duration: Duration,
    pub progress: bool,
}

pub fn run(model: Arc<Model>, set: Arc<PairSet>, cfg: &EngineConfig) -> Result<EngineRun, String> {
    // The options the service gives a request that sets none.
    let opts = model.default_options();
    // Reference pass: every distinct pair once (also warms the code and the workspace).
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(cfg.threads_per_worker.max(1))
        .build()
        .map_err(|e| e.to_string())?;
    let mut ws = Workspace::default();
    let mut matches = Vec::new();
    let mut acc = Correctness::default();
    let mut checked = 0;
    for p in &set.pairs {
        let (a, b) = (p.images[0].input(), p.images[1].input());
        let out = pool
            .install(|| model.forward(&mut ws, &a, &b, &opts))
            .map_err(|e| format!("pair {}: {e}", p.id))?;
        if let Some(t) = &p.truth {
            acc.add(Correctness::of(&out.matches0, t));
            checked += 1;
        }
        matches.push(PairMatches {
            id: p.id.clone(),
            matches0: out.matches0,
        });
    }
    drop(pool);

    let workers = cfg.workers.max(1);
    let seq = Arc::new(AtomicU64::new(0));
    let done = Arc::new(AtomicU64::new(0));
    let hist = Arc::new(Mutex::new(
        Histogram::<u64>::new_with_bounds(1, 3_600_000_000, 3).map_err(|e| e.to_string())?,
    ));
    let barrier = Arc::new(Barrier::new(workers + 1));
    let start_cell = Arc::new(Mutex::new(None::<Instant>));
    let mut handles = Vec::new();
    for w in 0..workers {
        let (model, set, seq, done, hist, barrier, start_cell) = (
            Arc::clone(&model),
            Arc::clone(&set),
            Arc::clone(&seq),
            Arc::clone(&done),
            Arc::clone(&hist),
            Arc::clone(&barrier),
            Arc::clone(&start_cell),
        );
        let (tpw, warmup, duration, opts) = (
            cfg.threads_per_worker.max(1),
            cfg.warmup,
            cfg.duration,
            opts.clone(),
        );
        handles.push(
            std::thread::Builder::new()
                .name(format!("engine-worker-{w}"))
                .spawn(move || {
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(tpw)
                        .thread_name(move |i| format!("engine-{w}-pool-{i}"))
                        .build()
                        .expect("rayon pool");
                    let mut ws = Workspace::default();
                    barrier.wait();
                    let start = start_cell
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .expect("start set before the barrier");
                    let (m0, m1) = (start + warmup, start + warmup + duration);
                    loop {
                        let t0 = Instant::now();
                        if t0 >= m1 {
                            break;
                        }
                        let s = seq.fetch_add(1, Ordering::Relaxed);
                        let p = &set.pairs[set.pick(s)];
                        let (a, b) = (p.images[0].input(), p.images[1].input());
                        let _ = pool.install(|| model.forward(&mut ws, &a, &b, &opts));
                        let t1 = Instant::now();
                        if t0 >= m0 && t1 <= m1 {
                            done.fetch_add(1, Ordering::Relaxed);
                            let _ = hist
                                .lock()
                                .unwrap_or_else(|e| e.into_inner())
                                .record(((t1 - t0).as_micros() as u64).max(1));
                        } else if t1 > m0 && t1 <= m1 {
                            // Started in the warm-up, finished in the window: count the pair.
                            done.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                })
                .map_err(|e| e.to_string())?,
        );
    }
    let start = Instant::now();
    *start_cell.lock().unwrap_or_else(|e| e.into_inner()) = Some(start);
    barrier.wait();
    let end = start + cfg.warmup + cfg.duration;
    if cfg.progress {
        let mut last = 0;
        while Instant::now() + Duration::from_secs(1) < end {
            std::thread::sleep(Duration::from_secs(1));
            let d = done.load(Ordering::Relaxed);
            let t = start.elapsed().as_secs_f64();
            let phase = if t < cfg.warmup.as_secs_f64() {
                "warm-up"
            } else {
                "measure"
            };
            eprintln!(
                "[{t:6.1}s {phase}] engine: {} forwards started, {d} measured ({:.1}/s)",
                seq.load(Ordering::Relaxed),
                (d - last) as f64
            );
            last = d;
        }
    }
    for h in handles {
        h.join().map_err(|_| "an engine worker panicked")?;
    }
    let n = done.load(Ordering::Relaxed);
    let h = hist.lock().unwrap_or_else(|e| e.into_inner());
    let info = model.info();
    Ok(EngineRun {
        report: EngineReport {
            weights: String::new(),
            model: format!("{} {}", info.name, info.version),
            keypoints: set.describe(),
            features: String::new(),
            distinct_pairs: set.pairs.len(),
            workers,
            threads_per_worker: cfg.threads_per_worker.max(1),
            warmup_s: cfg.warmup.as_secs_f64(),
            window_s: cfg.duration.as_secs_f64(),
            pairs: n,
            throughput: n as f64 / cfg.duration.as_secs_f64().max(1e-9),
            latency_ms: Latency::of(&h),
            accuracy: (checked > 0).then(|| Accuracy::new(acc, checked)),
        },
        matches,
    })
}
