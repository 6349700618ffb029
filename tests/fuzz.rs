//! Fuzzing of the request path: protobuf bytes -> `MatchRequest::decode` -> `decode_request`
//! (validation) -> `Model::forward`, on the tiny fixture model. The target must never panic;
//! input it accepts must produce a well-formed answer (lengths, mutual matches, scores and
//! matchability finite in [0, 1]); input it refuses must get INVALID_ARGUMENT with a message.
//!
//! Inputs come from the committed seed corpus `tests/fuzz/corpus/*.pb` (encoded requests made
//! from the parity fixtures, plus crafted edge cases) through a structure-aware mutator (field
//! values: NaN, infinities, zero and negative sizes, off-image keypoints, odd lengths, wrong
//! descriptor byte counts, random f16 bit patterns, extreme options) followed by byte-level
//! mutations (bit flips, truncation, splices, random insertions), and from raw random bytes.
//!
//! - `cargo test --test fuzz`: proptest runs a fixed number of cases (PROPTEST_CASES overrides).
//! - `MAKEGNN_FUZZ_SECS=60 cargo test --release --test fuzz fuzz_for_a_while -- --nocapture`:
//!   a time-bounded campaign (CI runs it); an input that fails is written to
//!   `target/fuzz-failures/` before the test fails: add it to the corpus once fixed.
//! - `MAKEGNN_WRITE_CORPUS=1 cargo test --test fuzz write_seed_corpus`: rewrites the seeds.
#![cfg(feature = "server")]

mod common;

use common::{load_model, Cases};
use makegnn::client::{image_f16, image_f32, proto};
use makegnn::engine::{MatchOutput, Model, Rng, Workspace};
use makegnn::service::decode_request;
use makegnn::service::Limits;
use proptest::prelude::*;
use prost::Message;
use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::{Duration, Instant};
use tonic::Code;

fn model() -> &'static Model {
    static M: OnceLock<Model> = OnceLock::new();
    M.get_or_init(|| load_model("tiny_makegnn"))
}

/// Tight limits keep every accepted input cheap to compute.
fn limits() -> Limits {
    Limits {
        max_keypoints_per_image: 300,
        ..Limits::default()
    }
}

fn corpus_dir() -> PathBuf {
    common::fixture_dir().join("..").join("fuzz").join("corpus")
}

fn corpus() -> &'static Vec<Vec<u8>> {
    static C: OnceLock<Vec<Vec<u8>>> = OnceLock::new();
    C.get_or_init(|| {
        let mut files: Vec<PathBuf> = std::fs::read_dir(corpus_dir())
            .expect("tests/fuzz/corpus exists")
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "pb"))
            .collect();
        files.sort();
        let seeds: Vec<Vec<u8>> = files
            .iter()
            .map(|p| std::fs::read(p).expect("seed"))
            .collect();
        assert!(seeds.len() >= 10, "seed corpus too small: {}", seeds.len());
        seeds
    })
}

// ------------------------------------------------------------------------------- the target

fn check_output(out: &MatchOutput, m: usize, n: usize) -> Result<(), String> {
    let lens = [
        (out.matches0.len(), m),
        (out.matches1.len(), n),
        (out.scores0.len(), m),
        (out.scores1.len(), n),
        (out.matchability0.len(), m),
        (out.matchability1.len(), n),
    ];
    if lens.iter().any(|(a, b)| a != b) {
        return Err(format!("output lengths {lens:?}"));
    }
    for (i, &j) in out.matches0.iter().enumerate() {
        if j >= 0 && out.matches1.get(j as usize) != Some(&(i as i32)) {
            return Err(format!("match {i} -> {j} is not mutual"));
        }
    }
    for (i, &j) in out.matches1.iter().enumerate() {
        if j >= 0 && out.matches0.get(j as usize) != Some(&(i as i32)) {
            return Err(format!("match {i} <- {j} is not mutual"));
        }
    }
    let unit = |v: &[f32]| v.iter().all(|x| x.is_finite() && (0.0..=1.0).contains(x));
    for (name, v) in [
        ("scores0", &out.scores0),
        ("scores1", &out.scores1),
        ("matchability0", &out.matchability0),
        ("matchability1", &out.matchability1),
    ] {
        if !unit(v) {
            return Err(format!("{name} not finite in [0, 1]"));
        }
    }
    Ok(())
}

