//! MatchOneToMany end to end (real server on 127.0.0.1:0, tiny fixture model, real tonic
//! client): K results equal to K single Match calls and to the engine bit for bit, in reference
//! order; invalid input named; admission all or none.
#![cfg(feature = "server")]

mod common;
#[path = "common/server.rs"]
mod server;

use common::{load_model, CaseImage, Cases};
use makegnn::client::{image_f32, proto};
use makegnn::engine::{MatchOptions, Workspace};
use server::*;
use tonic::Code;

fn image(c: &CaseImage) -> proto::Image {
    image_f32(
        &c.keypoints,
        &c.descriptors,
        Some(&c.scores),
        c.width,
        c.height,
    )
}

/// A query and references drawn from the fixture cases (every image has the model's D).
fn shortlist(cases: &Cases) -> (CaseImage, Vec<CaseImage>) {
    let names = case_names(cases);
    let query = cases.input(&names[0], 0);
    let mut refs = Vec::new();
    for n in &names {
        refs.push(cases.input(n, 1));
        if refs.len() == 6 {
            break;
        }
    }
    refs.push(cases.input(&names[names.len() - 1], 0));
    (query, refs)
}

fn options() -> (MatchOptions, proto::MatchOptions) {
    let o = MatchOptions {
        return_indices: true,
        ..MatchOptions::default()
    };
    let p = proto::MatchOptions {
        threshold: Some(o.threshold),
        sinkhorn_iterations: Some(o.sinkhorn_iters as u32),
        return_sampled_indices: true,
        ..Default::default()
    };
    (o, p)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn results_equal_single_matches_in_reference_order() {
    let mut cfg = test_config();
    cfg.workers = Some(2);
    let t = TestServer::start(cfg).await;
    let cases = Cases::load(MODEL);
    let (query, refs) = shortlist(&cases);
    let (opts, popts) = options();
    let mut c = t.client().await;
    let resp = c
        .match_one_to_many(proto::OneToManyRequest {
            id: "loc".into(),
            query: Some(image(&query)),
            references: refs.iter().map(image).collect(),
            options: Some(popts),
        })
        .await
        .expect("one-to-many answers");
    assert_eq!(resp.id, "loc");
    assert_eq!(resp.results.len(), refs.len());
    let model = load_model(MODEL);
    for (k, (r, reference)) in resp.results.iter().zip(&refs).enumerate() {
        assert_eq!(r.id, format!("loc/{k}"));
        let want = model
            .forward(
                &mut Workspace::default(),
                &query.as_input(),
                &reference.as_input(),
                &opts,
            )
            .expect("valid");
        assert_same(&format!("reference {k}"), r, &want);
        let single = c
            .match_pair(proto::MatchRequest {
                id: format!("single/{k}"),
                image0: Some(image(&query)),
                image1: Some(image(reference)),
                options: Some(popts),
            })
            .await
            .expect("single match");
        assert_same(&format!("single {k}"), &single, &want);
    }
    let m = t.scrape().await;
    assert_eq!(
        metric(&m, "makegnn_pairs_computed_total"),
        Some((2 * refs.len()) as f64)
    );
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn invalid_input_is_named_and_nothing_runs() {
    let mut cfg = test_config();
    cfg.limits.max_references = 4;
    let t = TestServer::start(cfg).await;
    let cases = Cases::load(MODEL);
    let (query, refs) = shortlist(&cases);
    let mut c = t.client().await;
    let call =
        |query: Option<proto::Image>, references: Vec<proto::Image>| proto::OneToManyRequest {
            id: "bad".into(),
            query,
            references,
            options: None,
        };
    let mut odd = image(&refs[2]);
    odd.keypoints.push(1.0);
    let mut short = image(&refs[1]);
    short.descriptors = Some(proto::image::Descriptors::F32Le(vec![0; 12]));
    let bad = [
        (call(Some(image(&query)), vec![]), "references"),
        (
            call(Some(image(&query)), refs.iter().map(image).collect()),
            "references",
        ),
        (call(None, vec![image(&refs[0])]), "query"),
        (
            call(
                Some(image(&query)),
                vec![image(&refs[0]), image(&refs[1]), odd],
            ),
            "references[2].keypoints",
        ),
        (
            call(Some(image(&query)), vec![image(&refs[0]), short]),
            "references[1].descriptors",
        ),
    ];
    for (req, field) in bad {
        let err = c.match_one_to_many(req).await.expect_err("invalid");
        assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
        assert!(
            err.message().contains(&format!("invalid {field}")),
            "{field}: {}",
            err.message()
        );
    }
    assert_eq!(t.server.stats().queued, 0);
    let m = t.scrape().await;
    assert_eq!(
        metric(&m, "makegnn_pairs_computed_total").unwrap_or(0.0),
        0.0
    );
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn admission_is_all_or_none() {
    let mut cfg = holding_config(100);
    cfg.limits.max_queued_requests = 4;
    let t = TestServer::start(cfg).await;
    let cases = Cases::load(MODEL);
    let (query, refs) = shortlist(&cases);
    let held = case(&t.model, &cases, "basic", "held", false);
    let mut c = t.client().await;
    let req = held.request.clone();
    let waiting = tokio::spawn(async move { c.match_pair(req).await });
    wait_until("one request queued", || t.server.stats().queued == 1).await;
    // Four pairs need four permits; three are free: nothing of the call may stay queued.
    let mut c = t.client().await;
    let err = c
        .match_one_to_many(proto::OneToManyRequest {
            id: "four".into(),
            query: Some(image(&query)),
            references: refs[..4].iter().map(image).collect(),
            options: None,
        })
        .await
        .expect_err("over capacity");
    assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");
    assert_eq!(t.server.stats().queued, 1);
    // Three fit beside the held one; the drain flushes all of them.
    let mut c3 = t.client().await;
    let three = proto::OneToManyRequest {
        id: "three".into(),
        query: Some(image(&query)),
        references: refs[..3].iter().map(image).collect(),
        options: None,
    };
    let fits = tokio::spawn(async move { c3.match_one_to_many(three).await });
    wait_until("four queued", || t.server.stats().queued == 4).await;
    let report = t.server.shutdown().await;
    assert!(report.clean);
    let r = fits.await.unwrap().expect("three answered");
    assert_eq!(r.results.len(), 3);
    assert_same(
        "held",
        &waiting.await.unwrap().expect("held"),
        &held.expected,
    );
}
