//! Geometric-consistency rescoring of the optimal matching's matches (docs/model.md
//! "Geometric-consistency rescoring"; `train/rescore.py` is its reference).
//!
//! Under a view change that is locally a similarity, the SIFT orientation of a true
//! correspondence turns by the local rotation and its size grows by the local scale. A pair's own
//! confident matches estimate both: the consensus rotation is the circular median of their
//! orientation differences, the consensus scale the median of their log2 size ratios. Every
//! candidate match (mutual, network score above the rescorer's floor) is described by five
//! features, the logit of its score, log2 of both sizes, and its orientation and scale errors
//! against the consensus, and rescored by a logistic regression fitted on validation pairs. The
//! parameters travel in the weights file's `rescorer` metadata entry (JSON, docs/weights.md).
//!
//! Every feature is computed in f64 in the reference's order of operations (sums in index order),
//! so ties in the circular median break the same way.

use super::error::WeightsError;
use std::f64::consts::{PI, TAU};

/// The features, in column order.
pub const FEATURES: [&str; 5] = [
    "logit",
    "log2_size0",
    "log2_size1",
    "orientation_error",
    "scale_error",
];

/// A fitted rescorer: p = sigmoid(sum_c w_c (x_c - mu_c) / sd_c + b) over the columns `cols`.
#[derive(Clone, Debug, PartialEq)]
pub struct Rescorer {
    cols: Vec<usize>,
    mu: Vec<f64>,
    sd: Vec<f64>,
    w: Vec<f64>,
    b: f64,
    /// The calibrated threshold on the rescored probability.
    threshold: f32,
    /// The score above which a match joins the pair's consensus.
    consensus: f64,
    /// The candidates: mutual matches whose network score exceeds this.
    floor: f32,
}

/// One image's SIFT geometry: keypoint sizes (diameters, px) and orientations (radians).
#[derive(Clone, Copy, Debug)]
pub struct Geometry<'a> {
    pub sizes: &'a [f32],
    pub orientations: &'a [f32],
}

fn bad(value: impl Into<String>) -> WeightsError {
    WeightsError::BadMetadata {
        key: "rescorer",
        value: value.into(),
    }
}

/// `d` in (-2 pi, 2 pi] as an angle in (-pi, pi].
fn wrap(d: f64) -> f64 {
    if d > PI {
        d - TAU
    } else if d <= -PI {
        d + TAU
    } else {
        d
    }
}

/// The first angle of `a` (each in (-pi, pi]) minimising the sum of wrapped absolute differences
/// to all of them; 0 for an empty set.
fn circular_median(a: &[f64]) -> f64 {
    let mut best = (f64::INFINITY, 0.0);
    for &x in a {
        let mut cost = 0.0;
        for &y in a {
            cost += wrap(x - y).abs();
        }
        if cost < best.0 {
            best = (cost, x);
        }
    }
    best.1
}

/// The median of `v` (the mean of the middle two for an even count); 0 when empty. Sorts `v`.
fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    let h = v.len() / 2;
    if v.len() % 2 == 1 {
        v[h]
    } else {
        (v[h - 1] + v[h]) / 2.0
    }
}

