//! The Rust engine against the PyTorch reference (train/model.py) on committed fixtures
//! (regenerate with `python train/make_fixtures.py`).
#![allow(clippy::needless_range_loop)]

mod common;

use common::{load_model, Cases};
use makegnn::engine::{Geometry, MatchOptions, MatchOutput, Model, Never, SinkhornKind, Workspace};

fn rel_err(got: &[f32], want: &[f32]) -> f64 {
    assert_eq!(got.len(), want.len());
    let scale = want
        .iter()
        .fold(0.0f64, |m, v| m.max(v.abs() as f64))
        .max(1e-6);
    let diff = got
        .iter()
        .zip(want)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs() as f64));
    diff / scale
}

fn max_abs(got: &[f32], want: &[f32]) -> f64 {
    assert_eq!(got.len(), want.len());
    got.iter()
        .zip(want)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs() as f64))
}

fn run_case(
    model: &Model,
    cases: &Cases,
    case: &str,
    opts: &MatchOptions,
    kind: SinkhornKind,
) -> MatchOutput {
    let (i0, i1) = (cases.input(case, 0), cases.input(case, 1));
    let (a, b) = (i0.as_input(), i1.as_input());
    model.validate_image("image0", &a).unwrap();
    model.validate_image("image1", &b).unwrap();
    let mut ws = Workspace::default();
    model
        .forward_unchecked(&mut ws, &a, &b, opts, kind, &Never)
        .unwrap()
}

/// Whether row `i` or column `j` of the reference plan (log P, (m+1) x (n+1)) has its best two
/// real entries within `eps`.
fn near_tie(lp: &[f32], m: usize, n: usize, i: usize, j: usize, eps: f32) -> bool {
    let gap = |vals: Vec<f32>| {
        let mut v = vals;
        v.sort_by(|a, b| b.total_cmp(a));
        v.len() < 2 || v[0] - v[1] < eps
    };
    let w = n + 1;
    gap((0..n).map(|c| lp[i * w + c]).collect()) || gap((0..m).map(|r| lp[r * w + j]).collect())
}

