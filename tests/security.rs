//! Transport security end to end: TLS, mutual TLS and the bearer-token interceptor on a real
//! server on 127.0.0.1:0, with certificates made fresh for each run (rcgen) and real tonic
//! clients.
#![cfg(feature = "server")]

mod common;
#[path = "common/server.rs"]
mod server;

use common::{load_model, Cases};
use makegnn::client::{Client, ConnectOptions};
use makegnn::service::{Secret, ServeConfig, TlsFiles};
use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair};
use server::*;
use tonic::transport::{Certificate, ClientTlsConfig, Identity};
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};

struct Pki {
    ca_pem: String,
    server: (String, String),
    client: (String, String),
    /// A client certificate from a CA the server does not trust.
    rogue_client: (String, String),
}

fn ca(name: &str) -> CertifiedIssuer<'static, KeyPair> {
    let mut p = CertificateParams::new(Vec::<String>::new()).expect("params");
    p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    p.distinguished_name
        .push(rcgen::DnType::CommonName, name.to_string());
    CertifiedIssuer::self_signed(p, KeyPair::generate().expect("key")).expect("CA")
}

fn leaf(issuer: &CertifiedIssuer<'static, KeyPair>, names: &[&str]) -> (String, String) {
    let key = KeyPair::generate().expect("key");
    let p = CertificateParams::new(names.iter().map(|s| s.to_string()).collect::<Vec<_>>())
        .expect("params");
    let cert = p.signed_by(&key, issuer).expect("signed");
    (cert.pem(), key.serialize_pem())
}

fn pki() -> Pki {
    let ca = ca("makegnn test CA");
    let rogue = ca_rogue();
    Pki {
        ca_pem: ca.pem(),
        server: leaf(&ca, &["localhost"]),
        client: leaf(&ca, &["mapping-job"]),
        rogue_client: leaf(&rogue, &["intruder"]),
    }
}

fn ca_rogue() -> CertifiedIssuer<'static, KeyPair> {
    ca("someone else's CA")
}

fn tls_config(p: &Pki, mutual: bool) -> ServeConfig {
    let mut cfg = test_config();
    cfg.tls = Some(TlsFiles {
        cert_pem: p.server.0.clone().into_bytes(),
        key_pem: p.server.1.clone().into_bytes(),
        client_ca_pem: mutual.then(|| p.ca_pem.clone().into_bytes()),
    });
    cfg
}

fn https(t: &TestServer) -> String {
    format!("https://localhost:{}", t.server.addr().port())
}

fn client_tls(p: &Pki, identity: Option<&(String, String)>) -> ClientTlsConfig {
    let mut c = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(&p.ca_pem))
        .domain_name("localhost");
    if let Some((cert, key)) = identity {
        c = c.identity(Identity::from_pem(cert, key));
    }
    c
}

