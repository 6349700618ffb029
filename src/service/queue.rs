//! The request queue and the batcher. Handlers push admitted [`Job`]s; idle workers call
//! [`Queue::next_batch`], which forms a batch by the [`BatchPolicy`]: dispatch once the queue
//! holds `max_pairs` pairs or `max_cost` keypoints, once the oldest request has waited
//! `max_delay`, or at once while draining. A worker takes its fair share (queued / idle workers,
//! at most `max_pairs`, at most `max_cost` keypoints but always at least one pair), so idle
//! workers are not starved by one large batch. Jobs whose client went away are dropped without
//! computing; jobs whose deadline passed are answered DEADLINE_EXCEEDED; both release their
//! admission permit (cancelled ones at the next purge: when a worker next looks at the queue). A
//! dispatched job keeps its permit until it is answered ([`Job::finish`]).

use super::admission::Permit;
use super::decode::DecodedRequest;
use super::error::ServiceError;
use super::metrics::Metrics;
use crate::engine::MatchOutput;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use tokio::sync::oneshot;

/// What a worker sends back for one pair.
#[derive(Debug)]
pub struct JobResult {
    pub output: MatchOutput,
    pub queue: Duration,
    pub compute: Duration,
    pub batch_size: usize,
}

pub type Reply = oneshot::Sender<Result<JobResult, ServiceError>>;

/// One admitted request on its way to a worker.
#[derive(Debug)]
pub struct Job {
    pub req: DecodedRequest,
    pub enqueued: Instant,
    /// The effective deadline (see `deadline::effective_deadline`).
    pub deadline: Option<Instant>,
    pub reply: Reply,
    pub span: tracing::Span,
    /// Admission capacity held until the job is dropped (answered, skipped or abandoned).
    _permit: Permit,
}

impl Job {
    pub fn new(
        req: DecodedRequest,
        permit: Permit,
        deadline: Option<Instant>,
        reply: Reply,
        span: tracing::Span,
    ) -> Job {
        Job {
            req,
            enqueued: Instant::now(),
            deadline,
            reply,
            span,
            _permit: permit,
        }
    }

    pub fn expired(&self, now: Instant) -> bool {
        self.deadline.is_some_and(|d| now >= d)
    }

    pub fn cancelled(&self) -> bool {
        self.reply.is_closed()
    }

    /// Answer the request (the receiver may already be gone). The admission permit is released
    /// first, so a client that sends its next request as soon as it has this answer finds the
    /// capacity already free.
    pub fn finish(self, answer: Result<JobResult, ServiceError>) {
        let Job { reply, _permit, .. } = self;
        drop(_permit);
        let _ = reply.send(answer);
    }

    /// Answer DEADLINE_EXCEEDED (the receiver may already be gone).
    pub fn answer_deadline(self, stage: &'static str) {
        let waited_ms = self.enqueued.elapsed().as_millis() as u64;
        self.finish(Err(ServiceError::DeadlineExceeded { stage, waited_ms }));
    }
}

/// How batches are formed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BatchPolicy {
    pub max_pairs: usize,
    pub max_cost: usize,
    pub max_delay: Duration,
}

/// A batch handed to one worker.
#[derive(Debug)]
pub struct Batch {
    pub jobs: Vec<Job>,
}

#[derive(Debug, Default)]
struct State {
    jobs: VecDeque<Job>,
    cost: usize,
    /// Workers waiting in `next_batch`.
    idle: usize,
    /// Dispatch without waiting for batches to fill (draining).
    flush: bool,
    /// No more pushes; workers exit once the queue is empty.
    closed: bool,
}

#[derive(Debug)]
pub struct Queue {
    state: Mutex<State>,
    cv: Condvar,
    policy: BatchPolicy,
    metrics: Arc<Metrics>,
    /// Set at the end of a drain: running forwards stop (see [`Queue::abort`]).
    aborted: AtomicBool,
}

