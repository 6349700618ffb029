//! Bilateral Context-Aware Sampling: matchability-weighted global pooling, the
//! context-normalisation matchability predictor, and radius NMS + top-k sampling.

use super::attention::grow;
use super::error::WeightsError;
use super::linalg::{relu, Linear, ROW_CHUNK};
use super::nn::{load_bn, load_linear};
use super::weights::Tensors;
use rayon::prelude::*;

/// InstanceNorm epsilon of the CN units.
pub const CN_EPS: f64 = 1e-3;
/// NMS radius factor sigma.
pub const NMS_SIGMA: f64 = 0.05;

/// One CN unit: InstanceNorm -> BatchNorm (as affine) -> ReLU -> linear.
#[derive(Clone, Debug)]
struct CnUnit {
    scale: Vec<f32>,
    shift: Vec<f32>,
    lin: Linear,
}

/// The matchability predictor of one BCAS layer.
#[derive(Clone, Debug)]
pub struct Predictor {
    dim: usize,
    /// First unit restricted to the F channels. Its input channels D..3D (the pooled vectors)
    /// are constant over points, so InstanceNorm maps them to 0 and their contribution
    /// relu(shift) is folded into the bias at load time.
    first: CnUnit,
    rest: Vec<CnUnit>,
    /// Shortcut weights split over [F | fg_own | fg_other], and its bias.
    sc_f: Vec<f32>,
    sc_own: Vec<f32>,
    sc_other: Vec<f32>,
    sc_b: f32,
}

/// Reusable buffers of the predictor.
#[derive(Default, Debug)]
pub struct PredBufs {
    a: Vec<f32>,
    b: Vec<f32>,
}

impl Predictor {
    pub fn load(t: &mut Tensors, l: usize, dim: usize) -> Result<Self, WeightsError> {
        let chans = [3 * dim, 3 * dim, dim, dim, 1];
        let mut units = Vec::new();
        for u in 0..4 {
            let p = format!("bcas.{l}.pred.cn.{u}");
            let (scale, shift) = load_bn(t, &format!("{p}.bn"), chans[u])?;
            let lin = load_linear(t, &format!("{p}.lin"), chans[u], chans[u + 1])?;
            units.push(CnUnit { scale, shift, lin });
        }
        let sc = load_linear(t, &format!("bcas.{l}.pred.shortcut"), 3 * dim, 1)?;
        let u0 = units.remove(0);
        let (n_in, n_out) = (u0.lin.n_in, u0.lin.n_out);
        let mut w = vec![0.0f32; n_out * dim];
        let mut b = u0.lin.b.clone();
        for o in 0..n_out {
            let row = &u0.lin.w[o * n_in..(o + 1) * n_in];
            w[o * dim..(o + 1) * dim].copy_from_slice(&row[..dim]);
            let mut acc = b[o] as f64;
            for c in dim..n_in {
                acc += row[c] as f64 * u0.shift[c].max(0.0) as f64;
            }
            b[o] = acc as f32;
        }
        let first = CnUnit {
            scale: u0.scale[..dim].to_vec(),
            shift: u0.shift[..dim].to_vec(),
            lin: Linear::new(w, b, dim, n_out),
        };
        Ok(Predictor {
            dim,
            first,
            rest: units,
            sc_f: sc.w[..dim].to_vec(),
            sc_own: sc.w[dim..2 * dim].to_vec(),
            sc_other: sc.w[2 * dim..].to_vec(),
            sc_b: sc.b[0],
        })
    }

