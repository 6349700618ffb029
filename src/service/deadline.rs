//! Client deadlines. tonic enforces `grpc-timeout` itself but answers CANCELLED ("Timeout
//! expired"); to answer DEADLINE_EXCEEDED the service reads the header and enforces the deadline
//! in the queue and in the handler, a small margin before tonic's own timer fires. The arrival
//! instant is stamped by [`ArrivalLayer`] right after tonic's timeout layer, before the body is
//! read, so both clocks start together.

use std::task::{Context, Poll};
use std::time::{Duration, Instant};
use tonic::codegen::http;
use tonic::metadata::MetadataMap;

/// When the request's headers arrived (a request extension).
#[derive(Clone, Copy, Debug)]
pub struct Arrival(pub Instant);

/// Tower layer inserting [`Arrival`] into every request.
#[derive(Clone, Copy, Debug, Default)]
pub struct ArrivalLayer;

impl<S> tower::Layer<S> for ArrivalLayer {
    type Service = ArrivalService<S>;
    fn layer(&self, inner: S) -> Self::Service {
        ArrivalService(inner)
    }
}

#[derive(Clone, Debug)]
pub struct ArrivalService<S>(S);

impl<S, B> tower::Service<http::Request<B>> for ArrivalService<S>
where
    S: tower::Service<http::Request<B>>,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = S::Future;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.0.poll_ready(cx)
    }

    fn call(&mut self, mut req: http::Request<B>) -> Self::Future {
        req.extensions_mut().insert(Arrival(Instant::now()));
        self.0.call(req)
    }
}

/// Parse a `grpc-timeout` value: 1 to 8 digits and a unit (H, M, S, m, u, n).
pub fn parse_grpc_timeout(v: &str) -> Option<Duration> {
    if v.len() < 2 || v.len() > 9 {
        return None;
    }
    let (digits, unit) = v.split_at(v.len() - 1);
    if !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.checked_mul(3600)?),
        "M" => Duration::from_secs(n.checked_mul(60)?),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// The instant by which the service answers DEADLINE_EXCEEDED: the client's deadline less a
/// margin (a tenth of the timeout, at most 25 ms), so the answer beats tonic's own timer (which
/// answers CANCELLED "Timeout expired"). The margin must cover the scheduling delay of a
/// saturated machine between the timer firing and the answer being written; capping it keeps
/// its cost to a long deadline small.
pub fn effective_deadline(arrival: Instant, meta: &MetadataMap) -> Option<Instant> {
    let timeout = parse_grpc_timeout(meta.get("grpc-timeout")?.to_str().ok()?)?;
    let margin = (timeout / 10).min(Duration::from_millis(25));
    arrival.checked_add(timeout.saturating_sub(margin))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses() {
        assert_eq!(parse_grpc_timeout("250m"), Some(Duration::from_millis(250)));
        assert_eq!(parse_grpc_timeout("1S"), Some(Duration::from_secs(1)));
        assert_eq!(parse_grpc_timeout("2M"), Some(Duration::from_secs(120)));
        assert_eq!(parse_grpc_timeout("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse_grpc_timeout("7u"), Some(Duration::from_micros(7)));
        assert_eq!(parse_grpc_timeout("9n"), Some(Duration::from_nanos(9)));
        for bad in ["", "m", "12", "123456789m", "-1m", "1x", "1.5S"] {
            assert_eq!(parse_grpc_timeout(bad), None, "{bad}");
        }
    }
}
