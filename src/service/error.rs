//! The one error type of the request path and its one mapping to a gRPC status.

use crate::engine::EngineError;
use thiserror::Error;
use tonic::{Code, Status};

/// Why admission turned a request away (the `reason` label of the rejections counter).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum RejectReason {
    /// The queue holds `max_queued_requests` requests.
    QueueRequests,
    /// The queued keypoints would exceed `max_queued_keypoints`.
    QueueKeypoints,
    /// The server is shutting down.
    Draining,
    /// The model is not warmed up yet.
    NotReady,
    /// Input failed validation.
    Invalid,
    /// The deadline passed before a worker reached the request.
    Deadline,
}

impl RejectReason {
    pub const ALL: [RejectReason; 6] = [
        RejectReason::QueueRequests,
        RejectReason::QueueKeypoints,
        RejectReason::Draining,
        RejectReason::NotReady,
        RejectReason::Invalid,
        RejectReason::Deadline,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            RejectReason::QueueRequests => "queue_requests",
            RejectReason::QueueKeypoints => "queue_keypoints",
            RejectReason::Draining => "draining",
            RejectReason::NotReady => "not_ready",
            RejectReason::Invalid => "invalid_argument",
            RejectReason::Deadline => "deadline",
        }
    }
}

/// Everything that can go wrong between receiving a request and answering it.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ServiceError {
    /// Bad input; `field` is the request path of the offending field (e.g. `image0.keypoints`).
    #[error("invalid {field}: {reason}")]
    InvalidArgument { field: String, reason: String },
    /// Admission refused the request: the queue is full.
    #[error("server overloaded ({}): {detail}; retry with backoff", reason.as_str())]
    Overloaded {
        reason: RejectReason,
        detail: String,
    },
    /// The client's deadline passed before the result was ready.
    #[error("deadline exceeded after {waited_ms} ms {stage}")]
    DeadlineExceeded { stage: &'static str, waited_ms: u64 },
    /// The model is not loaded and warmed up yet.
    #[error("server is not ready (model warming up)")]
    NotReady,
    /// The server is shutting down and admits nothing new.
    #[error("server is shutting down")]
    Draining,
    /// A bug or a worker fault; the message is safe to show.
    #[error("internal error: {0}")]
    Internal(String),
}

impl ServiceError {
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        ServiceError::InvalidArgument {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// The gRPC code of this error.
    pub fn code(&self) -> Code {
        match self {
            ServiceError::InvalidArgument { .. } => Code::InvalidArgument,
            ServiceError::Overloaded { .. } => Code::ResourceExhausted,
            ServiceError::DeadlineExceeded { .. } => Code::DeadlineExceeded,
            ServiceError::NotReady | ServiceError::Draining => Code::Unavailable,
            ServiceError::Internal(_) => Code::Internal,
        }
    }

    /// The single mapping from service errors to gRPC statuses.
    pub fn to_status(&self) -> Status {
        Status::new(self.code(), self.to_string())
    }
}

impl From<ServiceError> for Status {
    fn from(e: ServiceError) -> Status {
        e.to_status()
    }
}

impl From<EngineError> for ServiceError {
    fn from(e: EngineError) -> Self {
        match e {
            EngineError::InvalidInput { field, reason } => {
                ServiceError::InvalidArgument { field, reason }
            }
            // Workers answer interrupted forwards by why they stopped (deadline, cancellation,
            // shutdown); reaching this arm is a bug.
            EngineError::Interrupted => {
                ServiceError::Internal("the forward was interrupted".into())
            }
        }
    }
}

/// Name of a gRPC code as in google.rpc.Code (`RESOURCE_EXHAUSTED`), for metrics labels, logs
/// and the load generator's reports.
pub fn code_name(c: Code) -> &'static str {
    match c {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn status_codes() {
        let cases = [
            (
                ServiceError::invalid("image0.keypoints", "x"),
                Code::InvalidArgument,
            ),
            (
                ServiceError::Overloaded {
                    reason: RejectReason::QueueRequests,
                    detail: String::new(),
                },
                Code::ResourceExhausted,
            ),
            (
                ServiceError::DeadlineExceeded {
                    stage: "in the queue",
                    waited_ms: 1,
                },
                Code::DeadlineExceeded,
            ),
            (ServiceError::NotReady, Code::Unavailable),
            (ServiceError::Draining, Code::Unavailable),
            (ServiceError::Internal("x".into()), Code::Internal),
        ];
        for (e, code) in cases {
            assert_eq!(e.to_status().code(), code, "{e}");
        }
        let s = ServiceError::invalid("image0.keypoints", "odd").to_status();
        assert!(s.message().contains("image0.keypoints"));
    }
}
