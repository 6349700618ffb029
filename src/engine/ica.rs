//! Initialization Context Aggregation: L1 layers of full self then cross attention.

use super::attention::{AttnBufs, Propagation};
use super::error::WeightsError;
use super::interrupt::Interrupt;
use super::weights::Tensors;

#[derive(Clone, Debug)]
pub struct IcaLayer {
    pub self_attn: Propagation,
    pub cross_attn: Propagation,
}

impl IcaLayer {
    pub fn load(t: &mut Tensors, l: usize, dim: usize, heads: usize) -> Result<Self, WeightsError> {
        Ok(IcaLayer {
            self_attn: Propagation::load(t, &format!("ica.{l}.self_attn"), dim, heads)?,
            cross_attn: Propagation::load(t, &format!("ica.{l}.cross_attn"), dim, heads)?,
        })
    }

    /// F1_I = G(F_I, F_I); F_I <- G(F1_I, F1_J), both images updated simultaneously.
    /// `t0`, `t1` are scratch of the same sizes as `f0`, `f1`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        f0: &mut [f32],
        f1: &mut [f32],
        n0: usize,
        n1: usize,
        t0: &mut [f32],
        t1: &mut [f32],
        bufs: &mut AttnBufs,
        stop: &dyn Interrupt,
    ) {
        self.self_attn.forward(f0, n0, None, t0, bufs, stop);
        self.self_attn.forward(f1, n1, None, t1, bufs, stop);
        self.cross_attn
            .forward(t0, n0, Some((t1, n1, None)), f0, bufs, stop);
        self.cross_attn
            .forward(t1, n1, Some((t0, n0, None)), f1, bufs, stop);
    }

    pub fn flops(&self, n0: usize, n1: usize) -> f64 {
        self.self_attn.flops(n0, n0)
            + self.self_attn.flops(n1, n1)
            + self.cross_attn.flops(n0, n1)
            + self.cross_attn.flops(n1, n0)
    }
}
