//! Assembling and running the server: listeners, health, reflection, metrics endpoint, worker
//! pool, readiness after warm-up, and the graceful drain on shutdown.

use super::admission::Admission;
use super::auth::BearerAuth;
use super::backend::Backend;
use super::config::{check_limits, resolve_threads, ServeConfig, Threads};
use super::deadline::ArrivalLayer;
use super::grpc::{MatcherService, Shared};
use super::lifecycle::{Lifecycle, Phase};
use super::metrics::{serve_http, Metrics, StatsSnapshot};
use super::proto::{self, matcher_server::MatcherServer};
use super::queue::{BatchPolicy, Queue};
use super::worker::{PoolLayout, WorkerPool};
use crate::engine::Model;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};
use thiserror::Error;
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tonic_health::server::HealthReporter;
use tonic_health::ServingStatus;

/// The gRPC service name used for per-service health.
pub const SERVICE_NAME: &str = "makegnn.v1.Matcher";

/// Why the server could not start.
#[derive(Debug, Error)]
pub enum StartError {
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    #[error("TLS: {0}")]
    Tls(String),
    #[error("reflection service: {0}")]
    Reflection(String),
    #[error("cannot start worker threads: {0}")]
    Workers(String),
    #[error("warm-up failed: {0}")]
    WarmUp(String),
}

/// How long a shutdown waits for the workers after interrupting them at the drain timeout.
const WORKER_EXIT_GRACE: Duration = Duration::from_secs(2);

/// The least time a shutdown gives tonic to send the last answers and close the connections.
const CONNECTION_CLOSE_GRACE: Duration = Duration::from_millis(500);

/// How a shutdown went.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ShutdownReport {
    /// Every admitted request was answered and every connection closed within the timeout.
    pub clean: bool,
    /// Requests still queued or in flight when the drain timeout ran out.
    pub abandoned: u64,
    pub stats: StatsSnapshot,
}

/// A started server. Drop it only after [`RunningServer::shutdown`].
pub struct RunningServer {
    addr: SocketAddr,
    metrics_addr: Option<SocketAddr>,
    shared: Arc<Shared>,
    health: HealthReporter,
    stop_grpc: Option<oneshot::Sender<()>>,
    stop_metrics: Option<oneshot::Sender<()>>,
    grpc_task: GrpcTask,
    workers: Option<WorkerPool>,
    drain_timeout: Duration,
}

impl std::fmt::Debug for RunningServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunningServer")
            .field("addr", &self.addr)
            .field("metrics_addr", &self.metrics_addr)
            .finish_non_exhaustive()
    }
}

async fn set_health(h: &HealthReporter, status: ServingStatus) {
    h.set_service_status("", status).await;
    h.set_service_status(SERVICE_NAME, status).await;
}

/// Bind the listeners, start serving (NOT_SERVING), start the workers; the server reports
/// SERVING once every worker has run its warm-up forward (see [`RunningServer::wait_ready`]).
pub async fn start(cfg: ServeConfig, model: Arc<Model>) -> Result<RunningServer, StartError> {
    let backend: Arc<dyn Backend> = Arc::clone(&model) as Arc<dyn Backend>;
    start_with_backend(cfg, model, backend).await
}