    /// gamma[n] for one image from its features `f` and the pooled vectors of both images.
    pub fn forward(
        &self,
        f: &[f32],
        n: usize,
        fg_own: &[f32],
        fg_other: &[f32],
        gamma: &mut [f32],
        bufs: &mut PredBufs,
    ) {
        let dim = self.dim;
        let a = grow(&mut bufs.a, n * 3 * dim);
        let b = grow(&mut bufs.b, n * 3 * dim);
        a[..n * dim].copy_from_slice(&f[..n * dim]);
        norm_affine_relu(
            &mut a[..n * dim],
            n,
            dim,
            &self.first.scale,
            &self.first.shift,
        );
        self.first.lin.apply(&a[..n * dim], n, b);
        let mut cur_is_b = true;
        for u in &self.rest {
            let (src, dst) = if cur_is_b {
                (&mut *b, &mut *a)
            } else {
                (&mut *a, &mut *b)
            };
            norm_affine_relu(
                &mut src[..n * u.lin.n_in],
                n,
                u.lin.n_in,
                &u.scale,
                &u.shift,
            );
            u.lin.apply(&src[..n * u.lin.n_in], n, dst);
            cur_is_b = !cur_is_b;
        }
        let main = if cur_is_b { &b[..n] } else { &a[..n] };
        let dotf = |x: &[f32], y: &[f32]| {
            x.iter()
                .zip(y)
                .map(|(a, b)| *a as f64 * *b as f64)
                .sum::<f64>()
        };
        let c = self.sc_b as f64 + dotf(&self.sc_own, fg_own) + dotf(&self.sc_other, fg_other);
        for i in 0..n {
            let s = dotf(&self.sc_f, &f[i * dim..(i + 1) * dim]) + c;
            let z = main[i] as f64 + s;
            gamma[i] = (1.0 / (1.0 + (-z).exp())) as f32;
        }
    }
}

/// Per-channel InstanceNorm over the `n` rows (biased variance, eps 1e-3), then the BatchNorm
/// affine and ReLU, in place. Statistics are reduced over fixed row chunks in a fixed order.
fn norm_affine_relu(x: &mut [f32], n: usize, c: usize, scale: &[f32], shift: &[f32]) {
    let sums: Vec<Vec<f64>> = x
        .par_chunks(ROW_CHUNK * c)
        .map(|rows| {
            let mut s = vec![0.0f64; c];
            for row in rows.chunks_exact(c) {
                for (a, v) in s.iter_mut().zip(row) {
                    *a += *v as f64;
                }
            }
            s
        })
        .collect();
    let mut mean = vec![0.0f64; c];
    for s in &sums {
        for (m, v) in mean.iter_mut().zip(s) {
            *m += v;
        }
    }
    mean.iter_mut().for_each(|m| *m /= n as f64);
    let sq: Vec<Vec<f64>> = x
        .par_chunks(ROW_CHUNK * c)
        .map(|rows| {
            let mut s = vec![0.0f64; c];
            for row in rows.chunks_exact(c) {
                for ((a, v), m) in s.iter_mut().zip(row).zip(&mean) {
                    let d = *v as f64 - m;
                    *a += d * d;
                }
            }
            s
        })
        .collect();
    let mut var = vec![0.0f64; c];
    for s in &sq {
        for (m, v) in var.iter_mut().zip(s) {
            *m += v;
        }
    }
    // y = relu(((x - mean) / sqrt(var + eps)) * scale + shift) = relu(x * a + b)
    let mut mul = vec![0.0f32; c];
    let mut add = vec![0.0f32; c];
    for ch in 0..c {
        let inv = 1.0 / (var[ch] / n as f64 + CN_EPS).sqrt();
        mul[ch] = (inv * scale[ch] as f64) as f32;
        add[ch] = (shift[ch] as f64 - mean[ch] * inv * scale[ch] as f64) as f32;
    }
    x.par_chunks_mut(ROW_CHUNK * c).for_each(|rows| {
        for row in rows.chunks_exact_mut(c) {
            for ((v, m), a) in row.iter_mut().zip(&mul).zip(&add) {
                *v = *v * m + a;
            }
            relu(row);
        }
    });
}

/// fg = sum_i softmax(gamma)_i F_i (gamma = None: plain mean).
pub fn weighted_pool(f: &[f32], n: usize, dim: usize, gamma: Option<&[f32]>, out: &mut [f32]) {
    let mut acc = vec![0.0f64; dim];
    match gamma {
        None => {
            for row in f[..n * dim].chunks_exact(dim) {
                for (a, v) in acc.iter_mut().zip(row) {
                    *a += *v as f64;
                }
            }
            acc.iter_mut().for_each(|a| *a /= n as f64);
        }
        Some(g) => {
            let m = g[..n].iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
            let mut z = 0.0f64;
            for (row, gi) in f[..n * dim].chunks_exact(dim).zip(g) {
                let w = (*gi as f64 - m).exp();
                z += w;
                for (a, v) in acc.iter_mut().zip(row) {
                    *a += w * *v as f64;
                }
            }
            acc.iter_mut().for_each(|a| *a /= z);
        }
    }
    for (o, a) in out.iter_mut().zip(&acc) {
        *o = *a as f32;
    }
}

