//! The `makegnn.v1.Matcher` gRPC handlers: decode and validate, admit, enqueue, await the
//! worker's answer (bounded by the client's deadline), encode. Every error goes through
//! [`ServiceError::to_status`].

use super::admission::Admission;
use super::config::{Limits, Threads};
use super::deadline::{effective_deadline, Arrival};
use super::decode::{decode_one_to_many, decode_planned, plan_one_to_many, plan_request};
use super::error::{RejectReason, ServiceError};
use super::lifecycle::{Lifecycle, Phase};
use super::metrics::Metrics;
use super::proto::{self, matcher_server::Matcher};
use super::queue::{Job, JobResult, Queue};
use crate::engine::Model;
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::{mpsc, oneshot};
use tokio::task::JoinSet;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Code, Request, Response, Status, Streaming};
use tracing::Instrument;

/// State shared by the handlers, the workers and the server control.
#[derive(Debug)]
pub struct Shared {
    pub model: Arc<Model>,
    pub limits: Limits,
    pub threads: Threads,
    pub admission: Arc<Admission>,
    pub queue: Arc<Queue>,
    pub metrics: Arc<Metrics>,
    /// Starting / serving / draining (draining ends open streams).
    pub lifecycle: Arc<Lifecycle>,
}

/// Counts a request as in flight while its handler lives; a handler dropped before answering
/// (client cancelled) is counted as CANCELLED and pokes the queue so its job is dropped.
struct InFlight<'a> {
    shared: &'a Shared,
    start: Instant,
    answered: bool,
}

impl<'a> InFlight<'a> {
    fn new(shared: &'a Shared, start: Instant) -> Self {
        shared.metrics.in_flight_inc();
        InFlight {
            shared,
            start,
            answered: false,
        }
    }

    fn answer(&mut self, code: Code) {
        self.answered = true;
        self.shared.metrics.on_answered(code, self.start.elapsed());
    }
}

impl Drop for InFlight<'_> {
    fn drop(&mut self) {
        // The count first: a worker woken by the poke may purge the job and a reader of the
        // stats then sees the request neither queued nor in flight.
        self.shared.metrics.in_flight_dec();
        if !self.answered {
            self.shared
                .metrics
                .on_answered(Code::Cancelled, self.start.elapsed());
            self.shared.queue.poke();
        }
    }
}

fn reject_reason(e: &ServiceError) -> Option<RejectReason> {
    match e {
        ServiceError::Overloaded { reason, .. } => Some(*reason),
        ServiceError::InvalidArgument { .. } => Some(RejectReason::Invalid),
        ServiceError::Draining => Some(RejectReason::Draining),
        ServiceError::NotReady => Some(RejectReason::NotReady),
        _ => None,
    }
}

fn to_response(id: String, r: JobResult) -> proto::MatchResponse {
    let o = r.output;
    proto::MatchResponse {
        id,
        matches0: o.matches0,
        matches1: o.matches1,
        scores0: o.scores0,
        scores1: o.scores1,
        matchability0: o.matchability0,
        matchability1: o.matchability1,
        sampled: o
            .sampled
            .into_iter()
            .map(|[a, b]| proto::SampledIndices {
                indices0: a,
                indices1: b,
            })
            .collect(),
        timing: Some(proto::Timing {
            queue_us: r.queue.as_micros() as u64,
            compute_us: r.compute.as_micros() as u64,
            batch_size: r.batch_size as u32,
        }),
        sinkhorn_iterations: o.sinkhorn_iterations as u32,
        layers_run: o.layers_run as u32,
        rescored: o.rescored,
    }
}

impl Shared {
    /// Cheap refusals first: no decoding work while warming up or draining.
    fn refuse_unless_serving(&self) -> Result<(), ServiceError> {
        match self.lifecycle.phase() {
            Phase::Serving => Ok(()),
            Phase::Draining => Err(ServiceError::Draining),
            Phase::Starting | Phase::Failed(_) => Err(ServiceError::NotReady),
        }
    }

