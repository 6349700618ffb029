//! The gRPC matching service around the engine. The engine is pure synchronous math; this
//! module owns transport, validation, admission, the queue and batching, the worker threads,
//! health, metrics and shutdown. Data path (docs/architecture.md):
//!
//! request -> [`grpc`] (handler) -> [`decode`] (validate) -> [`admission`] (admit) ->
//! [`queue`] (queue + batch) -> [`worker`] (OS thread + rayon pool) -> engine -> oneshot ->
//! [`grpc`] (response). Errors: [`error::ServiceError`], mapped once to a gRPC status.

pub(crate) mod admission;
pub(crate) mod auth;
pub(crate) mod backend;
pub(crate) mod config;
pub(crate) mod deadline;
pub(crate) mod decode;
pub(crate) mod error;
pub(crate) mod grpc;
pub(crate) mod lifecycle;
pub(crate) mod metrics;
pub(crate) mod queue;
pub(crate) mod server;
pub(crate) mod worker;

/// Generated protobuf types and gRPC stubs of `makegnn.v1`.
pub mod proto {
    #![allow(clippy::all, missing_docs)]
    tonic::include_proto!("makegnn.v1");

    /// Encoded file descriptor set of `makegnn.v1` (for reflection).
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("makegnn_v1_descriptor");
}

pub use auth::check_token;
pub use backend::Backend;
pub use config::{parse_duration, resolve_threads, Limits, Secret, ServeConfig, Threads, TlsFiles};
pub use decode::{decode_request, DecodedRequest, OwnedImage};
pub use error::{code_name, ServiceError};
pub use metrics::StatsSnapshot;
pub use server::{
    start, start_with_backend, RunningServer, ShutdownReport, StartError, SERVICE_NAME,
};