/// r = 0.05 * mean over i != j of |p_i - p_j| (float64; 0 when n < 2). Exact pairwise sum,
/// reduced over fixed row chunks in order, so the result does not depend on the thread count.
pub fn nms_radius(p: &[f32], n: usize) -> f64 {
    if n < 2 {
        return 0.0;
    }
    const CH: usize = 128;
    let partial: Vec<f64> = (0..n.div_ceil(CH))
        .into_par_iter()
        .map(|c| {
            let mut s = 0.0f64;
            for i in c * CH..((c + 1) * CH).min(n) {
                let (xi, yi) = (p[2 * i] as f64, p[2 * i + 1] as f64);
                let mut acc = [0.0f64; 4];
                let rest = &p[2 * (i + 1)..2 * n];
                for (t, q) in rest.chunks_exact(2).enumerate() {
                    let dx = xi - q[0] as f64;
                    let dy = yi - q[1] as f64;
                    acc[t & 3] += (dx * dx + dy * dy).sqrt();
                }
                s += (acc[0] + acc[1]) + (acc[2] + acc[3]);
            }
            s
        })
        .collect();
    let total: f64 = partial.iter().sum();
    NMS_SIGMA * 2.0 * total / (n as f64 * (n as f64 - 1.0))
}

/// Reusable buffers of the sampler.
#[derive(Default, Debug)]
pub struct SampleBufs {
    order: Vec<u32>,
    cells: Vec<(i64, i64, u32)>,
    survive: Vec<bool>,
}

/// Radius NMS + top-k with deterministic ties; writes exactly `k` indices into `out`.
///
/// A point survives iff no point ranked before it (higher gamma; ties: lower index) lies strictly
/// within `radius` (squared distances in float64). Survivors in rank order come first, then the
/// suppressed points in rank order.
pub fn sample(
    p: &[f32],
    gamma: &[f32],
    radius: f64,
    k: usize,
    out: &mut Vec<u32>,
    bufs: &mut SampleBufs,
) {
    let n = gamma.len();
    out.clear();
    if n == 0 || k == 0 {
        return;
    }
    let before = |j: usize, i: usize| gamma[j] > gamma[i] || (gamma[j] == gamma[i] && j < i);
    bufs.survive.clear();
    bufs.survive.resize(n, true);
    if radius > 0.0 {
        let r2 = radius * radius;
        // Cell coordinates are clamped far inside i64 so the +-1 neighbourhood below cannot
        // overflow, whatever the (validated but possibly extreme) coordinates and radius.
        const CELL_MAX: f64 = (1u64 << 52) as f64;
        let cell = |v: f32| (v as f64 / radius).floor().clamp(-CELL_MAX, CELL_MAX) as i64;
        bufs.cells.clear();
        bufs.cells
            .extend((0..n).map(|i| (cell(p[2 * i]), cell(p[2 * i + 1]), i as u32)));
        bufs.cells.sort_unstable();
        let cells = &bufs.cells;
        let survive = &mut bufs.survive;
        for &(cx, cy, i) in cells.iter() {
            let i = i as usize;
            let (xi, yi) = (p[2 * i] as f64, p[2 * i + 1] as f64);
            'scan: for gx in cx - 1..=cx + 1 {
                let lo = cells.partition_point(|c| (c.0, c.1) < (gx, cy - 1));
                let hi = cells.partition_point(|c| (c.0, c.1) <= (gx, cy + 1));
                for &(_, _, j) in &cells[lo..hi] {
                    let j = j as usize;
                    if j == i || !before(j, i) {
                        continue;
                    }
                    let dx = xi - p[2 * j] as f64;
                    let dy = yi - p[2 * j + 1] as f64;
                    if dx * dx + dy * dy < r2 {
                        survive[i] = false;
                        break 'scan;
                    }
                }
            }
        }
    }
    bufs.order.clear();
    bufs.order.extend(0..n as u32);
    bufs.order.sort_unstable_by(|&a, &b| {
        gamma[b as usize]
            .total_cmp(&gamma[a as usize])
            .then(a.cmp(&b))
    });
    let survive = &bufs.survive;
    out.extend(
        bufs.order
            .iter()
            .copied()
            .filter(|&i| survive[i as usize])
            .take(k),
    );
    if out.len() < k {
        let need = k - out.len();
        out.extend(
            bufs.order
                .iter()
                .copied()
                .filter(|&i| !survive[i as usize])
                .take(need),
        );
    }
}

