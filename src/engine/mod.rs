//! The MaKeGNN CPU engine: pure, synchronous math (no async runtime, no transport types).
//!
//! One module per model stage, in forward order: [`encoder`], [`ica`] (built on [`attention`]),
//! [`bcas`] (matchability prediction and sampling), [`mkaca`], [`matching`] (Sinkhorn), then,
//! for a weights file that carries one and images that carry SIFT geometry, [`rescore`]
//! (geometric-consistency rescoring). The forward pass follows `docs/model.md`;
//! `train/model.py` and `train/rescore.py` are its reference.
//!
//! Threading: every parallel loop splits work into chunks fixed by the problem size and runs on
//! the *current* rayon pool, so outputs are bit-identical for any thread count. Callers choose
//! the pool (`ThreadPool::install`).

// Index loops are the clearest form for the numerical kernels here.
#![allow(clippy::needless_range_loop)]

pub(crate) mod attention;
pub(crate) mod bcas;
pub(crate) mod config;
pub(crate) mod encoder;
pub(crate) mod error;
pub(crate) mod ica;
pub(crate) mod interrupt;
pub(crate) mod linalg;
pub(crate) mod matching;
pub(crate) mod mkaca;
pub(crate) mod nn;
pub(crate) mod rescore;
pub(crate) mod rng;
pub(crate) mod simd;
pub(crate) mod weights;

pub use config::{
    exit_layers, num_samples, MatchOptions, ModelConfig, DEFAULT_RATIO, EXIT_CHECK_ITERATIONS,
    EXIT_POINT_CONFIDENCE,
};
pub use error::{EngineError, WeightsError};
pub use interrupt::{Interrupt, Never};
pub use matching::SinkhornKind;
pub use rescore::{Geometry, Rescorer};
pub use rng::{mix64, Rng};
pub use weights::{random_weights, ModelInfo};

use attention::{grow, AttnBufs};
use bcas::{PredBufs, Predictor, SampleBufs};
use encoder::Encoder;
use ica::IcaLayer;
use matching::{Matcher, SinkBufs};
use mkaca::{MkacaBufs, MkacaLayer};
use std::path::Path;
use std::time::{Duration, Instant};

/// Largest Sinkhorn iteration budget the engine accepts (a server may cap it lower).
pub const MAX_SINKHORN_ITERATIONS: usize = 10_000;

/// One image's input. Slices are row-major: `keypoints` n x 2 (x, y pixels), `descriptors` n x D.
/// `geometry`, each keypoint's SIFT size and orientation, is optional: the rescoring stage reads
/// it, the network does not.
#[derive(Clone, Copy, Debug)]
pub struct ImageInput<'a> {
    pub keypoints: &'a [f32],
    pub descriptors: &'a [f32],
    pub scores: Option<&'a [f32]>,
    pub geometry: Option<Geometry<'a>>,
    pub width: f32,
    pub height: f32,
}

impl ImageInput<'_> {
    pub fn len(&self) -> usize {
        self.keypoints.len() / 2
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }
}

/// Wall time spent per stage of one forward.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StageTimes {
    pub encoder: Duration,
    pub ica: Duration,
    pub bcas: Duration,
    pub mkaca: Duration,
    pub matching: Duration,
}

/// Intermediate features, kept on request (parity tests, debugging).
#[derive(Clone, Debug, Default)]
pub struct Intermediates {
    pub enc: [Vec<f32>; 2],
    /// Features after each layer (ICA layers, then BCAS+MKACA layers).
    pub layers: Vec<[Vec<f32>; 2]>,
    /// gamma of every BCAS layer.
    pub gammas: Vec<[Vec<f32>; 2]>,
    /// With pruning: which points are still active after every BCAS layer.
    pub active: Vec<[Vec<bool>; 2]>,
}

