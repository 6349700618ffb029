//! Optimal matching: final projection, dustbin-augmented score matrix, Sinkhorn, and mutual
//! nearest-neighbour extraction with a threshold.
//!
//! Sinkhorn first runs in the scaling (exp) domain: with K_ij = exp(Z_ij - max_j Z_ij) stored in
//! place of Z, one iteration is one fused pass over K (row dot product for the row scale, then
//! the scaled row accumulated into per-chunk column sums), so the (M+1) x (N+1) matrix is read
//! once per iteration. It is exactly the log-domain algorithm of docs/model.md, reparametrised
//! (a_i = exp(u_i + r_i), b_j = exp(v_j)). When a scale leaves the f32 range (a column whose
//! every entry underflows: sharp scores, signed descriptors) it switches to the log-domain
//! iteration on a recomputed Z, vectorised the same way (row and column log-sum-exps with the
//! SIMD exp, two exps per entry per iteration). Both stop early once every row marginal is
//! within `sinkhorn_tol`, and both poll the caller's [`Interrupt`] once per iteration.

use super::attention::grow;
use super::config::EXIT_POINT_CONFIDENCE;
use super::error::{EngineError, WeightsError};
use super::interrupt::Interrupt;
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
    /// Rows and columns with an entry (a match or the dustbin) >= EXIT_POINT_CONFIDENCE.
    pub confident: usize,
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
    #[allow(clippy::too_many_arguments)]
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

    /// Match two images' final features (`f0`: m x D, `f1`: n x D), m, n >= 1: [`prepare`],
    /// [`run`] to `iters`, [`assignment`].
    ///
    /// [`prepare`]: Matcher::prepare
    /// [`run`]: Matcher::run
    /// [`assignment`]: Matcher::assignment
    #[cfg(test)]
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
        stop: &dyn Interrupt,
    ) -> Result<Assignment, EngineError> {
        let mut plan = self.prepare(f0, m, f1, n, kind, bufs);
        self.run(&mut plan, iters, tol, bufs, stop)?;
        Ok(self.assignment(&plan, threshold, bufs))
    }

    /// Project both images' features and fill the score matrix (in `bufs`); no Sinkhorn
    /// iteration has run yet.
    pub fn prepare(
        &self,
        f0: &[f32],
        m: usize,
        f1: &[f32],
        n: usize,
        kind: SinkhornKind,
        bufs: &mut SinkBufs,
    ) -> Plan {
        let dim = self.proj.n_out;
        let [b0, b1] = &mut bufs.md;
        let md0 = grow(b0, m * dim);
        self.proj.apply(f0, m, md0);
        let md1 = grow(b1, n * dim);
        self.proj.apply(f1, n, md1);
        let log_domain = kind == SinkhornKind::LogDomain;
        let kmat = grow(&mut bufs.k, (m + 1) * (n + 1));
        let rmax = grow(&mut bufs.rmax, m + 1);
        self.scores(md0, md1, m, n, kmat, rmax, !log_domain);
        Plan {
            m,
            n,
            log_domain,
            done: 0,
            settled: false,
        }
    }

    /// Continue the plan's Sinkhorn up to `iters` iterations in all (or until every row
    /// marginal is within `tol`). Running to t1 and then on to t2 gives bit for bit what one run
    /// to t2 gives. When the scaling form leaves the f32 range, the log-domain form restarts
    /// from the first iteration, as a single run would.
    pub fn run(
        &self,
        plan: &mut Plan,
        iters: usize,
        tol: f32,
        bufs: &mut SinkBufs,
        stop: &dyn Interrupt,
    ) -> Result<(), EngineError> {
        if plan.settled || plan.done >= iters {
            return Ok(());
        }
        let (m, n) = (plan.m, plan.n);
        let (h, w) = (m + 1, n + 1);
        let nchunks = h.div_ceil(SROWS);
        if !plan.log_domain {
            let a = grow(&mut bufs.a, h);
            let b = grow(&mut bufs.b, w);
            let partial = grow(&mut bufs.partial, nchunks * w);
            let err = grow(&mut bufs.err, nchunks);
            let k = &bufs.k[..h * w];
            match sinkhorn_scaling(k, m, n, plan.done, iters, tol, a, b, partial, err, stop) {
                Outcome::Ran { to, converged } => {
                    plan.done = to;
                    plan.settled = converged;
                    return Ok(());
                }
                Outcome::OutOfRange => {
                    plan.log_domain = true;
                    plan.done = 0;
                    let dim = self.proj.n_out;
                    let [b0, b1] = &bufs.md;
                    let kmat = grow(&mut bufs.k, h * w);
                    let rmax = grow(&mut bufs.rmax, h);
                    self.scores(&b0[..m * dim], &b1[..n * dim], m, n, kmat, rmax, false);
                }
                Outcome::Interrupted => return Err(EngineError::Interrupted),
            }
        }
        let u = grow(&mut bufs.a, h);
        let v = grow(&mut bufs.b, w);
        let partial = grow(&mut bufs.partial, 2 * (nchunks + 1) * w);
        let err = grow(&mut bufs.err, nchunks);
        let z = &bufs.k[..h * w];
        let (to, converged) =
            sinkhorn_log(z, m, n, plan.done, iters, tol, u, v, partial, err, stop)?;
        plan.done = to;
        plan.settled = converged;
        Ok(())
    }

    /// The mutual matches above `threshold` of the plan as it stands (see [`extract`]).
    pub fn assignment(&self, plan: &Plan, threshold: f32, bufs: &mut SinkBufs) -> Assignment {
        let (m, n) = (plan.m, plan.n);
        let (h, w) = (m + 1, n + 1);
        let nchunks = h.div_ceil(SROWS);
        let partial = grow(&mut bufs.partial, nchunks * w);
        let pidx = &mut bufs.pidx;
        if pidx.len() < nchunks * w {
            pidx.resize(nchunks * w, 0);
        }
        let pidx = &mut pidx[..nchunks * w];
        let kmat = &bufs.k[..h * w];
        let (a, b) = (&bufs.a[..h], &bufs.b[..w]);
        let norm = -((m + n) as f64).ln();
        let mut out = if plan.log_domain {
            // log P = Z + u + v - norm.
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
                pidx,
                threshold,
                |_, j, kv| kv * b[j],
                |i, _, kv| kv * a[i],
                |i, j, kv| kv * a[i] * b[j] * s,
            )
        };
        out.iterations = plan.done;
        out.log_domain = plan.log_domain;
        out
    }
}

