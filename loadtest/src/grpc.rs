//! [`Target`]s over the gRPC API: unary `Match` and the `MatchStream` stream.

use crate::pairs::PairSet;
use crate::runner::{code_name, CallFuture, Outcome, Target};
use makegnn::client::{proto, Client};
use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::{mpsc, oneshot};
use tonic::transport::Endpoint;

/// Is the target URI's host a loopback address?
pub fn is_loopback(uri: &str) -> bool {
    let rest = uri.split_once("://").map_or(uri, |(_, r)| r);
    let authority = rest.split('/').next().unwrap_or("");
    let host = if let Some(h) = authority.strip_prefix('[') {
        h.split(']').next().unwrap_or("")
    } else {
        authority.rsplit_once(':').map_or(authority, |(h, _)| h)
    };
    host == "localhost"
        || host
            .parse::<std::net::IpAddr>()
            .map(|ip| ip.is_loopback())
            .unwrap_or(false)
}

/// How to reach a server with TLS and/or a bearer token (all optional).
#[derive(Clone, Debug, Default)]
pub struct Security {
    /// CA certificate (PEM) to trust; turns TLS on.
    pub ca_pem: Option<Vec<u8>>,
    /// Client certificate chain and key (PEM) for mutual TLS.
    pub identity: Option<(Vec<u8>, Vec<u8>)>,
    /// Server name to verify (default: the URI's host).
    pub domain: Option<String>,
    pub token: Option<String>,
}

/// Open `n` connections (separate HTTP/2 channels) to `uri`.
pub async fn connect(uri: &str, n: usize, sec: &Security) -> Result<Vec<Client>, String> {
    let mut out = Vec::new();
    for _ in 0..n.max(1) {
        let mut ep = Endpoint::from_shared(uri.to_string())
            .map_err(|e| format!("{uri}: {e}"))?
            .connect_timeout(Duration::from_secs(5))
            .tcp_nodelay(true);
        if let Some(ca) = &sec.ca_pem {
            if !uri.starts_with("https://") {
                return Err(format!("--tls-ca given: use an https:// target, not {uri}"));
            }
            use tonic::transport::{Certificate, ClientTlsConfig, Identity};
            let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca));
            if let Some((cert, key)) = &sec.identity {
                tls = tls.identity(Identity::from_pem(cert, key));
            }
            if let Some(d) = &sec.domain {
                tls = tls.domain_name(d.clone());
            }
            ep = ep.tls_config(tls).map_err(|e| format!("TLS: {e}"))?;
        }
        let ch = ep
            .connect()
            .await
            .map_err(|e| format!("cannot connect to {uri}: {e}"))?;
        let mut c = Client::from_channel(ch);
        if let Some(t) = &sec.token {
            c = c.with_token(t).map_err(|e| e.to_string())?;
        }
        out.push(c);
    }
    Ok(out)
}

/// Requests prepared once per distinct pair and cloned per call.
fn prepare(
    set: &PairSet,
    f16: bool,
    options: Option<proto::MatchOptions>,
) -> Vec<proto::MatchRequest> {
    set.pairs
        .iter()
        .map(|p| {
            let mut r = p.to_request(String::new(), f16);
            r.options = options;
            r
        })
        .collect()
}

pub struct UnaryTarget {
    clients: Vec<Client>,
    requests: Vec<proto::MatchRequest>,
    next: AtomicUsize,
    timeout: Option<Duration>,
}

impl UnaryTarget {
    pub fn new(
        clients: Vec<Client>,
        set: &PairSet,
        f16: bool,
        options: Option<proto::MatchOptions>,
        timeout: Option<Duration>,
    ) -> UnaryTarget {
        UnaryTarget {
            clients,
            requests: prepare(set, f16, options),
            next: AtomicUsize::new(0),
            timeout,
        }
    }
}

impl Target for UnaryTarget {
    fn call(&self, pair: usize, id: String) -> CallFuture {
        let i = self.next.fetch_add(1, Ordering::Relaxed) % self.clients.len();
        let mut client = self.clients[i].clone();
        let mut req = self.requests[pair].clone();
        req.id = id;
        let timeout = self.timeout;
        Box::pin(async move {
            let r = match timeout {
                Some(t) => client.match_pair_with_timeout(req, t).await,
                None => client.match_pair(req).await,
            };
            match r {
                Ok(r) => Outcome::Ok {
                    matches0: r.matches0,
                    timing: r.timing,
                },
                Err(s) => Outcome::Err(code_name(s.code()).into()),
            }
        })
    }
}

type Pending = Arc<Mutex<HashMap<String, oneshot::Sender<Outcome>>>>;

/// One open MatchStream.
struct Live {
    tx: mpsc::UnboundedSender<proto::MatchRequest>,
    pending: Pending,
}

