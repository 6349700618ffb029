//! `makegnn`: the MaKeGNN matching server (`serve`) and a weights inspector (`info`).

use clap::{Args, Parser, Subcommand};
use makegnn::engine::Model;
use makegnn::service::{self, parse_duration, Limits, Secret, ServeConfig, TlsFiles};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(name = "makegnn", version, about = "MaKeGNN feature matching on CPUs")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Run the gRPC matching server.
    Serve(Box<ServeArgs>),
    /// Print a weights file's config and metadata.
    Info {
        /// The safetensors weights file.
        weights: PathBuf,
    },
}

/// The metrics address, or none (disabled).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct MetricsAddr(Option<SocketAddr>);

/// "off" / "none" / "" disables; anything else is host:port.
fn parse_metrics_addr(s: &str) -> Result<MetricsAddr, String> {
    match s.trim() {
        "" | "off" | "none" | "disabled" => Ok(MetricsAddr(None)),
        a => a
            .parse()
            .map(|a| MetricsAddr(Some(a)))
            .map_err(|e| format!("`{a}` is not host:port: {e}")),
    }
}

#[derive(Args, Debug)]
struct ServeArgs {
    /// Weights file (safetensors).
    #[arg(
        long,
        env = "MAKEGNN_WEIGHTS",
        default_value = "weights/makegnn_rootsift.safetensors"
    )]
    weights: PathBuf,
    /// gRPC listen address.
    #[arg(long, env = "MAKEGNN_ADDR", default_value = "127.0.0.1:50051")]
    addr: SocketAddr,
    /// Prometheus /metrics listen address, or "off".
    #[arg(long, env = "MAKEGNN_METRICS_ADDR", default_value = "127.0.0.1:9464", value_parser = parse_metrics_addr)]
    metrics_addr: MetricsAddr,
    /// Worker threads (default: fill the cores with --threads-per-worker threads each).
    #[arg(long, env = "MAKEGNN_WORKERS")]
    workers: Option<usize>,
    /// Threads of each worker's engine pool (default: cores / workers, 1 when neither is set).
    /// workers x threads-per-worker is clamped to the available cores.
    #[arg(long, env = "MAKEGNN_THREADS_PER_WORKER")]
    threads_per_worker: Option<usize>,
    /// Keep every pair single-threaded. By default, with several workers, a pair that arrives
    /// alone (nothing else queued or computing) runs on all the workers' threads.
    #[arg(long, env = "MAKEGNN_NO_SPREAD")]
    no_spread: bool,
    /// Most keypoints per image.
    #[arg(long, env = "MAKEGNN_MAX_KEYPOINTS", default_value_t = Limits::default().max_keypoints_per_image)]
    max_keypoints: usize,
    /// Admission bound: most cost admitted and not yet answered (queued or being computed), in
    /// keypoint units: both images' keypoints plus a thousandth of that per Sinkhorn iteration of
    /// the request's budget.
    #[arg(long, env = "MAKEGNN_MAX_QUEUED_KEYPOINTS", default_value_t = Limits::default().max_queued_keypoints)]
    max_queued_keypoints: usize,
    /// Largest Sinkhorn iteration budget a request may ask for (at most 10000).
    #[arg(long, env = "MAKEGNN_MAX_SINKHORN_ITERATIONS", default_value_t = Limits::default().max_sinkhorn_iterations)]
    max_sinkhorn_iterations: usize,
    /// Most references of one MatchOneToMany call (at most --max-queued-requests).
    #[arg(long, env = "MAKEGNN_MAX_REFERENCES", default_value_t = Limits::default().max_references)]
    max_references: usize,
    /// Admission bound: most requests admitted and not yet answered (queued or being computed).
    #[arg(long, env = "MAKEGNN_MAX_QUEUED_REQUESTS", default_value_t = Limits::default().max_queued_requests)]
    max_queued_requests: usize,
    /// Most pairs per batch.
    #[arg(long, env = "MAKEGNN_MAX_BATCH_PAIRS", default_value_t = Limits::default().max_batch_pairs)]
    max_batch_pairs: usize,
    /// Most keypoints per batch.
    #[arg(long, env = "MAKEGNN_MAX_BATCH_COST", default_value_t = Limits::default().max_batch_cost)]
    max_batch_cost: usize,
    /// How long a queued request may wait for its batch to fill (0: dispatch when a worker is free).
    #[arg(long, env = "MAKEGNN_MAX_QUEUE_DELAY", default_value = "0ms", value_parser = parse_duration)]
    max_queue_delay: Duration,
    /// Most requests of one MatchStream in flight at once.
    #[arg(long, env = "MAKEGNN_STREAM_WINDOW", default_value_t = Limits::default().stream_window)]
    stream_window: usize,
    /// Largest gRPC message in bytes (bigger ones get OUT_OF_RANGE).
    #[arg(long, env = "MAKEGNN_MAX_MESSAGE_BYTES", default_value_t = Limits::default().max_message_bytes)]
    max_message_bytes: usize,
    /// Time allowed on SIGTERM/SIGINT to finish queued and in-flight work.
    #[arg(long, env = "MAKEGNN_DRAIN_TIMEOUT", default_value = "30s", value_parser = parse_duration)]
    drain_timeout: Duration,
    /// Close each client connection after this long (with a 30 s grace for its in-flight
    /// requests), so that clients re-resolve and rebalance over replicas; 0 keeps connections.
    #[arg(long, env = "MAKEGNN_MAX_CONNECTION_AGE", default_value = "0s", value_parser = parse_duration)]
    max_connection_age: Duration,
    /// Keypoints per image of each worker's warm-up forward before reporting SERVING.
    #[arg(long, env = "MAKEGNN_WARMUP_KEYPOINTS", default_value_t = ServeConfig::default().warmup_keypoints)]
    warmup_keypoints: usize,
    /// TLS: the server's certificate chain (PEM). Needs --tls-key.
    #[arg(long, env = "MAKEGNN_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// TLS: the server's private key (PEM). Needs --tls-cert.
    #[arg(long, env = "MAKEGNN_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Mutual TLS: accept only clients whose certificate chains to this CA (PEM). Needs TLS.
    #[arg(long, env = "MAKEGNN_TLS_CLIENT_CA", requires = "tls_cert")]
    tls_client_ca: Option<PathBuf>,
    /// Require `authorization: Bearer <token>` on Matcher calls; the token is the file's first
    /// line. Health and reflection stay open. Without this flag the token may come from the
    /// MAKEGNN_AUTH_TOKEN environment variable (no flag takes the token itself: command lines
    /// are visible to every user of the machine).
    #[arg(long, env = "MAKEGNN_AUTH_TOKEN_FILE")]
    auth_token_file: Option<PathBuf>,
    /// Log filter (tracing EnvFilter syntax), e.g. "info" or "makegnn=debug".
    #[arg(long, env = "MAKEGNN_LOG", default_value = "info")]
    log: String,
}

