//! `makegnn-loadtest`: load generator for a running `makegnn serve`, plus the engine-only
//! baseline, pair export and a readiness wait used by `loadtest/bench.sh`.
//!
//!     makegnn-loadtest run --mode closed --concurrency 8 --duration 30s
//!     makegnn-loadtest run --mode open --rate 40 --mix 512:1,1024:2,2048:1 --json out.json
//!     makegnn-loadtest engine --weights weights/makegnn_rootsift.safetensors --duration 20s
//!     makegnn-loadtest export --dim 128 --keypoints 1024 --pairs 16 --out pairs.mkgp
//!     makegnn-loadtest wait --timeout 120s

use clap::{Args, Parser, Subcommand, ValueEnum};
use makegnn::client::proto;
use makegnn::engine::Model;
use makegnn_loadtest::grpc::{self, is_loopback, StreamTarget, UnaryTarget};
use makegnn_loadtest::pairs::{parse_mix, read_pairs, write_pairs, PairSet, SynthOptions};
use makegnn_loadtest::report::{self, RunInfo};
use makegnn_loadtest::runner::{self, Mode, RunConfig, Target};
use makegnn_loadtest::schedule::Arrival;
use makegnn_loadtest::{engine, parse_duration};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(
    name = "makegnn-loadtest",
    version,
    about = "Load generator for the MaKeGNN matching service"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Drive load against a running server and report throughput, latency and errors.
    Run(Box<RunArgs>),
    /// Engine-only baseline: the same pairs through makegnn::engine::Model, no server.
    Engine(Box<EngineArgs>),
    /// Write the synthetic pairs to a pairs file (for the PyTorch reference).
    Export(ExportArgs),
    /// Wait until the server reports SERVING (grpc.health.v1).
    Wait {
        #[arg(long, default_value = "http://127.0.0.1:50051")]
        target: String,
        #[arg(long, default_value = "120s", value_parser = parse_duration)]
        timeout: Duration,
        #[arg(long)]
        allow_remote: bool,
    },
}

#[derive(Args, Debug, Clone)]
struct PairArgs {
    /// Keypoints per image of the synthetic pairs.
    #[arg(long, default_value_t = 1024, conflicts_with = "mix")]
    keypoints: usize,
    /// A mix of sizes, keypoints:weight, e.g. 512:1,1024:2,2048:1 (with --features: reweights
    /// the file's sizes).
    #[arg(long)]
    mix: Option<String>,
    /// Distinct synthetic pairs per size.
    #[arg(long, default_value_t = 8)]
    pairs: usize,
    /// Read pairs from a pairs file (`export` or loadtest/extract_features.py) instead.
    #[arg(long)]
    features: Option<PathBuf>,
    /// Seed of the synthetic pairs and of the request sequence.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Fraction of image 0's keypoints present in image 1.
    #[arg(long, default_value_t = SynthOptions::default().overlap)]
    overlap: f64,
    /// Relative descriptor noise of the synthetic correspondences.
    #[arg(long, default_value_t = SynthOptions::default().noise)]
    noise: f32,
}

