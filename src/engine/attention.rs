//! Attentional aggregation G(X, Y, w) = X + MLP([X || A(X, Y, w)]).
//!
//! A is multi-head attention with values scaled by w. It runs in query blocks of `BQ` rows and
//! key blocks of `BK` columns with an online (streaming) softmax, so memory per thread is
//! `BQ x BK` logits: never an N x N matrix, whatever the keypoint count.
//!
//! Load-time folding (exact in real arithmetic, within float rounding of the reference):
//! - log2(e)/sqrt(d) is folded into the query projection (logits in base 2, see `simd::exp2_shift_sum`);
//! - the merge projection is folded into the first MLP layer (W1b * Wm), and BatchNorm too.

use super::error::WeightsError;
use super::interrupt::Interrupt;
use super::linalg::{gemm_nn, gemm_nt, relu, Linear, ROW_CHUNK};
use super::nn::{load_bn, load_linear, with_scratch};
use super::simd;
use super::weights::Tensors;
use rayon::prelude::*;

/// Query rows per attention task.
pub const BQ: usize = 64;
/// Key columns per online-softmax step.
pub const BK: usize = 1024;

/// Reusable buffers of one G evaluation (grown on demand, never shrunk).
#[derive(Default, Debug)]
pub struct AttnBufs {
    q: Vec<f32>,
    kv: Vec<f32>,
    att: Vec<f32>,
}

pub(crate) fn grow(v: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if v.len() < len {
        v.resize(len, 0.0);
    }
    &mut v[..len]
}

/// The key/value side of an attention call: features, count, optional value weights.
pub type Keys<'a> = (&'a [f32], usize, Option<&'a [f32]>);

/// One G module with its folded weights.
#[derive(Clone, Debug)]
pub struct Propagation {
    dim: usize,
    heads: usize,
    /// [Wq / sqrt(d); Wk; Wv] (3D x D), for self attention in one GEMM.
    qkv: Linear,
    /// Wq / sqrt(d) alone (D x D).
    q: Linear,
    /// [Wk; Wv] (2D x D).
    kv: Linear,
    /// First MLP layer acting on X (2D x D), BatchNorm folded; bias includes the merge bias.
    w1x: Linear,
    /// First MLP layer acting on the attention output: W1b * Wm (2D x D), BatchNorm folded.
    w1a: Vec<f32>,
    /// Second MLP layer (D x 2D).
    w2: Linear,
}

impl Propagation {
    pub fn load(
        t: &mut Tensors,
        prefix: &str,
        dim: usize,
        heads: usize,
    ) -> Result<Self, WeightsError> {
        let d = dim / heads;
        let mut q = load_linear(t, &format!("{prefix}.attn.q"), dim, dim)?;
        // Logits in base 2: softmax(l) = 2^(l log2 e) / sum, so log2(e) / sqrt(d) goes in here.
        q.scale(std::f32::consts::LOG2_E / (d as f32).sqrt());
        let k = load_linear(t, &format!("{prefix}.attn.k"), dim, dim)?;
        let v = load_linear(t, &format!("{prefix}.attn.v"), dim, dim)?;
        let merge = load_linear(t, &format!("{prefix}.attn.merge"), dim, dim)?;
        let mut w1 = load_linear(t, &format!("{prefix}.mlp.lins.0"), 2 * dim, 2 * dim)?;
        let (s, b) = load_bn(t, &format!("{prefix}.mlp.bns.0"), 2 * dim)?;
        w1.fold_affine(&s, &b);
        let w2 = load_linear(t, &format!("{prefix}.mlp.lins.1"), 2 * dim, dim)?;
        // Split W1 = [W1x | W1b] over its input halves; fold the merge layer into W1b.
        let h = 2 * dim;
        let mut w1x = vec![0.0f32; h * dim];
        let mut w1a = vec![0.0f32; h * dim];
        let mut b1 = w1.b.clone();
        for o in 0..h {
            let row = &w1.w[o * h..(o + 1) * h];
            w1x[o * dim..(o + 1) * dim].copy_from_slice(&row[..dim]);
            let wb = &row[dim..];
            for c in 0..dim {
                let mut acc = 0.0f64;
                for j in 0..dim {
                    acc += wb[j] as f64 * merge.w[j * dim + c] as f64;
                }
                w1a[o * dim + c] = acc as f32;
            }
            b1[o] += wb
                .iter()
                .zip(&merge.b)
                .map(|(a, b)| (*a as f64) * (*b as f64))
                .sum::<f64>() as f32;
        }
        Ok(Propagation {
            dim,
            heads,
            qkv: Linear::concat(&[&q, &k, &v]),
            kv: Linear::concat(&[&k, &v]),
            q,
            w1x: Linear::new(w1x, b1, dim, h),
            w1a,
            w2,
        })
    }

