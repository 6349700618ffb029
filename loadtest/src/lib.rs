//! `makegnn-loadtest`: a load generator for the MaKeGNN matching service (closed and open loop,
//! unary and streaming), the engine-only baseline on the same pairs, and the pieces
//! `loadtest/bench.sh` builds its report from. See loadtest/README.md.

pub mod engine;
pub mod grpc;
pub mod pairs;
pub mod report;
pub mod runner;
pub mod schedule;
pub mod scrape;

/// Durations on the command line: "250us", "20ms", "1.5s", "2m" (a unit is required, as for
/// the server's flags).
pub use makegnn::service::parse_duration;
