//! Engine benchmark: per-pair latency, achieved GFLOP/s, fraction of measured GEMM throughput,
//! stage breakdown and peak heap memory, for the paper config and the SuperGlue config, on 1 and
//! 2 threads. Release build:
//!
//!     cargo bench --bench engine -- [--sizes 512,1024,2048,4096,10000] [--threads 1,2]
//!                                   [--reps 5] [--out docs/bench_engine.md]
//!                                   [--weights weights/makegnn_rootsift.safetensors]
//!
//! Weights are random (PyTorch-style init) at full size: speed does not depend on the values,
//! except through Sinkhorn early stopping, which the table reports (iterations run). With
//! `--weights`, a second table runs that file on the same keypoints with RootSIFT-like and with
//! signed unit descriptors (the latter give sharp scores and Sinkhorn's log-domain path), one
//! thread, and reports the time ratio, then on real RootSIFT features of Oxford graffiti 1 -> 3
//! (`benches/data/graf_rootsift_2048.safetensors`, written by `benches/make_features.py`) with
//! the ratio to the FLOP bound.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use makegnn::engine::{random_weights, Rng};
use makegnn::engine::{
    ImageInput, MatchOptions, Model, ModelConfig, Never, SinkhornKind, Workspace,
};
use std::alloc::{GlobalAlloc, Layout, System};
use std::fmt::Write as _;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

/// Counts live heap bytes and their peak.
struct Counting;
static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(l) };
        if !p.is_null() {
            let now = LIVE.fetch_add(l.size(), Ordering::Relaxed) + l.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) };
        LIVE.fetch_sub(l.size(), Ordering::Relaxed);
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        let q = unsafe { System.realloc(p, l, new) };
        if !q.is_null() {
            if new > l.size() {
                let now = LIVE.fetch_add(new - l.size(), Ordering::Relaxed) + new - l.size();
                PEAK.fetch_max(now, Ordering::Relaxed);
            } else {
                LIVE.fetch_sub(l.size() - new, Ordering::Relaxed);
            }
        }
        q
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// A synthetic pair: B sees a shifted, noisy copy of 70% of A's keypoints.
fn pair(n: usize, dim: usize, seed: u64) -> [(Vec<f32>, Vec<f32>, Vec<f32>); 2] {
    let mut r = Rng::new(seed);
    let kp0: Vec<f32> = (0..n)
        .flat_map(|_| [r.next_f32() * 639.0, r.next_f32() * 479.0])
        .collect();
    let d0: Vec<f32> = (0..n * dim).map(|_| r.next_f32()).collect();
    let mut kp1 = kp0.clone();
    let mut d1 = d0.clone();
    for i in 0..n {
        if i % 10 < 7 {
            kp1[2 * i] = (kp1[2 * i] + 5.0 + r.next_f32()).min(639.0);
            kp1[2 * i + 1] = (kp1[2 * i + 1] - 3.0 + r.next_f32()).max(0.0);
            for v in &mut d1[i * dim..(i + 1) * dim] {
                *v += 0.2 * r.next_f32();
            }
        } else {
            kp1[2 * i] = r.next_f32() * 639.0;
            kp1[2 * i + 1] = r.next_f32() * 479.0;
            for v in &mut d1[i * dim..(i + 1) * dim] {
                *v = r.next_f32();
            }
        }
    }
    let s: Vec<f32> = (0..n).map(|_| r.next_f32()).collect();
    [(kp0, d0, s.clone()), (kp1, d1, s)]
}

