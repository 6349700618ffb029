//! Shared building blocks: loading linear/BatchNorm tensors (with folding), MLPs, per-thread
//! scratch memory.

use super::error::WeightsError;
use super::linalg::{relu, Linear, ROW_CHUNK};
use super::weights::Tensors;
use rayon::prelude::*;
use std::cell::RefCell;

/// BatchNorm epsilon of the reference (`torch.nn.BatchNorm1d` default).
pub const BN_EPS: f32 = 1e-5;

thread_local! {
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Run `f` with a per-thread scratch slice of `len` floats (contents unspecified). The buffer
/// grows once per thread and is reused across calls, so steady-state forwards do not allocate.
/// Must not be nested; a nested call falls back to a temporary buffer instead of panicking.
pub fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut buf) => {
            if buf.len() < len {
                buf.resize(len, 0.0);
            }
            f(&mut buf[..len])
        }
        Err(_) => f(&mut vec![0.0; len]),
    })
}

/// Load `prefix.weight` (out x in) and `prefix.bias`.
pub fn load_linear(
    t: &mut Tensors,
    prefix: &str,
    n_in: usize,
    n_out: usize,
) -> Result<Linear, WeightsError> {
    let w = t.take(&format!("{prefix}.weight"), &[n_out, n_in])?;
    let b = t.take(&format!("{prefix}.bias"), &[n_out])?;
    Ok(Linear::new(w, b, n_in, n_out))
}

/// Load a BatchNorm as the per-channel affine `x * scale + shift` it computes at inference.
pub fn load_bn(
    t: &mut Tensors,
    prefix: &str,
    c: usize,
) -> Result<(Vec<f32>, Vec<f32>), WeightsError> {
    let g = t.take(&format!("{prefix}.weight"), &[c])?;
    let beta = t.take(&format!("{prefix}.bias"), &[c])?;
    let mean = t.take(&format!("{prefix}.running_mean"), &[c])?;
    let var = t.take(&format!("{prefix}.running_var"), &[c])?;
    let scale: Vec<f32> = g
        .iter()
        .zip(&var)
        .map(|(g, v)| g / (v + BN_EPS).sqrt())
        .collect();
    let shift: Vec<f32> = beta
        .iter()
        .zip(&mean)
        .zip(&scale)
        .map(|((b, m), s)| b - m * s)
        .collect();
    Ok((scale, shift))
}

/// `MLP(c0, ..., cn)`: linear layers with BatchNorm (folded) + ReLU after all but the last.
#[derive(Clone, Debug)]
pub struct Mlp {
    pub layers: Vec<Linear>,
}

impl Mlp {
    /// Load `prefix.lins.{i}` and `prefix.bns.{i}`, folding each BatchNorm into its linear.
    pub fn load(t: &mut Tensors, prefix: &str, channels: &[usize]) -> Result<Self, WeightsError> {
        let mut layers = Vec::new();
        for i in 0..channels.len() - 1 {
            let mut lin = load_linear(
                t,
                &format!("{prefix}.lins.{i}"),
                channels[i],
                channels[i + 1],
            )?;
            if i + 2 < channels.len() {
                let (s, b) = load_bn(t, &format!("{prefix}.bns.{i}"), channels[i + 1])?;
                lin.fold_affine(&s, &b);
            }
            layers.push(lin);
        }
        Ok(Mlp { layers })
    }

    pub fn n_out(&self) -> usize {
        self.layers.last().map_or(0, |l| l.n_out)
    }

    /// `y[rows x n_out] = MLP(x[rows x n_in])`, parallel over fixed row chunks.
    pub fn apply(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        let n_in = self.layers[0].n_in;
        let no = self.n_out();
        let widest = self.layers.iter().map(|l| l.n_out).max().unwrap_or(0);
        y[..rows * no]
            .par_chunks_mut(ROW_CHUNK * no)
            .enumerate()
            .for_each(|(c, yc)| {
                let r0 = c * ROW_CHUNK;
                let nr = yc.len() / no;
                with_scratch(2 * ROW_CHUNK * widest, |s| {
                    let xin = &x[r0 * n_in..(r0 + nr) * n_in];
                    let last = self.layers.len() - 1;
                    let mut stride = n_in;
                    for (i, lin) in self.layers.iter().enumerate() {
                        let (s0, s1) = s.split_at_mut(ROW_CHUNK * widest);
                        let (src, dst): (&[f32], &mut [f32]) = match i {
                            0 => (xin, s0),
                            i if i % 2 == 1 => (s0, s1),
                            _ => (s1, s0),
                        };
                        if i == last {
                            lin.apply_block(src, stride, yc, no, nr);
                        } else {
                            lin.apply_block(src, stride, dst, lin.n_out, nr);
                            relu(&mut dst[..nr * lin.n_out]);
                            stride = lin.n_out;
                        }
                    }
                });
            });
    }
}