    /// Count a failed call's rejection reason (if it is one) and log it.
    fn counted<T>(&self, res: Result<T, ServiceError>) -> Result<T, ServiceError> {
        if let Err(e) = &res {
            if let Some(r) = reject_reason(e) {
                self.metrics.on_rejected(r);
            }
            tracing::debug!(error = %e, "request failed");
        }
        res
    }

    /// A queued job's answer, or DEADLINE_EXCEEDED once `deadline` passes (dropping `rx` makes
    /// the worker skip the job), or why the worker pool dropped it.
    async fn await_result(
        &self,
        rx: oneshot::Receiver<Result<JobResult, ServiceError>>,
        deadline: Option<Instant>,
        queued_at: Instant,
    ) -> Result<JobResult, ServiceError> {
        let answer = match deadline {
            None => rx.await,
            Some(d) => {
                tokio::select! {
                    r = rx => r,
                    _ = tokio::time::sleep_until(d.into()) => {
                        return Err(ServiceError::DeadlineExceeded {
                            stage: "waiting for the result",
                            waited_ms: queued_at.elapsed().as_millis() as u64,
                        });
                    }
                }
            }
        };
        answer.map_err(|_| {
            if self.lifecycle.is_draining() {
                ServiceError::Draining
            } else {
                ServiceError::Internal("the request was dropped by the worker pool".into())
            }
        })?
    }

    /// One request through validate -> admit -> queue -> (worker) -> response.
    async fn run_one(
        &self,
        req: proto::MatchRequest,
        deadline: Option<Instant>,
    ) -> Result<proto::MatchResponse, ServiceError> {
        self.counted(self.run_one_inner(req, deadline).await)
    }

    async fn run_one_inner(
        &self,
        req: proto::MatchRequest,
        deadline: Option<Instant>,
    ) -> Result<proto::MatchResponse, ServiceError> {
        self.refuse_unless_serving()?;
        // Admission before the descriptor bytes are decoded: refusing a request costs only
        // reading its counts and options.
        let plan = plan_request(&self.model, &self.limits, &req)?;
        let permit = self.admission.try_admit(plan.cost)?;
        let decoded = decode_planned(&self.model, req, plan)?;
        let id = decoded.id.clone();
        let (tx, rx) = oneshot::channel();
        let queued_at = Instant::now();
        let job = Job::new(decoded, permit, deadline, tx, tracing::Span::current());
        self.queue.push(job)?;
        let result = self.await_result(rx, deadline, queued_at).await?;
        Ok(to_response(id, result))
    }

    /// A MatchOneToMany call: plan every pair, admit all of them or none, decode the query once,
    /// queue the K jobs together and await them all (bounded by the deadline).
    async fn run_one_to_many(
        &self,
        req: proto::OneToManyRequest,
        deadline: Option<Instant>,
    ) -> Result<proto::OneToManyResponse, ServiceError> {
        self.counted(self.run_one_to_many_inner(req, deadline).await)
    }

    async fn run_one_to_many_inner(
        &self,
        req: proto::OneToManyRequest,
        deadline: Option<Instant>,
    ) -> Result<proto::OneToManyResponse, ServiceError> {
        self.refuse_unless_serving()?;
        let plans = plan_one_to_many(&self.model, &self.limits, &req)?;
        // All or none: a refusal drops the permits taken so far, leaving nothing queued.
        let permits = plans
            .iter()
            .map(|p| self.admission.try_admit(p.cost))
            .collect::<Result<Vec<_>, _>>()?;
        let id = req.id.clone();
        let decoded = decode_one_to_many(&self.model, req, plans)?;
        let queued_at = Instant::now();
        let mut pending = Vec::with_capacity(decoded.len());
        for (d, permit) in decoded.into_iter().zip(permits) {
            let (tx, rx) = oneshot::channel();
            let pair_id = d.id.clone();
            self.queue
                .push(Job::new(d, permit, deadline, tx, tracing::Span::current()))?;
            pending.push((pair_id, rx));
        }
        let mut results = Vec::with_capacity(pending.len());
        for (pair_id, rx) in pending {
            let result = self.await_result(rx, deadline, queued_at).await?;
            results.push(to_response(pair_id, result));
        }
        Ok(proto::OneToManyResponse { id, results })
    }

