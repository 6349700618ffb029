//! Dense kernels on row-major f32 matrices, on top of faer's GEMM.
//!
//! Every GEMM runs single-threaded (`Par::Seq`); parallelism is ours, over row chunks whose size
//! depends only on the problem size. Each output row is then computed by the same instruction
//! sequence whatever the thread count, which is what makes outputs bit-identical for 1 or N
//! threads.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// Rows per parallel task for point-wise (per-row) work.
pub const ROW_CHUNK: usize = 64;

/// A row-major strided view. (faer 0.24.4's `from_row_major_slice_with_stride_mut` swaps the
/// strides, so this goes through the column-major constructor and a transpose.)
fn dst_view(dst: &mut [f32], stride: usize, rows: usize, cols: usize) -> MatMut<'_, f32> {
    MatMut::from_column_major_slice_with_stride_mut(
        &mut dst[..(rows - 1) * stride + cols],
        cols,
        rows,
        stride,
    )
    .transpose_mut()
}

/// `dst[rows x cols] (=|+=) a[rows x k] * b[cols x k]^T`, all row-major with strides.
#[allow(clippy::too_many_arguments)]
pub fn gemm_nt(
    dst: &mut [f32],
    dst_stride: usize,
    a: &[f32],
    a_stride: usize,
    b: &[f32],
    b_stride: usize,
    rows: usize,
    cols: usize,
    k: usize,
    accumulate: bool,
) {
    gemm(
        dst,
        dst_stride,
        a,
        a_stride,
        rows,
        cols,
        k,
        accumulate,
        || {
            MatRef::from_row_major_slice_with_stride(
                &b[..(cols - 1) * b_stride + k],
                cols,
                k,
                b_stride,
            )
            .transpose()
        },
    );
}

/// `dst[rows x cols] (=|+=) a[rows x k] * b[k x cols]`, all row-major with strides.
#[allow(clippy::too_many_arguments)]
pub fn gemm_nn(
    dst: &mut [f32],
    dst_stride: usize,
    a: &[f32],
    a_stride: usize,
    b: &[f32],
    b_stride: usize,
    rows: usize,
    cols: usize,
    k: usize,
    accumulate: bool,
) {
    gemm(
        dst,
        dst_stride,
        a,
        a_stride,
        rows,
        cols,
        k,
        accumulate,
        || {
            MatRef::from_row_major_slice_with_stride(
                &b[..(k - 1) * b_stride + cols],
                k,
                cols,
                b_stride,
            )
        },
    );
}

/// The body of both: `dst (=|+=) a * right()` with `right()` the k x cols right operand (built
/// only when there is something to multiply: `b` may be empty when k or cols is 0).
#[allow(clippy::too_many_arguments)]
fn gemm<'b>(
    dst: &mut [f32],
    dst_stride: usize,
    a: &[f32],
    a_stride: usize,
    rows: usize,
    cols: usize,
    k: usize,
    accumulate: bool,
    right: impl FnOnce() -> MatRef<'b, f32>,
) {
    if rows == 0 || cols == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for r in 0..rows {
                dst[r * dst_stride..r * dst_stride + cols].fill(0.0);
            }
        }
        return;
    }
    let d = dst_view(dst, dst_stride, rows, cols);
    let l = MatRef::from_row_major_slice_with_stride(
        &a[..(rows - 1) * a_stride + k],
        rows,
        k,
        a_stride,
    );
    let acc = if accumulate {
        Accum::Add
    } else {
        Accum::Replace
    };
    matmul(d, acc, l, right(), 1.0f32, Par::Seq);
}

/// A 1x1 linear layer `y = W x + b` with `W` stored `out x in` row-major (BatchNorm folded in).
#[derive(Clone, Debug)]
pub struct Linear {
    pub w: Vec<f32>,
    pub b: Vec<f32>,
    pub n_in: usize,
    pub n_out: usize,
}

impl Linear {
    pub fn new(w: Vec<f32>, b: Vec<f32>, n_in: usize, n_out: usize) -> Self {
        debug_assert_eq!(w.len(), n_in * n_out);
        debug_assert_eq!(b.len(), n_out);
        Self { w, b, n_in, n_out }
    }

