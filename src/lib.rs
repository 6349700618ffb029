//! MaKeGNN feature matching on CPUs. `engine` is the model (pure synchronous math, usable on its
//! own with `default-features = false`); `service` and `client` are the gRPC server and client
//! (feature `server`, on by default).

#[cfg(feature = "server")]
pub mod client;
pub mod engine;
#[cfg(feature = "server")]
pub mod service;