impl PairArgs {
    fn load(&self, dim: usize) -> Result<(PairSet, String), String> {
        let mix = self.mix.as_deref().map(parse_mix).transpose()?;
        if let Some(path) = &self.features {
            let (fdim, pairs) = read_pairs(path)?;
            if fdim != dim {
                return Err(format!(
                    "{}: descriptors have D = {fdim}, the model wants D = {dim}",
                    path.display()
                ));
            }
            if pairs.is_empty() {
                return Err(format!("{}: no pairs", path.display()));
            }
            let mut set = PairSet::new(dim, pairs);
            if let Some(m) = &mix {
                set.reweight(m)?;
            }
            return Ok((set, format!("file {}", path.display())));
        }
        let mix = mix.unwrap_or_else(|| vec![(self.keypoints, 1)]);
        let o = SynthOptions {
            overlap: self.overlap.clamp(0.0, 1.0),
            noise: self.noise,
            ..SynthOptions::default()
        };
        Ok((
            PairSet::synthetic(&mix, self.pairs, dim, self.seed, &o),
            "synthetic".into(),
        ))
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum LoopKind {
    /// Fixed concurrency: each of --concurrency workers sends its next request when the last
    /// one is answered.
    Closed,
    /// Fixed rate: requests are due on a schedule and sent without waiting for answers;
    /// latency counts from the due time.
    Open,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Api {
    /// One Match call per pair.
    Unary,
    /// Long-lived MatchStream calls (--streams of them).
    Stream,
}

#[derive(Args, Debug)]
struct RunArgs {
    /// Server URI; only loopback unless --allow-remote.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    target: String,
    /// Allow a non-loopback target (and metrics URL).
    #[arg(long)]
    allow_remote: bool,
    #[arg(long, value_enum, default_value_t = LoopKind::Closed)]
    mode: LoopKind,
    #[arg(long, value_enum, default_value_t = Api::Unary)]
    api: Api,
    /// Closed loop: requests in flight.
    #[arg(long, default_value_t = 4)]
    concurrency: usize,
    /// Open loop: requests per second.
    #[arg(long)]
    rate: Option<f64>,
    /// Open loop: send-time distribution.
    #[arg(long, value_enum, default_value_t = Arrival::Uniform)]
    arrival: Arrival,
    /// Open loop: most requests outstanding; at a due time with this many outstanding the
    /// request is not sent and counts as CLIENT_MAX_OUTSTANDING.
    #[arg(long, default_value_t = 4096)]
    max_outstanding: usize,
    #[command(flatten)]
    pairs: PairArgs,
    /// Send float16 descriptors.
    #[arg(long)]
    f16: bool,
    /// Measured duration (after the warm-up). Default 10s unless --requests is given.
    #[arg(long, value_parser = parse_duration)]
    duration: Option<Duration>,
    /// Stop after this many measured requests.
    #[arg(long)]
    requests: Option<u64>,
    /// Warm-up, excluded from the statistics.
    #[arg(long, default_value = "2s", value_parser = parse_duration)]
    warmup: Duration,
    /// How long to wait for in-flight requests after the window.
    #[arg(long, default_value = "30s", value_parser = parse_duration)]
    drain_timeout: Duration,
    /// Per-request deadline (grpc-timeout), unary only.
    #[arg(long, value_parser = parse_duration)]
    timeout: Option<Duration>,
    /// HTTP/2 connections.
    #[arg(long, default_value_t = 1)]
    connections: usize,
    /// Stream API: concurrent MatchStream calls.
    #[arg(long, default_value_t = 1)]
    streams: usize,
    /// Server /metrics URL, scraped at the start and end of the window; "off" disables.
    #[arg(long, default_value = "http://127.0.0.1:9464/metrics")]
    metrics_url: String,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Free-form label stored in the JSON.
    #[arg(long)]
    label: Option<String>,
    /// No progress lines.
    #[arg(long, short)]
    quiet: bool,
    /// Client runtime threads (1 keeps the client's CPU use small on a shared machine).
    #[arg(long, default_value_t = 1)]
    client_threads: usize,
    /// TLS: trust this CA (PEM); use an https:// target.
    #[arg(long)]
    tls_ca: Option<PathBuf>,
    /// Mutual TLS: client certificate chain (PEM); needs --tls-key.
    #[arg(long, requires = "tls_key", requires = "tls_ca")]
    tls_cert: Option<PathBuf>,
    /// Mutual TLS: client private key (PEM).
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// TLS server name to verify (default: the target's host).
    #[arg(long, requires = "tls_ca")]
    tls_domain: Option<String>,
    /// Bearer token file (first line), sent as `authorization: Bearer <token>`.
    #[arg(long)]
    token_file: Option<PathBuf>,
}

fn security(a: &RunArgs) -> Result<grpc::Security, String> {
    let read = |p: &PathBuf| std::fs::read(p).map_err(|e| format!("{}: {e}", p.display()));
    Ok(grpc::Security {
        ca_pem: a.tls_ca.as_ref().map(read).transpose()?,
        identity: match (&a.tls_cert, &a.tls_key) {
            (Some(c), Some(k)) => Some((read(c)?, read(k)?)),
            _ => None,
        },
        domain: a.tls_domain.clone(),
        token: match &a.token_file {
            Some(f) => Some(
                String::from_utf8_lossy(&read(f)?)
                    .lines()
                    .next()
                    .unwrap_or("")
                    .trim()
                    .to_string(),
            ),
            None => None,
        },
    })
}

#[derive(Args, Debug)]
struct EngineArgs {
    #[arg(long, default_value = "weights/makegnn_rootsift.safetensors")]
    weights: PathBuf,
    #[command(flatten)]
    pairs: PairArgs,
    /// Worker threads (default: the server's default layout for this machine's cores).
    #[arg(long)]
    workers: Option<usize>,
    #[arg(long)]
    threads_per_worker: Option<usize>,
    #[arg(long, default_value = "2s", value_parser = parse_duration)]
    warmup: Duration,
    #[arg(long, default_value = "10s", value_parser = parse_duration)]
    duration: Duration,
    /// Write the matches of every distinct pair (JSON) for the PyTorch comparison.
    #[arg(long)]
    matches_out: Option<PathBuf>,
    #[arg(long)]
    json: Option<PathBuf>,
    #[arg(long, short)]
    quiet: bool,
}

#[derive(Args, Debug)]
struct ExportArgs {
    /// Take D from this weights file...
    #[arg(long, conflicts_with = "dim")]
    weights: Option<PathBuf>,
    /// ...or give it.
    #[arg(long)]
    dim: Option<usize>,
    #[command(flatten)]
    pairs: PairArgs,
    #[arg(long)]
    out: PathBuf,
}

fn check_remote(url: &str, allow: bool) -> Result<(), String> {
    if allow || is_loopback(url) {
        Ok(())
    } else {
        Err(format!(
            "{url} is not a loopback address; pass --allow-remote to load a remote server"
        ))
    }
}

fn limits_json(l: &proto::ServerLimits) -> serde_json::Value {
    serde_json::json!({
        "max_keypoints_per_image": l.max_keypoints_per_image,
        "max_batch_pairs": l.max_batch_pairs,
        "max_batch_cost": l.max_batch_cost,
        "max_queued_keypoints": l.max_queued_keypoints,
        "max_queued_requests": l.max_queued_requests,
        "max_message_bytes": l.max_message_bytes,
        "workers": l.workers,
        "threads_per_worker": l.threads_per_worker,
        "stream_window": l.stream_window,
        "max_queue_delay_us": l.max_queue_delay_us,
    })
}

fn write_json(path: &PathBuf, v: &impl serde::Serialize) -> Result<(), String> {
    let s = serde_json::to_string_pretty(v).map_err(|e| e.to_string())?;
    std::fs::write(path, s + "\n").map_err(|e| format!("{}: {e}", path.display()))
}

async fn run_cmd(a: RunArgs) -> Result<(), String> {
    check_remote(&a.target, a.allow_remote)?;
    let metrics_url = match a.metrics_url.trim() {
        "" | "off" | "none" => None,
        u => {
            check_remote(u, a.allow_remote)?;
            Some(u.to_string())
        }
    };
    let mode = match a.mode {
        LoopKind::Closed => Mode::Closed {
            concurrency: a.concurrency.max(1),
        },
        LoopKind::Open => Mode::Open {
            rate: a
                .rate
                .filter(|r| *r > 0.0)
                .ok_or("--mode open needs --rate > 0")?,
            arrival: a.arrival,
            max_outstanding: a.max_outstanding,
        },
    };
    let mut clients = grpc::connect(&a.target, a.connections, &security(&a)?).await?;
    let info = clients[0].model_info().await.map_err(|s| {
        format!(
            "GetModelInfo: {}: {}",
            runner::code_name(s.code()),
            s.message()
        )
    })?;
    let dim = info.descriptor_dim as usize;
    let (set, features) = a.pairs.load(dim)?;
    let set = Arc::new(set);
    let target: Arc<dyn Target> = match a.api {
        Api::Unary => Arc::new(UnaryTarget::new(clients, &set, a.f16, None, a.timeout)),
        Api::Stream => Arc::new(StreamTarget::new(clients, a.streams, &set, a.f16, None)),
    };
    let cfg = RunConfig {
        mode,
        warmup: a.warmup,
        duration: a.duration,
        requests: a.requests,
        drain_timeout: a.drain_timeout,
        seed: a.pairs.seed,
        progress: !a.quiet,
        metrics_url,
    };
    let result = runner::run(target, Arc::clone(&set), &cfg).await;
    let (concurrency, rate, arrival, max_outstanding) = match mode {
        Mode::Closed { concurrency } => (Some(concurrency), None, None, None),
        Mode::Open {
            rate,
            arrival,
            max_outstanding,
        } => (
            None,
            Some(rate),
            Some(format!("{arrival:?}").to_lowercase()),
            Some(max_outstanding),
        ),
    };
    let run_info = RunInfo {
        label: a.label.clone(),
        target: a.target.clone(),
        mode: format!("{:?}", a.mode).to_lowercase(),
        api: format!("{:?}", a.api).to_lowercase(),
        concurrency,
        rate,
        arrival,
        max_outstanding,
        keypoints: set.describe(),
        features,
        distinct_pairs: set.pairs.len(),
        descriptor_dim: dim,
        f16: a.f16,
        warmup_s: a.warmup.as_secs_f64(),
        duration_s: a.duration.map(|d| d.as_secs_f64()),
        requests: a.requests,
        connections: a.connections.max(1),
        streams: (a.api == Api::Stream).then_some(a.streams.max(1)),
        model: Some(format!(
            "{} {} ({})",
            info.name,
            info.version,
            &info.content_sha256[..12.min(info.content_sha256.len())]
        )),
        server_limits: info.limits.as_ref().map(limits_json),
    };
    let rep = report::build(run_info, &result, a.mode == LoopKind::Open);
    print!("{}", report::table(&rep));
    if let Some(p) = &a.json {
        write_json(p, &rep)?;
    }
    Ok(())
}

fn engine_cmd(a: EngineArgs) -> Result<(), String> {
    let model = Model::load(&a.weights).map_err(|e| format!("{}: {e}", a.weights.display()))?;
    let dim = model.config().descriptor_dim;
    let (set, features) = a.pairs.load(dim)?;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let t = makegnn::service::resolve_threads(cores, a.workers, a.threads_per_worker);
    if let Some(why) = t.clamped {
        eprintln!(
            "warning: {why}; using {} x {}",
            t.workers, t.threads_per_worker
        );
    }
    eprintln!(
        "engine baseline: {} workers x {} threads, {} distinct pairs ({}), warm-up {:?}, window {:?}",
        t.workers,
        t.threads_per_worker,
        set.pairs.len(),
        set.describe(),
        a.warmup,
        a.duration
    );
    let cfg = engine::EngineConfig {
        workers: t.workers,
        threads_per_worker: t.threads_per_worker,
        warmup: a.warmup,
        duration: a.duration,
        progress: !a.quiet,
    };
    let mut r = engine::run(Arc::new(model), Arc::new(set), &cfg)?;
    r.report.weights = a.weights.display().to_string();
    r.report.features = features;
    let e = &r.report;
    println!(
        "engine-only ({} x {} threads, {} keypoints): {:.2} pairs/s over {:.1} s ({} forwards); forward ms p50 {:.2} p99 {:.2} max {:.2}",
        e.workers, e.threads_per_worker, e.keypoints, e.throughput, e.window_s, e.pairs,
        e.latency_ms.p50, e.latency_ms.p99, e.latency_ms.max
    );
    if let Some(acc) = &e.accuracy {
        println!(
            "  correct matches: precision {} recall {} over {} pairs",
            acc.precision.map_or("-".into(), |v| format!("{v:.3}")),
            acc.recall.map_or("-".into(), |v| format!("{v:.3}")),
            acc.pairs
        );
    }
    if let Some(p) = &a.json {
        write_json(p, &r.report)?;
    }
    if let Some(p) = &a.matches_out {
        write_json(p, &serde_json::json!({ "pairs": r.matches }))?;
    }
    Ok(())
}

fn export_cmd(a: ExportArgs) -> Result<(), String> {
    let dim = match (&a.weights, a.dim) {
        (Some(w), _) => {
            Model::load(w)
                .map_err(|e| format!("{}: {e}", w.display()))?
                .config()
                .descriptor_dim
        }
        (None, Some(d)) => d,
        (None, None) => return Err("give --weights or --dim".into()),
    };
    let (set, _) = a.pairs.load(dim)?;
    write_pairs(&a.out, dim, &set.pairs).map_err(|e| format!("{}: {e}", a.out.display()))?;
    println!(
        "wrote {} pairs ({} keypoints, D = {dim}) to {}",
        set.pairs.len(),
        set.describe(),
        a.out.display()
    );
    Ok(())
}

fn runtime(threads: usize) -> Result<tokio::runtime::Runtime, String> {
    let rt = if threads <= 1 {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
    } else {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(threads)
            .enable_all()
            .build()
    };
    rt.map_err(|e| format!("cannot start the runtime: {e}"))
}

fn main() -> ExitCode {
    let r = match Cli::parse().cmd {
        Cmd::Run(a) => runtime(a.client_threads).and_then(|rt| rt.block_on(run_cmd(*a))),
        Cmd::Engine(a) => engine_cmd(*a),
        Cmd::Export(a) => export_cmd(a),
        Cmd::Wait {
            target,
            timeout,
            allow_remote,
        } => check_remote(&target, allow_remote).and_then(|_| {
            runtime(1).and_then(|rt| {
                rt.block_on(grpc::wait_serving(
                    &target,
                    makegnn::service::SERVICE_NAME,
                    timeout,
                ))
            })
        }),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