    /// Scale every output channel (weights and bias) by `s`.
    pub fn scale(&mut self, s: f32) {
        self.w.iter_mut().for_each(|v| *v *= s);
        self.b.iter_mut().for_each(|v| *v *= s);
    }

    /// Fold a following per-channel affine `y' = y * scale + shift` into the layer.
    pub fn fold_affine(&mut self, scale: &[f32], shift: &[f32]) {
        for o in 0..self.n_out {
            for v in &mut self.w[o * self.n_in..(o + 1) * self.n_in] {
                *v *= scale[o];
            }
            self.b[o] = self.b[o] * scale[o] + shift[o];
        }
    }

    /// Stack the output channels of several layers with the same input width.
    pub fn concat(parts: &[&Linear]) -> Linear {
        let n_in = parts[0].n_in;
        let mut w = Vec::new();
        let mut b = Vec::new();
        for p in parts {
            debug_assert_eq!(p.n_in, n_in);
            w.extend_from_slice(&p.w);
            b.extend_from_slice(&p.b);
        }
        let n_out = b.len();
        Linear::new(w, b, n_in, n_out)
    }

    /// `y[rows x n_out] = x[rows x n_in] W^T + b` for one block of rows (single-threaded).
    pub fn apply_block(
        &self,
        x: &[f32],
        x_stride: usize,
        y: &mut [f32],
        y_stride: usize,
        rows: usize,
    ) {
        for r in 0..rows {
            y[r * y_stride..r * y_stride + self.n_out].copy_from_slice(&self.b);
        }
        gemm_nt(
            y, y_stride, x, x_stride, &self.w, self.n_in, rows, self.n_out, self.n_in, true,
        );
    }

    /// `y = x W^T + b` over all rows, parallel over fixed row chunks. `y` is `rows x n_out`.
    pub fn apply(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        let (ni, no) = (self.n_in, self.n_out);
        y[..rows * no]
            .par_chunks_mut(ROW_CHUNK * no)
            .enumerate()
            .for_each(|(c, yc)| {
                let r0 = c * ROW_CHUNK;
                let nr = yc.len() / no;
                self.apply_block(&x[r0 * ni..(r0 + nr) * ni], ni, yc, no, nr);
            });
    }
}

/// In-place ReLU.
#[inline]
pub fn relu(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive_nt(a: &[f32], b: &[f32], rows: usize, cols: usize, k: usize) -> Vec<f32> {
        let mut out = vec![0.0; rows * cols];
        for i in 0..rows {
            for j in 0..cols {
                out[i * cols + j] = (0..k).map(|t| a[i * k + t] * b[j * k + t]).sum();
            }
        }
        out
    }

    #[test]
    fn gemm_nt_matches_naive() {
        let (rows, cols, k) = (37, 29, 13);
        let a: Vec<f32> = (0..rows * k).map(|i| ((i * 7) % 11) as f32 - 5.0).collect();
        let b: Vec<f32> = (0..cols * k).map(|i| ((i * 3) % 13) as f32 - 6.0).collect();
        let mut out = vec![0.0; rows * cols];
        gemm_nt(&mut out, cols, &a, k, &b, k, rows, cols, k, false);
        assert_eq!(out, naive_nt(&a, &b, rows, cols, k));
    }

    #[test]
    fn linear_apply_rows_independent_of_chunking() {
        let (n_in, n_out, rows) = (24, 17, 3 * ROW_CHUNK + 5);
        let w: Vec<f32> = (0..n_in * n_out).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..n_out).map(|i| i as f32 * 0.1).collect();
        let lin = Linear::new(w, b, n_in, n_out);
        let x: Vec<f32> = (0..rows * n_in).map(|i| (i as f32 * 0.11).cos()).collect();
        let mut y = vec![0.0; rows * n_out];
        lin.apply(&x, rows, &mut y);
        for r in [0, ROW_CHUNK - 1, ROW_CHUNK, rows - 1] {
            for o in 0..n_out {
                let want: f32 = lin.b[o]
                    + (0..n_in)
                        .map(|t| x[r * n_in + t] * lin.w[o * n_in + t])
                        .sum::<f32>();
                assert!((y[r * n_out + o] - want).abs() < 1e-4);
            }
        }
    }
}