    fn model_info(&self) -> proto::ModelInfo {
        let (cfg, info, l) = (self.model.config(), self.model.info(), &self.limits);
        proto::ModelInfo {
            name: info.name.clone(),
            version: info.version.clone(),
            content_sha256: info.file_sha256.clone(),
            descriptor_dim: cfg.descriptor_dim as u32,
            heads: cfg.heads as u32,
            ica_layers: cfg.ica_layers as u32,
            bcas_layers: cfg.bcas_layers as u32,
            encoder_scores: cfg.encoder_scores,
            encoder_channels: cfg.encoder_channels.iter().map(|&c| c as u32).collect(),
            limits: Some(proto::ServerLimits {
                max_keypoints_per_image: l.max_keypoints_per_image as u32,
                max_batch_pairs: l.max_batch_pairs as u32,
                max_batch_cost: l.max_batch_cost as u64,
                max_queued_keypoints: l.max_queued_keypoints as u64,
                max_queued_requests: l.max_queued_requests as u32,
                max_message_bytes: l.max_message_bytes as u64,
                workers: self.threads.workers as u32,
                threads_per_worker: self.threads.threads_per_worker as u32,
                stream_window: l.stream_window as u32,
                max_queue_delay_us: l.max_queue_delay.as_micros() as u64,
                max_sinkhorn_iterations: l.max_sinkhorn_iterations as u32,
                max_references: l.max_references as u32,
            }),
            metadata: info.metadata.clone().into_iter().collect(),
            default_threshold: self.model.default_options().threshold,
            default_prune_threshold: self.model.default_options().prune_threshold,
            default_exit_confidence: self.model.default_options().exit_confidence,
            rescorer: self.model.rescorer().is_some(),
            default_rescored_threshold: self.model.rescorer().map_or(0.0, |r| r.threshold()),
        }
    }
}

fn arrival_and_deadline<T>(req: &Request<T>) -> (Instant, Option<Instant>) {
    let arrival = req
        .extensions()
        .get::<Arrival>()
        .map_or_else(Instant::now, |a| a.0);
    (arrival, effective_deadline(arrival, req.metadata()))
}

/// The tonic service.
#[derive(Clone, Debug)]
pub struct MatcherService {
    shared: Arc<Shared>,
}

impl MatcherService {
    pub fn new(shared: Arc<Shared>) -> Self {
        MatcherService { shared }
    }
}

/// One request of a stream, answered in the stream's response type.
async fn stream_item(
    shared: Arc<Shared>,
    req: proto::MatchRequest,
    deadline: Option<Instant>,
) -> proto::MatchStreamResponse {
    let mut guard = InFlight::new(&shared, Instant::now());
    let id = req.id.clone();
    let res = shared.run_one(req, deadline).await;
    guard.answer(res.as_ref().map_or_else(|e| e.code(), |_| Code::Ok));
    let result = match res {
        Ok(r) => proto::match_stream_response::Result::Response(r),
        Err(e) => proto::match_stream_response::Result::Error(proto::Error {
            code: e.code() as i32,
            message: e.to_string(),
        }),
    };
    proto::MatchStreamResponse {
        id,
        result: Some(result),
    }
}

