//! Property tests of engine invariants on the tiny fixture models: mutual matches, scores and
//! matchability in [0, 1], exactly k sampled indices, and permutation equivariance.

mod common;

use makegnn::engine::{num_samples, ImageInput, MatchOptions, MatchOutput, Model, Workspace};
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
}
