//! Optimal matching: final projection, dustbin-augmented score matrix, Sinkhorn, and mutual
//! nearest-neighbour extraction with a threshold.
//!
//! Sinkhorn runs in the scaling (exp) domain: with K_ij = exp(Z_ij - max_j Z_ij) stored in place
//! of Z, one iteration is one fused pass over K (row dot product for the row scale, then the
//! scaled row accumulated into per-chunk column sums), so the (M+1) x (N+1) matrix is read once
//! per iteration. It is exactly the log-domain algorithm of MODEL.md, reparametrised
//! (a_i = exp(u_i + r_i), b_j = exp(v_j)). It stops early once every row marginal is within
//! `sinkhorn_tol`; if any scale leaves the f32 range (an underflowed column, say) it falls back
//! to the log-domain iteration on a recomputed Z.

use super::attention::grow;
use super::error::WeightsError;
use super::linalg::{gemm_nt, Linear};
use super::nn::load_linear;
use super::simd;
use super::weights::Tensors;
use rayon::prelude::*;

/// Rows per Sinkhorn task; column sums are reduced over these fixed chunks in order.
const SROWS: usize = 64;
/// Columns per task of the column reduction.
const SCOLS: usize = 1024;

#[derive(Clone, Debug)]
pub struct Matcher {
    /// Final projection with D^(-1/4) folded in, so that mA . mB = S.
    proj: Linear,
    pub bin_score: f32,
}

/// Reusable buffers of the matching stage.
#[derive(Default, Debug)]
pub struct SinkBufs {
    md: [Vec<f32>; 2],
    k: Vec<f32>,
    rmax: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
    partial: Vec<f32>,
    pidx: Vec<u32>,
    err: Vec<f32>,
}

/// The result of matching.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Assignment {
    pub matches0: Vec<i32>,
    pub matches1: Vec<i32>,
    pub scores0: Vec<f32>,
    pub scores1: Vec<f32>,
    /// 1 - P(dustbin) per keypoint (used as matchability by the SuperGlue config).
    pub assigned0: Vec<f32>,
    pub assigned1: Vec<f32>,
    /// Iterations actually run.
    pub iterations: usize,
    /// Whether the log-domain fallback ran.
    pub log_domain: bool,
}

/// Which Sinkhorn implementation to use (the log-domain one is the reference and the fallback).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SinkhornKind {
    Scaling,
    LogDomain,
}

impl Matcher {
    pub fn load(t: &mut Tensors, dim: usize) -> Result<Self, WeightsError> {
        let mut proj = load_linear(t, "final_proj", dim, dim)?;
        proj.scale((dim as f32).powf(-0.25));
        let bin = t.take("bin_score", &[1])?;
        Ok(Matcher {
            proj,
            bin_score: bin[0],
        })
    }

    pub fn flops(&self, m: usize, n: usize, iters: usize) -> f64 {
        let d = self.proj.n_in as f64;
        let cells = (m as f64 + 1.0) * (n as f64 + 1.0);
        2.0 * (m + n) as f64 * d * d + 2.0 * m as f64 * n as f64 * d + 4.0 * cells * iters as f64
    }

    /// Fill `k` with Z (or K = exp(Z - rowmax) when `exp` is set, rowmax into `rmax`).
    fn scores(
        &self,
        md0: &[f32],
        md1: &[f32],
        m: usize,
        n: usize,
        k: &mut [f32],
        rmax: &mut [f32],
        exp: bool,
    ) {
        let dim = self.proj.n_out;
        let w = n + 1;
        let z = self.bin_score;
        k.par_chunks_mut(SROWS * w)
            .zip(rmax.par_chunks_mut(SROWS))
            .enumerate()
            .for_each(|(c, (kc, rc))| {
                let r0 = c * SROWS;
                let nr = kc.len() / w;
                let real = nr.min(m.saturating_sub(r0));
                gemm_nt(kc, w, &md0[r0 * dim..], dim, md1, dim, real, n, dim, false);
                for r in 0..nr {
                    let row = &mut kc[r * w..(r + 1) * w];
                    if r < real {
                        row[n] = z;
                    } else {
                        row.fill(z);
                    }
                    if exp {
                        let mx = simd::max(row);
                        simd::exp_shift_sum(row, mx);
                        rc[r] = mx;
                    } else {
                        rc[r] = 0.0;
                    }
                }
            });
    }