impl Rescorer {
    /// Parse and check the `rescorer` metadata entry.
    pub fn from_json(text: &str) -> Result<Self, WeightsError> {
        let v: serde_json::Value =
            serde_json::from_str(text).map_err(|e| bad(format!("{text} ({e})")))?;
        let num = |k: &str| {
            v.get(k)
                .and_then(serde_json::Value::as_f64)
                .filter(|x| x.is_finite())
                .ok_or_else(|| bad(format!("`{k}` is not a finite number in {text}")))
        };
        let list = |k: &str| {
            v.get(k)
                .and_then(serde_json::Value::as_array)
                .and_then(|a| {
                    a.iter()
                        .map(|x| x.as_f64().filter(|x| x.is_finite()))
                        .collect::<Option<Vec<f64>>>()
                })
                .ok_or_else(|| bad(format!("`{k}` is not a list of finite numbers in {text}")))
        };
        let cols = list("cols")?;
        let (mu, sd, w) = (list("mu")?, list("sd")?, list("w")?);
        let n = cols.len();
        if n == 0 || mu.len() != n || sd.len() != n || w.len() != n {
            return Err(bad(format!(
                "cols, mu, sd and w need one value per column: {text}"
            )));
        }
        let cols = cols
            .iter()
            .map(|&c| {
                (c.fract() == 0.0 && (0.0..FEATURES.len() as f64).contains(&c))
                    .then_some(c as usize)
            })
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| bad(format!("columns must lie in 0..{}: {text}", FEATURES.len())))?;
        // `features`, where present, names each column; a name other than the engine's for that
        // column means the file was fitted on features this engine does not compute.
        if let Some(names) = v.get("features") {
            let names = names
                .as_array()
                .and_then(|a| {
                    a.iter()
                        .map(serde_json::Value::as_str)
                        .collect::<Option<Vec<_>>>()
                })
                .ok_or_else(|| bad(format!("`features` is not a list of names in {text}")))?;
            let want: Vec<&str> = cols.iter().map(|&c| FEATURES[c]).collect();
            if names != want {
                return Err(bad(format!(
                    "`features` {names:?} do not name columns {cols:?}, which this engine \
                     computes as {want:?}: {text}"
                )));
            }
        }
        if sd.iter().any(|&s| s <= 0.0) {
            return Err(bad(format!("every sd must be positive: {text}")));
        }
        let (threshold, consensus, floor) = (num("threshold")?, num("consensus")?, num("floor")?);
        if !(0.0..=1.0).contains(&threshold)
            || !(0.0..=1.0).contains(&consensus)
            || !(0.0..1.0).contains(&floor)
        {
            return Err(bad(format!(
                "threshold and consensus must lie in [0, 1], floor in [0, 1): {text}"
            )));
        }
        Ok(Rescorer {
            cols,
            mu,
            sd,
            w,
            b: num("b")?,
            threshold: threshold as f32,
            consensus,
            floor: floor as f32,
        })
    }

    /// The calibrated threshold on the rescored probability.
    pub fn threshold(&self) -> f32 {
        self.threshold
    }

    /// The network score a match needs to be a candidate.
    pub fn floor(&self) -> f32 {
        self.floor
    }

    /// The rescored probability of each of image 0's candidate matches (`matches0[i] >= 0` with
    /// `scores0[i]` above the floor), written to `out` (0 elsewhere). Geometry slices are
    /// indexed like their image's keypoints (checked by the caller).
    pub fn rescore(&self, matches0: &[i32], scores0: &[f32], g: [Geometry; 2], out: &mut Vec<f32>) {
        out.clear();
        out.resize(matches0.len(), 0.0);
        let cand: Vec<(usize, usize)> = matches0
            .iter()
            .zip(scores0)
            .enumerate()
            .filter_map(|(i, (&j, &s))| {
                (s > self.floor)
                    .then(|| usize::try_from(j).ok())
                    .flatten()
                    .map(|j| (i, j))
            })
            .collect();
        if cand.is_empty() {
            return;
        }
        // Orientations modulo 2 pi first, into [0, 2 pi] (2 pi itself only by rounding a tiny
        // negative angle), so that their differences lie in [-2 pi, 2 pi] as `wrap` needs.
        let ori = |s: usize, k: usize| (g[s].orientations[k] as f64).rem_euclid(TAU);
        let size = |s: usize, k: usize| g[s].sizes[k] as f64;
        let d_ori: Vec<f64> = cand
            .iter()
            .map(|&(i, j)| wrap(ori(1, j) - ori(0, i)))
            .collect();
        let d_scale: Vec<f64> = cand
            .iter()
            .map(|&(i, j)| (size(1, j) / size(0, i)).log2())
            .collect();
        let strong: Vec<usize> = (0..cand.len())
            .filter(|&c| scores0[cand[c].0] as f64 > self.consensus)
            .collect();
        let c_ori = circular_median(&strong.iter().map(|&c| d_ori[c]).collect::<Vec<_>>());
        let c_scale = median(&mut strong.iter().map(|&c| d_scale[c]).collect::<Vec<_>>());
        for (c, &(i, j)) in cand.iter().enumerate() {
            let s = (scores0[i] as f64).clamp(1e-6, 1.0 - 1e-6);
            let x = [
                (s / (1.0 - s)).ln(),
                size(0, i).log2(),
                size(1, j).log2(),
                wrap(d_ori[c] - c_ori).abs(),
                (d_scale[c] - c_scale).abs(),
            ];
            let mut z = 0.0;
            for (k, &col) in self.cols.iter().enumerate() {
                z += (x[col] - self.mu[k]) / self.sd[k] * self.w[k];
            }
            out[i] = (1.0 / (1.0 + (-(z + self.b)).exp())) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rescorer(cols: &[usize]) -> Rescorer {
        let n = cols.len();
        Rescorer {
            cols: cols.to_vec(),
            mu: vec![0.0; n],
            sd: vec![1.0; n],
            w: vec![-1.0; n],
            b: 0.0,
            threshold: 0.5,
            consensus: 0.5,
            floor: 0.2,
        }
    }

    #[test]
    fn wrap_lands_in_half_open_interval() {
        assert_eq!(wrap(PI), PI);
        assert_eq!(wrap(-PI), PI);
        assert!((wrap(1.5 * PI) + 0.5 * PI).abs() < 1e-12);
        assert!((wrap(-1.5 * PI) - 0.5 * PI).abs() < 1e-12);
    }

    #[test]
    fn circular_median_follows_the_circle() {
        // Angles near +-pi: the median is on the far side, not near 0.
        let a = [3.0, -3.0, 3.1];
        assert_eq!(circular_median(&a), 3.1);
        assert_eq!(circular_median(&[]), 0.0);
        let mut v = vec![3.0, 1.0, 2.0, 10.0];
        assert_eq!(median(&mut v), 2.5);
    }

    #[test]
    fn parses_and_checks_json() {
        let ok = r#"{"cols": [0, 3], "mu": [0, 0], "sd": [1, 2], "w": [1, -1], "b": 0.5,
            "threshold": 0.3, "consensus": 0.5, "floor": 0.2,
            "features": ["logit", "orientation_error"]}"#;
        let r = Rescorer::from_json(ok).unwrap();
        assert_eq!(r.cols, vec![0, 3]);
        assert_eq!(r.threshold(), 0.3);
        for bad in [
            r#"{"cols": [0, 5], "mu": [0, 0], "sd": [1, 1], "w": [1, 1], "b": 0, "threshold": 0.3, "consensus": 0.5, "floor": 0.2}"#,
            r#"{"cols": [0], "mu": [0, 0], "sd": [1], "w": [1], "b": 0, "threshold": 0.3, "consensus": 0.5, "floor": 0.2}"#,
            r#"{"cols": [0], "mu": [0], "sd": [0], "w": [1], "b": 0, "threshold": 0.3, "consensus": 0.5, "floor": 0.2}"#,
            r#"{"cols": [0], "mu": [0], "sd": [1], "w": [1], "b": 0, "threshold": 1.3, "consensus": 0.5, "floor": 0.2}"#,
            r#"{"cols": [0], "mu": [0], "sd": [1], "w": [1], "threshold": 0.3, "consensus": 0.5, "floor": 0.2}"#,
            r#"{"cols": [0], "mu": [0], "sd": [1], "w": [1], "b": 0, "threshold": 0.3, "consensus": 0.5, "floor": 0.2, "features": ["scale_error"]}"#,
            r#"{"cols": [0], "mu": [0], "sd": [1], "w": [1], "b": 0, "threshold": 0.3, "consensus": 0.5, "floor": 0.2, "features": "logit"}"#,
            "not json",
        ] {
            assert!(Rescorer::from_json(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn inconsistent_orientation_lowers_the_probability() {
        // Five matches turn by +0.5 rad at equal size; the sixth turns by -2 rad.
        let m0 = [0, 1, 2, 3, 4, 5, -1];
        let s0 = [0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 0.0];
        let o0 = [0.1f32, 1.0, 2.0, 3.0, 4.0, 5.0, 0.0];
        let mut o1: Vec<f32> = o0.iter().map(|o| o + 0.5).collect();
        o1[5] = 3.0;
        let sizes = [4.0f32; 7];
        let g = [
            Geometry {
                sizes: &sizes,
                orientations: &o0,
            },
            Geometry {
                sizes: &sizes,
                orientations: &o1,
            },
        ];
        let mut p = Vec::new();
        rescorer(&[3]).rescore(&m0, &s0, g, &mut p);
        assert!(p[..5].iter().all(|&v| (v - 0.5).abs() < 1e-5), "{p:?}");
        assert!(p[5] < 0.2, "{p:?}");
        assert_eq!(p[6], 0.0);
        // Below the floor: not a candidate.
        let low = [0.9, 0.9, 0.9, 0.9, 0.9, 0.1, 0.0];
        rescorer(&[3]).rescore(&m0, &low, g, &mut p);
        assert_eq!(p[5], 0.0);
    }
}