/// Where an input ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Outcome {
    Undecodable,
    Refused,
    Computed,
}

/// One input through the whole request path. Err: the property violated (a panic propagates).
fn fuzz_one(ws: &mut Workspace, bytes: &[u8]) -> Result<Outcome, String> {
    let Ok(req) = proto::MatchRequest::decode(bytes) else {
        // tonic answers undecodable messages itself (INTERNAL "failed to decode")
        return Ok(Outcome::Undecodable);
    };
    let model = model();
    match decode_request(model, &limits(), req) {
        Err(e) => {
            let st = e.to_status();
            if st.code() != Code::InvalidArgument || st.message().is_empty() {
                return Err(format!("refused with {:?}: {}", st.code(), st.message()));
            }
            Ok(Outcome::Refused)
        }
        Ok(d) => {
            let [a, b] = &d.images;
            let out = model
                .forward(ws, &a.as_input(), &b.as_input(), &d.options)
                .map_err(|e| format!("validated input refused by the engine: {e}"))?;
            check_output(&out, a.len(), b.len()).map(|()| Outcome::Computed)
        }
    }
}

// ---------------------------------------------------------------------------- the mutator

/// A random element (each fuzz input is a function of its seed: the project's SplitMix64).
fn pick<T: Copy>(r: &mut Rng, v: &[T]) -> T {
    v[r.below(v.len())]
}

const NASTY: [f32; 12] = [
    f32::NAN,
    f32::INFINITY,
    f32::NEG_INFINITY,
    0.0,
    -0.0,
    -1.0,
    1e-30,
    1e30,
    f32::MAX,
    f32::MIN_POSITIVE,
    65504.0,
    1.0,
];

fn mutate_image(r: &mut Rng, im: &mut proto::Image) {
    match r.below(10) {
        0 => im.width = pick(r, &NASTY),
        1 => im.height = pick(r, &NASTY),
        2 if !im.keypoints.is_empty() => {
            let i = r.below(im.keypoints.len());
            im.keypoints[i] = if r.chance(0.5) {
                pick(r, &NASTY)
            } else {
                im.width + 1.0
            };
        }
        3 => {
            // odd length, or a keypoint without a descriptor
            if r.chance(0.5) {
                im.keypoints.push(1.0);
            } else {
                im.keypoints.extend([1.0, 1.0]);
            }
        }
        4 => {
            im.keypoints.clear();
            if r.chance(0.5) {
                im.descriptors = None;
            }
        }
        5 => {
            if let Some(proto::image::Descriptors::F32Le(b) | proto::image::Descriptors::F16Le(b)) =
                im.descriptors.as_mut()
            {
                let cut = r.below(b.len() + 1);
                b.truncate(cut);
            }
        }
        6 => {
            // random bit patterns as f16 descriptors (NaN, infinities, subnormals)
            let n = im.keypoints.len() / 2;
            let len = n * model().config().descriptor_dim * 2;
            let bytes = (0..len).map(|_| r.next_u64() as u8).collect();
            im.descriptors = Some(proto::image::Descriptors::F16Le(bytes));
        }
        7 => {
            let n = im.keypoints.len() / 2;
            im.scores = (0..n + r.below(2)).map(|_| pick(r, &NASTY)).collect();
        }
        8 if !im.keypoints.is_empty() => {
            // every keypoint on one spot (degenerate NMS / normalisation)
            let (x, y) = (im.keypoints[0], im.keypoints.get(1).copied().unwrap_or(0.0));
            for p in im.keypoints.chunks_exact_mut(2) {
                p[0] = x;
                p[1] = y;
            }
        }
        _ => {
            if let Some(proto::image::Descriptors::F32Le(b)) = im.descriptors.as_mut() {
                if b.len() >= 4 {
                    let i = 4 * r.below(b.len() / 4);
                    b[i..i + 4].copy_from_slice(&pick(r, &NASTY).to_le_bytes());
                }
            }
        }
    }
}