/// Every case of a fixture model against the reference, with both Sinkhorn implementations;
/// returns how many cases the scaling form handed to the log-domain iteration. With
/// `tie_eps > 0`, a match may differ where the reference's plan has a near-tie (`near_tie`).
fn check_model(name: &str, min_cases: usize, score_tol: f64, tie_eps: f32) -> usize {
    let model = load_model(name);
    let cases = Cases::load(name);
    assert!(cases.names.len() >= min_cases, "{name}: too few cases");
    let mut fell_back = 0;
    for case in &cases.names {
        let mut opts = cases.options(case);
        opts.keep_intermediates = true;
        opts.return_indices = true;
        opts.sinkhorn_tol = 0.0;
        for kind in [SinkhornKind::Scaling, SinkhornKind::LogDomain] {
            let out = run_case(&model, &cases, case, &opts, kind);
            fell_back += (kind == SinkhornKind::Scaling && out.sinkhorn_log_domain) as usize;
            let tag = format!("{name}/{case}/{kind:?}");
            let want_m0: Vec<i32> = cases
                .i64s(&format!("{case}.out.matches0"))
                .iter()
                .map(|&v| v as i32)
                .collect();
            let want_m1: Vec<i32> = cases
                .i64s(&format!("{case}.out.matches1"))
                .iter()
                .map(|&v| v as i32)
                .collect();
            let (mut s0, mut w0) = (
                out.scores0.clone(),
                cases.f32s(&format!("{case}.out.mscores0")),
            );
            let (mut s1, mut w1) = (
                out.scores1.clone(),
                cases.f32s(&format!("{case}.out.mscores1")),
            );
            if tie_eps > 0.0 && out.matches0 != want_m0 {
                // Only where the reference's own plan is a near-tie may f32 rounding decide
                // otherwise; those rows and columns are left out of the score comparison.
                let lp = cases.f32s(&format!("{case}.log_p"));
                let (m, n) = (want_m0.len(), want_m1.len());
                for i in 0..m {
                    let (a, b) = (out.matches0[i], want_m0[i]);
                    if a == b {
                        continue;
                    }
                    for j in [a, b].into_iter().filter(|&j| j >= 0) {
                        assert!(
                            near_tie(&lp, m, n, i, j as usize, tie_eps),
                            "{tag}: row {i} matched {a}, reference {b}, no near-tie"
                        );
                        s1[j as usize] = 0.0;
                        w1[j as usize] = 0.0;
                    }
                    (s0[i], w0[i]) = (0.0, 0.0);
                }
                for j in 0..n {
                    if out.matches1[j] != want_m1[j] {
                        (s1[j], w1[j]) = (0.0, 0.0);
                    }
                }
            } else {
                assert_eq!(out.matches0, want_m0, "{tag}: matches0");
                assert_eq!(out.matches1, want_m1, "{tag}: matches1");
            }
            let e = max_abs(&s0, &w0);
            assert!(e < score_tol, "{tag}: scores0 off by {e}");
            let e = max_abs(&s1, &w1);
            assert!(e < score_tol, "{tag}: scores1 off by {e}");
            let tol_g = if model.config().is_superglue() {
                1e-4
            } else {
                1e-5
            };
            let e = max_abs(
                &out.matchability0,
                &cases.f32s(&format!("{case}.out.gamma0")),
            );
            assert!(e < tol_g, "{tag}: matchability0 off by {e}");
            let e = max_abs(
                &out.matchability1,
                &cases.f32s(&format!("{case}.out.gamma1")),
            );
            assert!(e < tol_g, "{tag}: matchability1 off by {e}");
            let Some(inter) = &out.intermediates else {
                continue; // empty image: nothing computed
            };
            for s in 0..2 {
                let key = format!("{case}.enc{s}");
                let e = rel_err(&inter.enc[s], &cases.f32s(&key));
                assert!(e < 1e-4, "{tag}: {key} off by {e}");
            }
            for (l, feats) in inter.layers.iter().enumerate() {
                for s in 0..2 {
                    let key = format!("{case}.layer{l}.f{s}");
                    if !cases.has(&key) {
                        continue;
                    }
                    let e = rel_err(&feats[s], &cases.f32s(&key));
                    assert!(e < 1e-4, "{tag}: {key} off by {e}");
                }
            }
            for (l, (g, idx)) in inter.gammas.iter().zip(&out.sampled).enumerate() {
                for s in 0..2 {
                    let key = format!("{case}.bcas{l}.gamma{s}");
                    let e = max_abs(&g[s], &cases.f32s(&key));
                    assert!(e < 1e-5, "{tag}: {key} off by {e}");
                    let key = format!("{case}.bcas{l}.idx{s}");
                    let want: Vec<u32> = cases.i64s(&key).iter().map(|&v| v as u32).collect();
                    assert_eq!(idx[s], want, "{tag}: {key}");
                }
            }
            for (l, act) in inter.active.iter().enumerate() {
                for s in 0..2 {
                    let key = format!("{case}.bcas{l}.active{s}");
                    let want: Vec<bool> = cases.i64s(&key).iter().map(|&v| v != 0).collect();
                    assert_eq!(act[s], want, "{tag}: {key}");
                }
            }
            let key = format!("{case}.layers_run");
            if cases.has(&key) {
                let want = cases.i64s(&key)[0] as usize;
                assert_eq!(out.layers_run, want, "{tag}: layers run");
            } else {
                assert_eq!(
                    out.layers_run,
                    model.config().bcas_layers,
                    "{tag}: layers run"
                );
            }
            if cases.prune(case).is_some() {
                assert!(
                    !inter.active.is_empty(),
                    "{tag}: pruning case without pruning"
                );
                let last = &inter.active[inter.active.len() - 1];
                for s in 0..2 {
                    let (mt, sc) = if s == 0 {
                        (&out.matches0, &out.scores0)
                    } else {
                        (&out.matches1, &out.scores1)
                    };
                    for (i, &a) in last[s].iter().enumerate() {
                        assert!(
                            a || (mt[i] == -1 && sc[i] == 0.0),
                            "{tag}: pruned point matched"
                        );
                    }
                    assert!(last[s].iter().any(|&a| !a), "{tag}: nothing pruned");
                }
            }
            if out.matches0.len() > 1000 {
                break; // the 10k case: the log-domain fallback is too slow to run twice here
            }
        }
    }
    fell_back
}

#[test]
fn makegnn_matches_reference() {
    check_model("tiny_makegnn", 10, 1e-4, 0.0);
}

#[test]
fn superglue_config_matches_reference() {
    check_model("tiny_superglue", 10, 1e-4, 0.0);
}

/// Sharp scores (a final projection 7.5x the other fixtures'): the scaling form leaves the f32
/// range and the vectorised log-domain iteration takes over, with the reference's matches.
/// Scores agree to 1e-3: the potentials grow with |Z| (hundreds here), and exp(Z + u + v)
/// keeps f32's absolute precision of such sums, about 1e-4 relative. So sharp a plan is still
/// far from converged after 100 iterations and splits some points evenly between two partners;
/// there (log P within 1e-3 of the runner-up in the reference) either partner is accepted.
#[test]
fn sharp_scores_fall_back_to_the_log_domain_with_the_reference_matches() {
    let fell_back = check_model("tiny_makegnn_sharp", 6, 1e-3, 1e-3);
    assert!(
        fell_back >= 3,
        "only {fell_back} sharp cases left the scaling form"
    );
}