/// Pruning after one BCAS layer: clear `alive[i]` for every point with `gamma[i] < threshold`
/// that is not among the top `k` by gamma (descending, ties to the lower index); a pruned point
/// stays pruned. `order` is scratch.
pub fn prune(gamma: &[f32], threshold: f32, k: usize, alive: &mut [bool], order: &mut Vec<u32>) {
    if !gamma.iter().any(|&g| g < threshold) {
        return;
    }
    order.clear();
    order.extend(0..gamma.len() as u32);
    order.sort_unstable_by(|&a, &b| {
        gamma[b as usize]
            .total_cmp(&gamma[a as usize])
            .then(a.cmp(&b))
    });
    for &i in order.iter().skip(k) {
        if gamma[i as usize] < threshold {
            alive[i as usize] = false;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prune_keeps_the_top_k_and_never_revives() {
        let g = [0.1f32, 0.9, 0.05, 0.3, 0.05];
        let mut alive = vec![true; 5];
        let mut order = Vec::new();
        prune(&g, 0.2, 2, &mut alive, &mut order);
        // top 2: points 1 and 3; below 0.2 outside them: 0, 2, 4.
        assert_eq!(alive, vec![false, true, false, true, false]);
        let g = [0.9f32, 0.1, 0.9, 0.9, 0.9];
        prune(&g, 0.2, 2, &mut alive, &mut order);
        assert_eq!(alive, vec![false, false, false, true, false]);
        // Ties at the k-th place go to the lower index.
        let g = [0.1f32, 0.1, 0.1];
        let mut alive = vec![true; 3];
        prune(&g, 0.5, 1, &mut alive, &mut order);
        assert_eq!(alive, vec![true, false, false]);
    }

    #[test]
    fn radius_of_two_points() {
        let p = [0.0f32, 0.0, 3.0, 4.0];
        assert!((nms_radius(&p, 2) - 0.05 * 5.0).abs() < 1e-12);
        assert_eq!(nms_radius(&p[..2], 1), 0.0);
    }

    #[test]
    fn nms_suppresses_weaker_neighbour_and_fills() {
        // Points 0 and 1 are close, 2 is far. gamma: 1 > 0 > 2.
        let p = [0.0f32, 0.0, 0.01, 0.0, 5.0, 5.0];
        let g = [0.5f32, 0.9, 0.1];
        let mut out = Vec::new();
        let mut b = SampleBufs::default();
        sample(&p, &g, 0.1, 2, &mut out, &mut b);
        assert_eq!(out, vec![1, 2]);
        sample(&p, &g, 0.1, 3, &mut out, &mut b);
        assert_eq!(out, vec![1, 2, 0]);
        // Radius 0: no suppression, pure top-k.
        sample(&p, &g, 0.0, 3, &mut out, &mut b);
        assert_eq!(out, vec![1, 0, 2]);
    }

    #[test]
    fn ties_go_to_lower_index() {
        let p = [0.0f32, 0.0, 0.0, 0.0, 0.0, 0.0];
        let g = [0.5f32, 0.5, 0.5];
        let mut out = Vec::new();
        let mut b = SampleBufs::default();
        sample(&p, &g, 0.1, 3, &mut out, &mut b);
        assert_eq!(out, vec![0, 1, 2]);
        sample(&p, &g, 0.1, 1, &mut out, &mut b);
        assert_eq!(out, vec![0]);
    }
}