/// A fixed number of long-lived MatchStreams; calls go round-robin over them, and each answer is
/// routed back to its caller by request id. A stream that ends (e.g. UNAVAILABLE on drain) fails
/// its pending requests with the stream's code and is reopened by the next call.
pub struct StreamTarget {
    clients: Vec<Client>,
    streams: Vec<tokio::sync::Mutex<Option<Live>>>,
    requests: Vec<proto::MatchRequest>,
    next: AtomicUsize,
}

impl StreamTarget {
    pub fn new(
        clients: Vec<Client>,
        streams: usize,
        set: &PairSet,
        f16: bool,
        options: Option<proto::MatchOptions>,
    ) -> Arc<StreamTarget> {
        Arc::new(StreamTarget {
            clients,
            streams: (0..streams.max(1))
                .map(|_| tokio::sync::Mutex::new(None))
                .collect(),
            requests: prepare(set, f16, options),
            next: AtomicUsize::new(0),
        })
    }

    async fn open(client: &Client) -> Result<Live, String> {
        let (tx, rx) = mpsc::unbounded_channel();
        let mut client = client.clone();
        let mut stream = client
            .match_stream(tokio_stream::wrappers::UnboundedReceiverStream::new(rx))
            .await
            .map_err(|s| code_name(s.code()).to_string())?;
        let pending: Pending = Arc::default();
        let p = Arc::clone(&pending);
        tokio::spawn(async move {
            let end_code = loop {
                match stream.message().await {
                    Ok(Some(m)) => {
                        let out = match m.result {
                            Some(proto::match_stream_response::Result::Response(r)) => {
                                Outcome::Ok {
                                    matches0: r.matches0,
                                    timing: r.timing,
                                }
                            }
                            Some(proto::match_stream_response::Result::Error(e)) => {
                                Outcome::Err(code_name(tonic::Code::from_i32(e.code)).into())
                            }
                            None => Outcome::Err("EMPTY_STREAM_RESPONSE".into()),
                        };
                        let tx = p.lock().unwrap_or_else(|e| e.into_inner()).remove(&m.id);
                        if let Some(tx) = tx {
                            let _ = tx.send(out);
                        }
                    }
                    Ok(None) => break "STREAM_ENDED".to_string(),
                    Err(s) => break code_name(s.code()).to_string(),
                }
            };
            let mut g = p.lock().unwrap_or_else(|e| e.into_inner());
            for (_, tx) in g.drain() {
                let _ = tx.send(Outcome::Err(end_code.clone()));
            }
        });
        Ok(Live { tx, pending })
    }
}

impl Target for Arc<StreamTarget> {
    fn call(&self, pair: usize, id: String) -> CallFuture {
        let me = Arc::clone(self);
        let i = self.next.fetch_add(1, Ordering::Relaxed) % self.streams.len();
        let mut req = self.requests[pair].clone();
        req.id = id.clone();
        Box::pin(async move {
            let rx = {
                let mut slot = me.streams[i].lock().await;
                if slot.as_ref().is_none_or(|l| l.tx.is_closed()) {
                    let client = &me.clients[i % me.clients.len()];
                    match StreamTarget::open(client).await {
                        Ok(l) => *slot = Some(l),
                        Err(code) => return Outcome::Err(code),
                    }
                }
                let Some(live) = slot.as_ref() else {
                    return Outcome::Err("STREAM_CLOSED".into());
                };
                let (tx, rx) = oneshot::channel();
                live.pending
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .insert(id, tx);
                if live.tx.send(req).is_err() {
                    *slot = None;
                    return Outcome::Err("STREAM_CLOSED".into());
                }
                rx
            };
            rx.await
                .unwrap_or_else(|_| Outcome::Err("STREAM_CLOSED".into()))
        })
    }
}

/// Wait until the server's health service reports `service` SERVING.
pub async fn wait_serving(uri: &str, service: &str, timeout: Duration) -> Result<(), String> {
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::HealthCheckRequest;
    let deadline = tokio::time::Instant::now() + timeout;
    let mut last = String::from("not reached");
    while tokio::time::Instant::now() < deadline {
        if let Ok(ep) = Endpoint::from_shared(uri.to_string()) {
            if let Ok(ch) = ep.connect_timeout(Duration::from_secs(2)).connect().await {
                let mut h = HealthClient::new(ch);
                match h
                    .check(HealthCheckRequest {
                        service: service.to_string(),
                    })
                    .await
                {
                    Ok(r) if r.get_ref().status == 1 => return Ok(()),
                    Ok(r) => last = format!("status {}", r.get_ref().status),
                    Err(s) => last = format!("{}: {}", code_name(s.code()), s.message()),
                }
            } else {
                last = "connection refused".into();
            }
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    Err(format!("{uri} not SERVING after {timeout:?} ({last})"))
}