/// Early stopping (the production default) gives the reference's matches.
#[test]
fn early_stopping_keeps_matches() {
    for name in ["tiny_makegnn", "tiny_superglue"] {
        let model = load_model(name);
        let cases = Cases::load(name);
        for case in &cases.names {
            let mut opts = cases.options(case);
            opts.sinkhorn_tol = MatchOptions::default().sinkhorn_tol;
            let out = run_case(&model, &cases, case, &opts, SinkhornKind::Scaling);
            let want: Vec<i32> = cases
                .i64s(&format!("{case}.out.matches0"))
                .iter()
                .map(|&v| v as i32)
                .collect();
            assert_eq!(out.matches0, want, "{name}/{case}");
        }
    }
}

/// Same request, any thread count: bit-identical output.
#[test]
fn bit_identical_across_thread_counts() {
    let model = load_model("tiny_makegnn");
    let cases = Cases::load("tiny_makegnn");
    for case in ["ratio", "unequal", "large"] {
        let opts = MatchOptions {
            return_indices: true,
            ..cases.options(case)
        };
        let mut outs = Vec::new();
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            outs.push(
                pool.install(|| run_case(&model, &cases, case, &opts, SinkhornKind::Scaling)),
            );
        }
        for o in &outs[1..] {
            assert_eq!(o.matches0, outs[0].matches0, "{case}");
            assert_eq!(o.matches1, outs[0].matches1, "{case}");
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&o.scores0), bits(&outs[0].scores0), "{case}");
            assert_eq!(
                bits(&o.matchability0),
                bits(&outs[0].matchability0),
                "{case}"
            );
            assert_eq!(
                bits(&o.matchability1),
                bits(&outs[0].matchability1),
                "{case}"
            );
            assert_eq!(o.sampled, outs[0].sampled, "{case}");
        }
    }
}

/// Geometric-consistency rescoring: whole forwards with SIFT geometry against the reference's
/// network matches rescored by train/rescore.py, and the stage alone on chosen inputs.
#[test]
fn rescoring_matches_reference() {
    let name = "tiny_makegnn_rescored";
    let model = load_model(name);
    let cases = Cases::load(name);
    let r = model.rescorer().expect("the fixture carries a rescorer");
    assert!(cases.names.len() >= 2);
    for case in &cases.names {
        let (i0, i1) = (cases.input(case, 0), cases.input(case, 1));
        let (a, b) = (i0.as_input(), i1.as_input());
        let mut opts = model.default_options();
        opts.sinkhorn_tol = 0.0;
        let t = cases.f32s(&format!("{case}.opt.threshold"))[0];
        if t != r.threshold() {
            (opts.threshold, opts.rescored_threshold) = (t, Some(t));
        }
        assert!(model.rescoring(&a, &b, &opts).unwrap());
        let out = model
            .forward(&mut Workspace::default(), &a, &b, &opts)
            .unwrap();
        assert!(out.rescored, "{case}");
        let want = |k: &str| -> Vec<i32> {
            cases
                .i64s(&format!("{case}.out.{k}"))
                .iter()
                .map(|&v| v as i32)
                .collect()
        };
        assert_eq!(out.matches0, want("matches0"), "{case}: matches0");
        assert_eq!(out.matches1, want("matches1"), "{case}: matches1");
        assert!(out.matches0.iter().any(|&j| j >= 0), "{case}: nothing kept");
        for (got, key) in [(&out.scores0, "mscores0"), (&out.scores1, "mscores1")] {
            let e = max_abs(got, &cases.f32s(&format!("{case}.out.{key}")));
            assert!(e < 1e-5, "{case}: {key} off by {e}");
        }
        // Turned off, the same pair gets the network's matches at its own threshold.
        opts.rescore = Some(false);
        let plain = model
            .forward(&mut Workspace::default(), &a, &b, &opts)
            .unwrap();
        assert!(!plain.rescored);
        assert_ne!(plain.scores0, out.scores0, "{case}");
    }
    let stages = cases.list("stages");
    assert!(stages.len() >= 5);
    for case in &stages {
        let g = |k: &str| cases.f32s(&format!("stage.{case}.{k}"));
        let m0: Vec<i32> = cases
            .i64s(&format!("stage.{case}.matches0"))
            .iter()
            .map(|&v| v as i32)
            .collect();
        let (z0, o0, z1, o1) = (g("sizes0"), g("oris0"), g("sizes1"), g("oris1"));
        let geometry = [
            Geometry {
                sizes: &z0,
                orientations: &o0,
            },
            Geometry {
                sizes: &z1,
                orientations: &o1,
            },
        ];
        let mut p = Vec::new();
        r.rescore(&m0, &g("scores0"), geometry, &mut p);
        let want = g("p");
        let e = max_abs(&p, &want);
        assert!(e < 1e-6, "stage {case}: off by {e}");
        let exact = p.iter().zip(&want).filter(|(a, b)| a == b).count();
        eprintln!("stage {case}: {exact} of {} bit-identical", p.len());
    }
}