/// What one forward returns.
#[derive(Clone, Debug, Default)]
pub struct MatchOutput {
    /// For each keypoint of image A, the index of its match in B, or -1.
    pub matches0: Vec<i32>,
    pub matches1: Vec<i32>,
    /// Match confidences (0 where unmatched).
    pub scores0: Vec<f32>,
    pub scores1: Vec<f32>,
    /// Matchability: gamma of the last BCAS layer (SuperGlue config: 1 - P(dustbin)).
    pub matchability0: Vec<f32>,
    pub matchability1: Vec<f32>,
    /// Sampled indices of every BCAS layer, when asked for.
    pub sampled: Vec<[Vec<u32>; 2]>,
    pub intermediates: Option<Intermediates>,
    pub times: StageTimes,
    pub sinkhorn_iterations: usize,
    pub sinkhorn_log_domain: bool,
    /// BCAS + MKACA layers run: all of them, or fewer after an early exit.
    pub layers_run: usize,
    /// Whether the scores are the rescoring stage's (else the optimal matching's).
    pub rescored: bool,
}

/// Reusable memory for forwards. Buffers grow to the largest request seen and are then reused,
/// so a warm workspace makes no large allocation per call. One per worker.
#[derive(Default, Debug)]
pub struct Workspace {
    /// Normalized keypoints of each image, (x, y) interleaved.
    positions: [Vec<f32>; 2],
    /// The encoder's input rows (position, score, descriptor) of the image being encoded.
    encoder_input: Vec<f32>,
    /// Per-point features of each image, n x D: updated in place by every layer.
    features: [Vec<f32>; 2],
    /// Scratch of the same shape as `features` for the ICA layers.
    scratch: [Vec<f32>; 2],
    /// Matchability gamma of each image's points (the latest BCAS layer's).
    gamma: [Vec<f32>; 2],
    /// Each image's gamma-weighted mean feature (D), the BCAS predictor's global context.
    pooled: [Vec<f32>; 2],
    /// Indices sampled as matchable by the latest BCAS layer.
    sampled: [Vec<u32>; 2],
    /// Pruning: which points are still active, their indices, and the active rows of the
    /// final features.
    alive: [Vec<bool>; 2],
    active: [Vec<u32>; 2],
    active_features: [Vec<f32>; 2],
    prune_order: Vec<u32>,
    attn: AttnBufs,
    pred: PredBufs,
    mk: MkacaBufs,
    sample: SampleBufs,
    sink: SinkBufs,
    rescored: Vec<f32>,
}

/// A loaded model: folded weights, ready to run. `Sync`: share one across workers.
#[derive(Clone, Debug)]
pub struct Model {
    cfg: ModelConfig,
    info: ModelInfo,
    defaults: MatchOptions,
    encoder: Encoder,
    ica: Vec<IcaLayer>,
    bcas: Vec<Predictor>,
    mkaca: Vec<MkacaLayer>,
    matcher: Matcher,
    rescorer: Option<Rescorer>,
}