/// [`start`] with the workers running `backend` instead of the model's own forward; `model`
/// still defines the config that requests are validated against and `GetModelInfo` reports.
/// The steps, in order: check the configuration (limits, thread layout, TLS, token), build the
/// shared state, bind the listeners (so a bad address fails before any thread starts), serve
/// gRPC and `/metrics`, start the workers, and turn SERVING on once they have warmed up.
pub async fn start_with_backend(
    cfg: ServeConfig,
    model: Arc<Model>,
    backend: Arc<dyn Backend>,
) -> Result<RunningServer, StartError> {
    let threads = thread_layout(&cfg)?;
    let tls = tls_server(&cfg)?;
    if let Some(t) = &cfg.auth_token {
        super::auth::check_token(&t.0).map_err(StartError::Config)?;
    }
    let shared = shared_state(&cfg, Arc::clone(&model), threads);

    let (listener, addr) = bind(cfg.addr).await?;
    let metrics_listener = match cfg.metrics_addr {
        Some(a) => Some(bind(a).await?),
        None => None,
    };
    let metrics_addr = metrics_listener.as_ref().map(|(_, a)| *a);

    let (health, health_service) = tonic_health::server::health_reporter();
    set_health(&health, ServingStatus::NotServing).await;
    let (stop_grpc, grpc_task) = serve_grpc(&cfg, &shared, tls, health_service, listener)?;
    let stop_metrics = metrics_listener.map(|(l, _)| serve_metrics(l, Arc::clone(&shared.metrics)));

    let (wtx, wrx) = std::sync::mpsc::channel();
    let workers = WorkerPool::spawn(
        PoolLayout {
            workers: threads.workers,
            threads_per_worker: threads.threads_per_worker,
            spread: cfg.spread,
            warmup_keypoints: cfg.warmup_keypoints,
        },
        Arc::clone(&model),
        backend,
        Arc::clone(&shared.queue),
        Arc::clone(&shared.metrics),
        wtx,
    )
    .map_err(|e| StartError::Workers(e.to_string()))?;
    serve_when_warm(
        wrx,
        threads.workers,
        health.clone(),
        Arc::clone(&shared.lifecycle),
    );

    tracing::info!(
        %addr,
        metrics = ?metrics_addr,
        workers = threads.workers,
        threads_per_worker = threads.threads_per_worker,
        model = %model.info().name,
        version = %model.info().version,
        "listening"
    );
    Ok(RunningServer {
        addr,
        metrics_addr,
        shared,
        health,
        stop_grpc: Some(stop_grpc),
        stop_metrics,
        grpc_task,
        workers: Some(workers),
        drain_timeout: cfg.drain_timeout,
    })
}

/// The checked limits and the worker layout for this machine's cores (clamped, with a warning,
/// rather than oversubscribed).
fn thread_layout(cfg: &ServeConfig) -> Result<Threads, StartError> {
    check_limits(&cfg.limits).map_err(StartError::Config)?;
    let cores = cfg
        .cores
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let threads = resolve_threads(cores, cfg.workers, cfg.threads_per_worker);
    if let Some(why) = threads.clamped {
        tracing::warn!(
            cores,
            requested_workers = ?cfg.workers,
            requested_threads_per_worker = ?cfg.threads_per_worker,
            workers = threads.workers,
            threads_per_worker = threads.threads_per_worker,
            "{why}; clamped to avoid oversubscribing the cores"
        );
    }
    Ok(threads)
}

/// A tonic server builder with TLS, checked before anything binds so a bad certificate leaves
/// no socket open.
fn tls_server(cfg: &ServeConfig) -> Result<Option<tonic::transport::Server>, StartError> {
    use tonic::transport::{Certificate, Identity, ServerTlsConfig};
    let Some(tls) = &cfg.tls else {
        return Ok(None);
    };
    let mut t = ServerTlsConfig::new()
        .identity(Identity::from_pem(&tls.cert_pem, &tls.key_pem))
        // A peer that stalls its handshake gives its socket back after 10 s.
        .timeout(Duration::from_secs(10));
    if let Some(ca) = &tls.client_ca_pem {
        t = t.client_ca_root(Certificate::from_pem(ca));
    }
    let builder = tonic::transport::Server::builder()
        .tls_config(t)
        .map_err(|e| {
            StartError::Tls(match std::error::Error::source(&e) {
                Some(src) => format!("{e}: {src}"),
                None => e.to_string(),
            })
        })?;
    Ok(Some(builder))
}

/// What the handlers, the workers and the server control share.
fn shared_state(cfg: &ServeConfig, model: Arc<Model>, threads: Threads) -> Arc<Shared> {
    let limits = cfg.limits.clone();
    let metrics = Arc::new(Metrics::new());
    let lifecycle = Arc::new(Lifecycle::default());
    let admission = Admission::new(
        limits.max_queued_requests,
        limits.max_queued_keypoints,
        Arc::clone(&lifecycle),
    );
    let queue = Queue::new(
        BatchPolicy {
            max_pairs: limits.max_batch_pairs,
            max_cost: limits.max_batch_cost,
            max_delay: limits.max_queue_delay,
        },
        Arc::clone(&metrics),
    );
    Arc::new(Shared {
        model,
        limits,
        threads,
        admission,
        queue,
        metrics,
        lifecycle,
    })
}

