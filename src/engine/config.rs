//! Model configuration (read from the weights metadata) and per-call options.

use super::error::WeightsError;
use std::collections::HashMap;

/// Architecture hyper-parameters, stored in the weights file's metadata (docs/weights.md).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ModelConfig {
    /// Descriptor dimension D, also the network width.
    pub descriptor_dim: usize,
    /// Attention heads H (D % H == 0).
    pub heads: usize,
    /// Number of ICA (full self + cross attention) layers, L1.
    pub ica_layers: usize,
    /// Number of BCAS + MKACA layers, L2. 0 with a 3-channel encoder is SuperGlue.
    pub bcas_layers: usize,
    /// Hidden widths of the keypoint encoder MLP (input 2 or 3, output D).
    pub encoder_channels: Vec<usize>,
    /// Whether the encoder takes detection scores as a third input channel.
    pub encoder_scores: bool,
}

impl ModelConfig {
    /// The paper's configuration for RootSIFT: D = 128, 4 heads, L1 = 3, L2 = 6.
    pub fn paper() -> Self {
        ModelConfig {
            descriptor_dim: 128,
            heads: 4,
            ica_layers: 3,
            bcas_layers: 6,
            encoder_channels: vec![32, 64, 128, 256],
            encoder_scores: false,
        }
    }

    /// The SuperGlue architecture: 9 full layers, (x, y, score) encoder.
    pub fn superglue() -> Self {
        ModelConfig {
            ica_layers: 9,
            bcas_layers: 0,
            encoder_scores: true,
            ..Self::paper()
        }
    }

    pub fn is_superglue(&self) -> bool {
        self.bcas_layers == 0
    }

    pub(crate) fn from_metadata(meta: &HashMap<String, String>) -> Result<Self, WeightsError> {
        fn get<'a>(
            m: &'a HashMap<String, String>,
            k: &'static str,
        ) -> Result<&'a str, WeightsError> {
            m.get(k)
                .map(String::as_str)
                .ok_or(WeightsError::MissingMetadata(k))
        }
        fn num(m: &HashMap<String, String>, k: &'static str) -> Result<usize, WeightsError> {
            let v = get(m, k)?;
            v.trim().parse().map_err(|_| WeightsError::BadMetadata {
                key: k,
                value: v.to_string(),
            })
        }
        let enc = get(meta, "encoder_channels")?;
        let encoder_channels = enc
            .split(',')
            .filter(|s| !s.trim().is_empty())
            .map(|s| s.trim().parse::<usize>())
            .collect::<Result<Vec<_>, _>>()
            .map_err(|_| WeightsError::BadMetadata {
                key: "encoder_channels",
                value: enc.into(),
            })?;
        let scores = get(meta, "encoder_scores")?;
        let encoder_scores = match scores {
            "true" => true,
            "false" => false,
            _ => {
                return Err(WeightsError::BadMetadata {
                    key: "encoder_scores",
                    value: scores.into(),
                })
            }
        };
        let cfg = ModelConfig {
            descriptor_dim: num(meta, "descriptor_dim")?,
            heads: num(meta, "heads")?,
            ica_layers: num(meta, "ica_layers")?,
            bcas_layers: num(meta, "bcas_layers")?,
            encoder_channels,
            encoder_scores,
        };
        if cfg.descriptor_dim == 0
            || cfg.heads == 0
            || !cfg.descriptor_dim.is_multiple_of(cfg.heads)
        {
            return Err(WeightsError::BadMetadata {
                key: "heads",
                value: format!("{} heads for D = {}", cfg.heads, cfg.descriptor_dim),
            });
        }
        Ok(cfg)
    }
}

/// Default sampling ratio at inference: 128 matchable keypoints per 2000.
pub const DEFAULT_RATIO: f64 = 128.0 / 2000.0;