impl Model {
    /// Load a weights file (docs/weights.md).
    pub fn load(path: impl AsRef<Path>) -> Result<Self, WeightsError> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|source| WeightsError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_bytes(&bytes)
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self, WeightsError> {
        let (cfg, info, mut t) = weights::parse(bytes)?;
        let defaults = MatchOptions::from_metadata(&info.metadata)?;
        let rescorer = info
            .metadata
            .get("rescorer")
            .map(|j| Rescorer::from_json(j))
            .transpose()?;
        let (dim, heads) = (cfg.descriptor_dim, cfg.heads);
        let encoder = Encoder::load(&mut t, dim, &cfg.encoder_channels, cfg.encoder_scores)?;
        let ica = (0..cfg.ica_layers)
            .map(|l| IcaLayer::load(&mut t, l, dim, heads))
            .collect::<Result<_, _>>()?;
        let bcas = (0..cfg.bcas_layers)
            .map(|l| Predictor::load(&mut t, l, dim))
            .collect::<Result<_, _>>()?;
        let mkaca = (0..cfg.bcas_layers)
            .map(|l| MkacaLayer::load(&mut t, l, dim, heads))
            .collect::<Result<_, _>>()?;
        let matcher = Matcher::load(&mut t, dim)?;
        t.finish()?;
        Ok(Model {
            cfg,
            info,
            defaults,
            encoder,
            ica,
            bcas,
            mkaca,
            matcher,
            rescorer,
        })
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    pub fn info(&self) -> &ModelInfo {
        &self.info
    }

    /// The weights file's rescoring stage, if it carries one.
    pub fn rescorer(&self) -> Option<&Rescorer> {
        self.rescorer.as_ref()
    }

    /// The options a request starts from: `MatchOptions::default()` with the weights file's
    /// calibrated `match_threshold`, `prune_threshold` and `exit_confidence`, if it has them (a
    /// rescored pair's threshold defaults to the rescorer's own).
    pub fn default_options(&self) -> MatchOptions {
        self.defaults.clone()
    }

    /// Check one image's input against the model: lengths, finiteness, image bounds.
    pub fn validate_image(&self, which: &str, img: &ImageInput) -> Result<(), EngineError> {
        let dim = self.cfg.descriptor_dim;
        let f = |name: &str| format!("{which}.{name}");
        if !(img.width.is_finite() && img.height.is_finite() && img.width > 0.0 && img.height > 0.0)
        {
            return Err(EngineError::invalid(
                f("image_size"),
                format!(
                    "width and height must be positive and finite, got {} x {}",
                    img.width, img.height
                ),
            ));
        }
        if !img.keypoints.len().is_multiple_of(2) {
            return Err(EngineError::invalid(
                f("keypoints"),
                format!(
                    "{} values is not a list of (x, y) pairs",
                    img.keypoints.len()
                ),
            ));
        }
        let n = img.len();
        if img.descriptors.len() != n * dim {
            return Err(EngineError::invalid(
                f("descriptors"),
                format!(
                    "{} values for {n} keypoints; the model needs {n} x {dim}",
                    img.descriptors.len()
                ),
            ));
        }
        if let Some(s) = img.scores {
            if s.len() != n {
                return Err(EngineError::invalid(
                    f("scores"),
                    format!("{} scores for {n} keypoints", s.len()),
                ));
            }
            if let Some(i) = s.iter().position(|v| !v.is_finite()) {
                return Err(EngineError::invalid(
                    f("scores"),
                    format!("score {i} is not finite"),
                ));
            }
        }
        if let Some(g) = img.geometry {
            for (key, v) in [("sizes", g.sizes), ("orientations", g.orientations)] {
                if v.len() != n {
                    return Err(EngineError::invalid(
                        f(key),
                        format!("{} values for {n} keypoints", v.len()),
                    ));
                }
                if let Some(i) = v.iter().position(|v| !v.is_finite()) {
                    return Err(EngineError::invalid(
                        f(key),
                        format!("value {i} is not finite"),
                    ));
                }
            }
            if let Some(i) = g.sizes.iter().position(|&v| v <= 0.0) {
                return Err(EngineError::invalid(
                    f("sizes"),
                    format!("size {i} is {}; sizes must be positive", g.sizes[i]),
                ));
            }
        }
        for (i, p) in img.keypoints.chunks_exact(2).enumerate() {
            if !(p[0].is_finite() && p[1].is_finite()) {
                return Err(EngineError::invalid(
                    f("keypoints"),
                    format!("keypoint {i} is not finite"),
                ));
            }
            if p[0] < 0.0 || p[1] < 0.0 || p[0] > img.width || p[1] > img.height {
                return Err(EngineError::invalid(
                    f("keypoints"),
                    format!(
                        "keypoint {i} ({}, {}) lies outside the {} x {} image",
                        p[0], p[1], img.width, img.height
                    ),
                ));
            }
        }
        if let Some(i) = img.descriptors.iter().position(|v| !v.is_finite()) {
            return Err(EngineError::invalid(
                f("descriptors"),
                format!("value {i} (keypoint {}) is not finite", i / dim),
            ));
        }
        Ok(())
    }

    /// Check the options.
    pub fn validate_options(&self, o: &MatchOptions) -> Result<(), EngineError> {
        if !MatchOptions::valid_threshold(o.threshold) {
            return Err(EngineError::invalid(
                "options.threshold",
                "must lie in [0, 1]",
            ));
        }
        if !o
            .rescored_threshold
            .is_none_or(MatchOptions::valid_threshold)
        {
            return Err(EngineError::invalid(
                "options.rescored_threshold",
                "must lie in [0, 1]",
            ));
        }
        if o.sinkhorn_iters == 0 || o.sinkhorn_iters > MAX_SINKHORN_ITERATIONS {
            return Err(EngineError::invalid(
                "options.sinkhorn_iterations",
                format!("must lie in 1..={MAX_SINKHORN_ITERATIONS}"),
            ));
        }
        if !(o.sinkhorn_tol.is_finite() && o.sinkhorn_tol >= 0.0) {
            return Err(EngineError::invalid(
                "options.sinkhorn_tolerance",
                "must be finite and >= 0",
            ));
        }
        if !(o.ratio.is_finite() && o.ratio > 0.0 && o.ratio <= 1.0) {
            return Err(EngineError::invalid(
                "options.sampling_ratio",
                "must lie in (0, 1]",
            ));
        }
        if o.k == Some(0) {
            return Err(EngineError::invalid("options.k", "must be at least 1"));
        }
        if !MatchOptions::valid_exit(o.exit_confidence) {
            return Err(EngineError::invalid(
                "options.exit_confidence",
                "must lie in [0, 1]",
            ));
        }
        if !MatchOptions::valid_prune(o.prune_threshold) {
            return Err(EngineError::invalid(
                "options.prune_threshold",
                "must lie in [0, 1)",
            ));
        }
        Ok(())
    }

    /// Whether a pair gets rescored: the file carries a rescorer, both images carry geometry and
    /// `opts.rescore` does not turn it off. `opts.rescore == Some(true)` without the file's
    /// rescorer or either image's geometry is an invalid request.
    pub fn rescoring(
        &self,
        a: &ImageInput,
        b: &ImageInput,
        opts: &MatchOptions,
    ) -> Result<bool, EngineError> {
        let stage = self.rescore_stage(a, b, opts);
        if opts.rescore == Some(true) && stage.is_none() {
            let why = if self.rescorer.is_none() {
                "this weights file carries no rescorer (ModelInfo.rescorer)"
            } else {
                "rescoring needs sizes and orientations of both images"
            };
            return Err(EngineError::invalid("options.rescore", why));
        }
        Ok(stage.is_some())
    }

    /// The rescorer and both images' geometry when a pair gets rescored (see
    /// [`Model::rescoring`]).
    fn rescore_stage<'a>(
        &'a self,
        a: &ImageInput<'a>,
        b: &ImageInput<'a>,
        opts: &MatchOptions,
    ) -> Option<(&'a Rescorer, [Geometry<'a>; 2])> {
        match (&self.rescorer, a.geometry, b.geometry) {
            (Some(r), Some(g0), Some(g1)) if opts.rescore != Some(false) => Some((r, [g0, g1])),
            _ => None,
        }
    }

    /// Multiply-adds x 2 of one forward (attention, projections, MLPs, Sinkhorn).
    pub fn flops(&self, m: usize, n: usize, opts: &MatchOptions, iters_run: usize) -> f64 {
        let k0 = num_samples(m, opts.ratio, opts.k);
        let k1 = num_samples(n, opts.ratio, opts.k);
        let d = self.cfg.descriptor_dim as f64;
        let mut f = 0.0;
        let enc: f64 = self
            .encoder
            .mlp
            .layers
            .iter()
            .map(|l| 2.0 * (l.n_in * l.n_out) as f64)
            .sum();
        f += enc * (m + n) as f64;
        f += self.ica.iter().map(|l| l.flops(m, n)).sum::<f64>();
        f += self
            .mkaca
            .iter()
            .map(|l| l.flops(m, n, k0, k1))
            .sum::<f64>();
        // predictor: 3D x D, D x 3D, D x D, D x 1 per point
        f +=
            self.bcas.len() as f64 * 2.0 * (m + n) as f64 * (3.0 * d * d + 3.0 * d * d + d * d + d);
        f += self.matcher.flops(m, n, iters_run);
        f
    }

    /// Start the optimal matching of the features `f` (rows of D), over the `active` points of
    /// each image when pruning left some out: their rows gathered, projected, scored.
    #[allow(clippy::too_many_arguments)]
    fn prepare_points(
        &self,
        f: [&[f32]; 2],
        n: [usize; 2],
        active: Option<[&[u32]; 2]>,
        compact: &mut [Vec<f32>; 2],
        sink: &mut SinkBufs,
        sinkhorn: SinkhornKind,
    ) -> matching::Plan {
        let Some([a0, a1]) = active else {
            return self.matcher.prepare(f[0], n[0], f[1], n[1], sinkhorn, sink);
        };
        let dim = self.cfg.descriptor_dim;
        let [c0, c1] = compact;
        let (c0, c1) = (grow(c0, a0.len() * dim), grow(c1, a1.len() * dim));
        mkaca::gather_rows(f[0], dim, a0, c0);
        mkaca::gather_rows(f[1], dim, a1, c1);
        self.matcher
            .prepare(c0, a0.len(), c1, a1.len(), sinkhorn, sink)
    }

    /// Finish a matching started by [`Model::prepare_points`]: Sinkhorn on to the request's
    /// iterations, the matches, scattered back to all `n` points of each image when pruned.
    fn finish_points(
        &self,
        plan: &mut matching::Plan,
        n: [usize; 2],
        active: Option<[&[u32]; 2]>,
        sink: &mut SinkBufs,
        opts: &MatchOptions,
        stop: &dyn Interrupt,
    ) -> Result<matching::Assignment, EngineError> {
        self.matcher
            .run(plan, opts.sinkhorn_iters, opts.sinkhorn_tol, sink, stop)?;
        let local = self.matcher.assignment(plan, opts.threshold, sink);
        Ok(match active {
            None => local,
            Some(a) => matching::scatter(local, a, n),
        })
    }

    /// Run the model on one pair. Validates inputs first; never panics on bad input.
    pub fn forward(
        &self,
        ws: &mut Workspace,
        a: &ImageInput,
        b: &ImageInput,
        opts: &MatchOptions,
    ) -> Result<MatchOutput, EngineError> {
        self.forward_interruptible(ws, a, b, opts, &Never)
    }

    /// [`Model::forward`] that gives up with [`EngineError::Interrupted`] soon after `stop`
    /// fires (see [`interrupt`]).
    pub fn forward_interruptible(
        &self,
        ws: &mut Workspace,
        a: &ImageInput,
        b: &ImageInput,
        opts: &MatchOptions,
        stop: &dyn Interrupt,
    ) -> Result<MatchOutput, EngineError> {
        self.validate_image("image0", a)?;
        self.validate_image("image1", b)?;
        self.validate_options(opts)?;
        self.rescoring(a, b, opts)?;
        self.forward_unchecked(ws, a, b, opts, SinkhornKind::Scaling, stop)
    }

    /// Forward with a chosen Sinkhorn implementation (inputs already validated). The only error
    /// is [`EngineError::Interrupted`]. Rescores where [`Model::rescoring`] allows it.
    pub fn forward_unchecked(
        &self,
        ws: &mut Workspace,
        a: &ImageInput,
        b: &ImageInput,
        opts: &MatchOptions,
        sinkhorn: SinkhornKind,
        stop: &dyn Interrupt,
    ) -> Result<MatchOutput, EngineError> {
        let check = || {
            if stop.interrupted() {
                Err(EngineError::Interrupted)
            } else {
                Ok(())
            }
        };
        let (m, n) = (a.len(), b.len());
        let dim = self.cfg.descriptor_dim;
        // With rescoring, the optimal matching hands over its candidates (mutual matches above
        // the rescorer's floor) and the request's threshold applies to the rescored probability.
        let rescorer = self.rescore_stage(a, b, opts);
        let net_opts;
        let opts = match rescorer {
            Some((r, _)) => {
                net_opts = MatchOptions {
                    threshold: r.floor(),
                    ..opts.clone()
                };
                &net_opts
            }
            None => opts,
        };
        let mut out = MatchOutput {
            rescored: rescorer.is_some(),
            ..MatchOutput::default()
        };
        if m == 0 || n == 0 {
            out.matches0 = vec![-1; m];
            out.matches1 = vec![-1; n];
            out.scores0 = vec![0.0; m];
            out.scores1 = vec![0.0; n];
            out.matchability0 = vec![0.0; m];
            out.matchability1 = vec![0.0; n];
            return Ok(out);
        }
        let mut inter = opts.keep_intermediates.then(Intermediates::default);
        let ns = [m, n];
        let imgs = [a, b];

        // Encoder.
        let encoder_start = Instant::now();
        for s in 0..2 {
            let pos = grow(&mut ws.positions[s], 2 * ns[s]);
            encoder::normalize_keypoints(imgs[s].keypoints, imgs[s].width, imgs[s].height, pos);
            let input = grow(&mut ws.encoder_input, ns[s] * self.encoder.in_channels());
            let feat = grow(&mut ws.features[s], ns[s] * dim);
            self.encoder
                .forward(pos, imgs[s].scores, imgs[s].descriptors, ns[s], input, feat);
        }
        let [f0, f1] = &mut ws.features;
        let [scratch0, scratch1] = &mut ws.scratch;
        let (f0, f1) = (&mut f0[..m * dim], &mut f1[..n * dim]);
        let (scratch0, scratch1) = (grow(scratch0, m * dim), grow(scratch1, n * dim));
        if let Some(it) = inter.as_mut() {
            it.enc = [f0.to_vec(), f1.to_vec()];
        }
        out.times.encoder = encoder_start.elapsed();

        // ICA layers.
        let ica_start = Instant::now();
        for layer in &self.ica {
            check()?;
            layer.forward(f0, f1, m, n, scratch0, scratch1, &mut ws.attn, stop);
            if let Some(it) = inter.as_mut() {
                it.layers.push([f0.to_vec(), f1.to_vec()]);
            }
        }
        out.times.ica = ica_start.elapsed();

        // BCAS + MKACA layers.
        let mut exited = None;
        // Whether pruning has left any point out (then `ws.active` lists the active ones).
        let mut pruned = false;
        if !self.bcas.is_empty() {
            let radius = [
                bcas::nms_radius(&ws.positions[0], m),
                bcas::nms_radius(&ws.positions[1], n),
            ];
            let ks = [
                num_samples(m, opts.ratio, opts.k),
                num_samples(n, opts.ratio, opts.k),
            ];
            let [g0, g1] = &mut ws.gamma;
            let (g0, g1) = (grow(g0, m), grow(g1, n));
            for s in 0..2 {
                ws.alive[s].clear();
                ws.alive[s].resize(ns[s], true);
            }
            for (l, (pred, mk)) in self.bcas.iter().zip(&self.mkaca).enumerate() {
                check()?;
                let bcas_start = Instant::now();
                let [pooled0, pooled1] = &mut ws.pooled;
                let (pooled0, pooled1) = (grow(pooled0, dim), grow(pooled1, dim));
                bcas::weighted_pool(f0, m, dim, (l > 0).then_some(&*g0), pooled0);
                bcas::weighted_pool(f1, n, dim, (l > 0).then_some(&*g1), pooled1);
                pred.forward(f0, m, pooled0, pooled1, g0, &mut ws.pred);
                pred.forward(f1, n, pooled1, pooled0, g1, &mut ws.pred);
                if opts.prune_threshold > 0.0 {
                    for (s, g) in [&*g0, &*g1].into_iter().enumerate() {
                        let t = opts.prune_threshold;
                        bcas::prune(g, t, ks[s], &mut ws.alive[s], &mut ws.prune_order);
                        let alive = &ws.alive[s];
                        let active = &mut ws.active[s];
                        active.clear();
                        active.extend((0..ns[s] as u32).filter(|&i| alive[i as usize]));
                        pruned |= active.len() < ns[s];
                    }
                }
                bcas::sample(
                    &ws.positions[0],
                    g0,
                    radius[0],
                    ks[0],
                    &mut ws.sampled[0],
                    &mut ws.sample,
                );
                bcas::sample(
                    &ws.positions[1],
                    g1,
                    radius[1],
                    ks[1],
                    &mut ws.sampled[1],
                    &mut ws.sample,
                );
                if opts.return_indices {
                    out.sampled
                        .push([ws.sampled[0].clone(), ws.sampled[1].clone()]);
                }
                if let Some(it) = inter.as_mut() {
                    it.gammas.push([g0.to_vec(), g1.to_vec()]);
                    if opts.prune_threshold > 0.0 {
                        it.active.push([ws.alive[0].clone(), ws.alive[1].clone()]);
                    }
                }
                out.times.bcas += bcas_start.elapsed();
                let mkaca_start = Instant::now();
                let active = |s: usize| (ws.active[s].len() < ns[s]).then_some(&ws.active[s][..]);
                mk.forward(
                    [&mut *f0, &mut *f1],
                    [m, n],
                    [g0, g1],
                    [&ws.sampled[0], &ws.sampled[1]],
                    if pruned {
                        [active(0), active(1)]
                    } else {
                        [None, None]
                    },
                    dim,
                    &mut ws.mk,
                    &mut ws.attn,
                    stop,
                );
                if let Some(it) = inter.as_mut() {
                    it.layers.push([f0.to_vec(), f1.to_vec()]);
                }
                out.times.mkaca += mkaca_start.elapsed();
                out.layers_run = l + 1;
                if opts.exit_confidence > 0.0 && exit_layers(self.bcas.len()).contains(&l) {
                    // The check: the first EXIT_CHECK_ITERATIONS Sinkhorn iterations of this
                    // layer's matching; when confident enough, the same Sinkhorn goes on.
                    check()?;
                    let start = Instant::now();
                    let active = pruned.then_some([&ws.active[0][..], &ws.active[1][..]]);
                    let mut plan = self.prepare_points(
                        [&*f0, &*f1],
                        [m, n],
                        active,
                        &mut ws.active_features,
                        &mut ws.sink,
                        sinkhorn,
                    );
                    let iters = opts.sinkhorn_iters.min(EXIT_CHECK_ITERATIONS);
                    self.matcher
                        .run(&mut plan, iters, opts.sinkhorn_tol, &mut ws.sink, stop)?;
                    let confident = self
                        .matcher
                        .assignment(&plan, opts.threshold, &mut ws.sink)
                        .confident;
                    let points = active.map_or(m + n, |[a0, a1]| a0.len() + a1.len());
                    if confident as f64 >= opts.exit_confidence as f64 * points as f64 {
                        exited = Some(self.finish_points(
                            &mut plan,
                            [m, n],
                            active,
                            &mut ws.sink,
                            opts,
                            stop,
                        )?);
                    }
                    out.times.matching += start.elapsed();
                    if exited.is_some() {
                        break;
                    }
                }
            }
        }

        // Optimal matching, over the points still active (unless a layer exited early).
        check()?;
        let matching_start = Instant::now();
        let mut asg = match exited {
            Some(asg) => asg,
            None => {
                let active = pruned.then_some([&ws.active[0][..], &ws.active[1][..]]);
                let mut plan = self.prepare_points(
                    [&*f0, &*f1],
                    [m, n],
                    active,
                    &mut ws.active_features,
                    &mut ws.sink,
                    sinkhorn,
                );
                let asg =
                    self.finish_points(&mut plan, [m, n], active, &mut ws.sink, opts, stop)?;
                out.times.matching += matching_start.elapsed();
                asg
            }
        };
        if self.bcas.is_empty() {
            out.matchability0 = asg.assigned0;
            out.matchability1 = asg.assigned1;
        } else {
            out.matchability0 = ws.gamma[0][..m].to_vec();
            out.matchability1 = ws.gamma[1][..n].to_vec();
        }
        if let Some((r, g)) = rescorer {
            let start = Instant::now();
            r.rescore(&asg.matches0, &asg.scores0, g, &mut ws.rescored);
            let threshold = opts.rescored_threshold.unwrap_or(r.threshold());
            asg.scores1.iter_mut().for_each(|v| *v = 0.0);
            asg.matches1.iter_mut().for_each(|v| *v = -1);
            for (i, &p) in ws.rescored.iter().enumerate() {
                match usize::try_from(asg.matches0[i]) {
                    Ok(j) if p > threshold => {
                        asg.scores0[i] = p;
                        asg.matches1[j] = i as i32;
                        asg.scores1[j] = p;
                    }
                    _ => {
                        asg.matches0[i] = -1;
                        asg.scores0[i] = 0.0;
                    }
                }
            }
            out.times.matching += start.elapsed();
        }
        out.matches0 = std::mem::take(&mut asg.matches0);
        out.matches1 = std::mem::take(&mut asg.matches1);
        out.scores0 = std::mem::take(&mut asg.scores0);
        out.scores1 = std::mem::take(&mut asg.scores1);
        out.sinkhorn_iterations = asg.iterations;
        out.sinkhorn_log_domain = asg.log_domain;
        out.intermediates = inter;
        Ok(out)
    }
}
