//! Property tests of engine invariants on the tiny fixture models: mutual matches, scores and
//! matchability in [0, 1], exactly k sampled indices, permutation equivariance, and rescoring
//! that only ever keeps the network's own candidates.

mod common;

use makegnn::engine::{
    num_samples, Geometry, ImageInput, MatchOptions, MatchOutput, Model, Workspace,
};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};
use std::sync::OnceLock;

fn model() -> &'static Model {
    static M: OnceLock<Model> = OnceLock::new();
    M.get_or_init(|| common::load_model("tiny_makegnn"))
}

#[derive(Clone, Debug)]
struct Image {
    kpts: Vec<f32>,
    desc: Vec<f32>,
}

fn image(max_n: usize) -> impl Strategy<Value = Image> {
    (0..=max_n).prop_flat_map(|n| {
        (
            prop::collection::vec(0.0f32..640.0, 2 * n),
            prop::collection::vec(-1.0f32..1.0, 32 * n),
        )
            .prop_map(|(mut kpts, desc)| {
                for p in kpts.chunks_exact_mut(2) {
                    p[1] *= 0.75; // y within the 480-pixel height
                }
                Image { kpts, desc }
            })
    })
}

/// Two images of one scene: B sees A's keypoints shifted by a few pixels, with perturbed
/// descriptors, in reverse order (so the network finds matches to rescore).
fn related_pair(max_n: usize) -> impl Strategy<Value = (Image, Image)> {
    (image(max_n), -8.0f32..8.0, 0.0f32..0.3).prop_map(|(a, shift, noise)| {
        let n = a.kpts.len() / 2;
        let mut kpts = Vec::with_capacity(2 * n);
        let mut desc = Vec::with_capacity(32 * n);
        for i in (0..n).rev() {
            kpts.push((a.kpts[2 * i] + shift).clamp(0.0, 640.0));
            kpts.push((a.kpts[2 * i + 1] - shift).clamp(0.0, 480.0));
            for (c, &v) in a.desc[32 * i..32 * (i + 1)].iter().enumerate() {
                let wobble = if (i + c) % 2 == 0 { noise } else { -noise };
                desc.push(v + wobble);
            }
        }
        (a, Image { kpts, desc })
    })
}

fn run(a: &Image, b: &Image, opts: &MatchOptions) -> MatchOutput {
    fn img(x: &Image) -> ImageInput<'_> {
        ImageInput {
            keypoints: &x.kpts,
            descriptors: &x.desc,
            scores: None,
            geometry: None,
            width: 640.0,
            height: 480.0,
        }
    }
    let mut ws = Workspace::default();
    model()
        .forward(&mut ws, &img(a), &img(b), opts)
        .expect("valid input")
}

