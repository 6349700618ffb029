//! Image pairs to send: synthetic ones with known correspondences, or features read from a pairs
//! file (written by `makegnn-loadtest export` or `loadtest/extract_features.py`).
//!
//! # Pairs file format (`.mkgp`, version 1)
//!
//! ```text
//! bytes 0..8    b"MKGPAIR1"
//! bytes 8..16   header length H, u64 little endian
//! bytes 16..16+H  header, UTF-8 JSON (below)
//! bytes 16+H..  data section: raw little-endian arrays, at the byte offsets the header names
//! ```
//!
//! ```json
//! {"format": "makegnn-pairs", "version": 1, "dim": 128,
//!  "pairs": [{"id": "synthetic-1024-0",
//!             "image0": {"n": 1024, "width": 640.0, "height": 480.0,
//!                        "keypoints": 0, "descriptors": 8192, "scores": null},
//!             "image1": {...},
//!             "truth": 1056768}]}
//! ```
//!
//! `keypoints` is n x 2 f32 (x, y pixels), `descriptors` n x dim f32 row-major, `scores` n f32 or
//! null, `truth` (or null when unknown) n0 i32: for each keypoint of image 0 the index of its true
//! correspondence in image 1, or -1. Offsets are bytes from the start of the data section.

use makegnn::client::{image_f16, image_f32, proto};
use makegnn::engine::ImageInput;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const MAGIC: &[u8; 8] = b"MKGPAIR1";

#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub keypoints: Vec<f32>,
    pub descriptors: Vec<f32>,
    pub scores: Option<Vec<f32>>,
    pub width: f32,
    pub height: f32,
}

impl Image {
    pub fn len(&self) -> usize {
        self.keypoints.len() / 2
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    pub fn input(&self) -> ImageInput<'_> {
        ImageInput {
            keypoints: &self.keypoints,
            descriptors: &self.descriptors,
            scores: self.scores.as_deref(),
            geometry: None,
            width: self.width,
            height: self.height,
        }
    }

    pub fn to_proto(&self, f16: bool) -> proto::Image {
        let f = if f16 { image_f16 } else { image_f32 };
        f(
            &self.keypoints,
            &self.descriptors,
            self.scores.as_deref(),
            self.width,
            self.height,
        )
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Pair {
    pub id: String,
    pub images: [Image; 2],
    /// For each keypoint of image 0, its true correspondence in image 1 (or -1), when known.
    pub truth: Option<Vec<i32>>,
}

impl Pair {
    /// Keypoints of both images (the size class of a pair is image 0's count).
    pub fn keypoints(&self) -> usize {
        self.images[0].len()
    }

    pub fn to_request(&self, id: String, f16: bool) -> proto::MatchRequest {
        proto::MatchRequest {
            id,
            image0: Some(self.images[0].to_proto(f16)),
            image1: Some(self.images[1].to_proto(f16)),
            options: None,
        }
    }
}

/// Correctness counts of one answer against the truth.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Correctness {
    /// Keypoints of image 0 with a match.
    pub matched: u64,
    /// Matches equal to the true correspondence.
    pub correct: u64,
    /// Keypoints of image 0 that have a true correspondence.
    pub truth: u64,
}

impl Correctness {
    pub fn of(matches0: &[i32], truth: &[i32]) -> Correctness {
        let mut c = Correctness::default();
        for (i, &m) in matches0.iter().enumerate() {
            let t = truth.get(i).copied().unwrap_or(-1);
            c.matched += (m >= 0) as u64;
            c.correct += (m >= 0 && m == t) as u64;
        }
        c.truth = truth.iter().filter(|&&t| t >= 0).count() as u64;
        c
    }

    pub fn add(&mut self, o: Correctness) {
        self.matched += o.matched;
        self.correct += o.correct;
        self.truth += o.truth;
    }

    /// Fraction of returned matches that are correct.
    pub fn precision(&self) -> Option<f64> {
        (self.matched > 0).then(|| self.correct as f64 / self.matched as f64)
    }

