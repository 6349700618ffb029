//! The gRPC service end to end: a real server on 127.0.0.1:0 with the tiny fixture model, real
//! tonic clients. Tests that need requests to sit in the queue use a long `max_queue_delay` with
//! a `max_batch_pairs` above what they send (the queue then holds them until the batch fills or
//! a drain flushes it), so nothing depends on timing.
#![cfg(feature = "server")]

mod common;
#[path = "common/server.rs"]
mod server;

use common::{load_model, Cases};
use makegnn::client::{image_f32, proto, with_geometry, Client};
use makegnn::engine::{ImageInput, Workspace};
use server::*;
use std::collections::HashMap;
use std::time::Duration;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn round_trip_equals_engine_bit_for_bit() {
    let t = TestServer::start(test_config()).await;
    let cases = Cases::load(MODEL);
    let mut c = t.client().await;
    for name in case_names(&cases) {
        for f16 in [false, true] {
            let k = case(&t.model, &cases, &name, &format!("{name}-{f16}"), f16);
            let r = c.match_pair(k.request.clone()).await.expect("match ok");
            assert_eq!(r.id, format!("{name}-{f16}"));
            assert_same(&format!("{name} f16={f16}"), &r, &k.expected);
            let timing = r.timing.expect("timing");
            assert_eq!(timing.batch_size, 1);
        }
    }
    let info = c.model_info().await.unwrap();
    let model = load_model(MODEL);
    assert_eq!(info.name, model.info().name);
    assert_eq!(info.content_sha256, model.info().file_sha256);
    assert_eq!(info.descriptor_dim, 32);
    assert_eq!(info.heads as usize, model.config().heads);
    assert_eq!(info.default_threshold, model.default_options().threshold);
    let limits = info.limits.unwrap();
    assert_eq!(limits.workers, 1);
    assert_eq!(limits.max_keypoints_per_image, 8192);
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_clients_get_their_own_answers() {
    let mut cfg = test_config();
    cfg.workers = Some(2);
    let t = TestServer::start(cfg).await;
    let cases = Cases::load(MODEL);
    let names = case_names(&cases);
    let mut tasks = Vec::new();
    for client_no in 0..6 {
        let mut c = Client::connect(t.uri()).await.unwrap();
        let work: Vec<Case> = names
            .iter()
            .cycle()
            .skip(client_no)
            .take(5)
            .enumerate()
            .map(|(i, n)| case(&t.model, &cases, n, &format!("c{client_no}-{i}"), false))
            .collect();
        tasks.push(tokio::spawn(async move {
            for k in work {
                let r = c.match_pair(k.request.clone()).await.expect("match ok");
                assert_eq!(r.id, k.request.id);
                assert_same(&k.name, &r, &k.expected);
            }
        }));
    }
    for task in tasks {
        task.await.unwrap();
    }
    assert_eq!(t.server.stats().computed, 30);
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batch_composition_does_not_change_results() {
    let cases = Cases::load(MODEL);
    let names = case_names(&cases);
    let n = names.len();
    // Alone: batches of one.
    let mut cfg = test_config();
    cfg.limits.max_batch_pairs = 1;
    let alone = TestServer::start(cfg).await;
    // Mixed: the queue holds requests until all n are there, then one worker runs one batch.
    let mixed = TestServer::start(holding_config(n)).await;
    let reqs: Vec<Case> = names
        .iter()
        .map(|name| case(&alone.model, &cases, name, name, false))
        .collect();
    let mut solo = HashMap::new();
    let mut c = alone.client().await;
    for k in &reqs {
        let r = c.match_pair(k.request.clone()).await.unwrap();
        assert_eq!(r.timing.as_ref().unwrap().batch_size, 1);
        solo.insert(k.name.clone(), r);
    }
    let mut tasks = Vec::new();
    for k in &reqs {
        let mut c = mixed.client().await;
        let req = k.request.clone();
        tasks.push(tokio::spawn(async move { c.match_pair(req).await }));
    }
    for (k, task) in reqs.iter().zip(tasks) {
        let r = task.await.unwrap().expect("match ok");
        assert_eq!(
            r.timing.as_ref().unwrap().batch_size as usize,
            n,
            "{}",
            k.name
        );
        assert_same(&k.name, &r, &k.expected);
        let s = &solo[&k.name];
        assert_eq!((&r.matches0, &r.matches1), (&s.matches0, &s.matches1));
        assert_eq!(r.sampled, s.sampled);
    }
    assert_eq!(mixed.server.stats().batches, 1);
    alone.server.shutdown().await;
    mixed.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_is_resource_exhausted_while_health_serves() {
    let mut cfg = holding_config(100);
    cfg.limits.max_queued_requests = 2;
    let t = TestServer::start(cfg).await;
    let cases = Cases::load(MODEL);
    let k = case(&t.model, &cases, "basic", "held", false);
    let mut held = Vec::new();
    for _ in 0..2 {
        let mut c = t.client().await;
        let req = k.request.clone();
        held.push(tokio::spawn(async move { c.match_pair(req).await }));
    }
    wait_until("two requests queued", || t.server.stats().queued == 2).await;
    let mut c = t.client().await;
    let err = c.match_pair(k.request.clone()).await.unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");
    // Health never goes through admission.
    assert_eq!(t.health("").await.unwrap(), ServingStatus::Serving);
    assert_eq!(
        t.health("makegnn.v1.Matcher").await.unwrap(),
        ServingStatus::Serving
    );
    let m = t.scrape().await;
    assert_eq!(
        metric(&m, "makegnn_rejections_total{reason=\"queue_requests\"}"),
        Some(1.0)
    );
    assert_eq!(
        metric(&m, "makegnn_requests_total{code=\"RESOURCE_EXHAUSTED\"}"),
        Some(1.0)
    );
    assert_eq!(metric(&m, "makegnn_queue_depth"), Some(2.0));
    // The held requests still complete (the drain flushes the queue).
    let report = t.server.shutdown().await;
    assert!(report.clean);
    for h in held {
        let r = h.await.unwrap().expect("held request answered");
        assert_same("held", &r, &k.expected);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deadline_in_queue_is_deadline_exceeded() {
    let t = TestServer::start(holding_config(100)).await;
    let cases = Cases::load(MODEL);
    let k = case(&t.model, &cases, "basic", "late", false);
    let mut c = t.client().await;
    let err = c
        .match_pair_with_timeout(k.request.clone(), Duration::from_millis(300))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::DeadlineExceeded, "{err:?}");
    wait_until("deadline skip counted", || {
        t.server.stats().skipped_deadline == 1
    })
    .await;
    let s = t.server.stats();
    assert_eq!((s.computed, s.queued), (0, 0));
    // A generous deadline is fine.
    let mut cfg = test_config();
    cfg.metrics_addr = None;
    let fast = TestServer::start(cfg).await;
    let mut c = fast.client().await;
    let r = c
        .match_pair_with_timeout(k.request.clone(), Duration::from_secs(30))
        .await
        .unwrap();
    assert_same("deadline ok", &r, &k.expected);
    t.server.shutdown().await;
    fast.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancelled_request_is_not_computed() {
    let t = TestServer::start(holding_config(100)).await;
    let cases = Cases::load(MODEL);
    let k = case(&t.model, &cases, "basic", "gone", false);
    let mut c = t.client().await;
    let req = k.request.clone();
    let task = tokio::spawn(async move { c.match_pair(req).await });
    wait_until("request queued", || t.server.stats().queued == 1).await;
    task.abort();
    // The server sees the reset, drops the handler, and the worker drops the job unseen.
    wait_until("cancelled job skipped", || {
        t.server.stats().skipped_cancelled == 1
    })
    .await;
    let s = t.server.stats();
    assert_eq!((s.computed, s.queued, s.in_flight), (0, 0, 0));
    let m = t.scrape().await;
    assert_eq!(
        metric(&m, "makegnn_skipped_total{reason=\"cancelled\"}"),
        Some(1.0)
    );
    assert_eq!(metric(&m, "makegnn_pairs_computed_total"), Some(0.0));
    let report = t.server.shutdown().await;
    assert_eq!(report.stats.computed, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn graceful_shutdown_loses_no_accepted_request() {
    let t = TestServer::start(holding_config(100)).await;
    let cases = Cases::load(MODEL);
    let names = case_names(&cases);
    let work: Vec<Case> = names
        .iter()
        .take(6)
        .map(|n| case(&t.model, &cases, n, n, false))
        .collect();
    let mut tasks = Vec::new();
    for k in &work {
        let mut c = t.client().await;
        let req = k.request.clone();
        tasks.push(tokio::spawn(async move { c.match_pair(req).await }));
    }
    // A stream with one request queued too.
    let mut sc = t.client().await;
    let (stx, srx) = tokio::sync::mpsc::channel(4);
    stx.send(work[0].request.clone()).await.unwrap();
    let mut stream = sc
        .match_stream(tokio_stream::wrappers::ReceiverStream::new(srx))
        .await
        .unwrap();
    wait_until("all queued", || t.server.stats().queued == 7).await;
    let mut late = t.client().await;
    t.server.begin_drain().await;
    assert_eq!(t.health("").await.unwrap(), ServingStatus::NotServing);
    assert_eq!(
        t.health("makegnn.v1.Matcher").await.unwrap(),
        ServingStatus::NotServing
    );
    let err = late.match_pair(work[0].request.clone()).await.unwrap_err();
    assert_eq!(err.code(), Code::Unavailable, "{err:?}");
    let report = t.server.shutdown().await;
    assert!(report.clean, "{report:?}");
    assert_eq!(report.abandoned, 0);
    for (k, task) in work.iter().zip(tasks) {
        let r = task.await.unwrap().expect("accepted request answered");
        assert_same(&k.name, &r, &k.expected);
    }
    // The stream's queued request is answered, then the stream ends with UNAVAILABLE.
    let first = stream.message().await.expect("stream answer").expect("one");
    match first.result {
        Some(proto::match_stream_response::Result::Response(r)) => {
            assert_same("stream", &r, &work[0].expected)
        }
        other => panic!("unexpected {other:?}"),
    }
    let end = stream.message().await.unwrap_err();
    assert_eq!(end.code(), Code::Unavailable);
    drop(stx);
    assert_eq!(report.stats.computed, 7);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_endpoint_shows_counters_moving() {
    let t = TestServer::start(test_config()).await;
    let before = t.scrape().await;
    assert!(before.starts_with("HTTP/1.1 200"), "{before}");
    assert_eq!(
        metric(&before, "makegnn_requests_total{code=\"OK\"}"),
        Some(0.0)
    );
    assert_eq!(
        metric(&before, "makegnn_build_info{version=\"0.1.0\"}"),
        Some(1.0)
    );
    let cases = Cases::load(MODEL);
    let k = case(&t.model, &cases, "basic", "m", false);
    let mut c = t.client().await;
    for _ in 0..3 {
        c.match_pair(k.request.clone()).await.unwrap();
    }
    let mut bad = k.request.clone();
    bad.image0 = None;
    assert_eq!(
        c.match_pair(bad).await.unwrap_err().code(),
        Code::InvalidArgument
    );
    let after = t.scrape().await;
    let get = |s: &str| metric(&after, s).unwrap_or_else(|| panic!("no {s} in\n{after}"));
    assert_eq!(get("makegnn_requests_total{code=\"OK\"}"), 3.0);
    assert_eq!(
        get("makegnn_requests_total{code=\"INVALID_ARGUMENT\"}"),
        1.0
    );
    assert_eq!(
        get("makegnn_rejections_total{reason=\"invalid_argument\"}"),
        1.0
    );
    assert_eq!(get("makegnn_pairs_computed_total"), 3.0);
    assert_eq!(get("makegnn_request_duration_seconds_count"), 4.0);
    assert_eq!(get("makegnn_compute_duration_seconds_count"), 3.0);
    assert_eq!(get("makegnn_queue_duration_seconds_count"), 3.0);
    assert_eq!(get("makegnn_batch_size_count"), 3.0);
    assert_eq!(get("makegnn_batch_size_bucket{le=\"1\"}"), 3.0);
    assert_eq!(get("makegnn_keypoints_per_request_count"), 3.0);
    assert_eq!(get("makegnn_keypoints_per_request_sum"), 3.0 * 105.0);
    assert_eq!(get("makegnn_queue_depth"), 0.0);
    assert_eq!(get("makegnn_in_flight_requests"), 0.0);
    assert!(after.contains("makegnn_request_duration_seconds_bucket{le=\"0.005\"}"));
    // Only /metrics is served.
    let other = http_get(t.server.metrics_addr().unwrap(), "/healthz").await;
    assert!(other.starts_with("HTTP/1.1 404"), "{other}");
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_invalid_argument_naming_the_field() {
    let mut cfg = test_config();
    cfg.limits.max_keypoints_per_image = 64;
    cfg.metrics_addr = None;
    let t = TestServer::start(cfg).await;
    let kp = |n: usize| -> Vec<f32> { (0..2 * n).map(|i| (i % 50) as f32).collect() };
    let desc = |n: usize| -> Vec<f32> { (0..32 * n).map(|i| ((i % 7) as f32) * 0.1).collect() };
    let good = |n: usize| image_f32(&kp(n), &desc(n), None, 100.0, 100.0);
    let req = |a: Option<proto::Image>, b: Option<proto::Image>| proto::MatchRequest {
        id: "bad".into(),
        image0: a,
        image1: b,
        options: None,
    };
    let mut nan = desc(4);
    nan[5] = f32::NAN;
    let opts = |o: proto::MatchOptions| proto::MatchRequest {
        options: Some(o),
        ..req(Some(good(4)), Some(good(4)))
    };
    let mut cases: Vec<(&str, proto::MatchRequest)> = vec![
        ("image0", req(None, Some(good(4)))),
        ("image1", req(Some(good(4)), None)),
        (
            "image0.keypoints",
            req(
                Some(proto::Image {
                    keypoints: vec![1.0, 2.0, 3.0],
                    ..good(4)
                }),
                Some(good(4)),
            ),
        ),
        (
            "image1.descriptors.f32_le",
            req(
                Some(good(4)),
                Some(image_f32(&kp(4), &desc(3), None, 100.0, 100.0)),
            ),
        ),
        (
            "image0.descriptors.f16_le",
            req(
                Some(proto::Image {
                    descriptors: Some(proto::image::Descriptors::F16Le(vec![0; 3])),
                    ..good(4)
                }),
                Some(good(4)),
            ),
        ),
        (
            "image0.descriptors",
            req(
                Some(proto::Image {
                    descriptors: None,
                    ..good(4)
                }),
                Some(good(4)),
            ),
        ),
        (
            "image0.descriptors",
            req(
                Some(image_f32(&kp(4), &nan, None, 100.0, 100.0)),
                Some(good(4)),
            ),
        ),
        (
            "image1.keypoints",
            req(
                Some(good(4)),
                Some(image_f32(&kp(4), &desc(4), None, 5.0, 5.0)),
            ),
        ),
        (
            "image0.image_size",
            req(
                Some(image_f32(&kp(4), &desc(4), None, 0.0, 100.0)),
                Some(good(4)),
            ),
        ),
        ("image0.keypoints", req(Some(good(65)), Some(good(4)))),
        (
            "image0.scores",
            req(
                Some(image_f32(&kp(4), &desc(4), Some(&[1.0, 1.0]), 100.0, 100.0)),
                Some(good(4)),
            ),
        ),
        (
            "options.threshold",
            opts(proto::MatchOptions {
                threshold: Some(2.0),
                ..Default::default()
            }),
        ),
        (
            "options.sinkhorn_iterations",
            opts(proto::MatchOptions {
                sinkhorn_iterations: Some(0),
                ..Default::default()
            }),
        ),
        (
            "options.sampling_ratio",
            opts(proto::MatchOptions {
                sampling_ratio: Some(0.0),
                ..Default::default()
            }),
        ),
        (
            "options.k",
            opts(proto::MatchOptions {
                k: Some(0),
                ..Default::default()
            }),
        ),
    ];
    for t in [1.0, -0.1, f32::NAN] {
        cases.push((
            "options.prune_threshold",
            opts(proto::MatchOptions {
                prune_threshold: Some(t),
                ..Default::default()
            }),
        ));
    }
    for t in [1.5, -0.1, f32::NAN] {
        cases.push((
            "options.exit_confidence",
            opts(proto::MatchOptions {
                exit_confidence: Some(t),
                ..Default::default()
            }),
        ));
    }
    let mut long_id = req(Some(good(4)), Some(good(4)));
    long_id.id = "x".repeat(300);
    cases.push(("id", long_id));
    let mut c = t.client().await;
    for (field, r) in cases {
        let e = match c.match_pair(r).await {
            Err(e) => e,
            Ok(_) => panic!("{field}: accepted"),
        };
        assert_eq!(e.code(), Code::InvalidArgument, "{field}: {e:?}");
        assert!(
            e.message().starts_with(&format!("invalid {field}:")),
            "{field}: {}",
            e.message()
        );
    }
    // Empty sets are valid and give empty results.
    let r = c
        .match_pair(req(Some(good(0)), Some(good(4))))
        .await
        .unwrap();
    assert!(r.matches0.is_empty());
    assert_eq!(r.matches1, vec![-1; 4]);
    // A message over the size limit is refused by the transport with OUT_OF_RANGE.
    let mut cfg = test_config();
    cfg.metrics_addr = None;
    cfg.limits.max_message_bytes = 4096;
    let small = TestServer::start(cfg).await;
    let mut c = small.client().await;
    let e = c
        .match_pair(req(Some(good(60)), Some(good(60))))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::OutOfRange, "{e:?}");
    t.server.shutdown().await;
    small.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn match_stream_round_trip() {
    let mut cfg = test_config();
    cfg.limits.stream_window = 3;
    cfg.workers = Some(2);
    let t = TestServer::start(cfg).await;
    let cases = Cases::load(MODEL);
    let mut work: Vec<Case> = Vec::new();
    for round in 0..3 {
        for n in case_names(&cases) {
            work.push(case(
                &t.model,
                &cases,
                &n,
                &format!("{n}-{round}"),
                round == 1,
            ));
        }
    }
    let mut reqs: Vec<proto::MatchRequest> = work.iter().map(|k| k.request.clone()).collect();
    let mut bad = reqs[0].clone();
    bad.id = "bad".into();
    bad.image1 = None;
    reqs.insert(5, bad);
    let total = reqs.len();
    let mut c = t.client().await;
    let mut stream = c.match_stream(tokio_stream::iter(reqs)).await.unwrap();
    let mut got = HashMap::new();
    while let Some(item) = stream.message().await.expect("stream ok") {
        assert!(got.insert(item.id.clone(), item).is_none(), "duplicate id");
    }
    assert_eq!(got.len(), total);
    for k in &work {
        match &got[&k.request.id].result {
            Some(proto::match_stream_response::Result::Response(r)) => {
                assert_eq!(r.id, k.request.id);
                assert_same(&k.request.id, r, &k.expected);
            }
            other => panic!("{}: {other:?}", k.request.id),
        }
    }
    match &got["bad"].result {
        Some(proto::match_stream_response::Result::Error(e)) => {
            assert_eq!(e.code, Code::InvalidArgument as i32);
            assert!(e.message.contains("image1"), "{}", e.message);
        }
        other => panic!("bad: {other:?}"),
    }
    assert_eq!(t.server.stats().computed as usize, work.len());
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_v1_and_v1alpha_list_the_services() {
    use tokio_stream::StreamExt;
    let mut cfg = test_config();
    cfg.metrics_addr = None;
    let t = TestServer::start(cfg).await;
    {
        use tonic_reflection::pb::v1::{
            server_reflection_client::ServerReflectionClient,
            server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
            ServerReflectionRequest,
        };
        let mut r = ServerReflectionClient::new(t.channel().await);
        let req = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut s = r
            .server_reflection_info(tokio_stream::iter([req]))
            .await
            .unwrap()
            .into_inner();
        let resp = s.next().await.unwrap().unwrap();
        let Some(MessageResponse::ListServicesResponse(l)) = resp.message_response else {
            panic!("no list")
        };
        let names: Vec<String> = l.service.into_iter().map(|s| s.name).collect();
        assert!(
            names.contains(&"makegnn.v1.Matcher".to_string()),
            "{names:?}"
        );
        assert!(
            names.contains(&"grpc.health.v1.Health".to_string()),
            "{names:?}"
        );
    }
    {
        use tonic_reflection::pb::v1alpha::{
            server_reflection_client::ServerReflectionClient,
            server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
            ServerReflectionRequest,
        };
        let mut r = ServerReflectionClient::new(t.channel().await);
        let req = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut s = r
            .server_reflection_info(tokio_stream::iter([req]))
            .await
            .unwrap()
            .into_inner();
        let resp = s.next().await.unwrap().unwrap();
        let Some(MessageResponse::ListServicesResponse(l)) = resp.message_response else {
            panic!("no list")
        };
        assert!(l.service.iter().any(|s| s.name == "makegnn.v1.Matcher"));
    }
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lone_pairs_spread_over_the_cores_bit_for_bit() {
    let cases = Cases::load(MODEL);
    for spread in [true, false] {
        let mut cfg = test_config();
        cfg.workers = Some(2);
        cfg.spread = spread;
        let t = TestServer::start(cfg).await;
        let names = case_names(&cases);
        // One at a time: each arrives alone.
        let mut c = t.client().await;
        for name in &names {
            let k = case(&t.model, &cases, name, name, false);
            let r = c.match_pair(k.request.clone()).await.expect("answered");
            assert_same(&format!("{name} alone (spread {spread})"), &r, &k.expected);
        }
        let alone = t.server.stats().spread;
        assert_eq!(alone, if spread { names.len() as u64 } else { 0 });
        // Many at once: single-threaded beside each other, same answers.
        let mut calls = Vec::new();
        for round in 0..3 {
            for name in &names {
                let k = case(&t.model, &cases, name, &format!("{name}-{round}"), false);
                let mut c = t.client().await;
                calls.push(tokio::spawn(async move {
                    let r = c.match_pair(k.request.clone()).await;
                    (k, r)
                }));
            }
        }
        for h in calls {
            let (k, r) = h.await.unwrap();
            assert_same(&k.name, &r.expect("answered"), &k.expected);
        }
        let m = t.scrape().await;
        assert_eq!(
            metric(&m, "makegnn_spread_forwards_total"),
            Some(t.server.stats().spread as f64)
        );
        t.server.shutdown().await;
    }
}

/// SIFT sizes and orientations over gRPC: a weights file with a rescorer rescores the pairs that
/// carry them, bit for bit as the engine does; bad geometry is INVALID_ARGUMENT naming the field.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn geometry_rescores_pairs_that_carry_it() {
    const RESCORED: &str = "tiny_makegnn_rescored";
    let mut cfg = test_config();
    cfg.metrics_addr = None;
    let t = TestServer::start_model(cfg.clone(), RESCORED).await;
    let cases = Cases::load(RESCORED);
    let mut c = t.client().await;
    let info = c.model_info().await.unwrap();
    assert!(info.rescorer);
    let rescorer = t.model.rescorer().expect("fixture rescorer");
    assert_eq!(info.default_rescored_threshold, rescorer.threshold());
    let image = |im: &common::CaseImage, geometry: bool| {
        let img = image_f32(
            &im.keypoints,
            &im.descriptors,
            Some(&im.scores),
            im.width,
            im.height,
        );
        match (&im.geometry, geometry) {
            (Some((s, o)), true) => with_geometry(img, s, o),
            _ => img,
        }
    };
    for name in &cases.names {
        let imgs = [cases.input(name, 0), cases.input(name, 1)];
        let cases = [
            (true, None, None),
            (true, Some(true), None),
            (true, Some(false), None),
            (false, None, None),
            (true, None, Some(0.6)),
            (false, None, Some(0.6)),
        ];
        for (geometry, rescore, threshold) in cases {
            let mut opts = t.model.default_options();
            opts.rescore = rescore;
            if let Some(th) = threshold {
                (opts.threshold, opts.rescored_threshold) = (th, Some(th));
            }
            let (a, b) = (imgs[0].as_input(), imgs[1].as_input());
            let (a, b) = if geometry {
                (a, b)
            } else {
                (
                    ImageInput {
                        geometry: None,
                        ..a
                    },
                    ImageInput {
                        geometry: None,
                        ..b
                    },
                )
            };
            let want = t
                .model
                .forward(&mut Workspace::default(), &a, &b, &opts)
                .unwrap();
            assert_eq!(want.rescored, geometry && rescore != Some(false));
            let r = c
                .match_pair(proto::MatchRequest {
                    id: name.clone(),
                    image0: Some(image(&imgs[0], geometry)),
                    image1: Some(image(&imgs[1], geometry)),
                    options: Some(proto::MatchOptions {
                        rescore,
                        threshold,
                        ..Default::default()
                    }),
                })
                .await
                .expect("match ok");
            let tag = format!("{name} {geometry} {rescore:?} {threshold:?}");
            assert_same(&tag, &r, &want);
            if let Some(th) = threshold {
                assert!(r.scores0.iter().all(|&s| s == 0.0 || s > th), "{tag}");
            }
        }
    }
    // Bad geometry, and rescoring required where it cannot run.
    let base = || image(&cases.input(&cases.names[0], 0), true);
    let n = base().keypoints.len() / 2;
    let req = |a: proto::Image, rescore: Option<bool>| proto::MatchRequest {
        id: "bad".into(),
        image0: Some(a),
        image1: Some(base()),
        options: Some(proto::MatchOptions {
            rescore,
            ..Default::default()
        }),
    };
    let mut zero = base().sizes;
    zero[3] = 0.0;
    let mut nan = base().orientations;
    nan[1] = f32::NAN;
    let bad = [
        (
            "image0.orientations",
            req(
                proto::Image {
                    orientations: vec![],
                    ..base()
                },
                None,
            ),
        ),
        (
            "image0.sizes",
            req(
                proto::Image {
                    sizes: vec![],
                    ..base()
                },
                None,
            ),
        ),
        (
            "image0.sizes",
            req(
                proto::Image {
                    sizes: zero,
                    ..base()
                },
                None,
            ),
        ),
        (
            "image0.orientations",
            req(
                proto::Image {
                    orientations: nan,
                    ..base()
                },
                None,
            ),
        ),
        (
            "image0.sizes",
            req(
                proto::Image {
                    sizes: vec![2.0; n - 1],
                    orientations: vec![0.0; n - 1],
                    ..base()
                },
                None,
            ),
        ),
        (
            "options.rescore",
            req(
                proto::Image {
                    sizes: vec![],
                    orientations: vec![],
                    ..base()
                },
                Some(true),
            ),
        ),
    ];
    for (field, r) in bad {
        let e = c.match_pair(r).await.expect_err(field);
        assert_eq!(e.code(), Code::InvalidArgument, "{field}: {e:?}");
        assert!(
            e.message().starts_with(&format!("invalid {field}:")),
            "{field}: {}",
            e.message()
        );
    }
    // A file without a rescorer ignores geometry, and refuses to require rescoring.
    let plain = TestServer::start_model(cfg, MODEL).await;
    let mut p = plain.client().await;
    assert!(!p.model_info().await.unwrap().rescorer);
    let r = p.match_pair(req(base(), None)).await.unwrap();
    assert!(!r.rescored);
    let e = p.match_pair(req(base(), Some(true))).await.unwrap_err();
    assert!(e.message().starts_with("invalid options.rescore:"), "{e:?}");
    t.server.shutdown().await;
    plain.server.shutdown().await;
}
