//! Optional bearer-token authentication of the `makegnn.v1.Matcher` service, as a tonic
//! interceptor: a call without `authorization: Bearer <token>` or with another token gets
//! UNAUTHENTICATED before anything is decoded. Tokens are compared through their SHA-256
//! digests with a constant-time equality, so the comparison time says nothing about the secret.

use super::metrics::Metrics;
use sha2::{Digest, Sha256};
use std::sync::Arc;
use tonic::service::Interceptor;
use tonic::{Request, Status};

/// What a bearer token may be: non-empty printable ASCII without spaces (so it fits an HTTP/2
/// header value as sent). The one check, for the CLI and the server alike.
pub fn check_token(token: &str) -> Result<(), String> {
    if token.is_empty() || token.bytes().any(|b| !(0x21..=0x7e).contains(&b)) {
        return Err("the auth token must be non-empty printable ASCII without spaces".into());
    }
    Ok(())
}

/// The interceptor; with no token configured it lets every call through.
#[derive(Clone)]
pub struct BearerAuth {
    expected: Option<[u8; 32]>,
    metrics: Arc<Metrics>,
}

impl std::fmt::Debug for BearerAuth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BearerAuth")
            .field("enabled", &self.expected.is_some())
            .finish()
    }
}

fn digest(token: &[u8]) -> [u8; 32] {
    Sha256::digest(token).into()
}

fn constant_time_eq(a: &[u8; 32], b: &[u8; 32]) -> bool {
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The token of an `authorization` header value: "Bearer <token>" (scheme case-insensitive).
fn bearer(value: &[u8]) -> Option<&[u8]> {
    let (scheme, rest) = (value.get(..7)?, value.get(7..)?);
    (scheme.eq_ignore_ascii_case(b"bearer ") && !rest.is_empty()).then_some(rest)
}

impl BearerAuth {
    pub fn new(token: Option<&str>, metrics: Arc<Metrics>) -> BearerAuth {
        BearerAuth {
            expected: token.map(|t| digest(t.as_bytes())),
            metrics,
        }
    }

    /// Whether a request with these headers may pass.
    pub fn check(&self, headers: &tonic::metadata::MetadataMap) -> Result<(), Status> {
        let Some(expected) = &self.expected else {
            return Ok(());
        };
        let presented = headers
            .get("authorization")
            .and_then(|v| bearer(v.as_bytes()));
        let ok = presented.is_some_and(|t| constant_time_eq(&digest(t), expected));
        if ok {
            return Ok(());
        }
        self.metrics.on_auth_failure();
        Err(Status::unauthenticated(if presented.is_none() {
            "missing bearer token: send `authorization: Bearer <token>`"
        } else {
            "invalid bearer token"
        }))
    }
}

impl Interceptor for BearerAuth {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        self.check(req.metadata())?;
        Ok(req)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::metadata::MetadataMap;

    fn headers(v: Option<&str>) -> MetadataMap {
        let mut m = MetadataMap::new();
        if let Some(v) = v {
            m.insert("authorization", v.parse().unwrap());
        }
        m
    }

    #[test]
    fn token_checks() {
        let metrics = Arc::new(Metrics::new());
        let auth = BearerAuth::new(Some("s3cret"), Arc::clone(&metrics));
        assert!(auth.check(&headers(Some("Bearer s3cret"))).is_ok());
        assert!(auth.check(&headers(Some("bearer s3cret"))).is_ok());
        for bad in [
            None,
            Some("Bearer s3cre"),
            Some("Bearer s3cret "),
            Some("s3cret"),
            Some("Bearer "),
            Some("Basic czNjcmV0"),
            Some("Bearer S3CRET"),
        ] {
            let e = auth.check(&headers(bad)).unwrap_err();
            assert_eq!(e.code(), tonic::Code::Unauthenticated, "{bad:?}");
        }
        assert_eq!(metrics.snapshot().auth_failures, 7);
        let open = BearerAuth::new(None, metrics);
        assert!(open.check(&headers(None)).is_ok());
    }
}