    /// Match two images' final features (`f0`: m x D, `f1`: n x D), m, n >= 1.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        f0: &[f32],
        m: usize,
        f1: &[f32],
        n: usize,
        iters: usize,
        tol: f32,
        threshold: f32,
        kind: SinkhornKind,
        bufs: &mut SinkBufs,
    ) -> Assignment {
        let dim = self.proj.n_out;
        let [b0, b1] = &mut bufs.md;
        let md0 = grow(b0, m * dim);
        self.proj.apply(f0, m, md0);
        let md1 = grow(b1, n * dim);
        self.proj.apply(f1, n, md1);
        let (h, w) = (m + 1, n + 1);
        let kmat = grow(&mut bufs.k, h * w);
        let rmax = grow(&mut bufs.rmax, h);
        let nchunks = h.div_ceil(SROWS);
        let norm = -((m + n) as f64).ln();
        let mut log_domain = kind == SinkhornKind::LogDomain;
        let mut done = 0;
        if !log_domain {
            self.scores(md0, md1, m, n, kmat, rmax, true);
            let a = grow(&mut bufs.a, h);
            let b = grow(&mut bufs.b, w);
            let partial = grow(&mut bufs.partial, nchunks * w);
            let err = grow(&mut bufs.err, nchunks);
            match sinkhorn_scaling(kmat, m, n, iters, tol, a, b, partial, err) {
                Some(t) => done = t,
                None => log_domain = true,
            }
        }
        if log_domain {
            self.scores(md0, md1, m, n, kmat, rmax, false);
            let u = grow(&mut bufs.a, h);
            let v = grow(&mut bufs.b, w);
            let partial = grow(&mut bufs.partial, 2 * nchunks * w);
            sinkhorn_log(kmat, m, n, iters, u, v, partial);
            done = iters;
        }
        let partial = grow(&mut bufs.partial, nchunks * w);
        let pidx = &mut bufs.pidx;
        if pidx.len() < nchunks * w {
            pidx.resize(nchunks * w, 0);
        }
        let (a, b) = (&bufs.a[..h], &bufs.b[..w]);
        let mut out = if log_domain {
            // log P = Z + u + v - norm.
            let pidx = &mut pidx[..nchunks * w];
            let prob = |i: usize, j: usize, z: f32| ((z + a[i] + b[j]) as f64 - norm).exp() as f32;
            extract(
                kmat,
                m,
                n,
                partial,
                pidx,
                threshold,
                |_, j, z| z + b[j],
                |i, _, z| z + a[i],
                prob,
            )
        } else {
            let s = (m + n) as f32;
            extract(
                kmat,
                m,
                n,
                partial,
                &mut pidx[..nchunks * w],
                threshold,
                |_, j, kv| kv * b[j],
                |i, _, kv| kv * a[i],
                |i, j, kv| kv * a[i] * b[j] * s,
            )
        };
        out.iterations = done;
        out.log_domain = log_domain;
        out
    }
}

