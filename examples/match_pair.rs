//! Call a running `makegnn serve` with one synthetic pair and print the matches.
//!
//! Image 1 is image 0 shifted by (+12, +7) pixels with slightly perturbed descriptors, plus
//! some distractor keypoints, so the correct answer is known: keypoint i of image 0 should
//! match keypoint i of image 1. Works with any model (it asks the server for D).
//!
//!     cargo run --release -- serve &
//!     cargo run --release --example match_pair -- http://127.0.0.1:50051 [keypoints]

use makegnn::client::{image_f32, proto, Client};

struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32) / ((1u64 << 24) as f32)
    }
}

fn normalize(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
    v.iter_mut().for_each(|x| *x /= n);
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
    let mut rng = Lcg(42);
    let (mut k0, mut d0) = (Vec::new(), Vec::new());
    for _ in 0..n {
        k0.extend([rng.next() * (w - 20.0), rng.next() * (h - 20.0)]);
        let mut d: Vec<f32> = (0..dim).map(|_| rng.next() - 0.5).collect();
        normalize(&mut d);
        d0.extend(d);
    }
    let extra = n / 4;
    let (mut k1, mut d1) = (Vec::new(), Vec::new());
    for i in 0..n {
        k1.extend([k0[2 * i] + 12.0, k0[2 * i + 1] + 7.0]);
        let mut d: Vec<f32> = d0[i * dim..(i + 1) * dim]
            .iter()
            .map(|x| x + 0.05 * (rng.next() - 0.5))
            .collect();
        normalize(&mut d);
        d1.extend(d);
    }
    for _ in 0..extra {
        k1.extend([rng.next() * w, rng.next() * h]);
        let mut d: Vec<f32> = (0..dim).map(|_| rng.next() - 0.5).collect();
        normalize(&mut d);
        d1.extend(d);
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
    let matched = r.matches0.iter().filter(|&&m| m >= 0).count();
    let correct = r
        .matches0
        .iter()
        .enumerate()
        .filter(|&(i, &m)| m == i as i32)
        .count();
    let t = r.timing.unwrap_or_default();
    println!(
        "request {}: {matched} of {n} keypoints matched, {correct} correct; queue {} us, compute {} us, batch of {}",
        r.id, t.queue_us, t.compute_us, t.batch_size
    );
    for (i, &m) in r.matches0.iter().enumerate().take(5) {
        println!("  kp {i} -> {m} (score {:.3})", r.scores0[i]);
    }
    Ok(())
}