    /// Fraction of true correspondences found.
    pub fn recall(&self) -> Option<f64> {
        (self.truth > 0).then(|| self.correct as f64 / self.truth as f64)
    }
}

/// The project's deterministic generator (splitmix64), so every tool builds the same pairs from
/// the same seed.
pub use makegnn::engine::{mix64, Rng};

/// How synthetic pairs are made.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthOptions {
    /// Fraction of image 0's keypoints that reappear in image 1; the rest of image 1 is
    /// distractors, so both images have the same count.
    pub overlap: f64,
    /// Descriptor noise, relative to the descriptor's own values.
    pub noise: f32,
    pub width: f32,
    pub height: f32,
    /// Pixel shift of image 1 (plus up to 1 px of jitter).
    pub shift: (f32, f32),
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            overlap: 0.8,
            noise: 0.15,
            width: 640.0,
            height: 480.0,
            shift: (12.0, 7.0),
        }
    }
}

/// A RootSIFT-like descriptor: non-negative, sqrt of an L1-normalised skewed vector (unit L2).
fn rootsift_like(rng: &mut Rng, dim: usize) -> Vec<f32> {
    let raw: Vec<f32> = (0..dim)
        .map(|_| {
            let u = rng.next_f32();
            u * u * u
        })
        .collect();
    rootsift(raw)
}

fn rootsift(raw: Vec<f32>) -> Vec<f32> {
    let l1 = raw.iter().map(|v| v.abs()).sum::<f32>().max(1e-12);
    raw.into_iter().map(|v| (v.abs() / l1).sqrt()).collect()
}

/// A synthetic pair with `n` keypoints per image: image 1 holds shifted copies (with
/// descriptor noise) of `overlap * n` keypoints of image 0, in shuffled order, plus distractors.
pub fn synthetic_pair(n: usize, dim: usize, seed: u64, o: &SynthOptions) -> Pair {
    let mut rng = Rng::new(mix64(seed.wrapping_add(n as u64 * 1_000_003)));
    let (w, h) = (o.width, o.height);
    let mut k0 = Vec::with_capacity(2 * n);
    let mut d0 = Vec::with_capacity(n * dim);
    for _ in 0..n {
        k0.extend([
            rng.next_f32() * (w - o.shift.0 - 1.0),
            rng.next_f32() * (h - o.shift.1 - 1.0),
        ]);
        d0.extend(rootsift_like(&mut rng, dim));
    }
    let common = ((n as f64 * o.overlap).round() as usize).min(n);
    // Slot of image 1 for each common keypoint: a random permutation.
    let mut slots: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        let j = rng.below(i + 1);
        slots.swap(i, j);
    }
    let mut k1 = vec![0.0f32; 2 * n];
    let mut d1 = vec![0.0f32; n * dim];
    let mut truth = vec![-1i32; n];
    let mut filled = vec![false; n];
    for i in 0..common {
        let s = slots[i];
        k1[2 * s] = (k0[2 * i] + o.shift.0 + rng.next_f32()).min(w);
        k1[2 * s + 1] = (k0[2 * i + 1] + o.shift.1 + rng.next_f32()).min(h);
        // RootSIFT of a perturbed squared descriptor.
        let raw: Vec<f32> = d0[i * dim..(i + 1) * dim]
            .iter()
            .map(|&v| v * v * (1.0 + o.noise * (2.0 * rng.next_f32() - 1.0)))
            .collect();
        d1[s * dim..(s + 1) * dim].copy_from_slice(&rootsift(raw));
        truth[i] = s as i32;
        filled[s] = true;
    }
    for s in 0..n {
        if !filled[s] {
            k1[2 * s] = rng.next_f32() * w;
            k1[2 * s + 1] = rng.next_f32() * h;
            d1[s * dim..(s + 1) * dim].copy_from_slice(&rootsift_like(&mut rng, dim));
        }
    }
    let img = |keypoints, descriptors| Image {
        keypoints,
        descriptors,
        scores: None,
        width: w,
        height: h,
    };
    Pair {
        id: format!("synthetic-{n}-{seed}"),
        images: [img(k0, d0), img(k1, d1)],
        truth: Some(truth),
    }
}

/// Parse `512:1,1024:2,2048:1` (keypoints:weight; a bare count has weight 1).
pub fn parse_mix(s: &str) -> Result<Vec<(usize, u32)>, String> {
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let (n, w) = match part.split_once(':') {
            Some((n, w)) => (n.trim(), w.trim()),
            None => (part, "1"),
        };
        let n: usize = n
            .parse()
            .map_err(|_| format!("`{part}`: `{n}` is not a keypoint count"))?;
        let w: u32 = w
            .parse()
            .map_err(|_| format!("`{part}`: `{w}` is not a weight"))?;
        if w == 0 {
            continue;
        }
        out.push((n, w));
    }
    if out.is_empty() {
        return Err(format!("`{s}`: no size with a positive weight"));
    }
    Ok(out)
}

