//! Call a running `makegnn serve` with one synthetic pair and print the matches, judged against
//! the known answer and against the NN + ratio test on the same descriptors.
//!
//! The descriptors are RootSIFT-like (square roots of L1-normalised non-negative histograms,
//! so unit-norm and non-negative, as the shipped model is trained on). Image 1 is image 0
//! shifted by (+12, +7) pixels with perturbed descriptors, plus a quarter more distractor
//! keypoints, so the correct answer is known: keypoint i of image 0 should match keypoint i of
//! image 1. Works with any model (it asks the server for D).
//!
//!     cargo run --release -- serve &
//!     cargo run --release --example match_pair -- http://127.0.0.1:50051 [keypoints]

use makegnn::client::{image_f32, proto, Client};
use makegnn::engine::Rng;

/// A RootSIFT-like descriptor from a non-negative histogram: sqrt of its L1 normalisation.
fn root(hist: &[f32]) -> Vec<f32> {
    let l1 = hist.iter().sum::<f32>().max(1e-12);
    hist.iter().map(|x| (x / l1).sqrt()).collect()
}

/// A random peaky histogram (most bins small, a few large), like SIFT's gradient histograms.
fn histogram(rng: &mut Rng, dim: usize) -> Vec<f32> {
    (0..dim).map(|_| rng.next_f32().powi(4)).collect()
}

/// NN + ratio test (0.8) of each row of `d0` among the rows of `d1` (unit vectors).
fn ratio_test(d0: &[f32], d1: &[f32], dim: usize) -> Vec<i32> {
    d0.chunks_exact(dim)
        .map(|a| {
            let (mut best, mut second, mut arg) = (f32::INFINITY, f32::INFINITY, -1);
            for (j, b) in d1.chunks_exact(dim).enumerate() {
                let dist: f32 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
                if dist < best {
                    (second, best, arg) = (best, dist, j as i32);
                } else if dist < second {
                    second = dist;
                }
            }
            if best.sqrt() < 0.8 * second.sqrt() {
                arg
            } else {
                -1
            }
        })
        .collect()
}

/// (matched, correct) where keypoint i of image 0 should match keypoint i of image 1.
fn judge(matches0: &[i32]) -> (usize, usize) {
    let matched = matches0.iter().filter(|&&m| m >= 0).count();
    let correct = matches0
        .iter()
        .enumerate()
        .filter(|&(i, &m)| m == i as i32)
        .count();
    (matched, correct)
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let uri = args
        .next()
        .unwrap_or_else(|| "http://127.0.0.1:50051".to_string());
    let n: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(512);
    let mut client = Client::connect(uri.clone()).await?;
    let info = client.model_info().await?;
    let dim = info.descriptor_dim as usize;
    println!(
        "server {uri}: model {} {} (D = {dim}, sha256 {}...)",
        info.name,
        info.version,
        &info.content_sha256[..12.min(info.content_sha256.len())]
    );

    let (w, h) = (640.0f32, 480.0f32);
    let mut rng = Rng::new(42);
    let (mut k0, mut hist0) = (Vec::new(), Vec::new());
    for _ in 0..n {
        k0.extend([rng.next_f32() * (w - 20.0), rng.next_f32() * (h - 20.0)]);
        hist0.push(histogram(&mut rng, dim));
    }
    let d0: Vec<f32> = hist0.iter().flat_map(|hg| root(hg)).collect();
    let extra = n / 4;
    let (mut k1, mut d1) = (Vec::new(), Vec::new());
    for (i, hg) in hist0.iter().enumerate() {
        k1.extend([k0[2 * i] + 12.0, k0[2 * i + 1] + 7.0]);
        // The same histogram seen again: every bin off by up to 80%, plus clutter.
        let seen: Vec<f32> = hg
            .iter()
            .map(|x| x * (0.2 + 1.6 * rng.next_f32()) + 0.15 * rng.next_f32().powi(4))
            .collect();
        d1.extend(root(&seen));
    }
    for _ in 0..extra {
        k1.extend([rng.next_f32() * w, rng.next_f32() * h]);
        d1.extend(root(&histogram(&mut rng, dim)));
    }
    let scores0 = vec![1.0; n];
    let scores1 = vec![1.0; n + extra];
    let request = proto::MatchRequest {
        id: "example-1".into(),
        image0: Some(image_f32(&k0, &d0, Some(&scores0), w, h)),
        image1: Some(image_f32(&k1, &d1, Some(&scores1), w, h)),
        options: None,
    };
    let r = client.match_pair(request).await?;
    let (matched, correct) = judge(&r.matches0);
    let t = r.timing.unwrap_or_default();
    println!(
        "request {}: {matched} of {n} keypoints matched, {correct} correct ({:.1}% precision, \
         {:.1}% recall); {} Sinkhorn iterations; queue {} us, compute {} us, batch of {}",
        r.id,
        100.0 * correct as f64 / matched.max(1) as f64,
        100.0 * correct as f64 / n.max(1) as f64,
        r.sinkhorn_iterations,
        t.queue_us,
        t.compute_us,
        t.batch_size
    );
    let (rm, rc) = judge(&ratio_test(&d0, &d1, dim));
    println!(
        "NN + ratio test 0.8 on the same descriptors: {rm} matched, {rc} correct ({:.1}% \
         precision, {:.1}% recall)",
        100.0 * rc as f64 / rm.max(1) as f64,
        100.0 * rc as f64 / n.max(1) as f64
    );
    for (i, &m) in r.matches0.iter().enumerate().take(5) {
        println!("  kp {i} -> {m} (score {:.3})", r.scores0[i]);
    }
    Ok(())
}