fn config() -> Config {
    Config {
        cases: 48,
        rng_seed: RngSeed::Fixed(20261214),
        ..Config::default()
    }
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn outputs_are_consistent(a in image(48), b in image(48), k in prop::option::of(1usize..12), thr in 0.0f32..0.5) {
        let opts = MatchOptions { k, threshold: thr, return_indices: true, ..MatchOptions::default() };
        let out = run(&a, &b, &opts);
        let (m, n) = (a.kpts.len() / 2, b.kpts.len() / 2);
        prop_assert_eq!(out.matches0.len(), m);
        prop_assert_eq!(out.matches1.len(), n);
        for (i, &j) in out.matches0.iter().enumerate() {
            if j >= 0 {
                prop_assert_eq!(out.matches1[j as usize], i as i32, "matches are mutual");
                prop_assert!(out.scores0[i] > thr && out.scores0[i] <= 1.0 + 1e-5);
                prop_assert_eq!(out.scores1[j as usize], out.scores0[i]);
            } else {
                prop_assert_eq!(out.scores0[i], 0.0);
            }
        }
        prop_assert_eq!(out.matches1.iter().filter(|&&j| j >= 0).count(), out.matches0.iter().filter(|&&j| j >= 0).count());
        for g in out.matchability0.iter().chain(&out.matchability1) {
            prop_assert!((0.0..=1.0).contains(g));
        }
        if m > 0 && n > 0 {
            prop_assert_eq!(out.sampled.len(), model().config().bcas_layers);
            for layer in &out.sampled {
                let want = [num_samples(m, opts.ratio, k), num_samples(n, opts.ratio, k)];
                for s in 0..2 {
                    prop_assert_eq!(layer[s].len(), want[s], "exactly k indices");
                    let mut u = layer[s].clone();
                    u.sort_unstable();
                    u.dedup();
                    prop_assert_eq!(u.len(), want[s], "indices distinct");
                }
            }
        }
    }

    #[test]
    fn permuting_keypoints_permutes_the_output(a in image(40), b in image(40), seed in any::<u64>()) {
        let m = a.kpts.len() / 2;
        // A permutation of A's keypoints (Fisher-Yates).
        let mut perm: Vec<usize> = (0..m).collect();
        let mut rng = makegnn::engine::Rng::new(seed);
        for i in (1..m).rev() {
            perm.swap(i, rng.below(i + 1));
        }
        let pa = Image {
            kpts: perm.iter().flat_map(|&i| [a.kpts[2 * i], a.kpts[2 * i + 1]]).collect(),
            desc: perm.iter().flat_map(|&i| a.desc[32 * i..32 * (i + 1)].to_vec()).collect(),
        };
        let opts = MatchOptions { k: Some(6), ..MatchOptions::default() };
        let base = run(&a, &b, &opts);
        let out = run(&pa, &b, &opts);
        for (new_i, &old_i) in perm.iter().enumerate() {
            prop_assert_eq!(out.matches0[new_i], base.matches0[old_i]);
            prop_assert!((out.matchability0[new_i] - base.matchability0[old_i]).abs() < 1e-5);
            prop_assert!((out.scores0[new_i] - base.scores0[old_i]).abs() < 1e-4);
        }
        for (j, &i) in out.matches1.iter().enumerate() {
            let want = base.matches1[j];
            prop_assert_eq!(if i >= 0 { perm[i as usize] as i32 } else { -1 }, want);
        }
    }

    #[test]
    fn rescoring_keeps_a_subset_of_the_candidates(
        (a, b) in related_pair(40),
        geo in prop::collection::vec((0.5f32..40.0, -20.0f32..20.0), 80),
        thr in prop::option::of(0.0f32..1.0),
    ) {
        static RESCORED: OnceLock<Model> = OnceLock::new();
        let model = RESCORED.get_or_init(|| common::load_model("tiny_makegnn_rescored"));
        let r = model.rescorer().expect("fixture rescorer");
        let (m, n) = (a.kpts.len() / 2, b.kpts.len() / 2);
        let (z0, o0): (Vec<f32>, Vec<f32>) = geo[..m].iter().copied().unzip();
        let (z1, o1): (Vec<f32>, Vec<f32>) = geo[40..40 + n].iter().copied().unzip();
        fn img<'a>(x: &'a Image, z: &'a [f32], o: &'a [f32], g: bool) -> ImageInput<'a> {
            ImageInput {
                keypoints: &x.kpts,
                descriptors: &x.desc,
                scores: None,
                geometry: g.then_some(Geometry { sizes: z, orientations: o }),
                width: 640.0,
                height: 480.0,
            }
        }
        let mut opts = model.default_options();
        opts.rescored_threshold = thr;
        let mut ws = Workspace::default();
        let (ga, gb) = (img(&a, &z0, &o0, true), img(&b, &z1, &o1, true));
        let out = model.forward(&mut ws, &ga, &gb, &opts).expect("valid input");
        prop_assert!(out.rescored);
        // The candidates: the network's mutual matches above the rescorer's floor.
        let plain = MatchOptions { threshold: r.floor(), rescore: Some(false), ..opts.clone() };
        let cand = model
            .forward(&mut ws, &img(&a, &z0, &o0, false), &img(&b, &z1, &o1, false), &plain)
            .expect("valid input");
        let t = thr.unwrap_or(r.threshold());
        for (i, &j) in out.matches0.iter().enumerate() {
            if j >= 0 {
                prop_assert_eq!(cand.matches0[i], j, "a kept match is a candidate");
                prop_assert_eq!(out.matches1[j as usize], i as i32);
                prop_assert!(out.scores0[i] > t && out.scores0[i] <= 1.0);
                prop_assert_eq!(out.scores1[j as usize], out.scores0[i]);
            } else {
                prop_assert_eq!(out.scores0[i], 0.0);
            }
        }
        prop_assert_eq!(
            out.matches1.iter().filter(|&&j| j >= 0).count(),
            out.matches0.iter().filter(|&&j| j >= 0).count()
        );
        prop_assert_eq!(&out.matchability0, &cand.matchability0);
    }
}