/// One size class of a set: its pairs and its weight in the mix.
#[derive(Clone, Debug)]
pub struct Group {
    pub keypoints: usize,
    pub weight: u32,
    pub indices: Vec<usize>,
}

/// The pairs a run draws from, and the deterministic order it draws them in.
#[derive(Clone, Debug)]
pub struct PairSet {
    pub dim: usize,
    pub pairs: Vec<Pair>,
    pub groups: Vec<Group>,
    total_weight: u64,
}

impl PairSet {
    /// Group `pairs` by image 0's keypoint count, each size weighted by its number of pairs
    /// (every pair equally likely).
    pub fn new(dim: usize, pairs: Vec<Pair>) -> PairSet {
        let mut groups: Vec<Group> = Vec::new();
        for (i, p) in pairs.iter().enumerate() {
            match groups.iter_mut().find(|g| g.keypoints == p.keypoints()) {
                Some(g) => g.indices.push(i),
                None => groups.push(Group {
                    keypoints: p.keypoints(),
                    weight: 1,
                    indices: vec![i],
                }),
            }
        }
        groups.sort_by_key(|g| g.keypoints);
        for g in &mut groups {
            g.weight = g.indices.len() as u32;
        }
        let total_weight = groups.iter().map(|g| g.weight as u64).sum();
        PairSet {
            dim,
            pairs,
            groups,
            total_weight,
        }
    }

    /// `per_size` synthetic pairs of each size in `mix`.
    pub fn synthetic(
        mix: &[(usize, u32)],
        per_size: usize,
        dim: usize,
        seed: u64,
        o: &SynthOptions,
    ) -> PairSet {
        let mut pairs = Vec::new();
        let mut groups = Vec::new();
        for &(n, weight) in mix {
            let start = pairs.len();
            for k in 0..per_size.max(1) {
                pairs.push(synthetic_pair(n, dim, seed.wrapping_add(k as u64), o));
            }
            groups.push(Group {
                keypoints: n,
                weight,
                indices: (start..pairs.len()).collect(),
            });
        }
        let total_weight = groups.iter().map(|g| g.weight as u64).sum();
        PairSet {
            dim,
            pairs,
            groups,
            total_weight,
        }
    }

    /// Reweight the size classes by a mix (sizes not in the mix get weight 0).
    pub fn reweight(&mut self, mix: &[(usize, u32)]) -> Result<(), String> {
        for g in &mut self.groups {
            g.weight = mix
                .iter()
                .find(|(n, _)| *n == g.keypoints)
                .map_or(0, |m| m.1);
        }
        self.total_weight = self.groups.iter().map(|g| g.weight as u64).sum();
        if self.total_weight == 0 {
            return Err("no pair of the file has a size named in --mix".into());
        }
        Ok(())
    }

    /// The pair of the `seq`-th request: a size class drawn by weight, then a pair of it; a
    /// pure function of `seq`, so the server run and the engine baseline see the same sequence.
    pub fn pick(&self, seq: u64) -> usize {
        let h = mix64(seq.wrapping_mul(0x2545_F491_4F6C_DD1D).wrapping_add(1));
        let mut r = if self.groups.len() > 1 {
            h % self.total_weight.max(1)
        } else {
            0
        };
        let g = self
            .groups
            .iter()
            .find(|g| {
                if r < g.weight as u64 {
                    true
                } else {
                    r -= g.weight as u64;
                    false
                }
            })
            .unwrap_or(&self.groups[0]);
        // Round-robin inside the class, offset so that classes do not move in lockstep.
        g.indices[((seq ^ (h >> 32)) % g.indices.len() as u64) as usize]
    }

    /// A short description, e.g. "1024" or "512:1,1024:2".
    pub fn describe(&self) -> String {
        let live: Vec<&Group> = self.groups.iter().filter(|g| g.weight > 0).collect();
        if live.len() == 1 {
            live[0].keypoints.to_string()
        } else {
            live.iter()
                .map(|g| format!("{}:{}", g.keypoints, g.weight))
                .collect::<Vec<_>>()
                .join(",")
        }
    }
}

