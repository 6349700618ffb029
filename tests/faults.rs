//! Fault isolation and storms against a real server on 127.0.0.1:0: an injected engine panic fails
//! only its own request; clients that vanish mid-request, raw TCP garbage and overload lose no
//! request that was accepted, and the server keeps serving and drains to zero.
#![cfg(feature = "server")]

mod common;
#[path = "common/server.rs"]
mod server;

use common::{load_model, Cases};
use makegnn::client::{proto, Client};
use makegnn::engine::{
    EngineError, ImageInput, Interrupt, MatchOptions, MatchOutput, Model, Workspace,
};
use makegnn::service::Backend;
use server::*;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::io::AsyncWriteExt;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;

/// The image width that makes [`PanicOn`] panic.
const POISON_WIDTH: f32 = 4099.0;

/// The real model, except that a pair whose first image is `POISON_WIDTH` wide panics inside the
/// worker's rayon pool, as a bug in the engine would.
struct PanicOn {
    model: Arc<Model>,
    /// The thread of every forward, in call order (a forward runs on its worker's rayon pool).
    threads: std::sync::Mutex<Vec<std::thread::ThreadId>>,
}

impl Backend for PanicOn {
    fn forward(
        &self,
        ws: &mut Workspace,
        a: &ImageInput,
        b: &ImageInput,
        opts: &MatchOptions,
        stop: &dyn Interrupt,
    ) -> Result<MatchOutput, EngineError> {
        if let Ok(mut t) = self.threads.lock() {
            t.push(std::thread::current().id());
        }
        if a.width == POISON_WIDTH {
            // Scribble on the workspace first, as a crash half-way through a forward would.
            let _ = self.model.forward_interruptible(ws, a, b, opts, stop);
            panic!("injected engine fault");
        }
        self.model.forward_interruptible(ws, a, b, opts, stop)
    }
}