/// Read a stream's requests, keep at most `window` of them in flight, forward the answers.
async fn drive_stream(
    shared: Arc<Shared>,
    mut inbound: Streaming<proto::MatchRequest>,
    out: mpsc::Sender<Result<proto::MatchStreamResponse, Status>>,
    deadline: Option<Instant>,
) {
    let window = shared.limits.stream_window.max(1);
    let mut phase = shared.lifecycle.watch();
    let mut tasks: JoinSet<proto::MatchStreamResponse> = JoinSet::new();
    // A drain that began before this stream subscribed ends it at once.
    let already_draining = *phase.borrow() == Phase::Draining;
    let mut reading = !already_draining;
    let mut watch_drain = !already_draining;
    let mut ended_by_drain = already_draining;
    loop {
        if !reading && tasks.is_empty() {
            break;
        }
        tokio::select! {
            biased;
            _ = out.closed() => return, // client gone: dropping `tasks` aborts them
            Some(done) = tasks.join_next(), if !tasks.is_empty() => {
                let item = done.unwrap_or_else(|e| proto::MatchStreamResponse {
                    id: String::new(),
                    result: Some(proto::match_stream_response::Result::Error(proto::Error {
                        code: Code::Internal as i32,
                        message: ServiceError::Internal(format!("stream task failed: {e}")).to_string(),
                    })),
                });
                if out.send(Ok(item)).await.is_err() {
                    return;
                }
            }
            changed = phase.changed(), if watch_drain => {
                let draining = *phase.borrow_and_update() == Phase::Draining;
                if changed.is_err() || draining {
                    watch_drain = false;
                }
                if changed.is_ok() && draining && reading {
                    reading = false;
                    ended_by_drain = true;
                }
            }
            msg = inbound.message(), if reading && tasks.len() < window => {
                match msg {
                    Ok(Some(req)) => {
                        let span = tracing::info_span!("request", rpc = "MatchStream", id = %req.id);
                        tasks.spawn(stream_item(Arc::clone(&shared), req, deadline).instrument(span));
                    }
                    Ok(None) => reading = false,
                    Err(status) => {
                        // A broken or oversized message ends the stream with its status.
                        let _ = out.send(Err(status)).await;
                        return;
                    }
                }
            }
        }
    }
    if ended_by_drain {
        let _ = out.send(Err(ServiceError::Draining.to_status())).await;
    }
}

#[tonic::async_trait]
impl Matcher for MatcherService {
    async fn r#match(
        &self,
        request: Request<proto::MatchRequest>,
    ) -> Result<Response<proto::MatchResponse>, Status> {
        let (arrival, deadline) = arrival_and_deadline(&request);
        let req = request.into_inner();
        let span = tracing::info_span!("request", rpc = "Match", id = %req.id);
        let shared = &self.shared;
        async move {
            let mut guard = InFlight::new(shared, arrival);
            let res = shared.run_one(req, deadline).await;
            guard.answer(res.as_ref().map_or_else(|e| e.code(), |_| Code::Ok));
            res.map(Response::new).map_err(|e| e.to_status())
        }
        .instrument(span)
        .await
    }

    type MatchStreamStream = ReceiverStream<Result<proto::MatchStreamResponse, Status>>;

    async fn match_stream(
        &self,
        request: Request<Streaming<proto::MatchRequest>>,
    ) -> Result<Response<Self::MatchStreamStream>, Status> {
        if self.shared.lifecycle.is_draining() {
            return Err(ServiceError::Draining.to_status());
        }
        let (_, deadline) = arrival_and_deadline(&request);
        let inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(self.shared.limits.stream_window.max(1));
        tokio::spawn(drive_stream(
            Arc::clone(&self.shared),
            inbound,
            tx,
            deadline,
        ));
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn match_one_to_many(
        &self,
        request: Request<proto::OneToManyRequest>,
    ) -> Result<Response<proto::OneToManyResponse>, Status> {
        let (arrival, deadline) = arrival_and_deadline(&request);
        let req = request.into_inner();
        let span = tracing::info_span!(
            "request",
            rpc = "MatchOneToMany",
            id = %req.id,
            references = req.references.len()
        );
        let shared = &self.shared;
        async move {
            let mut guard = InFlight::new(shared, arrival);
            let res = shared.run_one_to_many(req, deadline).await;
            guard.answer(res.as_ref().map_or_else(|e| e.code(), |_| Code::Ok));
            res.map(Response::new).map_err(|e| e.to_status())
        }
        .instrument(span)
        .await
    }

    async fn get_model_info(
        &self,
        _request: Request<proto::GetModelInfoRequest>,
    ) -> Result<Response<proto::ModelInfo>, Status> {
        Ok(Response::new(self.shared.model_info()))
    }
}
