//! Open-loop send schedule. Request i is *due* at `start + offset(i)` whatever happened to the
//! earlier ones; its latency is measured from that due time, so time spent waiting behind a slow
//! server or a stalled client (coordinated omission) shows up in the numbers.

use crate::pairs::Rng;
use std::time::{Duration, Instant};

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Arrival {
    /// Evenly spaced sends, 1/rate apart.
    Uniform,
    /// Poisson arrivals (exponential gaps with mean 1/rate).
    Poisson,
}

#[derive(Clone, Debug)]
pub struct Schedule {
    rate: f64,
    arrival: Arrival,
    rng: Rng,
    i: u64,
    t: f64,
}

impl Schedule {
    /// `rate` in requests per second (> 0).
    pub fn new(rate: f64, arrival: Arrival, seed: u64) -> Schedule {
        Schedule {
            rate: rate.max(1e-9),
            arrival,
            rng: Rng::new(seed),
            i: 0,
            t: 0.0,
        }
    }

    /// Offset from the run's start of the next request's due time.
    pub fn next_offset(&mut self) -> Duration {
        let secs = match self.arrival {
            Arrival::Uniform => self.i as f64 / self.rate,
            Arrival::Poisson => {
                let now = self.t;
                let u = self.rng.next_f64();
                self.t += -(1.0 - u).ln() / self.rate;
                now
            }
        };
        self.i += 1;
        Duration::from_secs_f64(secs)
    }
}

/// Latency of an open-loop request: from its due time, not from when it was actually sent.
pub fn open_loop_latency(due: Instant, done: Instant) -> Duration {
    done.saturating_duration_since(due)
}