async fn bind(addr: SocketAddr) -> Result<(TcpListener, SocketAddr), StartError> {
    let bind_error = |source| StartError::Bind { addr, source };
    let listener = TcpListener::bind(addr).await.map_err(bind_error)?;
    let local = listener.local_addr().map_err(bind_error)?;
    Ok((listener, local))
}

type GrpcTask = JoinHandle<Result<(), tonic::transport::Error>>;

/// Serve health, reflection (v1 and v1alpha) and the Matcher (behind the bearer-token check) on
/// `listener` until the returned sender fires.
fn serve_grpc(
    cfg: &ServeConfig,
    shared: &Arc<Shared>,
    tls: Option<tonic::transport::Server>,
    health_service: tonic_health::pb::health_server::HealthServer<
        impl tonic_health::pb::health_server::Health,
    >,
    listener: TcpListener,
) -> Result<(oneshot::Sender<()>, GrpcTask), StartError> {
    let reflection = |b: tonic_reflection::server::Builder<'static>| {
        b.register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let refl_v1 = reflection(tonic_reflection::server::Builder::configure())
        .build_v1()
        .map_err(|e| StartError::Reflection(e.to_string()))?;
    let refl_v1alpha = reflection(tonic_reflection::server::Builder::configure())
        .build_v1alpha()
        .map_err(|e| StartError::Reflection(e.to_string()))?;
    let limits = &shared.limits;
    let matcher = MatcherServer::new(MatcherService::new(Arc::clone(shared)))
        .max_decoding_message_size(limits.max_message_bytes)
        .max_encoding_message_size(limits.max_message_bytes);
    let auth = BearerAuth::new(
        cfg.auth_token.as_ref().map(|s| s.0.as_str()),
        Arc::clone(&shared.metrics),
    );
    let matcher = tonic::service::interceptor::InterceptedService::new(matcher, auth);

    let (stop, stop_rx) = oneshot::channel::<()>();
    let mut builder = tls.unwrap_or_else(tonic::transport::Server::builder);
    if let Some(age) = cfg.max_connection_age {
        builder = builder
            .max_connection_age(age)
            .max_connection_age_grace(Duration::from_secs(30));
    }
    let router = builder
        .layer(ArrivalLayer)
        .add_service(health_service)
        .add_service(refl_v1)
        .add_service(refl_v1alpha)
        .add_service(matcher);
    let task = tokio::spawn(router.serve_with_incoming_shutdown(
        tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true)),
        async {
            let _ = stop_rx.await;
        },
    ));
    Ok((stop, task))
}

/// Serve `/metrics` (and the histogram upkeep) until the returned sender fires.
fn serve_metrics(listener: TcpListener, metrics: Arc<Metrics>) -> oneshot::Sender<()> {
    let (tx, rx) = oneshot::channel::<()>();
    tokio::spawn(async move {
        let upkeep = {
            let m = Arc::clone(&metrics);
            async move {
                loop {
                    tokio::time::sleep(Duration::from_secs(5)).await;
                    m.upkeep();
                }
            }
        };
        tokio::select! {
            _ = serve_http(listener, metrics, async { let _ = rx.await; }) => {}
            _ = upkeep => {}
        }
    });
    tx
}

/// Wait (off the runtime) for every worker's warm-up report, then SERVING, unless a drain has
/// begun meanwhile; a failed warm-up leaves the server NOT_SERVING with the reason.
fn serve_when_warm(
    reports: std::sync::mpsc::Receiver<Result<(), String>>,
    workers: usize,
    health: HealthReporter,
    lifecycle: Arc<Lifecycle>,
) {
    tokio::spawn(async move {
        let t0 = Instant::now();
        let outcome = tokio::task::spawn_blocking(move || {
            for _ in 0..workers {
                match reports.recv() {
                    Ok(Ok(())) => {}
                    Ok(Err(e)) => return Err(e),
                    Err(_) => return Err("a worker exited during warm-up".to_string()),
                }
            }
            Ok(())
        })
        .await
        .unwrap_or_else(|e| Err(format!("warm-up task failed: {e}")));
        match outcome {
            Ok(()) => {
                if lifecycle.serve() {
                    set_health(&health, ServingStatus::Serving).await;
                }
                tracing::info!(
                    warmup_ms = t0.elapsed().as_millis() as u64,
                    "model warmed up; SERVING"
                );
            }
            Err(e) => {
                tracing::error!(error = %e, "warm-up failed; staying NOT_SERVING");
                lifecycle.fail(e);
            }
        }
    });
}