fn mutate_request(r: &mut Rng, req: &mut proto::MatchRequest) {
    for _ in 0..1 + r.below(3) {
        match r.below(8) {
            0 | 1 => {
                if let Some(im) = req.image0.as_mut() {
                    mutate_image(r, im)
                }
            }
            2 | 3 => {
                if let Some(im) = req.image1.as_mut() {
                    mutate_image(r, im)
                }
            }
            4 => {
                if r.chance(0.5) {
                    req.image0 = None
                } else {
                    req.image1 = None
                }
            }
            5 => req.id = "x".repeat(pick(r, &[0, 1, 256, 257, 5000])),
            _ => {
                let o = req.options.get_or_insert_with(Default::default);
                match r.below(6) {
                    0 => o.threshold = Some(pick(r, &NASTY)),
                    1 => {
                        o.sinkhorn_iterations =
                            Some(pick(r, &[0, 1, 2, 100, 10_000, 10_001, u32::MAX]))
                    }
                    2 => o.sampling_ratio = Some(pick(r, &NASTY) as f64),
                    3 => o.k = Some(pick(r, &[0, 1, 3, 1000, u32::MAX])),
                    4 => o.sinkhorn_tolerance = Some(pick(r, &NASTY)),
                    _ => o.return_sampled_indices = !o.return_sampled_indices,
                }
            }
        }
    }
}

fn mutate_bytes(r: &mut Rng, b: &mut Vec<u8>, other: &[u8]) {
    for _ in 0..1 + r.below(4) {
        match r.below(5) {
            0 if !b.is_empty() => {
                let i = r.below(b.len());
                b[i] ^= 1 << r.below(8);
            }
            1 => {
                let cut = r.below(b.len() + 1);
                b.truncate(cut);
            }
            2 if !b.is_empty() => {
                let i = r.below(b.len());
                b[i] = r.next_u64() as u8;
            }
            3 => {
                let at = r.below(b.len() + 1);
                let ins: Vec<u8> = (0..1 + r.below(16)).map(|_| r.next_u64() as u8).collect();
                b.splice(at..at, ins);
            }
            _ => {
                // splice a piece of another seed in
                let at = r.below(b.len() + 1);
                let from = r.below(other.len() + 1);
                let len = r.below(other.len() - from + 1).min(256);
                b.splice(at..at, other[from..from + len].iter().copied());
            }
        }
    }
}

/// The fuzz input made from `seed`.
fn input(seed: u64) -> Vec<u8> {
    let seeds = corpus();
    let mut r = Rng::new(seed);
    let base = &seeds[r.below(seeds.len())];
    match r.below(10) {
        0 => (0..r.below(512)).map(|_| r.next_u64() as u8).collect(),
        1..=3 => {
            let mut b = base.clone();
            let other = &seeds[r.below(seeds.len())];
            mutate_bytes(&mut r, &mut b, other);
            b
        }
        _ => {
            let Ok(mut req) = proto::MatchRequest::decode(base.as_slice()) else {
                return base.clone();
            };
            mutate_request(&mut r, &mut req);
            let mut b = req.encode_to_vec();
            if r.chance(0.2) {
                let other = &seeds[r.below(seeds.len())];
                mutate_bytes(&mut r, &mut b, other);
            }
            b
        }
    }
}

fn save_failure(bytes: &[u8], why: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("target")
        .join("fuzz-failures");
    let _ = std::fs::create_dir_all(&dir);
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for &b in bytes {
        h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
    }
    let path = dir.join(format!("failure-{h:016x}.pb"));
    let _ = std::fs::write(&path, bytes);
    let _ = std::fs::write(path.with_extension("txt"), why);
    path
}

/// Run one input; on a violated property or a panic, save the input and fail.
fn run_saving(ws: &mut Workspace, bytes: &[u8]) -> Result<Outcome, String> {
    let res = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| fuzz_one(ws, bytes)));
    let why = match res {
        Ok(Ok(o)) => return Ok(o),
        Ok(Err(why)) => why,
        Err(p) => {
            *ws = Workspace::default();
            let msg = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_default();
            format!("panic: {msg}")
        }
    };
    let path = save_failure(bytes, &why);
    Err(format!("{why} (input saved to {})", path.display()))
}

// ------------------------------------------------------------------------------------ tests

