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
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        f: [&mut [f32]; 2],
        n: [usize; 2],
        g: [&[f32]; 2],
        m: [&[u32]; 2],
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
        let (k0, k1) = (m[0].len(), m[1].len());
        let h0 = grow(&mut bufs.h[0], n[0] * dim);
        self.intra.forward(
            f0,
            n[0],
            Some((&bufs.fm[0][..k0 * dim], k0, Some(&bufs.gm[0][..k0]))),
            h0,
            attn,
            stop,
        );
        let h1 = grow(&mut bufs.h[1], n[1] * dim);
        self.intra.forward(
            f1,
            n[1],
            Some((&bufs.fm[1][..k1 * dim], k1, Some(&bufs.gm[1][..k1]))),
            h1,
            attn,
            stop,
        );
        self.inter.forward(
            &bufs.h[0][..n[0] * dim],
            n[0],
            Some((&bufs.fm[1][..k1 * dim], k1, Some(&bufs.gm[1][..k1]))),
            f0,
            attn,
            stop,
        );
        self.inter.forward(
            &bufs.h[1][..n[1] * dim],
            n[1],
            Some((&bufs.fm[0][..k0 * dim], k0, Some(&bufs.gm[0][..k0]))),
            f1,
            attn,
            stop,
        );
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