/// Per-call options.
#[derive(Clone, Debug, PartialEq)]
pub struct MatchOptions {
    /// Keep a mutual match only when its score exceeds this (default 0.2, or the weights file's
    /// `match_threshold`: `Model::default_options`).
    pub threshold: f32,
    /// Sinkhorn iterations (default 100).
    pub sinkhorn_iters: usize,
    /// Stop Sinkhorn early once every row marginal is within this relative error (0 disables).
    pub sinkhorn_tol: f32,
    /// Fraction of keypoints sampled as matchable per BCAS layer (default 128/2000).
    pub ratio: f64,
    /// Explicit number of sampled keypoints per image (overrides `ratio`).
    pub k: Option<usize>,
    /// Return the sampled indices of every BCAS layer.
    pub return_indices: bool,
    /// Keep intermediate features (for parity tests and debugging; allocates).
    pub keep_intermediates: bool,
    /// Pruning threshold on the matchability gamma, in [0, 1); 0 (the default, or the weights
    /// file's `prune_threshold`) runs every point through every layer. See docs/model.md
    /// "Pruning".
    pub prune_threshold: f32,
    /// Early exit, in [0, 1]: after each MKACA layer of [`exit_layers`], stop when at least this
    /// share of the (active) points is confidently assigned (docs/model.md "Early exit"); 0 (the
    /// default, or the weights file's `exit_confidence`) runs every layer.
    pub exit_confidence: f32,
    /// Geometric-consistency rescoring: `None` (the default) rescores whenever the weights file
    /// carries a rescorer and both images carry sizes and orientations; `Some(false)` never;
    /// `Some(true)` requires it (`Model::rescoring`).
    pub rescore: Option<bool>,
    /// The threshold on the rescored probability when a pair is rescored (`threshold` applies
    /// otherwise); `None` (the default): the weights file's rescorer's calibrated one.
    pub rescored_threshold: Option<f32>,
}

/// Early exit: a point is confident when one entry of its row (image A) or column (image B) of
/// the plan, a real match or the dustbin, holds at least this share of its mass.
pub const EXIT_POINT_CONFIDENCE: f32 = 0.9;

/// Early exit: a check decides on the plan after this many Sinkhorn iterations (or the
/// request's, if fewer); when it exits, the same Sinkhorn goes on to the request's iterations.
pub const EXIT_CHECK_ITERATIONS: usize = 20;

/// The BCAS + MKACA layers (0-based) after which early exit is checked: from the middle one to
/// the last but one (2, 3 and 4 of 6).
pub fn exit_layers(layers: usize) -> std::ops::Range<usize> {
    (layers.div_ceil(2)).saturating_sub(1)..layers.saturating_sub(1)
}

impl Default for MatchOptions {
    fn default() -> Self {
        MatchOptions {
            threshold: 0.2,
            sinkhorn_iters: 100,
            sinkhorn_tol: 1e-5,
            ratio: DEFAULT_RATIO,
            k: None,
            return_indices: false,
            keep_intermediates: false,
            prune_threshold: 0.0,
            exit_confidence: 0.0,
            rescore: None,
            rescored_threshold: None,
        }
    }
}

impl MatchOptions {
    /// A match threshold is a score in [0, 1].
    pub(crate) fn valid_threshold(t: f32) -> bool {
        t.is_finite() && (0.0..=1.0).contains(&t)
    }

    /// A pruning threshold is a matchability in [0, 1).
    pub(crate) fn valid_prune(t: f32) -> bool {
        t.is_finite() && (0.0..1.0).contains(&t)
    }

    /// An early-exit share is a fraction in [0, 1].
    pub(crate) fn valid_exit(t: f32) -> bool {
        t.is_finite() && (0.0..=1.0).contains(&t)
    }

    /// The defaults of a weights file: `MatchOptions::default()` with the file's calibrated
    /// `match_threshold` and its `prune_threshold` where its metadata carries them
    /// (docs/weights.md).
    pub(crate) fn from_metadata(
        meta: &std::collections::BTreeMap<String, String>,
    ) -> Result<Self, WeightsError> {
        let mut opts = MatchOptions::default();
        let get = |key: &'static str, valid: fn(f32) -> bool| {
            meta.get(key)
                .map(|v| {
                    v.trim().parse().ok().filter(|&t| valid(t)).ok_or_else(|| {
                        WeightsError::BadMetadata {
                            key,
                            value: v.clone(),
                        }
                    })
                })
                .transpose()
        };
        if let Some(t) = get("match_threshold", Self::valid_threshold)? {
            opts.threshold = t;
        }
        if let Some(t) = get("prune_threshold", Self::valid_prune)? {
            opts.prune_threshold = t;
        }
        if let Some(t) = get("exit_confidence", Self::valid_exit)? {
            opts.exit_confidence = t;
        }
        Ok(opts)
    }
}

/// k_I = clamp(round(ratio * n), 1, n); 0 for an empty image. Rounds half away from zero.
pub fn num_samples(n: usize, ratio: f64, k: Option<usize>) -> usize {
    if n == 0 {
        return 0;
    }
    let k = k.unwrap_or_else(|| (ratio * n as f64 + 0.5).floor().max(0.0) as usize);
    k.clamp(1, n)
}