/// Scaling-form Sinkhorn. Returns the iterations run, or None when a scale left the f32 range.
#[allow(clippy::too_many_arguments)]
fn sinkhorn_scaling(
    k: &[f32],
    m: usize,
    n: usize,
    iters: usize,
    tol: f32,
    a: &mut [f32],
    b: &mut [f32],
    partial: &mut [f32],
    err: &mut [f32],
) -> Option<usize> {
    let (h, w) = (m + 1, n + 1);
    let mn = (m + n) as f32;
    let mu = |i: usize| if i < m { 1.0 / mn } else { n as f32 / mn };
    let nu = |j: usize| if j < n { 1.0 / mn } else { m as f32 / mn };
    b.fill(1.0);
    a.fill(0.0);
    for t in 0..iters {
        let bref: &[f32] = b;
        partial
            .par_chunks_mut(w)
            .zip(a.par_chunks_mut(SROWS))
            .zip(err.par_iter_mut())
            .enumerate()
            .for_each(|(c, ((pc, ac), ec))| {
                let r0 = c * SROWS;
                let mut worst = 0.0f32;
                for (r, ai) in ac.iter_mut().enumerate() {
                    let i = r0 + r;
                    let row = &k[i * w..(i + 1) * w];
                    let s = simd::dot(row, bref);
                    let target = mu(i);
                    if t > 0 {
                        worst = worst.max(((*ai * s - target) / target).abs());
                    }
                    *ai = target / s;
                    if r == 0 {
                        for (p, kv) in pc.iter_mut().zip(row) {
                            *p = *ai * kv;
                        }
                    } else {
                        simd::axpy(pc, *ai, row);
                    }
                }
                *ec = if t > 0 { worst } else { f32::INFINITY };
            });
        let nch = h.div_ceil(SROWS);
        let pref: &[f32] = partial;
        b.par_chunks_mut(SCOLS).enumerate().for_each(|(c, bc)| {
            let j0 = c * SCOLS;
            for (jj, bj) in bc.iter_mut().enumerate() {
                let j = j0 + jj;
                let mut s = 0.0f32;
                for ch in 0..nch {
                    s += pref[ch * w + j];
                }
                *bj = nu(j) / s;
            }
        });
        let ok = a.iter().chain(b.iter()).all(|v| v.is_finite() && *v > 0.0);
        if !ok {
            return None;
        }
        let worst = err.iter().copied().fold(0.0f32, f32::max);
        if tol > 0.0 && worst < tol {
            return Some(t + 1);
        }
    }
    Some(iters)
}

/// Log-domain Sinkhorn on Z (the reference algorithm; used as the fallback): u, v potentials.
fn sinkhorn_log(
    z: &[f32],
    m: usize,
    n: usize,
    iters: usize,
    u: &mut [f32],
    v: &mut [f32],
    partial: &mut [f32],
) {
    let (h, w) = (m + 1, n + 1);
    let norm = -((m + n) as f64).ln();
    let log_mu = |i: usize| if i < m { norm } else { (n as f64).ln() + norm } as f32;
    let log_nu = |j: usize| if j < n { norm } else { (m as f64).ln() + norm } as f32;
    u.fill(0.0);
    v.fill(0.0);
    let nch = h.div_ceil(SROWS);
    let (pmax, psum) = partial.split_at_mut(nch * w);
    for _ in 0..iters {
        let vref: &[f32] = v;
        u.par_chunks_mut(SROWS).enumerate().for_each(|(c, uc)| {
            let mut tmp = vec![0.0f32; w];
            for (r, ui) in uc.iter_mut().enumerate() {
                let i = c * SROWS + r;
                for (t, (zv, vv)) in tmp.iter_mut().zip(z[i * w..(i + 1) * w].iter().zip(vref)) {
                    *t = zv + vv;
                }
                let mx = simd::max(&tmp);
                let s = simd::exp_shift_sum(&mut tmp, mx);
                *ui = log_mu(i) - (mx + s.ln());
            }
        });
        let uref: &[f32] = u;
        pmax.par_chunks_mut(w)
            .zip(psum.par_chunks_mut(w))
            .enumerate()
            .for_each(|(c, (pm, ps))| {
                pm.fill(f32::NEG_INFINITY);
                ps.fill(0.0);
                for i in c * SROWS..((c + 1) * SROWS).min(h) {
                    for j in 0..w {
                        let x = z[i * w + j] + uref[i];
                        if x > pm[j] {
                            ps[j] = ps[j] * simd::exp_scalar(pm[j] - x) + 1.0;
                            pm[j] = x;
                        } else {
                            ps[j] += simd::exp_scalar(x - pm[j]);
                        }
                    }
                }
            });
        for (j, vj) in v.iter_mut().enumerate() {
            let mut mx = f32::NEG_INFINITY;
            for c in 0..nch {
                mx = mx.max(pmax[c * w + j]);
            }
            let mut s = 0.0f32;
            for c in 0..nch {
                s += psum[c * w + j] * simd::exp_scalar(pmax[c * w + j] - mx);
            }
            *vj = log_nu(j) - (mx + s.ln());
        }
    }
}