    /// Multiply-add count of one evaluation with `nx` queries and `ny` keys.
    pub fn flops(&self, nx: usize, ny: usize) -> f64 {
        let d = self.dim as f64;
        let (nx, ny) = (nx as f64, ny as f64);
        2.0 * (nx * d * d
            + ny * 2.0 * d * d
            + 2.0 * nx * ny * d
            + nx * (2.0 * d * d * 2.0)
            + nx * 2.0 * d * d)
    }

    /// `out[nx x D] = G(x, y, w)`. `y = None` means self attention (y = x, w = 1). Once `stop`
    /// fires, the remaining query blocks are skipped and `out` is meaningless (the caller
    /// checks `stop` before using it).
    pub fn forward(
        &self,
        x: &[f32],
        nx: usize,
        y: Option<Keys<'_>>,
        out: &mut [f32],
        bufs: &mut AttnBufs,
        stop: &dyn Interrupt,
    ) {
        let dim = self.dim;
        let att = grow(&mut bufs.att, nx * dim);
        match y {
            None => {
                let qkv = grow(&mut bufs.q, nx * 3 * dim);
                self.qkv.apply(x, nx, qkv);
                let layout = AttendLayout {
                    q_stride: 3 * dim,
                    q_col: 0,
                    kv_stride: 3 * dim,
                    k_col: dim,
                    v_col: 2 * dim,
                    queries: nx,
                    keys: nx,
                    dim,
                    heads: self.heads,
                };
                attend(qkv, qkv, layout, att, stop);
            }
            Some((y, ny, w)) => {
                let q = grow(&mut bufs.q, nx * dim);
                self.q.apply(x, nx, q);
                let kv = grow(&mut bufs.kv, ny * 2 * dim);
                self.kv.apply(y, ny, kv);
                if let Some(w) = w {
                    kv.par_chunks_mut(ROW_CHUNK * 2 * dim)
                        .enumerate()
                        .for_each(|(c, rows)| {
                            for (r, row) in rows.chunks_exact_mut(2 * dim).enumerate() {
                                let wr = w[c * ROW_CHUNK + r];
                                row[dim..].iter_mut().for_each(|v| *v *= wr);
                            }
                        });
                }
                let layout = AttendLayout {
                    q_stride: dim,
                    q_col: 0,
                    kv_stride: 2 * dim,
                    k_col: 0,
                    v_col: dim,
                    queries: nx,
                    keys: ny,
                    dim,
                    heads: self.heads,
                };
                attend(q, kv, layout, att, stop);
            }
        }
        self.post(x, att, nx, out);
    }

    /// out = x + W2 relu(W1x x + W1a att + b1) + b2, per row chunk.
    fn post(&self, x: &[f32], att: &[f32], nx: usize, out: &mut [f32]) {
        let dim = self.dim;
        let h = 2 * dim;
        out[..nx * dim]
            .par_chunks_mut(ROW_CHUNK * dim)
            .enumerate()
            .for_each(|(c, oc)| {
                let r0 = c * ROW_CHUNK;
                let nr = oc.len() / dim;
                let xc = &x[r0 * dim..(r0 + nr) * dim];
                with_scratch(ROW_CHUNK * h, |hid| {
                    self.w1x.apply_block(xc, dim, hid, h, nr);
                    gemm_nt(
                        hid,
                        h,
                        &att[r0 * dim..(r0 + nr) * dim],
                        dim,
                        &self.w1a,
                        dim,
                        nr,
                        h,
                        dim,
                        true,
                    );
                    relu(&mut hid[..nr * h]);
                    for r in 0..nr {
                        for ch in 0..dim {
                            oc[r * dim + ch] = xc[r * dim + ch] + self.w2.b[ch];
                        }
                    }
                    gemm_nt(oc, dim, hid, h, &self.w2.w, h, nr, dim, h, true);
                });
            });
    }
}