impl RunningServer {
    /// The bound gRPC address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The bound `/metrics` address, if enabled.
    pub fn metrics_addr(&self) -> Option<SocketAddr> {
        self.metrics_addr
    }

    pub fn stats(&self) -> StatsSnapshot {
        self.shared.metrics.snapshot()
    }

    /// Wait until the warm-up has finished (SERVING) or failed.
    pub async fn wait_ready(&self) -> Result<(), StartError> {
        let mut rx = self.shared.lifecycle.watch();
        loop {
            match &*rx.borrow_and_update() {
                Phase::Serving => return Ok(()),
                Phase::Failed(e) => return Err(StartError::WarmUp(e.clone())),
                Phase::Draining => {
                    return Err(StartError::WarmUp("the server began draining".into()))
                }
                Phase::Starting => {}
            }
            if rx.changed().await.is_err() {
                return Err(StartError::WarmUp("warm-up task ended".into()));
            }
        }
    }

    /// First step of a shutdown, also usable alone: stop admitting (UNAVAILABLE), report
    /// NOT_SERVING, end open streams once their in-flight requests are answered, and dispatch
    /// everything queued without waiting for batches to fill. Listeners stay open.
    pub async fn begin_drain(&self) {
        if !self.shared.lifecycle.drain() {
            return;
        }
        tracing::info!("draining: admitting nothing new");
        set_health(&self.health, ServingStatus::NotServing).await;
        self.shared.queue.flush();
    }

    /// Graceful shutdown: drain (see [`RunningServer::begin_drain`]), wait for every admitted
    /// request to be answered, stop the workers and close the listeners, all within the drain
    /// timeout.
    pub async fn shutdown(mut self) -> ShutdownReport {
        let t0 = Instant::now();
        let until = t0 + self.drain_timeout;
        self.begin_drain().await;
        let shared = Arc::clone(&self.shared);
        let pending = move || {
            let s = shared.metrics.snapshot();
            s.queued + s.in_flight
        };
        while pending() > 0 && Instant::now() < until {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let abandoned = pending();
        let mut clean = abandoned == 0;
        if clean {
            // Workers exit once the queue is empty.
            self.shared.queue.close();
        } else {
            // The drain timeout ran out: answer what is left UNAVAILABLE and interrupt the
            // running forwards, so the workers exit within one attention block or Sinkhorn
            // iteration.
            tracing::warn!(
                abandoned,
                "drain timeout: interrupting the requests still in flight"
            );
            self.shared.queue.abort();
        }
        if let Some(w) = self.workers.take() {
            // Join off the runtime; interrupted forwards end within a fraction of a second.
            let join = tokio::task::spawn_blocking(move || w.join());
            if tokio::time::timeout(WORKER_EXIT_GRACE, join).await.is_err() {
                tracing::warn!("workers still busy after the drain; exiting without them");
                clean = false;
            }
        }
        if let Some(tx) = self.stop_grpc.take() {
            let _ = tx.send(());
        }
        if let Some(tx) = self.stop_metrics.take() {
            let _ = tx.send(());
        }
        // tonic waits for every connection to close; bound that by the drain timeout.
        let left = until.saturating_duration_since(Instant::now());
        match tokio::time::timeout(left.max(CONNECTION_CLOSE_GRACE), &mut self.grpc_task).await {
            Ok(Ok(Ok(()))) => {}
            Ok(Ok(Err(e))) => {
                tracing::warn!(error = %e, "gRPC server ended with an error");
                clean = false;
            }
            Ok(Err(e)) => {
                tracing::warn!(error = %e, "gRPC server task failed");
                clean = false;
            }
            Err(_) => {
                tracing::warn!("connections still open at the drain timeout; closing them");
                self.grpc_task.abort();
                clean = false;
            }
        }
        let stats = self.stats();
        tracing::info!(
            clean,
            abandoned,
            drain_ms = t0.elapsed().as_millis() as u64,
            computed = stats.computed,
            "shut down"
        );
        ShutdownReport {
            clean,
            abandoned,
            stats,
        }
    }
}