/// A pair's optimal matching in progress ([`Matcher::prepare`]): its score matrix lives in the
/// [`SinkBufs`] it was prepared in, and Sinkhorn has run `done` iterations there.
#[derive(Clone, Copy, Debug)]
pub struct Plan {
    m: usize,
    n: usize,
    log_domain: bool,
    done: usize,
    /// Stopped at the tolerance: more iterations would not run.
    settled: bool,
}

/// An assignment over the active points of a pruned pair (`active[s]`: their indices in image s,
/// ascending) as one over all `n[s]` points: pruned points unmatched, with score and assigned
/// mass 0.
pub fn scatter(local: Assignment, active: [&[u32]; 2], n: [usize; 2]) -> Assignment {
    let mut out = Assignment {
        matches0: vec![-1; n[0]],
        matches1: vec![-1; n[1]],
        scores0: vec![0.0; n[0]],
        scores1: vec![0.0; n[1]],
        assigned0: vec![0.0; n[0]],
        assigned1: vec![0.0; n[1]],
        iterations: local.iterations,
        log_domain: local.log_domain,
        confident: local.confident,
    };
    let sides = [
        (&local.matches0, &local.scores0, &local.assigned0),
        (&local.matches1, &local.scores1, &local.assigned1),
    ];
    for (s, (lm, ls, la)) in sides.into_iter().enumerate() {
        let (own, other) = (active[s], active[1 - s]);
        let (mt, sc, asg) = if s == 0 {
            (&mut out.matches0, &mut out.scores0, &mut out.assigned0)
        } else {
            (&mut out.matches1, &mut out.scores1, &mut out.assigned1)
        };
        for (r, &i) in own.iter().enumerate() {
            let i = i as usize;
            mt[i] = usize::try_from(lm[r]).map_or(-1, |j| other[j] as i32);
            sc[i] = ls[r];
            asg[i] = la[r];
        }
    }
    out
}

/// The stopping rule of both Sinkhorn forms: every chunk's worst relative row-marginal error
/// (before this iteration's row update) is below `tol` (0: never stop early).
fn converged(err: &[f32], tol: f32) -> bool {
    tol > 0.0 && err.iter().copied().fold(0.0f32, f32::max) < tol
}