/// Descriptors of `n` keypoints: RootSIFT-like (sqrt of L1-normalised peaky non-negative
/// histograms), or signed unit vectors. 70% of image 1's are perturbed copies of image 0's.
fn descriptors(n: usize, dim: usize, signed: bool, seed: u64) -> [Vec<f32>; 2] {
    let mut r = Rng::new(seed.wrapping_add(1 << 32));
    let hist = |r: &mut Rng| -> Vec<f32> {
        (0..dim)
            .map(|_| {
                if signed {
                    r.next_f32() - 0.5
                } else {
                    r.next_f32().powi(4)
                }
            })
            .collect()
    };
    let unit = |v: Vec<f32>| -> Vec<f32> {
        if signed {
            let l2 = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
            v.iter().map(|x| x / l2).collect()
        } else {
            let l1 = v.iter().sum::<f32>().max(1e-12);
            v.iter().map(|x| (x / l1).sqrt()).collect()
        }
    };
    let (mut d0, mut d1) = (Vec::new(), Vec::new());
    for i in 0..n {
        let h = hist(&mut r);
        let seen: Vec<f32> = if i % 10 < 7 {
            h.iter()
                .map(|x| {
                    if signed {
                        x + 0.1 * (r.next_f32() - 0.5)
                    } else {
                        x * (0.7 + 0.6 * r.next_f32())
                    }
                })
                .collect()
        } else {
            hist(&mut r)
        };
        d0.extend(unit(h));
        d1.extend(unit(seen));
    }
    [d0, d1]
}

/// One image's features: keypoints, descriptors, scores, width, height.
type ImageFeatures = (Vec<f32>, Vec<f32>, Vec<f32>, f32, f32);
/// A real pair's features, top `n` per image.
type Features = [ImageFeatures; 2];

/// Median total and matching-stage ms of `reps` forwards after a warm-up, and the last output.
fn timed(
    model: &Model,
    pool: &rayon::ThreadPool,
    a: &ImageInput,
    b: &ImageInput,
    opts: &MatchOptions,
    reps: usize,
) -> (f64, f64, makegnn::engine::MatchOutput) {
    let mut ws = Workspace::default();
    let (mut times, mut matching) = (Vec::new(), Vec::new());
    let mut last = None;
    for _ in 0..reps.max(2) + 1 {
        let t0 = Instant::now();
        let out = pool
            .install(|| model.forward(&mut ws, a, b, opts))
            .expect("forward");
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        matching.push(out.times.matching.as_secs_f64() * 1e3);
        last = Some(out);
    }
    times.remove(0); // warm-up
    matching.remove(0);
    (
        median(&mut times),
        median(&mut matching),
        last.expect("ran"),
    )
}

fn real_features(n: usize) -> Option<Features> {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/benches/data/graf_rootsift_2048.safetensors"
    );
    let bytes = std::fs::read(path).ok()?;
    let st = safetensors::SafeTensors::deserialize(&bytes).ok()?;
    let f32s = |name: &str| -> Option<Vec<f32>> {
        let t = st.tensor(name).ok()?;
        Some(match t.dtype() {
            safetensors::Dtype::F16 => t
                .data()
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            _ => t
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        })
    };
    let mut out: Vec<ImageFeatures> = Vec::new();
    for s in 0..2 {
        let (k, d, sc, size) = (
            f32s(&format!("kpts{s}"))?,
            f32s(&format!("desc{s}"))?,
            f32s(&format!("scores{s}"))?,
            f32s(&format!("size{s}"))?,
        );
        let m = n.min(sc.len());
        let dim = d.len() / sc.len();
        out.push((
            k[..2 * m].to_vec(),
            d[..m * dim].to_vec(),
            sc[..m].to_vec(),
            size[0],
            size[1],
        ));
    }
    let b = out.pop()?;
    let a = out.pop()?;
    Some([a, b])
}

