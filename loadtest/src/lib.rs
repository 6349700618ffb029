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

use std::time::Duration;

/// Parse "250us", "20ms", "1.5s", "2m" or a bare number of seconds.
pub fn parse_duration(s: &str) -> Result<Duration, String> {
    let s = s.trim();
    let split = s
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(s.len());
    let (num, unit) = s.split_at(split);
    let v: f64 = num
        .parse()
        .map_err(|_| format!("`{s}` is not a duration (e.g. 500ms, 30s, 2m)"))?;
    let secs = match unit.trim() {
        "us" | "µs" => v * 1e-6,
        "ms" => v * 1e-3,
        "" | "s" => v,
        "m" | "min" => v * 60.0,
        u => return Err(format!("unknown unit `{u}` in `{s}` (use us, ms, s or m)")),
    };
    Duration::try_from_secs_f64(secs).map_err(|e| format!("`{s}`: {e}"))
}
