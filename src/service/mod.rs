//! The gRPC matching service around the engine. The engine is pure synchronous math; this
//! module owns transport, validation, admission, the queue and batching, the worker threads,
//! health, metrics and shutdown. Data path (docs/architecture.md):
//!
//! request -> [`grpc`] (handler) -> [`decode`] (validate) -> [`admission`] (admit) ->
//! [`queue`] (queue + batch) -> [`worker`] (OS thread + rayon pool) -> engine -> oneshot ->
//! [`grpc`] (response). Errors: [`error::ServiceError`], mapped once to a gRPC status.

pub mod admission;
pub mod auth;
pub mod backend;
pub mod config;
pub mod deadline;
pub mod decode;
pub mod error;
pub mod grpc;
pub mod metrics;
pub mod queue;
pub mod server;
pub mod worker;

/// Generated protobuf types and gRPC stubs of `makegnn.v1`.
pub mod proto {
    #![allow(clippy::all, missing_docs)]
    tonic::include_proto!("makegnn.v1");

    /// Encoded file descriptor set of `makegnn.v1` (for reflection).
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("makegnn_v1_descriptor");
}

pub use backend::Backend;
pub use config::{Limits, Secret, ServeConfig, TlsFiles};
pub use error::ServiceError;
pub use metrics::StatsSnapshot;
pub use server::{
    start, start_with_backend, RunningServer, ShutdownReport, StartError, SERVICE_NAME,
};