/// The shipped-weights table: per size, RootSIFT-like vs signed descriptors on one thread.
fn descriptor_kinds(path: &str, sizes: &[usize], reps: usize, md: &mut String) {
    let model = match Model::load(path) {
        Ok(m) => m,
        Err(e) => {
            eprintln!("--weights {path}: {e}");
            return;
        }
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    let opts = model.default_options();
    let dim = model.config().descriptor_dim;
    let _ = writeln!(
        md,
        "\n{path} ({}), one thread, default options; the same keypoints with RootSIFT-like and with signed unit descriptors:\n\n| N | descriptors | ms (median) | matching ms | Sinkhorn iterations | log-domain | signed / RootSIFT |\n|---|---|---|---|---|---|---|",
        model.info().version
    );
    for &n in sizes.iter().filter(|&&n| n <= 4096) {
        let p = pair(n, dim, n as u64);
        let mut base = 0.0;
        for signed in [false, true] {
            let d = descriptors(n, dim, signed, n as u64);
            let img = |s: usize| ImageInput {
                keypoints: &p[s].0,
                descriptors: &d[s],
                scores: Some(&p[s].2),
                geometry: None,
                width: 640.0,
                height: 480.0,
            };
            let (a, b) = (img(0), img(1));
            let (ms, matching_ms, out) = timed(&model, &pool, &a, &b, &opts, reps);
            let kind = if signed {
                "signed unit"
            } else {
                "RootSIFT-like"
            };
            let ratio = if signed {
                format!("{:.2}", ms / base)
            } else {
                base = ms;
                String::new()
            };
            eprintln!(
                "weights n={n:5} {kind:13}: {ms:8.1} ms, matching {matching_ms:.1} ms, {} iterations, log-domain {}",
                out.sinkhorn_iterations,
                out.sinkhorn_log_domain
            );
            let _ = writeln!(
                md,
                "| {n} | {kind} | {ms:.1} | {matching_ms:.1} | {} | {} | {ratio} |",
                out.sinkhorn_iterations,
                if out.sinkhorn_log_domain { "yes" } else { "no" }
            );
        }
    }
    let g = gemm_gflops(1, &pool);
    let peak = g.0.max(g.1);
    let _ = writeln!(
        md,
        "\nThe same file on real RootSIFT features (OpenCV SIFT, top N by response) of Oxford graffiti 1 -> 3, one thread; FLOP bound at the GEMM throughput measured in the same run ({peak:.1} GFLOP/s):\n\n| N | ms (median) | matching ms | Sinkhorn iterations | matches | GFLOP | ratio to FLOP bound |\n|---|---|---|---|---|---|---|"
    );
    for &n in sizes.iter().filter(|&&n| n <= 2048) {
        let Some(f) = real_features(n) else {
            eprintln!(
                "no benches/data/graf_rootsift_2048.safetensors: run benches/make_features.py"
            );
            return;
        };
        let img = |s: usize| ImageInput {
            keypoints: &f[s].0,
            descriptors: &f[s].1,
            scores: Some(&f[s].2),
            geometry: None,
            width: f[s].3,
            height: f[s].4,
        };
        let (a, b) = (img(0), img(1));
        let (ms, matching_ms, out) = timed(&model, &pool, &a, &b, &opts, reps);
        let (m0, m1) = (a.len(), b.len());
        let flops = model.flops(m0, m1, &opts, out.sinkhorn_iterations);
        let bound_ms = flops / (peak * 1e6);
        let matches = out.matches0.iter().filter(|&&m| m >= 0).count();
        eprintln!(
            "real graf n={n}: {ms:.1} ms, {} iterations, {matches} matches, {:.2}x FLOP bound",
            out.sinkhorn_iterations,
            ms / bound_ms
        );
        let _ = writeln!(
            md,
            "| {n} | {ms:.1} | {matching_ms:.1} | {} | {matches} | {:.1} | {:.2}x |",
            out.sinkhorn_iterations,
            flops / 1e9,
            ms / bound_ms
        );
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// GEMM throughput in GFLOP/s for the engine's dominant shapes, with `threads` threads, both as
/// one faer-parallel GEMM and as independent single-threaded GEMMs (how the engine runs); the
/// better of the two is the machine's throughput for that shape.
fn gemm_gflops(threads: usize, pool: &rayon::ThreadPool) -> (f64, f64) {
    let shapes = [(2048usize, 128usize, 128usize), (2048, 32, 1024)]; // projection, logits
    let mut best = [0.0f64; 2];
    for (si, &(m, k, n)) in shapes.iter().enumerate() {
        let a = Mat::<f32>::from_fn(m, k, |i, j| ((i * 7 + j * 3) % 13) as f32 * 0.1);
        let b = Mat::<f32>::from_fn(k, n, |i, j| ((i * 5 + j) % 11) as f32 * 0.1);
        let mut cs: Vec<Mat<f32>> = (0..threads).map(|_| Mat::<f32>::zeros(m, n)).collect();
        let flops = 2.0 * (m * n * k) as f64;
        for mode in 0..2 {
            let mut times = Vec::new();
            for _ in 0..15 {
                let t = Instant::now();
                if mode == 0 {
                    let par = if threads == 1 {
                        Par::Seq
                    } else {
                        Par::rayon(threads)
                    };
                    pool.install(|| {
                        matmul(
                            cs[0].as_mut(),
                            Accum::Replace,
                            a.as_ref(),
                            b.as_ref(),
                            1.0f32,
                            par,
                        )
                    });
                    times.push(flops / t.elapsed().as_secs_f64());
                } else {
                    pool.install(|| {
                        use rayon::prelude::*;
                        cs.par_iter_mut().for_each(|c| {
                            matmul(
                                c.as_mut(),
                                Accum::Replace,
                                a.as_ref(),
                                b.as_ref(),
                                1.0f32,
                                Par::Seq,
                            )
                        })
                    });
                    times.push(threads as f64 * flops / t.elapsed().as_secs_f64());
                }
            }
            best[si] = best[si].max(median(&mut times) / 1e9);
        }
    }
    (best[0], best[1])
}

struct Row {
    config: &'static str,
    n: usize,
    threads: usize,
    ms: f64,
    gflop: f64,
    gflops: f64,
    frac: f64,
    peak_mb: f64,
    iters: usize,
    stages: [f64; 5],
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let get = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let list = |s: String| {
        s.split(',')
            .filter_map(|x| x.trim().parse::<usize>().ok())
            .collect::<Vec<_>>()
    };
    let sizes = get("--sizes")
        .map(list)
        .unwrap_or_else(|| vec![512, 1024, 2048, 4096, 10000]);
    let threads = get("--threads").map(list).unwrap_or_else(|| vec![1, 2]);
    let reps: usize = get("--reps").and_then(|s| s.parse().ok()).unwrap_or(5);
    let out_path = get("--out").unwrap_or_else(|| "docs/bench_engine.md".to_string());

    let configs: [(&'static str, ModelConfig); 2] = [
        ("MaKeGNN", ModelConfig::paper()),
        ("SuperGlue", ModelConfig::superglue()),
    ];
    let models: Vec<Model> = configs
        .iter()
        .map(|(_, c)| Model::from_bytes(&random_weights(c, 42)).expect("random weights load"))
        .collect();
    let opts = MatchOptions::default();
    let mut rows: Vec<Row> = Vec::new();
    let mut gemm = Vec::new();
    let mut sink_rows = Vec::new();
    for &t in &threads {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build()
            .expect("pool");
        let g = gemm_gflops(t, &pool);
        eprintln!(
            "threads {t}: GEMM {:.1} GFLOP/s (N x 128 x 128), {:.1} GFLOP/s (N x 32 x 1024)",
            g.0, g.1
        );
        gemm.push((t, g));
        let gi = gemm.len() - 1;
        let first_row = rows.len();
        for (ci, (cname, cfg)) in configs.iter().enumerate() {
            let model = &models[ci];
            for &n in &sizes {
                let p = pair(n, cfg.descriptor_dim, n as u64);
                let img = |s: usize| ImageInput {
                    keypoints: &p[s].0,
                    descriptors: &p[s].1,
                    scores: Some(&p[s].2),
                    geometry: None,
                    width: 640.0,
                    height: 480.0,
                };
                let (a, b) = (img(0), img(1));
                let mut ws = Workspace::default();
                let warm = pool
                    .install(|| model.forward(&mut ws, &a, &b, &opts))
                    .expect("forward");
                let r = if n >= 4096 { reps.min(3) } else { reps };
                let mut times = Vec::new();
                let mut stages = vec![Vec::new(); 5];
                let mut peak = 0usize;
                let mut iters = warm.sinkhorn_iterations;
                for rep in 0..r {
                    // First rep measures peak memory from a cold workspace; later reps reuse it.
                    let mut cold = Workspace::default();
                    let wsr = if rep == 0 { &mut cold } else { &mut ws };
                    let base = LIVE.load(Ordering::Relaxed);
                    PEAK.store(base, Ordering::Relaxed);
                    let t0 = Instant::now();
                    let out = pool
                        .install(|| model.forward(wsr, &a, &b, &opts))
                        .expect("forward");
                    let dt = t0.elapsed().as_secs_f64();
                    if rep == 0 {
                        peak = PEAK.load(Ordering::Relaxed) - base;
                        continue;
                    }
                    times.push(dt);
                    iters = out.sinkhorn_iterations;
                    let s = &out.times;
                    for (k, d) in [s.encoder, s.ica, s.bcas, s.mkaca, s.matching]
                        .iter()
                        .enumerate()
                    {
                        stages[k].push(d.as_secs_f64() * 1e3);
                    }
                }
                let ms = median(&mut times) * 1e3;
                let flops = model.flops(n, n, &opts, iters);
                let gflops = flops / (ms * 1e6);
                let peak_gemm = g.0.max(g.1);
                let mut st = [0.0; 5];
                for k in 0..5 {
                    st[k] = median(&mut stages[k]);
                }
                eprintln!(
                    "{cname:9} n={n:5} t={t}: {ms:9.1} ms  {:8.1} GFLOP  {gflops:6.1} GFLOP/s  {:4.0}% of GEMM  peak {:7.1} MiB  sinkhorn iters {iters}",
                    flops / 1e9,
                    100.0 * gflops / peak_gemm,
                    peak as f64 / (1 << 20) as f64
                );
                rows.push(Row {
                    config: cname,
                    n,
                    threads: t,
                    ms,
                    gflop: flops / 1e9,
                    gflops,
                    frac: gflops / peak_gemm,
                    peak_mb: peak as f64 / (1 << 20) as f64,
                    iters,
                    stages: st,
                });
                if ci == 0 && n == 2048 {
                    // Sinkhorn variants on the same pair: scaling form vs the log-domain loop.
                    let mut o = opts.clone();
                    o.sinkhorn_tol = 0.0;
                    let mut tm = Vec::new();
                    let mut matches = Vec::new();
                    for kind in [SinkhornKind::Scaling, SinkhornKind::LogDomain] {
                        let mut ts = Vec::new();
                        for _ in 0..3 {
                            let out = pool
                                .install(|| {
                                    model.forward_unchecked(&mut ws, &a, &b, &o, kind, &Never)
                                })
                                .expect("never interrupted");
                            ts.push(out.times.matching.as_secs_f64() * 1e3);
                            matches = out.matches0.clone();
                        }
                        tm.push((median(&mut ts), matches.clone()));
                    }
                    let early = pool
                        .install(|| model.forward(&mut ws, &a, &b, &opts))
                        .expect("forward");
                    sink_rows.push((
                        t,
                        tm[0].0,
                        tm[1].0,
                        early.times.matching.as_secs_f64() * 1e3,
                        early.sinkhorn_iterations,
                        tm[0].1 == tm[1].1 && early.matches0 == tm[1].1,
                    ));
                }
            }
        }
        // GEMM throughput is measured before and after this thread count's runs; the better
        // of the two per shape is the baseline, so one noisy moment cannot inflate the ratios.
        let g2 = gemm_gflops(t, &pool);
        eprintln!("threads {t}: GEMM again {:.1} / {:.1} GFLOP/s", g2.0, g2.1);
        let best = (gemm[gi].1 .0.max(g2.0), gemm[gi].1 .1.max(g2.1));
        gemm[gi].1 = best;
        for r in &mut rows[first_row..] {
            r.frac = r.gflops / best.0.max(best.1);
        }
    }
    let mut md = String::new();
    let _ = writeln!(
        md,
        "<!-- written by: cargo bench --bench engine -- {} -->",
        args[1..].join(" ")
    );
    let _ = writeln!(
        md,
        "Machine GEMM throughput, best of a measurement before and after each thread count's runs.\n\n| threads | GEMM N x 128 x 128 (GFLOP/s) | GEMM N x 32 x 1024 (GFLOP/s) |\n|---|---|---|"
    );
    for (t, g) in &gemm {
        let _ = writeln!(md, "| {t} | {:.1} | {:.1} |", g.0, g.1);
    }
    let _ = writeln!(
        md,
        "\n| config | keypoints | threads | median ms | GFLOP | GFLOP/s | of GEMM peak | FLOP-bound ms | ratio to FLOP-bound | peak heap MiB | Sinkhorn iters | encoder / ICA / BCAS / MKACA / matching ms |\n|---|---|---|---|---|---|---|---|---|---|---|---|"
    );
    for r in &rows {
        let g = gemm
            .iter()
            .find(|(t, _)| *t == r.threads)
            .map(|(_, g)| g.0.max(g.1))
            .unwrap_or(1.0);
        let bound_ms = r.gflop / g * 1e3;
        let _ = writeln!(
            md,
            "| {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.0}% | {:.1} | {:.2}x | {:.1} | {} | {:.1} / {:.1} / {:.1} / {:.1} / {:.1} |",
            r.config,
            r.n,
            r.threads,
            r.ms,
            r.gflop,
            r.gflops,
            100.0 * r.frac,
            bound_ms,
            r.ms / bound_ms,
            r.peak_mb,
            r.iters,
            r.stages[0],
            r.stages[1],
            r.stages[2],
            r.stages[3],
            r.stages[4]
        );
    }
    let _ = writeln!(md, "\n| keypoints | threads | MaKeGNN ms | SuperGlue ms | MaKeGNN / SuperGlue time | MaKeGNN MiB | SuperGlue MiB |\n|---|---|---|---|---|---|---|");
    for r in rows.iter().filter(|r| r.config == "MaKeGNN") {
        if let Some(s) = rows
            .iter()
            .find(|s| s.config == "SuperGlue" && s.n == r.n && s.threads == r.threads)
        {
            let _ = writeln!(
                md,
                "| {} | {} | {:.1} | {:.1} | {:.2} | {:.1} | {:.1} |",
                r.n,
                r.threads,
                r.ms,
                s.ms,
                r.ms / s.ms,
                r.peak_mb,
                s.peak_mb
            );
        }
    }
    if !sink_rows.is_empty() {
        let _ = writeln!(md, "\n| Sinkhorn at 2048 x 2048 (paper config) | threads | scaling form, 100 it. (ms) | log-domain, 100 it. (ms) | speed-up | early stop (ms, iterations) | same matches |\n|---|---|---|---|---|---|---|");
        for (t, s, l, e, it, same) in &sink_rows {
            let _ = writeln!(
                md,
                "| matching stage | {t} | {s:.1} | {l:.1} | {:.1}x | {e:.1}, {it} | {same} |",
                l / s
            );
        }
    }
    if let Some(w) = get("--weights") {
        descriptor_kinds(&w, &sizes, reps, &mut md);
    }
    if let Err(e) = std::fs::write(&out_path, &md) {
        eprintln!("cannot write {out_path}: {e}");
    }
    println!("{md}");
}
