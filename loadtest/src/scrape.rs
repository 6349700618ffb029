//! Reads the server's Prometheus `/metrics` before and after the measured window and derives
//! what the run did on the server side from the counter and histogram differences.

use serde::Serialize;
use std::collections::BTreeMap;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// Every sample of an exposition, keyed by `name{labels}` exactly as written.
pub type Samples = BTreeMap<String, f64>;

/// Parse the Prometheus text exposition format (comments and malformed lines are skipped).
pub fn parse_exposition(text: &str) -> Samples {
    let mut out = Samples::new();
    for line in text.lines() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        // The series ends at the closing brace of the labels, or at the first space.
        let split = match line.find('{') {
            Some(open) => match line[open..].find('}') {
                Some(close) => open + close + 1,
                None => continue,
            },
            None => match line.find(char::is_whitespace) {
                Some(i) => i,
                None => continue,
            },
        };
        let (series, rest) = line.split_at(split);
        // Value, then an optional timestamp.
        let Some(v) = rest.split_whitespace().next() else {
            continue;
        };
        let v = match v {
            "+Inf" => f64::INFINITY,
            "-Inf" => f64::NEG_INFINITY,
            "NaN" => f64::NAN,
            v => match v.parse::<f64>() {
                Ok(v) => v,
                Err(_) => continue,
            },
        };
        out.insert(series.trim().to_string(), v);
    }
    out
}

/// `after - before` for every series of `after` (series missing before count from 0).
pub fn diff(before: &Samples, after: &Samples) -> Samples {
    after
        .iter()
        .map(|(k, v)| (k.clone(), v - before.get(k).copied().unwrap_or(0.0)))
        .collect()
}

/// The label value of `label` in a series key like `name{a="x",b="y"}`.
fn label_value<'a>(series: &'a str, label: &str) -> Option<&'a str> {
    let open = series.find('{')?;
    let inner = series[open + 1..].strip_suffix('}')?;
    for kv in inner.split(',') {
        let (k, v) = kv.split_once('=')?;
        if k.trim() == label {
            return Some(v.trim().trim_matches('"'));
        }
    }
    None
}

fn series_name(series: &str) -> &str {
    series.split('{').next().unwrap_or(series)
}

/// What the server did during the window, from the metric differences.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ServerStats {
    /// Pairs the engine computed.
    pub pairs_computed: f64,
    /// Batches dispatched and their mean size.
    pub batches: f64,
    pub mean_batch_size: Option<f64>,
    /// Mean time from admission to a worker starting the pair, and engine time per pair (ms).
    pub mean_queue_ms: Option<f64>,
    pub mean_compute_ms: Option<f64>,
    /// Mean server-side request time (ms).
    pub mean_request_ms: Option<f64>,
    /// Answered requests by gRPC code (codes with a zero difference left out).
    pub requests_by_code: BTreeMap<String, f64>,
    /// Rejections by reason (zero differences left out).
    pub rejections_by_reason: BTreeMap<String, f64>,
}

fn mean(d: &Samples, hist: &str, scale: f64) -> Option<f64> {
    let sum = d.get(&format!("{hist}_sum"))?;
    let count = d.get(&format!("{hist}_count"))?;
    (*count > 0.0).then(|| sum / count * scale)
}

/// Derive [`ServerStats`] from a difference of two scrapes.
pub fn server_stats(d: &Samples) -> ServerStats {
    let mut s = ServerStats {
        pairs_computed: d
            .get("makegnn_pairs_computed_total")
            .copied()
            .unwrap_or(0.0),
        batches: d.get("makegnn_batch_size_count").copied().unwrap_or(0.0),
        mean_batch_size: mean(d, "makegnn_batch_size", 1.0),
        mean_queue_ms: mean(d, "makegnn_queue_duration_seconds", 1e3),
        mean_compute_ms: mean(d, "makegnn_compute_duration_seconds", 1e3),
        mean_request_ms: mean(d, "makegnn_request_duration_seconds", 1e3),
        ..ServerStats::default()
    };
    for (k, v) in d {
        if *v == 0.0 {
            continue;
        }
        match series_name(k) {
            "makegnn_requests_total" => {
                if let Some(c) = label_value(k, "code") {
                    *s.requests_by_code.entry(c.to_string()).or_default() += v;
                }
            }
            "makegnn_rejections_total" => {
                if let Some(r) = label_value(k, "reason") {
                    *s.rejections_by_reason.entry(r.to_string()).or_default() += v;
                }
            }
            _ => {}
        }
    }
    s
}

/// `http://host:port/path` -> (host:port, path). Only plain HTTP.
pub fn split_http_url(url: &str) -> Result<(String, String), String> {
    let rest = url
        .strip_prefix("http://")
        .ok_or_else(|| format!("`{url}`: only http:// metrics URLs are supported"))?;
    let (hostport, path) = match rest.find('/') {
        Some(i) => (&rest[..i], &rest[i..]),
        None => (rest, "/metrics"),
    };
    Ok((hostport.to_string(), path.to_string()))
}

/// GET the exposition (HTTP/1.1, `Connection: close`), with a timeout.
pub async fn fetch(url: &str) -> Result<String, String> {
    let (hostport, path) = split_http_url(url)?;
    let fut = async {
        let mut sock = TcpStream::connect(&hostport)
            .await
            .map_err(|e| format!("{hostport}: {e}"))?;
        let req = format!("GET {path} HTTP/1.1\r\nHost: {hostport}\r\nConnection: close\r\n\r\n");
        sock.write_all(req.as_bytes())
            .await
            .map_err(|e| e.to_string())?;
        let mut buf = Vec::new();
        sock.read_to_end(&mut buf)
            .await
            .map_err(|e| e.to_string())?;
        let text = String::from_utf8_lossy(&buf).into_owned();
        let (head, body) = text
            .split_once("\r\n\r\n")
            .ok_or("malformed HTTP response")?;
        let status = head.lines().next().unwrap_or("");
        if !status.contains(" 200") {
            return Err(format!("{url}: {status}"));
        }
        Ok(body.to_string())
    };
    tokio::time::timeout(Duration::from_secs(5), fut)
        .await
        .map_err(|_| format!("{url}: timed out"))?
}

pub async fn scrape(url: &str) -> Result<Samples, String> {
    fetch(url).await.map(|t| parse_exposition(&t))
}