/// How the scaling-form loop ended.
enum Outcome {
    /// Ran up to iteration `to` (of all the plan's runs), stopping early at the tolerance when
    /// `converged`.
    Ran { to: usize, converged: bool },
    /// A scale left the f32 range.
    OutOfRange,
    /// The caller's interrupt fired.
    Interrupted,
}

/// Scaling-form Sinkhorn, iterations `start..iters`, `start` < `iters` (from `a`, `b` as
/// iteration `start` left them; `start` = 0 initialises them).
#[allow(clippy::too_many_arguments)]
fn sinkhorn_scaling(
    k: &[f32],
    m: usize,
    n: usize,
    start: usize,
    iters: usize,
    tol: f32,
    a: &mut [f32],
    b: &mut [f32],
    partial: &mut [f32],
    err: &mut [f32],
    stop: &dyn Interrupt,
) -> Outcome {
    let (h, w) = (m + 1, n + 1);
    let mn = (m + n) as f32;
    let mu = |i: usize| if i < m { 1.0 / mn } else { n as f32 / mn };
    let nu = |j: usize| if j < n { 1.0 / mn } else { m as f32 / mn };
    if start == 0 {
        b.fill(1.0);
        a.fill(0.0);
    }
    for t in start..iters {
        if stop.interrupted() {
            return Outcome::Interrupted;
        }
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
            return Outcome::OutOfRange;
        }
        if converged(err, tol) {
            return Outcome::Ran {
                to: t + 1,
                converged: true,
            };
        }
    }
    Outcome::Ran {
        to: iters,
        converged: false,
    }
}