/// Where [`attend`] finds Q, K and V in its row-major buffers, and the problem's size.
#[derive(Clone, Copy, Debug)]
struct AttendLayout {
    /// Row stride of the query buffer, and the column where Q starts in a row.
    q_stride: usize,
    q_col: usize,
    /// Row stride of the key/value buffer, and the columns where K and V start in a row.
    kv_stride: usize,
    k_col: usize,
    v_col: usize,
    queries: usize,
    keys: usize,
    /// Channels D (all heads) and the number of heads H.
    dim: usize,
    heads: usize,
}

/// Multi-head attention `out[queries x D] = softmax(Q K^T) V` per head (Q pre-scaled), with Q,
/// K and V placed in `q` and `kv` as `layout` says. Heads are contiguous channel blocks of width
/// D / H. Each query block first polls `stop` and is skipped once it has fired.
fn attend(q: &[f32], kv: &[f32], layout: AttendLayout, out: &mut [f32], stop: &dyn Interrupt) {
    let AttendLayout {
        q_stride: qs,
        q_col: qo,
        kv_stride: kvs,
        k_col: ko,
        v_col: vo,
        queries: nx,
        keys: ny,
        dim,
        heads,
    } = layout;
    let d = dim / heads;
    let bk = ny.min(BK);
    out[..nx * dim]
        .par_chunks_mut(BQ * dim)
        .enumerate()
        .for_each(|(c, oc)| {
            if stop.interrupted() {
                return;
            }
            let r0 = c * BQ;
            let nq = oc.len() / dim;
            with_scratch(BQ * bk + 2 * BQ, |s| {
                let (logits, stats) = s.split_at_mut(BQ * bk);
                let (mx, sum) = stats.split_at_mut(BQ);
                for h in 0..heads {
                    let qh = &q[r0 * qs + qo + h * d..];
                    let mut j0 = 0;
                    while j0 < ny {
                        let nk = (ny - j0).min(bk);
                        let first = j0 == 0;
                        let kh = &kv[j0 * kvs + ko + h * d..];
                        gemm_nt(logits, nk, qh, qs, kh, kvs, nq, nk, d, false);
                        for r in 0..nq {
                            let row = &mut logits[r * nk..(r + 1) * nk];
                            let m = simd::max(row);
                            if first {
                                mx[r] = m;
                                sum[r] = simd::exp2_shift_sum(row, m);
                            } else {
                                let m_new = mx[r].max(m);
                                let alpha = simd::exp2_scalar(mx[r] - m_new);
                                let s = simd::exp2_shift_sum(row, m_new);
                                sum[r] = sum[r] * alpha + s;
                                mx[r] = m_new;
                                if alpha != 1.0 {
                                    oc[r * dim + h * d..r * dim + (h + 1) * d]
                                        .iter_mut()
                                        .for_each(|v| *v *= alpha);
                                }
                            }
                        }
                        let vh = &kv[j0 * kvs + vo + h * d..];
                        gemm_nn(
                            &mut oc[h * d..],
                            dim,
                            logits,
                            nk,
                            vh,
                            kvs,
                            nq,
                            d,
                            nk,
                            !first,
                        );
                        j0 += nk;
                    }
                    for r in 0..nq {
                        let inv = 1.0 / sum[r];
                        oc[r * dim + h * d..r * dim + (h + 1) * d]
                            .iter_mut()
                            .for_each(|v| *v *= inv);
                    }
                }
            });
        });
}