impl Queue {
    pub fn new(policy: BatchPolicy, metrics: Arc<Metrics>) -> Arc<Queue> {
        Arc::new(Queue {
            state: Mutex::new(State::default()),
            cv: Condvar::new(),
            policy,
            metrics,
            aborted: AtomicBool::new(false),
        })
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A poisoned lock only means a thread panicked while holding it; the state stays
        // consistent (every mutation is a single push or pop), so keep going.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Enqueue an admitted job. Fails with UNAVAILABLE once the queue is flushing or closed.
    pub fn push(&self, job: Job) -> Result<(), ServiceError> {
        let mut st = self.lock();
        if st.flush || st.closed {
            return Err(ServiceError::Draining);
        }
        st.cost += job.req.cost();
        self.metrics.on_admitted(job.req.keypoints());
        st.jobs.push_back(job);
        drop(st);
        self.cv.notify_all();
        Ok(())
    }

    /// Wake the workers so they drop jobs whose client went away (called by handlers that are
    /// dropped before their answer).
    pub fn poke(&self) {
        self.cv.notify_all();
    }

    /// Stop accepting and dispatch everything queued without waiting for batches to fill.
    pub fn flush(&self) {
        self.lock().flush = true;
        self.cv.notify_all();
    }

    /// Let the workers exit once the queue is empty.
    pub fn close(&self) {
        let mut st = self.lock();
        st.flush = true;
        st.closed = true;
        drop(st);
        self.cv.notify_all();
    }

    /// End of a drain: answer every queued job UNAVAILABLE, close the queue, and make every
    /// running forward stop at its next interrupt check (its job is answered UNAVAILABLE too),
    /// so the workers exit within one attention block or Sinkhorn iteration.
    pub fn abort(&self) {
        self.aborted.store(true, Ordering::Release);
        let mut st = self.lock();
        let jobs = std::mem::take(&mut st.jobs);
        st.cost = 0;
        st.flush = true;
        st.closed = true;
        drop(st);
        self.metrics.on_dequeued(jobs.len());
        for job in jobs {
            job.finish(Err(ServiceError::Draining));
        }
        self.cv.notify_all();
    }

    /// Whether [`Queue::abort`] has been called.
    pub fn aborted(&self) -> bool {
        self.aborted.load(Ordering::Acquire)
    }

    /// No request is waiting (a worker may still be computing).
    pub fn is_empty(&self) -> bool {
        self.lock().jobs.is_empty()
    }

    /// Drop cancelled jobs and answer expired ones, anywhere in the queue.
    fn purge(&self, st: &mut State, now: Instant) {
        if !st.jobs.iter().any(|j| j.cancelled() || j.expired(now)) {
            return;
        }
        let jobs = std::mem::take(&mut st.jobs);
        for job in jobs {
            if job.expired(now) {
                st.cost -= job.req.cost();
                self.metrics.on_dequeued(1);
                self.metrics.on_skipped_deadline();
                job.span
                    .in_scope(|| tracing::debug!("deadline passed in the queue"));
                job.answer_deadline("in the queue");
            } else if job.cancelled() {
                st.cost -= job.req.cost();
                self.metrics.on_dequeued(1);
                self.metrics.on_skipped_cancelled();
                job.span
                    .in_scope(|| tracing::debug!("client went away; skipped"));
            } else {
                st.jobs.push_back(job);
            }
        }
    }

    /// Block until a batch is ready (`None`: the queue is closed and empty; the worker exits).
    pub fn next_batch(&self) -> Option<Batch> {
        let p = self.policy;
        let mut st = self.lock();
        st.idle += 1;
        loop {
            let now = Instant::now();
            self.purge(&mut st, now);
            let Some(oldest) = st.jobs.front() else {
                if st.closed {
                    st.idle -= 1;
                    return None;
                }
                st = self.cv.wait(st).unwrap_or_else(|e| e.into_inner());
                continue;
            };
            let fill_by = oldest
                .enqueued
                .checked_add(p.max_delay)
                .unwrap_or(now + Duration::from_secs(86_400));
            let ready =
                st.flush || st.jobs.len() >= p.max_pairs || st.cost >= p.max_cost || now >= fill_by;
            if ready {
                let idle = st.idle.max(1);
                let share = st.jobs.len().div_ceil(idle).clamp(1, p.max_pairs);
                let mut jobs = Vec::with_capacity(share);
                let mut cost = 0;
                while let Some(front) = st.jobs.front() {
                    let c = front.req.cost();
                    if jobs.len() >= share || (!jobs.is_empty() && cost + c > p.max_cost) {
                        break;
                    }
                    let Some(job) = st.jobs.pop_front() else {
                        break;
                    };
                    cost += c;
                    st.cost -= c;
                    // The admission permit stays with the job until it is answered: admission
                    // bounds the work in the system (queued + in workers' batches), so the wait
                    // of an admitted request is bounded by that work / throughput.
                    jobs.push(job);
                }
                st.idle -= 1;
                let more = !st.jobs.is_empty();
                drop(st);
                self.metrics.on_dequeued(jobs.len());
                self.metrics.on_batch(jobs.len());
                if more {
                    self.cv.notify_all();
                }
                return Some(Batch { jobs });
            }
            // Sleep until the batch must go, or the earliest deadline, or a push / poke.
            let wake = st
                .jobs
                .iter()
                .filter_map(|j| j.deadline)
                .fold(fill_by, |a, d| a.min(d));
            let wait = wake.saturating_duration_since(now);
            st = self
                .cv
                .wait_timeout(st, wait)
                .map(|(g, _)| g)
                .unwrap_or_else(|e| e.into_inner().0);
        }
    }
}