#[derive(Serialize, Deserialize)]
struct ImageHeader {
    n: usize,
    width: f32,
    height: f32,
    keypoints: u64,
    descriptors: u64,
    scores: Option<u64>,
}

#[derive(Serialize, Deserialize)]
struct PairHeader {
    id: String,
    image0: ImageHeader,
    image1: ImageHeader,
    truth: Option<u64>,
}

#[derive(Serialize, Deserialize)]
struct FileHeader {
    format: String,
    version: u32,
    dim: usize,
    pairs: Vec<PairHeader>,
}

/// Write pairs in the `.mkgp` format.
pub fn write_pairs(path: &Path, dim: usize, pairs: &[Pair]) -> std::io::Result<()> {
    let mut data: Vec<u8> = Vec::new();
    let put_f32 = |data: &mut Vec<u8>, v: &[f32]| {
        let off = data.len() as u64;
        data.extend(v.iter().flat_map(|x| x.to_le_bytes()));
        off
    };
    let mut headers = Vec::new();
    for p in pairs {
        let img = |data: &mut Vec<u8>, im: &Image| ImageHeader {
            n: im.len(),
            width: im.width,
            height: im.height,
            keypoints: put_f32(data, &im.keypoints),
            descriptors: put_f32(data, &im.descriptors),
            scores: im.scores.as_ref().map(|s| put_f32(data, s)),
        };
        let image0 = img(&mut data, &p.images[0]);
        let image1 = img(&mut data, &p.images[1]);
        let truth = p.truth.as_ref().map(|t| {
            let off = data.len() as u64;
            data.extend(t.iter().flat_map(|x| x.to_le_bytes()));
            off
        });
        headers.push(PairHeader {
            id: p.id.clone(),
            image0,
            image1,
            truth,
        });
    }
    let header = serde_json::to_vec(&FileHeader {
        format: "makegnn-pairs".into(),
        version: 1,
        dim,
        pairs: headers,
    })
    .map_err(std::io::Error::other)?;
    let mut out = Vec::with_capacity(16 + header.len() + data.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(&header);
    out.extend_from_slice(&data);
    std::fs::write(path, out)
}

/// Read a `.mkgp` pairs file: (descriptor dim, pairs).
pub fn read_pairs(path: &Path) -> Result<(usize, Vec<Pair>), String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    parse_pairs(&bytes).map_err(|e| format!("{}: {e}", path.display()))
}

pub fn parse_pairs(bytes: &[u8]) -> Result<(usize, Vec<Pair>), String> {
    if bytes.len() < 16 || &bytes[..8] != MAGIC {
        return Err("not a pairs file (no MKGPAIR1 magic)".into());
    }
    let hlen = u64::from_le_bytes(bytes[8..16].try_into().unwrap_or_default()) as usize;
    let hend = 16usize
        .checked_add(hlen)
        .filter(|&e| e <= bytes.len())
        .ok_or("truncated header")?;
    let header: FileHeader =
        serde_json::from_slice(&bytes[16..hend]).map_err(|e| format!("bad header: {e}"))?;
    if header.version != 1 {
        return Err(format!("unsupported version {}", header.version));
    }
    let data = &bytes[hend..];
    let slice = |off: u64, count: usize| -> Result<&[u8], String> {
        let start = off as usize;
        let end = start
            .checked_add(count * 4)
            .filter(|&e| e <= data.len())
            .ok_or_else(|| format!("array at {off} ({count} values) past the end"))?;
        Ok(&data[start..end])
    };
    let f32s = |off: u64, count: usize| -> Result<Vec<f32>, String> {
        Ok(slice(off, count)?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    };
    let dim = header.dim;
    let img = |h: &ImageHeader| -> Result<Image, String> {
        Ok(Image {
            keypoints: f32s(h.keypoints, 2 * h.n)?,
            descriptors: f32s(h.descriptors, h.n * dim)?,
            scores: h.scores.map(|o| f32s(o, h.n)).transpose()?,
            width: h.width,
            height: h.height,
        })
    };
    let mut pairs = Vec::new();
    for p in &header.pairs {
        let truth = p
            .truth
            .map(|o| {
                slice(o, p.image0.n).map(|b| {
                    b.chunks_exact(4)
                        .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                        .collect()
                })
            })
            .transpose()?;
        pairs.push(Pair {
            id: p.id.clone(),
            images: [img(&p.image0)?, img(&p.image1)?],
            truth,
        });
    }
    Ok((dim, pairs))
}
