//! The worker pool: dedicated OS threads (not tokio threads), each owning an engine
//! [`Workspace`] and a rayon pool of `threads_per_worker` threads. A worker takes a batch from
//! the queue and runs its pairs one after another with `pool.install(|| model.forward(..))`;
//! every pair is computed independently, so its output does not depend on the batch. Before each
//! pair it re-checks that the client is still waiting and the deadline has not passed, and the
//! forward itself polls the same conditions (and the queue's abort at the end of a drain), so a
//! pair nobody waits for gives its worker back within one attention block or Sinkhorn
//! iteration instead of running to the end. A panic
//! inside the engine fails only that request (INTERNAL): the worker's state (workspace and rayon
//! pool, which the panic may have left half-written) is replaced by a new one and the worker takes
//! the next job; everything else queued or in flight is untouched.
//!
//! Work-conserving parallelism ([`Spread`]): with several single-threaded workers, a pair that
//! arrives alone (nothing else queued, no other worker computing) runs on one pool holding all
//! the layout's threads, so a lone request gets every core; while it runs, other workers wait
//! for it before starting theirs (two pools busy at once on the same cores collapse), and as
//! soon as requests queue up each runs single-threaded beside the others. Outputs do not depend
//! on the thread count, so a pair's answer is bit-identical either way.

use super::backend::Backend;
use super::error::ServiceError;
use super::metrics::Metrics;
use super::queue::{Batch, Job, JobResult, Queue};
use crate::engine::{EngineError, ImageInput, Model, Workspace};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::mpsc;
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Instant;

pub struct WorkerPool {
    handles: Vec<JoinHandle<()>>,
}

impl std::fmt::Debug for WorkerPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WorkerPool")
            .field("workers", &self.handles.len())
            .finish()
    }
}

/// The shared wide pool and who is computing (see the module docs).
pub struct Spread {
    pool: rayon::ThreadPool,
    state: Mutex<SpreadState>,
    cv: Condvar,
}

#[derive(Default)]
struct SpreadState {
    /// Workers computing single-threaded.
    narrow: usize,
    /// A worker is computing on the wide pool.
    wide: bool,
}

/// How one pair runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Width {
    Narrow,
    Wide,
}

impl std::fmt::Debug for Spread {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Spread")
            .field("threads", &self.pool.current_num_threads())
            .finish()
    }
}

impl Spread {
    fn new(threads: usize) -> Result<Spread, rayon::ThreadPoolBuildError> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("makegnn-wide-t{i}"))
            .build()?;
        Ok(Spread {
            pool,
            state: Mutex::new(SpreadState::default()),
            cv: Condvar::new(),
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, SpreadState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Wide when `alone` (the pair's batch is the only work queued) and nobody else computes;
    /// otherwise narrow, after any wide forward has ended.
    fn begin(&self, alone: bool) -> Width {
        let mut st = self.lock();
        if alone && st.narrow == 0 && !st.wide {
            st.wide = true;
            return Width::Wide;
        }
        while st.wide {
            st = self.cv.wait(st).unwrap_or_else(|e| e.into_inner());
        }
        st.narrow += 1;
        Width::Narrow
    }

    fn end(&self, width: Width) {
        let mut st = self.lock();
        match width {
            Width::Wide => st.wide = false,
            Width::Narrow => st.narrow -= 1,
        }
        self.cv.notify_all();
    }
}

/// A deterministic synthetic pair (`n` keypoints per image in a 640 x 480 image, unit-norm
/// descriptors) for the warm-up forward.
pub fn synthetic_image(dim: usize, n: usize, seed: u64) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut rng = crate::engine::Rng::new(seed);
    let mut next = move || rng.next_f32();
    let mut kp = Vec::with_capacity(2 * n);
    for _ in 0..n {
        kp.push(next() * 640.0);
        kp.push(next() * 480.0);
    }
    let mut desc = Vec::with_capacity(n * dim);
    for _ in 0..n {
        let row: Vec<f32> = (0..dim).map(|_| next() - 0.5).collect();
        let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-6);
        desc.extend(row.iter().map(|v| v / norm));
    }
    let scores = (0..n).map(|_| 0.5 + 0.5 * next()).collect();
    (kp, desc, scores)
}

