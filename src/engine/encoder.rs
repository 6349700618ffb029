//! Keypoint normalisation and the position encoder: F0 = d / |d| + MLP(p'[, score]).

use super::error::WeightsError;
use super::nn::Mlp;
use super::weights::Tensors;

/// p' = (p - (W/2, H/2)) / (0.7 * max(W, H)), computed in f32 exactly as the reference does.
pub fn normalize_keypoints(kpts: &[f32], width: f32, height: f32, out: &mut [f32]) {
    let (cx, cy) = (width / 2.0, height / 2.0);
    let scale = 0.7f32 * width.max(height);
    for (o, p) in out.chunks_exact_mut(2).zip(kpts.chunks_exact(2)) {
        o[0] = (p[0] - cx) / scale;
        o[1] = (p[1] - cy) / scale;
    }
}

/// The keypoint encoder.
#[derive(Clone, Debug)]
pub struct Encoder {
    pub mlp: Mlp,
    pub with_scores: bool,
}

impl Encoder {
    pub fn load(
        t: &mut Tensors,
        dim: usize,
        hidden: &[usize],
        with_scores: bool,
    ) -> Result<Self, WeightsError> {
        let mut ch = vec![if with_scores { 3 } else { 2 }];
        ch.extend_from_slice(hidden);
        ch.push(dim);
        Ok(Encoder {
            mlp: Mlp::load(t, "kenc", &ch)?,
            with_scores,
        })
    }

    pub fn in_channels(&self) -> usize {
        if self.with_scores {
            3
        } else {
            2
        }
    }

    /// `out[n x D] = normalize(desc) + MLP(input)`. `input` is scratch of n x in_channels.
    pub fn forward(
        &self,
        p_norm: &[f32],
        scores: Option<&[f32]>,
        desc: &[f32],
        n: usize,
        input: &mut [f32],
        out: &mut [f32],
    ) {
        let c = self.in_channels();
        let dim = self.mlp.n_out();
        for i in 0..n {
            input[i * c] = p_norm[2 * i];
            input[i * c + 1] = p_norm[2 * i + 1];
            if self.with_scores {
                input[i * c + 2] = scores.map_or(1.0, |s| s[i]);
            }
        }
        self.mlp.apply(&input[..n * c], n, out);
        for (o, d) in out[..n * dim]
            .chunks_exact_mut(dim)
            .zip(desc.chunks_exact(dim))
        {
            let norm = d
                .iter()
                .map(|v| (*v as f64) * (*v as f64))
                .sum::<f64>()
                .sqrt();
            let inv = 1.0 / norm.max(1e-12);
            for (ov, dv) in o.iter_mut().zip(d) {
                *ov += (*dv as f64 * inv) as f32;
            }
        }
    }
}