#[test]
fn every_seed_passes_unmutated() {
    let mut ws = Workspace::default();
    let mut accepted = 0;
    for (i, s) in corpus().iter().enumerate() {
        run_saving(&mut ws, s).unwrap_or_else(|e| panic!("seed {i}: {e}"));
        let req = proto::MatchRequest::decode(s.as_slice()).expect("seeds decode");
        accepted += decode_request(model(), &limits(), req).is_ok() as usize;
    }
    assert!(accepted >= 10, "only {accepted} seeds are valid requests");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 1500, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn mutated_requests_never_panic(seed in any::<u64>()) {
        thread_local!(static WS: std::cell::RefCell<Workspace> = Default::default());
        let bytes = input(seed);
        let r = WS.with(|ws| run_saving(&mut ws.borrow_mut(), &bytes));
        prop_assert!(r.is_ok(), "seed {seed}: {}", r.unwrap_err());
    }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..2048)) {
        let r = run_saving(&mut Workspace::default(), &bytes);
        prop_assert!(r.is_ok(), "{}", r.unwrap_err());
    }
}

#[test]
fn fuzz_for_a_while() {
    let secs: f64 = std::env::var("MAKEGNN_FUZZ_SECS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2.0);
    let start_seed: u64 = std::env::var("MAKEGNN_FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(1, |d| d.as_nanos() as u64)
        });
    let t0 = Instant::now();
    let budget = Duration::from_secs_f64(secs);
    let mut ws = Workspace::default();
    let mut n = 0u64;
    let mut counts = [0u64; 3];
    // At least MIN_INPUTS whatever the clock, so that a loaded machine still fuzzes enough
    // inputs for some to reach the engine.
    const MIN_INPUTS: u64 = 100;
    while t0.elapsed() < budget || n < MIN_INPUTS {
        let seed = start_seed.wrapping_add(n);
        let bytes = input(seed);
        match run_saving(&mut ws, &bytes) {
            Ok(o) => counts[o as usize] += 1,
            Err(e) => panic!("MAKEGNN_FUZZ_SEED={seed}: {e}"),
        }
        n += 1;
    }
    eprintln!(
        "fuzz: {n} inputs in {:.1} s from MAKEGNN_FUZZ_SEED={start_seed}, no failure \
         (undecodable {}, refused INVALID_ARGUMENT {}, computed {})",
        t0.elapsed().as_secs_f64(),
        counts[0],
        counts[1],
        counts[2]
    );
    assert!(counts[2] > 0, "no input reached the engine");
}

/// Rewrites the seed corpus from the parity fixtures (run with MAKEGNN_WRITE_CORPUS=1).
#[test]
fn write_seed_corpus() {
    if std::env::var_os("MAKEGNN_WRITE_CORPUS").is_none() {
        return;
    }
    let dir = corpus_dir();
    std::fs::create_dir_all(&dir).expect("corpus dir");
    let cases = Cases::load("tiny_makegnn");
    let lim = limits();
    let mut written = 0;
    for name in &cases.names {
        let (a, b) = (cases.input(name, 0), cases.input(name, 1));
        let most = a.keypoints.len().max(b.keypoints.len()) / 2;
        if most > lim.max_keypoints_per_image {
            continue;
        }
        let o = cases.options(name);
        for f16 in [false, true] {
            let img = if f16 { image_f16 } else { image_f32 };
            let (ia, ib) = (a.as_input(), b.as_input());
            let req = proto::MatchRequest {
                id: format!("{name}-{}", if f16 { "f16" } else { "f32" }),
                image0: Some(img(
                    ia.keypoints,
                    ia.descriptors,
                    ia.scores,
                    ia.width,
                    ia.height,
                )),
                image1: Some(img(
                    ib.keypoints,
                    ib.descriptors,
                    ib.scores,
                    ib.width,
                    ib.height,
                )),
                options: Some(proto::MatchOptions {
                    threshold: Some(o.threshold),
                    sinkhorn_iterations: Some(o.sinkhorn_iters as u32),
                    sampling_ratio: Some(o.ratio),
                    k: o.k.map(|k| k as u32),
                    return_sampled_indices: f16,
                    sinkhorn_tolerance: None,
                    prune_threshold: (o.prune_threshold > 0.0).then_some(o.prune_threshold),
                    exit_confidence: (o.exit_confidence > 0.0).then_some(o.exit_confidence),
                    rescore: None,
                }),
            };
            let path = dir.join(format!("{}.pb", req.id));
            std::fs::write(&path, req.encode_to_vec()).expect("write seed");
            written += 1;
        }
    }
    eprintln!("wrote {written} seeds to {}", dir.display());
}