fn warm_up(model: &Model, ws: &mut Workspace, pool: &rayon::ThreadPool, n: usize) {
    if n == 0 {
        return;
    }
    let dim = model.config().descriptor_dim;
    let (k0, d0, s0) = synthetic_image(dim, n, 1);
    let (k1, d1, s1) = synthetic_image(dim, n, 2);
    let a = ImageInput {
        keypoints: &k0,
        descriptors: &d0,
        scores: Some(&s0),
        geometry: None,
        width: 640.0,
        height: 480.0,
    };
    let b = ImageInput {
        keypoints: &k1,
        descriptors: &d1,
        scores: Some(&s1),
        geometry: None,
        width: 640.0,
        height: 480.0,
    };
    let opts = model.default_options();
    let _ = pool.install(|| model.forward(ws, &a, &b, &opts));
}

fn build_pool(
    worker: usize,
    threads: usize,
) -> Result<rayon::ThreadPool, rayon::ThreadPoolBuildError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(move |i| format!("makegnn-w{worker}-t{i}"))
        .build()
}

/// A worker's replaceable state.
struct WorkerState {
    id: usize,
    threads: usize,
    ws: Workspace,
    pool: rayon::ThreadPool,
}

impl WorkerState {
    /// After a panic: a fresh workspace and a fresh pool (the old pool is kept only if a new one
    /// cannot be built, which the log says).
    fn replace(&mut self) {
        self.ws = Workspace::default();
        match build_pool(self.id, self.threads) {
            Ok(p) => self.pool = p,
            Err(e) => {
                tracing::error!(worker = self.id, error = %e, "cannot rebuild the thread pool; keeping the old one")
            }
        }
    }
}

fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// Whether nobody waits for `job`'s answer any more: the drain was aborted, its deadline has
/// passed, or its client went away. The worker checks it before a forward, and the forward polls
/// it (its [`crate::engine::Interrupt`]).
fn unwanted(job: &Job, source: &Queue, now: Instant) -> bool {
    source.aborted() || job.expired(now) || job.cancelled()
}

/// Answer an [`unwanted`] job by why: UNAVAILABLE after an aborted drain, DEADLINE_EXCEEDED once
/// its deadline has passed, nothing for a client that went away. Expiry before cancellation, as
/// the queue's purge does: a handler whose deadline passed has dropped its receiver too, and that
/// is a deadline, not a client that went away.
fn abandon(job: Job, source: &Queue, metrics: &Metrics, stage: &'static str) {
    if source.aborted() {
        job.finish(Err(ServiceError::Draining));
    } else if job.expired(Instant::now()) {
        metrics.on_skipped_deadline();
        job.answer_deadline(stage);
    } else {
        metrics.on_skipped_cancelled();
        job.span
            .in_scope(|| tracing::debug!(stage, "client went away; skipped"));
    }
}

fn run_batch(
    backend: &dyn Backend,
    st: &mut WorkerState,
    spread: Option<&Spread>,
    metrics: &Metrics,
    source: &Queue,
    batch: Batch,
) {
    let size = batch.jobs.len();
    for job in batch.jobs {
        // A lone pair may take every core; otherwise wait out a wide forward (see Spread).
        let width = spread.map(|sp| (sp, sp.begin(size == 1 && source.is_empty())));
        let start = Instant::now();
        if unwanted(&job, source, start) {
            if let Some((sp, w)) = width {
                sp.end(w);
            }
            abandon(job, source, metrics, "before compute");
            continue;
        }
        let queue = start.duration_since(job.enqueued);
        let [a, b] = &job.req.images;
        let (a, b, opts) = (a.as_input(), b.as_input(), &job.req.options);
        let stop = || unwanted(&job, source, Instant::now());
        let res = catch_unwind(AssertUnwindSafe(|| {
            let ws = &mut st.ws;
            match width {
                Some((sp, Width::Wide)) => {
                    sp.pool.install(|| backend.forward(ws, &a, &b, opts, &stop))
                }
                _ => st.pool.install(|| backend.forward(ws, &a, &b, opts, &stop)),
            }
        }));
        if let Some((sp, w)) = width {
            sp.end(w);
            if w == Width::Wide {
                metrics.on_spread();
            }
        }
        let compute = start.elapsed();
        let answer = match res {
            Ok(Err(EngineError::Interrupted)) => {
                job.span.in_scope(|| {
                    tracing::debug!(
                        compute_us = compute.as_micros() as u64,
                        "forward interrupted"
                    )
                });
                abandon(job, source, metrics, "during compute");
                continue;
            }
            Ok(Ok(output)) => {
                metrics.on_computed(queue, compute);
                Ok(JobResult {
                    output,
                    queue,
                    compute,
                    batch_size: size,
                })
            }
            Ok(Err(e)) => Err(ServiceError::from(e)),
            Err(panic) => {
                let msg = panic_message(panic.as_ref());
                metrics.on_worker_panic();
                job.span.in_scope(|| {
                    tracing::error!(worker = st.id, panic = %msg, "engine panicked; request failed, worker state replaced")
                });
                st.replace();
                Err(ServiceError::Internal(
                    "the engine failed on this request".into(),
                ))
            }
        };
        job.span.in_scope(|| {
            tracing::debug!(
                queue_us = queue.as_micros() as u64,
                compute_us = compute.as_micros() as u64,
                batch_size = size,
                "pair done"
            )
        });
        // The client may have gone while we computed; nothing to do then.
        job.finish(answer);
    }
}

