//! Matchable Keypoint-Assisted Context Aggregation: infusion into the sampled keypoints,
//! refinement among them, and back-broadcast to every keypoint (intra- then inter-image).

use super::attention::{grow, AttnBufs, Propagation};
use super::error::WeightsError;
use super::interrupt::Interrupt;
use super::weights::Tensors;

#[derive(Clone, Debug)]
pub struct MkacaLayer {
    pub infuse: Propagation,
    pub refine: Propagation,
    pub intra: Propagation,
    pub inter: Propagation,
}

/// Buffers of one MKACA layer (grown on demand).
#[derive(Default, Debug)]
pub struct MkacaBufs {
    fm: [Vec<f32>; 2],
    tmp: Vec<f32>,
    gm: [Vec<f32>; 2],
    h: [Vec<f32>; 2],
    /// The active points' rows (pruning), before and after the layer.
    active_in: Vec<f32>,
    active_out: Vec<f32>,
}

/// Gather the rows `idx` of `f` (row width `dim`) into `out`.
pub fn gather_rows(f: &[f32], dim: usize, idx: &[u32], out: &mut [f32]) {
    for (o, &i) in out.chunks_exact_mut(dim).zip(idx) {
        let i = i as usize;
        o.copy_from_slice(&f[i * dim..(i + 1) * dim]);
    }
}

impl MkacaLayer {
    pub fn load(t: &mut Tensors, l: usize, dim: usize, heads: usize) -> Result<Self, WeightsError> {
        let p = |t: &mut Tensors, name: &str| {
            Propagation::load(t, &format!("mkaca.{l}.{name}"), dim, heads)
        };
        Ok(MkacaLayer {
            infuse: p(t, "infuse")?,
            refine: p(t, "refine")?,
            intra: p(t, "intra")?,
            inter: p(t, "inter")?,
        })
    }

    /// One MKACA layer; `f` are updated in place. `g` matchability, `m` sampled indices.
    /// `active[s]`: with pruning, the points of image s the intra/inter update runs on (in
    /// ascending order; the other rows keep their features); `None`: every point.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        f: [&mut [f32]; 2],
        n: [usize; 2],
        g: [&[f32]; 2],
        m: [&[u32]; 2],
        active: [Option<&[u32]>; 2],
        dim: usize,
        bufs: &mut MkacaBufs,
        attn: &mut AttnBufs,
        stop: &dyn Interrupt,
    ) {
        let [f0, f1] = f;
        for side in 0..2 {
            let (fi, gi, mi) = if side == 0 {
                (&*f0, g[0], m[0])
            } else {
                (&*f1, g[1], m[1])
            };
            let k = mi.len();
            let tmp = grow(&mut bufs.tmp, k * dim);
            gather_rows(fi, dim, mi, tmp);
            let fm = grow(&mut bufs.fm[side], k * dim);
            // Guided global context infusion: FM1 = G(FM, F, gamma).
            self.infuse
                .forward(tmp, k, Some((fi, n[side], Some(gi))), fm, attn, stop);
            // Global context refinement: FM2 = G(FM1, FM1).
            self.refine.forward(fm, k, None, tmp, attn, stop);
            fm.copy_from_slice(tmp);
            let gm = grow(&mut bufs.gm[side], k);
            for (o, &i) in gm.iter_mut().zip(mi) {
                *o = gi[i as usize];
            }
        }
        // Back-broadcast: F <- G(G(F, FM_own, gm_own), FM_other, gm_other), per image.
        for (side, fi) in [f0, f1].into_iter().enumerate() {
            let other = 1 - side;
            let (ko, kt) = (m[side].len(), m[other].len());
            let own = (&bufs.fm[side][..ko * dim], ko, Some(&bufs.gm[side][..ko]));
            let theirs = (&bufs.fm[other][..kt * dim], kt, Some(&bufs.gm[other][..kt]));
            match active[side] {
                None => {
                    let h = grow(&mut bufs.h[side], n[side] * dim);
                    self.intra.forward(fi, n[side], Some(own), h, attn, stop);
                    self.inter.forward(h, n[side], Some(theirs), fi, attn, stop);
                }
                Some(rows) => {
                    let na = rows.len();
                    let x = grow(&mut bufs.active_in, na * dim);
                    gather_rows(fi, dim, rows, x);
                    let h = grow(&mut bufs.h[side], na * dim);
                    self.intra.forward(x, na, Some(own), h, attn, stop);
                    let y = grow(&mut bufs.active_out, na * dim);
                    self.inter.forward(h, na, Some(theirs), y, attn, stop);
                    for (src, &i) in y.chunks_exact(dim).zip(rows) {
                        let i = i as usize;
                        fi[i * dim..(i + 1) * dim].copy_from_slice(src);
                    }
                }
            }
        }
    }

    pub fn flops(&self, n0: usize, n1: usize, k0: usize, k1: usize) -> f64 {
        self.infuse.flops(k0, n0)
            + self.infuse.flops(k1, n1)
            + self.refine.flops(k0, k0)
            + self.refine.flops(k1, k1)
            + self.intra.flops(n0, k0)
            + self.intra.flops(n1, k1)
            + self.inter.flops(n0, k1)
            + self.inter.flops(n1, k0)
    }
}