/// Connect and make one call (a TLS failure can surface at either step).
async fn try_match(
    uri: String,
    opts: ConnectOptions,
    req: makegnn::client::proto::MatchRequest,
) -> Result<makegnn::client::proto::MatchResponse, String> {
    let mut c = Client::connect_with(uri, opts)
        .await
        .map_err(|e| format!("connect: {e}"))?;
    c.match_pair(req).await.map_err(|s| format!("{s:?}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_serves_trusting_clients_and_refuses_plaintext() {
    let p = pki();
    let t = TestServer::start(tls_config(&p, false)).await;
    let cases = Cases::load(MODEL);
    let k = case(&t.model, &cases, "basic", "tls", false);
    // A plaintext client cannot talk to the TLS port...
    let plain = try_match(t.uri(), ConnectOptions::default(), k.request.clone()).await;
    assert!(plain.is_err(), "plaintext got through: {plain:?}");
    // ...a client that does not trust our CA neither...
    let untrusting = ConnectOptions {
        tls: Some(ClientTlsConfig::new().domain_name("localhost")),
        token: None,
    };
    assert!(try_match(https(&t), untrusting, k.request.clone())
        .await
        .is_err());
    // ...and one that does gets the exact engine answer; the failed handshakes did no harm.
    let opts = ConnectOptions {
        tls: Some(client_tls(&p, None)),
        token: None,
    };
    let r = try_match(https(&t), opts, k.request.clone())
        .await
        .expect("TLS match");
    assert_same("tls", &r, &k.expected);
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutual_tls_requires_a_client_certificate_from_the_trusted_ca() {
    let p = pki();
    let t = TestServer::start(tls_config(&p, true)).await;
    let cases = Cases::load(MODEL);
    let k = case(&t.model, &cases, "basic", "mtls", false);
    for (what, id) in [
        ("no client certificate", None),
        ("rogue CA", Some(&p.rogue_client)),
    ] {
        let opts = ConnectOptions {
            tls: Some(client_tls(&p, id)),
            token: None,
        };
        let r = try_match(https(&t), opts, k.request.clone()).await;
        assert!(r.is_err(), "{what}: got through");
    }
    let opts = ConnectOptions {
        tls: Some(client_tls(&p, Some(&p.client))),
        token: None,
    };
    let r = try_match(https(&t), opts, k.request.clone())
        .await
        .expect("mTLS match");
    assert_same("mtls", &r, &k.expected);
    assert_eq!(
        t.server.stats().computed,
        1,
        "refused clients computed nothing"
    );
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bearer_token_gates_the_matcher_but_not_health() {
    let mut cfg = test_config();
    cfg.auth_token = Some(Secret("correct-horse-battery".into()));
    let t = TestServer::start(cfg).await;
    let cases = Cases::load(MODEL);
    let k = case(&t.model, &cases, "basic", "auth", false);
    for (what, token) in [("no token", None), ("wrong token", Some("correct-horse"))] {
        let opts = ConnectOptions {
            tls: None,
            token: token.map(String::from),
        };
        let mut c = Client::connect_with(t.uri(), opts).await.expect("connects");
        let e = c.match_pair(k.request.clone()).await.unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "{what}: {e:?}");
        let e = c.model_info().await.unwrap_err();
        assert_eq!(
            e.code(),
            Code::Unauthenticated,
            "{what} (model info): {e:?}"
        );
    }
    // Health stays open for probes (documented in docs/reliability.md).
    let mut h = HealthClient::new(t.channel().await);
    let st = h
        .check(HealthCheckRequest {
            service: "makegnn.v1.Matcher".into(),
        })
        .await
        .expect("health without a token")
        .into_inner()
        .status();
    assert_eq!(st, ServingStatus::Serving);
    let opts = ConnectOptions {
        tls: None,
        token: Some("correct-horse-battery".into()),
    };
    let mut c = Client::connect_with(t.uri(), opts).await.expect("connects");
    let r = c.match_pair(k.request.clone()).await.expect("authorised");
    assert_same("auth", &r, &k.expected);
    let s = t.server.stats();
    assert_eq!((s.auth_failures, s.admitted), (4, 1));
    let m = t.scrape().await;
    assert_eq!(metric(&m, "makegnn_auth_failures_total"), Some(4.0));
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn token_over_mutual_tls() {
    let p = pki();
    let mut cfg = tls_config(&p, true);
    cfg.auth_token = Some(Secret("t0ken".into()));
    let t = TestServer::start(cfg).await;
    let cases = Cases::load(MODEL);
    let k = case(&t.model, &cases, "basic", "both", false);
    let without = ConnectOptions {
        tls: Some(client_tls(&p, Some(&p.client))),
        token: None,
    };
    let e = try_match(https(&t), without, k.request.clone())
        .await
        .unwrap_err();
    assert!(e.contains("Unauthenticated"), "{e}");
    let with = ConnectOptions {
        tls: Some(client_tls(&p, Some(&p.client))),
        token: Some("t0ken".into()),
    };
    let r = try_match(https(&t), with, k.request.clone())
        .await
        .expect("ok");
    assert_same("both", &r, &k.expected);
    t.server.shutdown().await;
}