/// The pool's shape.
#[derive(Clone, Copy, Debug)]
pub struct PoolLayout {
    pub workers: usize,
    pub threads_per_worker: usize,
    /// Run a pair that arrives alone on all `workers x threads_per_worker` threads (with more
    /// than one worker).
    pub spread: bool,
    /// Keypoints per image of each worker's warm-up forward (0: none).
    pub warmup_keypoints: usize,
}

impl WorkerPool {
    /// Start `layout.workers` threads running `backend` (`model` gives the warm-up its config).
    /// Each reports on `ready` once its pool is built and its warm-up forward has run (or why it
    /// could not start).
    pub fn spawn(
        layout: PoolLayout,
        model: Arc<Model>,
        backend: Arc<dyn Backend>,
        queue: Arc<Queue>,
        metrics: Arc<Metrics>,
        ready: mpsc::Sender<Result<(), String>>,
    ) -> std::io::Result<WorkerPool> {
        let PoolLayout {
            workers,
            threads_per_worker,
            spread,
            warmup_keypoints,
        } = layout;
        let spread = if spread && workers > 1 {
            let sp = Spread::new(workers * threads_per_worker)
                .map_err(|e| std::io::Error::other(format!("wide thread pool: {e}")))?;
            Some(Arc::new(sp))
        } else {
            None
        };
        let mut handles = Vec::with_capacity(workers);
        for w in 0..workers {
            let (model, backend, queue, metrics, ready, spread) = (
                Arc::clone(&model),
                Arc::clone(&backend),
                Arc::clone(&queue),
                Arc::clone(&metrics),
                ready.clone(),
                spread.clone(),
            );
            let h = std::thread::Builder::new()
                .name(format!("makegnn-worker-{w}"))
                .spawn(move || {
                    let pool = match build_pool(w, threads_per_worker) {
                        Ok(p) => p,
                        Err(e) => {
                            let _ = ready.send(Err(format!("worker {w}: thread pool: {e}")));
                            return;
                        }
                    };
                    let mut st = WorkerState {
                        id: w,
                        threads: threads_per_worker,
                        ws: Workspace::default(),
                        pool,
                    };
                    let warm = catch_unwind(AssertUnwindSafe(|| {
                        warm_up(&model, &mut st.ws, &st.pool, warmup_keypoints)
                    }));
                    if warm.is_err() {
                        let _ = ready.send(Err(format!("worker {w}: warm-up forward panicked")));
                        return;
                    }
                    let _ = ready.send(Ok(()));
                    drop(ready);
                    while let Some(batch) = queue.next_batch() {
                        // Engine panics are caught per pair inside run_batch; this outer guard
                        // keeps the worker alive should anything else in it panic (the batch's
                        // unanswered jobs are dropped, their handlers answer INTERNAL).
                        let r = catch_unwind(AssertUnwindSafe(|| {
                            run_batch(
                                backend.as_ref(),
                                &mut st,
                                spread.as_deref(),
                                &metrics,
                                &queue,
                                batch,
                            )
                        }));
                        if let Err(p) = r {
                            metrics.on_worker_panic();
                            tracing::error!(worker = w, panic = %panic_message(p.as_ref()), "worker panicked outside the engine; state replaced");
                            st.replace();
                        }
                    }
                    tracing::debug!(worker = w, "worker stopped");
                })?;
            handles.push(h);
        }
        Ok(WorkerPool { handles })
    }

    /// Wait for every worker to exit (after `Queue::close`).
    pub fn join(self) {
        for h in self.handles {
            let _ = h.join();
        }
    }
}