fn read_file(what: &str, path: &PathBuf) -> Result<Vec<u8>, String> {
    std::fs::read(path).map_err(|e| format!("cannot read {what} {}: {e}", path.display()))
}

/// The TLS material and the bearer token named by the flags.
fn security(a: &ServeArgs) -> Result<(Option<TlsFiles>, Option<Secret>), String> {
    let tls = match (&a.tls_cert, &a.tls_key) {
        (Some(c), Some(k)) => Some(TlsFiles {
            cert_pem: read_file("--tls-cert", c)?,
            key_pem: read_file("--tls-key", k)?,
            client_ca_pem: match &a.tls_client_ca {
                Some(ca) => Some(read_file("--tls-client-ca", ca)?),
                None => None,
            },
        }),
        _ => None,
    };
    let (token, source) = match &a.auth_token_file {
        Some(f) => {
            let raw = read_file("--auth-token-file", f)?;
            let text = String::from_utf8(raw)
                .map_err(|_| format!("--auth-token-file {}: not UTF-8", f.display()))?;
            let first = text.lines().next().unwrap_or("").trim().to_string();
            (Some(first), format!("--auth-token-file {}", f.display()))
        }
        None => (
            std::env::var("MAKEGNN_AUTH_TOKEN")
                .ok()
                .map(|t| t.trim().to_string()),
            "MAKEGNN_AUTH_TOKEN".to_string(),
        ),
    };
    if let Some(t) = &token {
        service::check_token(t).map_err(|e| format!("{source}: {e}"))?;
    }
    Ok((tls, token.map(Secret)))
}

fn info(weights: &PathBuf) -> ExitCode {
    let model = match Model::load(weights) {
        Ok(m) => m,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::FAILURE;
        }
    };
    let (c, i) = (model.config(), model.info());
    println!("file:             {}", weights.display());
    println!("name:             {}", i.name);
    println!("version:          {}", i.version);
    println!("sha256:           {}", i.file_sha256);
    println!("descriptor_dim:   {}", c.descriptor_dim);
    println!("heads:            {}", c.heads);
    println!("ica_layers:       {}", c.ica_layers);
    println!("bcas_layers:      {}", c.bcas_layers);
    println!("encoder_channels: {:?}", c.encoder_channels);
    println!("encoder_scores:   {}", c.encoder_scores);
    println!(
        "threshold:        {} (default of requests that set none)",
        model.default_options().threshold
    );
    println!(
        "prune_threshold:  {} (default of requests that set none; 0: no pruning)",
        model.default_options().prune_threshold
    );
    println!(
        "exit_confidence:  {} (default of requests that set none; 0: no early exit)",
        model.default_options().exit_confidence
    );
    println!("metadata:");
    for (k, v) in &i.metadata {
        println!("  {k} = {v}");
    }
    ExitCode::SUCCESS
}