fn poisoned(req: &proto::MatchRequest) -> proto::MatchRequest {
    let mut r = req.clone();
    if let Some(im) = r.image0.as_mut() {
        im.width = POISON_WIDTH;
    }
    r.id = "poison".into();
    r
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn injected_panic_fails_only_its_request_and_the_worker_carries_on() {
    // One worker; the queue holds requests until 5 are queued, so the poisoned one sits in the
    // middle of a batch with good ones before and after it.
    let cfg = holding_config(5);
    let backend: Arc<std::sync::Mutex<Option<Arc<PanicOn>>>> = Arc::default();
    let keep = Arc::clone(&backend);
    let t = TestServer::start_with_backend(cfg, move |model| {
        let b = Arc::new(PanicOn {
            model,
            threads: Default::default(),
        });
        *keep.lock().unwrap() = Some(Arc::clone(&b));
        b
    })
    .await;
    let backend = backend.lock().unwrap().clone().expect("backend built");
    let cases = Cases::load(MODEL);
    let names = case_names(&cases);
    let good: Vec<Case> = names
        .iter()
        .take(4)
        .enumerate()
        .map(|(i, n)| case(&t.model, &cases, n, &format!("good-{i}"), false))
        .collect();
    // Queue order: good-0, good-1, poison, good-2, good-3 (the fifth dispatches the batch).
    let mut order: Vec<(Option<usize>, proto::MatchRequest)> = good
        .iter()
        .enumerate()
        .map(|(i, k)| (Some(i), k.request.clone()))
        .collect();
    order.insert(2, (None, poisoned(&good[0].request)));
    let mut tasks = Vec::new();
    for (pos, (which, req)) in order.into_iter().enumerate() {
        let mut c = t.client().await;
        tasks.push((which, tokio::spawn(async move { c.match_pair(req).await })));
        if pos < 4 {
            wait_until("request queued", || {
                t.server.stats().queued == pos as u64 + 1
            })
            .await;
        }
    }
    for (which, task) in tasks {
        let r = task.await.expect("task");
        match which {
            None => {
                let e = r.expect_err("poisoned request fails");
                assert_eq!(e.code(), Code::Internal, "{e:?}");
                assert!(
                    !e.message().contains("injected"),
                    "panic text leaked: {e:?}"
                );
            }
            Some(i) => assert_same(
                &format!("good-{i}"),
                &r.expect("good ok"),
                &good[i].expected,
            ),
        }
    }
    assert_eq!(t.server.stats().batches, 1, "all five went in one batch");
    // The worker's pool was replaced after the panic: the pairs after the poisoned one ran on
    // a new pool thread, the ones before it (and the poisoned one) on the old.
    let threads = backend.threads.lock().unwrap().clone();
    assert_eq!(threads.len(), 5, "{threads:?}");
    assert!(
        threads[0] == threads[1] && threads[1] == threads[2],
        "{threads:?}"
    );
    assert!(
        threads[3] != threads[2] && threads[3] == threads[4],
        "{threads:?}"
    );
    // The same worker, its state replaced, keeps giving exact answers.
    let c = t.client().await;
    for k in &good {
        full_batch_of(&c, k).await;
    }
    assert_eq!(t.health("").await.unwrap(), ServingStatus::Serving);
    let s = t.server.stats();
    assert_eq!(s.worker_panics, 1);
    let m = t.scrape().await;
    assert_eq!(metric(&m, "makegnn_worker_panics_total"), Some(1.0));
    assert_eq!(
        metric(&m, "makegnn_requests_total{code=\"INTERNAL\"}"),
        Some(1.0)
    );
    let report = t.server.shutdown().await;
    assert!(report.clean);
}

/// With the holding config a lone request waits for its batch to fill: send a full batch of
/// copies and check every answer.
async fn full_batch_of(c: &Client, k: &Case) {
    let mut tasks = Vec::new();
    for _ in 0..5 {
        let mut c = c.clone();
        let req = k.request.clone();
        tasks.push(tokio::spawn(async move { c.match_pair(req).await }));
    }
    for task in tasks {
        let r = task.await.expect("task").expect("follow-up ok");
        assert_same(&k.name, &r, &k.expected);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn disconnect_and_garbage_storm_loses_no_accepted_request() {
    let mut cfg = test_config();
    cfg.workers = Some(2);
    // Small admission bounds, so that part of the storm is also refused as overload.
    cfg.limits.max_queued_requests = 6;
    let t = TestServer::start(cfg).await;
    let cases = Cases::load(MODEL);
    // The plain cases: the pruning and early-exit ones are larger and would keep the two
    // workers busy enough for the storm to refuse every steady request.
    let names: Vec<String> = case_names(&cases)
        .into_iter()
        .filter(|n| cases.prune(n).is_none() && cases.exit_confidence(n).is_none())
        .collect();
    let work: Vec<Case> = names
        .iter()
        .enumerate()
        .map(|(i, n)| case(&t.model, &cases, n, &format!("steady-{i}"), false))
        .collect();
    let work = Arc::new(work);
    let addr = t.server.addr();
    let uri = t.uri();

    // Storm 1: clients on their own connections that send a burst and vanish after 0-15 ms.
    let mut storm = Vec::new();
    for s in 0..24u64 {
        let (uri, work) = (uri.clone(), Arc::clone(&work));
        storm.push(tokio::spawn(async move {
            let Ok(c) = Client::connect(uri).await else {
                return;
            };
            let mut reqs = tokio::task::JoinSet::new();
            for j in 0..4 {
                let mut c = c.clone();
                let req = work[(s as usize + j) % work.len()].request.clone();
                reqs.spawn(async move { c.match_pair(req).await });
            }
            tokio::time::sleep(Duration::from_millis(s % 16)).await;
            reqs.abort_all(); // the requests are reset, the connection dropped
        }));
    }
    // Storm 2: raw TCP peers that send garbage, half a preface, or nothing, then hang up.
    for s in 0..24u64 {
        storm.push(tokio::spawn(async move {
            let Ok(mut sock) = tokio::net::TcpStream::connect(addr).await else {
                return;
            };
            let junk: &[u8] = match s % 3 {
                0 => b"GET / HTTP/1.1\r\nHost: x\r\n\r\n",
                1 => b"PRI * HTTP/2.0\r\n\r\nSM",
                _ => &[0xff; 64],
            };
            let _ = sock.write_all(junk).await;
            tokio::time::sleep(Duration::from_millis(s % 7)).await;
        }));
    }
    // Meanwhile steady clients: every request either succeeds with the exact engine answer or
    // is refused at once with RESOURCE_EXHAUSTED (never lost, never another code). Like real
    // clients they back off a little after a refusal, and they keep sending until the storm is
    // over and they have had an answer, so the test never passes on refusals alone.
    let storm_over = Arc::new(AtomicBool::new(false));
    let mut steady = Vec::new();
    for cno in 0..3usize {
        let (uri, work) = (uri.clone(), Arc::clone(&work));
        let storm_over = Arc::clone(&storm_over);
        steady.push(tokio::spawn(async move {
            let mut c = Client::connect(uri).await.expect("steady client connects");
            let (mut ok, mut refused) = (0usize, 0usize);
            let t0 = std::time::Instant::now();
            let mut i = 0;
            while i < 12 || ok == 0 || !storm_over.load(Ordering::SeqCst) {
                assert!(
                    t0.elapsed() < Duration::from_secs(20),
                    "steady client {cno}: {ok} answered, {refused} refused in 20 s"
                );
                let k = &work[(cno * 5 + i) % work.len()];
                match c.match_pair(k.request.clone()).await {
                    Ok(r) => {
                        assert_same(&k.name, &r, &k.expected);
                        ok += 1;
                    }
                    Err(e) if e.code() == Code::ResourceExhausted => {
                        refused += 1;
                        tokio::time::sleep(Duration::from_millis(3)).await;
                    }
                    Err(e) => panic!("steady request {}: {e:?}", k.name),
                }
                i += 1;
            }
            (ok, refused, i)
        }));
    }
    for h in storm {
        h.await.expect("storm task");
    }
    storm_over.store(true, Ordering::SeqCst);
    let (mut ok_total, mut sent_total) = (0, 0);
    for h in steady {
        let (ok, refused, sent) = h.await.expect("steady task");
        assert_eq!(ok + refused, sent);
        assert!(ok > 0, "a steady client had no answer");
        ok_total += ok;
        sent_total += sent;
    }
    // Everything admitted was either computed or dropped because its client left; nothing is
    // stuck in the queue, in a worker's batch or in flight.
    wait_until("queue, batches and handlers drained", || {
        let s = t.server.stats();
        s.queued == 0
            && s.in_flight == 0
            && s.admitted == s.computed + s.skipped_cancelled + s.skipped_deadline
    })
    .await;
    eprintln!(
        "storm: steady ok {ok_total} of {sent_total}; {:?}",
        t.server.stats()
    );
    assert_eq!(t.health("").await.unwrap(), ServingStatus::Serving);
    let mut c = t.client().await;
    let r = c
        .match_pair(work[0].request.clone())
        .await
        .expect("after the storm");
    assert_same("after", &r, &work[0].expected);
    let report = t.server.shutdown().await;
    assert!(report.clean, "{report:?}");
}

/// The real model behind a gate: each forward waits until the test opens the gate.
struct Gated {
    model: Arc<Model>,
    gate: std::sync::Mutex<std::sync::mpsc::Receiver<()>>,
    entered: AtomicUsize,
}

impl Backend for Gated {
    fn forward(
        &self,
        ws: &mut Workspace,
        a: &ImageInput,
        b: &ImageInput,
        opts: &MatchOptions,
        stop: &dyn Interrupt,
    ) -> Result<MatchOutput, EngineError> {
        self.entered.fetch_add(1, Ordering::SeqCst);
        if let Ok(rx) = self.gate.lock() {
            let _ = rx.recv_timeout(Duration::from_secs(20));
        }
        self.model.forward_interruptible(ws, a, b, opts, stop)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn admission_counts_requests_being_computed() {
    // One request of capacity: while it is being computed (queue empty) the next is refused, so
    // an admitted request never waits behind more work than the bound.
    let mut cfg = test_config();
    cfg.limits.max_queued_requests = 1;
    cfg.warmup_keypoints = 0;
    let (open, gate) = std::sync::mpsc::channel();
    let backend = Arc::new(Gated {
        model: Arc::new(load_model(MODEL)),
        gate: std::sync::Mutex::new(gate),
        entered: AtomicUsize::new(0),
    });
    let b2 = Arc::clone(&backend);
    let t = TestServer::start_with_backend(cfg, move |_| b2 as Arc<dyn Backend>).await;
    let cases = Cases::load(MODEL);
    let k = case(&t.model, &cases, "basic", "gated", false);
    let mut c = t.client().await;
    let req = k.request.clone();
    let first = tokio::spawn(async move { c.match_pair(req).await });
    wait_until("first request in the engine", || {
        backend.entered.load(Ordering::SeqCst) == 1
    })
    .await;
    assert_eq!(t.server.stats().queued, 0);
    let mut c = t.client().await;
    let e = c.match_pair(k.request.clone()).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    open.send(()).expect("gate");
    let r = first.await.expect("task").expect("first answered");
    assert_same("gated", &r, &k.expected);
    // Answered: the capacity is back.
    open.send(()).expect("gate");
    let r = c
        .match_pair(k.request.clone())
        .await
        .expect("admitted again");
    assert_same("gated again", &r, &k.expected);
    t.server.shutdown().await;
}