/// Log-domain Sinkhorn on Z (the reference algorithm; used when the scaling form leaves the f32
/// range): u, v potentials. Row pass: u_i = log mu_i - LSE_j(Z_ij + v_j), read-only SIMD
/// max and exp-sum per row. Column pass: per chunk of `SROWS` rows a running column max, then
/// the column exp-sums at that max; the chunks' partial (max, sum) pairs are combined in chunk
/// order at the common max. The stopping rule is the scaling form's: the relative error of the
/// row marginals before a row update, |exp(u_old - u_new) - 1|, below `tol`.
#[allow(clippy::too_many_arguments)]
fn sinkhorn_log(
    z: &[f32],
    m: usize,
    n: usize,
    start: usize,
    iters: usize,
    tol: f32,
    u: &mut [f32],
    v: &mut [f32],
    partial: &mut [f32],
    err: &mut [f32],
    stop: &dyn Interrupt,
) -> Result<(usize, bool), EngineError> {
    let (h, w) = (m + 1, n + 1);
    let norm = -((m + n) as f64).ln();
    let log_mu = |i: usize| if i < m { norm } else { (n as f64).ln() + norm } as f32;
    let log_nu = |j: usize| if j < n { norm } else { (m as f64).ln() + norm } as f32;
    if start == 0 {
        u.fill(0.0);
        v.fill(0.0);
    }
    let nch = h.div_ceil(SROWS);
    let (pmax, rest) = partial.split_at_mut(nch * w);
    let (psum, rest) = rest.split_at_mut(nch * w);
    let (cmax, csum) = rest.split_at_mut(w);
    let csum = &mut csum[..w];
    for t in start..iters {
        if stop.interrupted() {
            return Err(EngineError::Interrupted);
        }
        let vref: &[f32] = v;
        u.par_chunks_mut(SROWS)
            .zip(err.par_iter_mut())
            .enumerate()
            .for_each(|(c, (uc, ec))| {
                let mut worst = 0.0f32;
                for (r, ui) in uc.iter_mut().enumerate() {
                    let i = c * SROWS + r;
                    let row = &z[i * w..(i + 1) * w];
                    let mx = simd::max_of_sum(row, vref);
                    let s = simd::exp_sum_of_sum(row, vref, mx);
                    let new = log_mu(i) - (mx + s.ln());
                    if t > 0 {
                        worst = worst.max(((*ui - new).exp() - 1.0).abs());
                    }
                    *ui = new;
                }
                *ec = if t > 0 { worst } else { f32::INFINITY };
            });
        let uref: &[f32] = u;
        pmax.par_chunks_mut(w)
            .zip(psum.par_chunks_mut(w))
            .enumerate()
            .for_each(|(c, (pm, ps))| {
                let rows = c * SROWS..((c + 1) * SROWS).min(h);
                pm.fill(f32::NEG_INFINITY);
                for i in rows.clone() {
                    simd::max_acc(pm, &z[i * w..(i + 1) * w], uref[i]);
                }
                ps.fill(0.0);
                for i in rows {
                    simd::exp_acc(ps, &z[i * w..(i + 1) * w], uref[i], pm);
                }
            });
        let (pm, ps): (&[f32], &[f32]) = (pmax, psum);
        v.par_chunks_mut(SCOLS)
            .zip(cmax.par_chunks_mut(SCOLS))
            .zip(csum.par_chunks_mut(SCOLS))
            .enumerate()
            .for_each(|(c, ((vc, mx), s))| {
                let cols = c * SCOLS..c * SCOLS + vc.len();
                mx.copy_from_slice(&pm[cols.clone()]);
                for ch in 1..nch {
                    simd::max_acc(mx, &pm[ch * w + cols.start..ch * w + cols.end], 0.0);
                }
                s.fill(0.0);
                for ch in 0..nch {
                    let r = ch * w + cols.start..ch * w + cols.end;
                    simd::scaled_exp_acc(s, &ps[r.clone()], &pm[r], mx);
                }
                for (jj, vj) in vc.iter_mut().enumerate() {
                    *vj = log_nu(cols.start + jj) - (mx[jj] + s[jj].ln());
                }
            });
        if converged(err, tol) {
            return Ok((t + 1, true));
        }
    }
    Ok((iters, false))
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
        confident: 0,
    };
    let sure = |p: f32| p >= EXIT_POINT_CONFIDENCE;
    out.confident = (0..m)
        .filter(|&i| {
            let j = idx0[i] as usize;
            sure(prob(i, j, x[i * w + j])) || sure(prob(i, n, x[i * w + n]))
        })
        .count()
        + (0..n)
            .filter(|&j| {
                let i = idx1[j] as usize;
                sure(prob(i, j, x[i * w + j])) || sure(prob(m, j, x[m * w + j]))
            })
            .count();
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::interrupt::Never;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// Features whose scores Z = f0 . f1 span about +-`spread` (signed, like non-RootSIFT
    /// descriptors), from the project's generator.
    fn features(rows: usize, dim: usize, spread: f32, seed: u64) -> Vec<f32> {
        let mut rng = crate::engine::Rng::new(seed);
        (0..rows * dim)
            .map(|_| (rng.next_f32() - 0.5) * (spread / dim as f32).sqrt() * 3.4)
            .collect()
    }

    /// Sharp signed scores (Z spread over about +-300 and more): beyond the scaling form's f32
    /// range for these sizes and seeds, as scores of signed descriptors under a sharp final
    /// projection are.
    fn sharp(m: usize, n: usize, dim: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
        (
            features(m, dim, 1000.0, seed),
            features(n, dim, 1000.0, seed + 1),
        )
    }

    fn matcher(dim: usize, bin: f32) -> Matcher {
        let mut w = vec![0.0f32; dim * dim];
        for i in 0..dim {
            w[i * dim + i] = 1.0;
        }
        Matcher {
            proj: Linear::new(w, vec![0.0; dim], dim, dim),
            bin_score: bin,
        }
    }

    /// f64 log-domain Sinkhorn (docs/model.md), `iters` full iterations: log P.
    fn reference(
        f0: &[f32],
        f1: &[f32],
        m: usize,
        n: usize,
        dim: usize,
        bin: f64,
        iters: usize,
    ) -> Vec<f64> {
        let (h, w) = (m + 1, n + 1);
        let mut z = vec![bin; h * w];
        for i in 0..m {
            for j in 0..n {
                z[i * w + j] = (0..dim)
                    .map(|c| f0[i * dim + c] as f64 * f1[j * dim + c] as f64)
                    .sum();
            }
        }
        let norm = -((m + n) as f64).ln();
        let lmu = |i: usize| if i < m { norm } else { (n as f64).ln() + norm };
        let lnu = |j: usize| if j < n { norm } else { (m as f64).ln() + norm };
        let lse = |xs: &mut dyn Iterator<Item = f64>| {
            let v: Vec<f64> = xs.collect();
            let mx = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            mx + v.iter().map(|x| (x - mx).exp()).sum::<f64>().ln()
        };
        let (mut u, mut v) = (vec![0.0f64; h], vec![0.0f64; w]);
        for _ in 0..iters {
            for i in 0..h {
                u[i] = lmu(i) - lse(&mut (0..w).map(|j| z[i * w + j] + v[j]));
            }
            for j in 0..w {
                v[j] = lnu(j) - lse(&mut (0..h).map(|i| z[i * w + j] + u[i]));
            }
        }
        (0..h * w)
            .map(|k| z[k] + u[k / w] + v[k % w] - norm)
            .collect()
    }

    /// Mutual argmax of the reference plan over the real rows and columns (first index on
    /// ties), with P; `None` where the row's or its column's best two entries are within 1e-3
    /// in log P (a near-tie that f32 may break either way).
    fn reference_matches(lp: &[f64], m: usize, n: usize) -> Vec<Option<(i32, f64)>> {
        let w = n + 1;
        let top2 = |it: &mut dyn Iterator<Item = (usize, f64)>| {
            let (mut best, mut bi, mut second) = (f64::NEG_INFINITY, 0, f64::NEG_INFINITY);
            for (k, x) in it {
                if x > best {
                    (second, best, bi) = (best, x, k);
                } else if x > second {
                    second = x;
                }
            }
            (bi, best - second < 1e-3)
        };
        (0..m)
            .map(|i| {
                let (j, row_tie) = top2(&mut (0..n).map(|j| (j, lp[i * w + j])));
                let (ci, col_tie) = top2(&mut (0..m).map(|r| (r, lp[r * w + j])));
                if row_tie || col_tie {
                    None
                } else if ci == i {
                    Some((j as i32, lp[i * w + j].exp()))
                } else {
                    Some((-1, 0.0))
                }
            })
            .collect()
    }

    #[allow(clippy::too_many_arguments)]
    fn run(
        mt: &Matcher,
        f0: &[f32],
        f1: &[f32],
        m: usize,
        n: usize,
        iters: usize,
        tol: f32,
        kind: SinkhornKind,
    ) -> Assignment {
        let mut bufs = SinkBufs::default();
        mt.forward(f0, m, f1, n, iters, tol, 0.0, kind, &mut bufs, &Never)
            .unwrap()
    }

    fn assert_matches_reference(asg: &Assignment, want: &[Option<(i32, f64)>], tag: &str) {
        let clear = want.iter().filter(|w| w.is_some()).count();
        assert!(
            clear * 10 >= want.len() * 8,
            "{tag}: {clear} of {} rows without near-ties",
            want.len()
        );
        for (i, w) in want.iter().enumerate() {
            let Some((j, p)) = w else { continue };
            assert_eq!(asg.matches0[i], *j, "{tag}: row {i}");
            assert!(
                (asg.scores0[i] as f64 - p).abs() < 2e-4 * p.max(1.0),
                "{tag}: row {i}: {} vs {p}",
                asg.scores0[i]
            );
        }
    }

    #[test]
    fn sharp_signed_scores_take_the_log_domain_and_match_the_reference() {
        let (m, n, dim) = (70, 90, 16);
        let (f0, f1) = sharp(m, n, dim, 2);
        let mt = matcher(dim, 1.0);
        let asg = run(&mt, &f0, &f1, m, n, 100, 0.0, SinkhornKind::Scaling);
        assert!(
            asg.log_domain,
            "these scores leave the scaling form's f32 range"
        );
        assert_eq!(asg.iterations, 100);
        let want = reference_matches(&reference(&f0, &f1, m, n, dim, 1.0, 100), m, n);
        assert!(
            want.iter()
                .filter(|w| w.is_some_and(|(j, _)| j >= 0))
                .count()
                > 10
        );
        assert_matches_reference(&asg, &want, "sharp");
    }

    /// A plan run to t1 and then on to t2 is bit for bit a plan run to t2 at once, in both
    /// forms, across the fallback to the log domain and across a stop at the tolerance.
    #[test]
    fn a_plan_run_in_two_parts_is_the_plan_run_at_once() {
        let (m, n, dim) = (130, 75, 32);
        let smooth = (features(m, dim, 8.0, 3), features(n, dim, 8.0, 4));
        let (sm, sn) = (70, 90);
        let sharp = sharp(sm, sn, 16, 2);
        let cases = [
            (&smooth, m, n, dim, SinkhornKind::Scaling, 0.0),
            (&smooth, m, n, dim, SinkhornKind::LogDomain, 0.0),
            (&smooth, m, n, dim, SinkhornKind::Scaling, 1e-3),
            (&smooth, m, n, dim, SinkhornKind::LogDomain, 1e-3),
            (&sharp, sm, sn, 16, SinkhornKind::Scaling, 0.0),
        ];
        for (c, ((f0, f1), m, n, dim, kind, tol)) in cases.into_iter().enumerate() {
            let mt = matcher(dim, 0.5);
            let once = run(&mt, f0, f1, m, n, 60, tol, kind);
            for t1 in [1, 5, 20, 59, 60] {
                let mut bufs = SinkBufs::default();
                let mut plan = mt.prepare(f0, m, f1, n, kind, &mut bufs);
                mt.run(&mut plan, t1, tol, &mut bufs, &Never).unwrap();
                let first = mt.assignment(&plan, 0.0, &mut bufs);
                assert!(first.iterations <= t1, "case {c}");
                mt.run(&mut plan, 60, tol, &mut bufs, &Never).unwrap();
                let twice = mt.assignment(&plan, 0.0, &mut bufs);
                assert_eq!(twice, once, "case {c}, first part {t1}");
            }
            if tol > 0.0 {
                assert!(once.iterations < 60, "case {c} stops at the tolerance");
            }
        }
    }

    #[test]
    fn both_forms_agree_where_the_scaling_form_works() {
        let (m, n, dim) = (130, 75, 32);
        let (f0, f1) = (features(m, dim, 8.0, 3), features(n, dim, 8.0, 4));
        let mt = matcher(dim, 0.5);
        let want = reference_matches(&reference(&f0, &f1, m, n, dim, 0.5, 30), m, n);
        for kind in [SinkhornKind::Scaling, SinkhornKind::LogDomain] {
            let asg = run(&mt, &f0, &f1, m, n, 30, 0.0, kind);
            assert_eq!(asg.log_domain, kind == SinkhornKind::LogDomain);
            assert_matches_reference(&asg, &want, &format!("{kind:?}"));
        }
        // The same stopping rule: both stop at the same iteration, well inside the budget.
        let a = run(&mt, &f0, &f1, m, n, 1000, 1e-3, SinkhornKind::Scaling);
        let b = run(&mt, &f0, &f1, m, n, 1000, 1e-3, SinkhornKind::LogDomain);
        assert!(a.iterations < 1000, "{}", a.iterations);
        assert!(
            a.iterations.abs_diff(b.iterations) <= 1,
            "{} vs {}",
            a.iterations,
            b.iterations
        );
        assert_eq!(a.matches0, b.matches0);
    }

    #[test]
    fn the_log_domain_stops_early_at_the_tolerance() {
        let (m, n, dim) = (60, 80, 16);
        let (f0, f1) = (features(m, dim, 30.0, 5), features(n, dim, 30.0, 6));
        let mt = matcher(dim, 1.0);
        let asg = run(&mt, &f0, &f1, m, n, 10_000, 1e-3, SinkhornKind::LogDomain);
        assert!(asg.iterations < 10_000, "{}", asg.iterations);
        let full = run(&mt, &f0, &f1, m, n, 10_000, 0.0, SinkhornKind::LogDomain);
        assert_eq!(full.iterations, 10_000);
        assert_eq!(asg.matches0, full.matches0);
    }

    #[test]
    fn an_interrupt_stops_either_loop() {
        let (m, n, dim) = (40, 50, 16);
        for log_domain in [false, true] {
            let (f0, f1) = if log_domain {
                sharp(m, n, dim, 7)
            } else {
                (features(m, dim, 8.0, 7), features(n, dim, 8.0, 8))
            };
            let polls = AtomicUsize::new(0);
            let stop = || polls.fetch_add(1, Ordering::Relaxed) >= 5;
            let mut bufs = SinkBufs::default();
            let r = matcher(dim, 1.0).forward(
                &f0,
                m,
                &f1,
                n,
                10_000,
                0.0,
                0.0,
                SinkhornKind::Scaling,
                &mut bufs,
                &stop,
            );
            assert_eq!(r, Err(EngineError::Interrupted), "log domain {log_domain}");
            let p = polls.load(Ordering::Relaxed);
            assert!(p <= 7 + log_domain as usize * 2, "{p} polls");
        }
    }
}