async fn wait_for_signal() -> &'static str {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => tokio::select! {
                _ = term.recv() => "SIGTERM",
                _ = tokio::signal::ctrl_c() => "SIGINT",
            },
            Err(e) => {
                tracing::warn!(error = %e, "cannot listen for SIGTERM; only SIGINT stops the server");
                let _ = tokio::signal::ctrl_c().await;
                "SIGINT"
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
        "SIGINT"
    }
}

fn serve(a: ServeArgs) -> ExitCode {
    let filter = tracing_subscriber::EnvFilter::try_new(&a.log)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let (tls, auth_token) = match security(&a) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::FAILURE;
        }
    };
    let model = match Model::load(&a.weights) {
        Ok(m) => Arc::new(m),
        Err(e) => {
            eprintln!(
                "error: cannot load weights {}: {e}\n(pass --weights or set MAKEGNN_WEIGHTS)",
                a.weights.display()
            );
            return ExitCode::FAILURE;
        }
    };
    if !a.addr.ip().is_loopback() && (tls.is_none() || auth_token.is_none()) {
        tracing::warn!(
            addr = %a.addr,
            tls = tls.is_some(),
            auth = auth_token.is_some(),
            "listening beyond loopback without both TLS and a bearer token; make sure the network is trusted"
        );
    }
    tracing::info!(
        tls = tls.is_some(),
        mutual_tls = tls.as_ref().is_some_and(|t| t.client_ca_pem.is_some()),
        auth = auth_token.is_some(),
        "transport security"
    );
    let cfg = ServeConfig {
        addr: a.addr,
        metrics_addr: a.metrics_addr.0,
        workers: a.workers,
        threads_per_worker: a.threads_per_worker,
        cores: None,
        spread: !a.no_spread,
        limits: Limits {
            max_keypoints_per_image: a.max_keypoints,
            max_queued_keypoints: a.max_queued_keypoints,
            max_queued_requests: a.max_queued_requests,
            max_batch_pairs: a.max_batch_pairs,
            max_batch_cost: a.max_batch_cost,
            max_queue_delay: a.max_queue_delay,
            stream_window: a.stream_window,
            max_message_bytes: a.max_message_bytes,
            max_sinkhorn_iterations: a.max_sinkhorn_iterations,
            max_references: a.max_references,
            ..Limits::default()
        },
        drain_timeout: a.drain_timeout,
        max_connection_age: (!a.max_connection_age.is_zero()).then_some(a.max_connection_age),
        warmup_keypoints: a.warmup_keypoints,
        tls,
        auth_token,
    };
    // The engine runs on its own worker threads; the runtime only does I/O and decoding.
    let rt = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("makegnn-io")
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: cannot start the async runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    let code = rt.block_on(async move {
        let server = match service::start(cfg, model).await {
            Ok(s) => s,
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::FAILURE;
            }
        };
        tokio::select! {
            r = server.wait_ready() => {
                if let Err(e) = r {
                    eprintln!("error: {e}");
                    let _ = server.shutdown().await;
                    return ExitCode::FAILURE;
                }
            }
            sig = wait_for_signal() => {
                tracing::info!(signal = sig, "signal during warm-up; shutting down");
                server.shutdown().await;
                return ExitCode::SUCCESS;
            }
        }
        let sig = wait_for_signal().await;
        tracing::info!(
            signal = sig,
            "shutting down gracefully (a second signal exits now)"
        );
        tokio::spawn(async {
            wait_for_signal().await;
            tracing::warn!("second signal: exiting without finishing the drain");
            std::process::exit(130);
        });
        let report = server.shutdown().await;
        if !report.clean {
            tracing::warn!(abandoned = report.abandoned, "drain timed out");
        }
        ExitCode::SUCCESS
    });
    // A worker still inside a forward holds a blocking task of the runtime; do not wait for it
    // (the shutdown has already bounded that wait).
    rt.shutdown_timeout(Duration::from_millis(100));
    code
}

fn main() -> ExitCode {
    match Cli::parse().cmd {
        Cmd::Serve(a) => serve(*a),
        Cmd::Info { weights } => info(&weights),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_addr_off() {
        assert_eq!(parse_metrics_addr("off"), Ok(MetricsAddr(None)));
    }

    #[test]
    fn cli_parses() {
        use clap::CommandFactory;
        Cli::command().debug_assert();
        let cli = Cli::try_parse_from(["makegnn", "serve", "--metrics-addr", "off"]).unwrap();
        let Cmd::Serve(a) = cli.cmd else { panic!() };
        assert_eq!(a.metrics_addr, MetricsAddr(None));
    }
}