/// Mutual nearest neighbours over the real rows/columns of the plan.
/// `row_val(i, j, x)` orders a row, `col_val(i, j, x)` a column (both monotone in log P there),
/// `prob(i, j, x)` gives the normalised plan entry exp(log P_ij); `x` is the stored matrix entry.
#[allow(clippy::too_many_arguments)]
fn extract(
    x: &[f32],
    m: usize,
    n: usize,
    pmax: &mut [f32],
    pidx: &mut [u32],
    threshold: f32,
    row_val: impl Fn(usize, usize, f32) -> f32 + Sync,
    col_val: impl Fn(usize, usize, f32) -> f32 + Sync,
    prob: impl Fn(usize, usize, f32) -> f32 + Sync,
) -> Assignment {
    let w = n + 1;
    let nch = m.div_ceil(SROWS);
    // Row argmax (first index on ties).
    let mut idx0 = vec![0u32; m];
    idx0.par_chunks_mut(SROWS).enumerate().for_each(|(c, ic)| {
        for (r, o) in ic.iter_mut().enumerate() {
            let i = c * SROWS + r;
            let row = &x[i * w..i * w + n];
            let mut best = f32::NEG_INFINITY;
            let mut bi = 0;
            for (j, v) in row.iter().enumerate() {
                let val = row_val(i, j, *v);
                if val > best {
                    best = val;
                    bi = j;
                }
            }
            *o = bi as u32;
        }
    });
    // Column argmax: per-chunk partials, reduced in chunk order with strict '>' (first index).
    pmax[..nch * w]
        .par_chunks_mut(w)
        .zip(pidx[..nch * w].par_chunks_mut(w))
        .enumerate()
        .for_each(|(c, (pm, pi))| {
            pm.fill(f32::NEG_INFINITY);
            for i in c * SROWS..((c + 1) * SROWS).min(m) {
                for j in 0..n {
                    let val = col_val(i, j, x[i * w + j]);
                    if val > pm[j] {
                        pm[j] = val;
                        pi[j] = i as u32;
                    }
                }
            }
        });
    let mut idx1 = vec![0u32; n];
    for (j, o) in idx1.iter_mut().enumerate() {
        let mut best = f32::NEG_INFINITY;
        for c in 0..nch {
            if pmax[c * w + j] > best {
                best = pmax[c * w + j];
                *o = pidx[c * w + j];
            }
        }
    }
    let mut out = Assignment {
        matches0: vec![-1; m],
        matches1: vec![-1; n],
        scores0: vec![0.0; m],
        scores1: vec![0.0; n],
        assigned0: (0..m).map(|i| 1.0 - prob(i, n, x[i * w + n])).collect(),
        assigned1: (0..n).map(|j| 1.0 - prob(m, j, x[m * w + j])).collect(),
        iterations: 0,
        log_domain: false,
    };
    let mut valid0 = vec![false; m];
    for i in 0..m {
        let j = idx0[i] as usize;
        if idx1[j] as usize == i {
            let s = prob(i, j, x[i * w + j]);
            if s > threshold {
                valid0[i] = true;
                out.matches0[i] = j as i32;
                out.scores0[i] = s;
            }
        }
    }
    for j in 0..n {
        let i = idx1[j] as usize;
        if idx0[i] as usize == j && valid0[i] {
            out.matches1[j] = i as i32;
            out.scores1[j] = out.scores0[i];
        }
    }
    out
}
