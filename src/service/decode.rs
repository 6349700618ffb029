//! Request decoding and validation: proto messages to owned engine inputs, with
//! INVALID_ARGUMENT naming the field on any problem, in two steps. [`plan_request`] reads what
//! admission needs (keypoint counts, options, hence the cost) without touching the descriptor
//! bytes; [`decode_planned`] then decodes and checks the rest, after admission, so a flood of
//! large requests is refused before any is decoded. The engine's own checks
//! (`Model::validate_image`, `Model::validate_options`) run here, on the request path, so a bad
//! request never reaches the queue.

use super::config::Limits;
use super::error::ServiceError;
use super::proto;
use crate::engine::{Geometry, ImageInput, MatchOptions, Model};

/// One image, decoded and owned.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OwnedImage {
    pub keypoints: Vec<f32>,
    pub descriptors: Vec<f32>,
    pub scores: Option<Vec<f32>>,
    /// SIFT sizes and orientations, both or neither.
    pub geometry: Option<(Vec<f32>, Vec<f32>)>,
    pub width: f32,
    pub height: f32,
}

impl OwnedImage {
    pub fn as_input(&self) -> ImageInput<'_> {
        ImageInput {
            keypoints: &self.keypoints,
            descriptors: &self.descriptors,
            scores: self.scores.as_deref(),
            geometry: self.geometry.as_ref().map(|(s, o)| Geometry {
                sizes: s,
                orientations: o,
            }),
            width: self.width,
            height: self.height,
        }
    }

    pub fn len(&self) -> usize {
        self.keypoints.len() / 2
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }
}

/// A validated request, ready for the queue.
#[derive(Clone, Debug)]
pub struct DecodedRequest {
    pub id: String,
    pub images: [OwnedImage; 2],
    pub options: MatchOptions,
    cost: usize,
}

impl DecodedRequest {
    /// Admission and batching cost ([`request_cost`]).
    pub fn cost(&self) -> usize {
        self.cost
    }

    /// Keypoints of both images.
    pub fn keypoints(&self) -> usize {
        self.images[0].len() + self.images[1].len()
    }
}

/// Sinkhorn iterations that cost about as much as the rest of a forward. Both grow with the
/// product of the keypoint counts; the scaling form's iteration is about this share of a forward
/// (`docs/benchmarks.md`, shipped weights), the log-domain form's several times more, so a
/// budget that falls back is undercounted.
pub const SINKHORN_ITERATIONS_PER_FORWARD: usize = 1000;

/// Cost of a pair in keypoint units, the unit of admission and batching: the keypoints of both
/// images, plus the Sinkhorn iteration budget as a share of a forward
/// ([`SINKHORN_ITERATIONS_PER_FORWARD`]). The default 100 iterations add a tenth; the budget is
/// counted in full although Sinkhorn usually stops early, because a request may not.
pub fn request_cost(n0: usize, n1: usize, sinkhorn_iters: usize) -> usize {
    let n = n0 + n1;
    n.saturating_add(n.saturating_mul(sinkhorn_iters) / SINKHORN_ITERATIONS_PER_FORWARD)
}

/// What admission needs to know about a request, read without decoding its descriptors.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    pub options: MatchOptions,
    pub cost: usize,
}

/// Check a request's id, keypoint counts and options against the model and the limits, and
/// price it ([`request_cost`]). A request that could never be admitted (its cost exceeds the
/// whole queue's) is INVALID_ARGUMENT, not a retryable RESOURCE_EXHAUSTED.
pub fn plan_request(
    model: &Model,
    limits: &Limits,
    req: &proto::MatchRequest,
) -> Result<Plan, ServiceError> {
    check_id(&req.id, limits)?;
    let n0 = keypoint_count("image0", req.image0.as_ref(), limits)?;
    let n1 = keypoint_count("image1", req.image1.as_ref(), limits)?;
    let options = decode_options(model.default_options(), req.options.as_ref(), limits)?;
    model.validate_options(&options)?;
    let cost = request_cost(n0, n1, options.sinkhorn_iters);
    if cost > limits.max_queued_keypoints {
        return Err(ServiceError::invalid(
            "options.sinkhorn_iterations",
            format!(
                "{n0} + {n1} keypoints with {} Sinkhorn iterations cost {cost} keypoint units, \
                 more than this server ever admits at once ({}); send fewer iterations or \
                 keypoints",
                options.sinkhorn_iters, limits.max_queued_keypoints
            ),
        ));
    }
    Ok(Plan { options, cost })
}

/// A request id within the length limit.
fn check_id(id: &str, limits: &Limits) -> Result<(), ServiceError> {
    if id.len() > limits.max_id_bytes {
        return Err(ServiceError::invalid(
            "id",
            format!(
                "{} bytes exceed the limit of {}",
                id.len(),
                limits.max_id_bytes
            ),
        ));
    }
    Ok(())
}

/// Keypoints of one image: present, (x, y) pairs, within the per-image limit.
fn keypoint_count(
    which: &str,
    img: Option<&proto::Image>,
    limits: &Limits,
) -> Result<usize, ServiceError> {
    let img = img.ok_or_else(|| ServiceError::invalid(which, "missing"))?;
    if img.keypoints.len() % 2 != 0 {
        return Err(ServiceError::invalid(
            format!("{which}.keypoints"),
            format!(
                "{} values is not a list of (x, y) pairs",
                img.keypoints.len()
            ),
        ));
    }
    let n = img.keypoints.len() / 2;
    if n > limits.max_keypoints_per_image {
        return Err(ServiceError::invalid(
            format!("{which}.keypoints"),
            format!(
                "{n} keypoints exceed the server limit of {} per image",
                limits.max_keypoints_per_image
            ),
        ));
    }
    Ok(n)
}

/// Decode one image whose keypoint count [`plan_request`] has checked.
fn decode_image(
    which: &str,
    img: Option<proto::Image>,
    dim: usize,
) -> Result<OwnedImage, ServiceError> {
    let img = img.ok_or_else(|| ServiceError::invalid(which, "missing"))?;
    let f = |name: &str| format!("{which}.{name}");
    let n = img.keypoints.len() / 2;
    use proto::image::Descriptors;
    let descriptors = match img.descriptors {
        None if n == 0 => Vec::new(),
        None => {
            return Err(ServiceError::invalid(
                f("descriptors"),
                format!("missing: set f32_le or f16_le ({n} x {dim} values)"),
            ))
        }
        Some(Descriptors::F32Le(b)) => {
            if b.len() != n * dim * 4 {
                return Err(ServiceError::invalid(
                    f("descriptors.f32_le"),
                    format!(
                        "{} bytes for {n} keypoints; the model needs {n} x {dim} x 4 = {} bytes",
                        b.len(),
                        n * dim * 4
                    ),
                ));
            }
            crate::engine::weights::f32_from_le(&b)
        }
        Some(Descriptors::F16Le(b)) => {
            if b.len() != n * dim * 2 {
                return Err(ServiceError::invalid(
                    f("descriptors.f16_le"),
                    format!(
                        "{} bytes for {n} keypoints; the model needs {n} x {dim} x 2 = {} bytes",
                        b.len(),
                        n * dim * 2
                    ),
                ));
            }
            crate::engine::weights::f32_from_f16_le(&b)
        }
    };
    let scores = if img.scores.is_empty() {
        None
    } else {
        Some(img.scores)
    };
    let geometry = match (img.sizes.is_empty(), img.orientations.is_empty()) {
        (true, true) => None,
        (false, false) => Some((img.sizes, img.orientations)),
        (empty_sizes, _) => {
            let (sent, missing) = if empty_sizes {
                ("orientations", "sizes")
            } else {
                ("sizes", "orientations")
            };
            return Err(ServiceError::invalid(
                f(missing),
                format!("missing: {sent} were sent, and sizes and orientations go together"),
            ));
        }
    };
    Ok(OwnedImage {
        keypoints: img.keypoints,
        descriptors,
        scores,
        geometry,
        width: img.width,
        height: img.height,
    })
}

/// Proto options over `defaults` (the model's: `Model::default_options`); unset fields keep them.
/// The Sinkhorn iteration budget is capped by `limits.max_sinkhorn_iterations`.
pub fn decode_options(
    defaults: MatchOptions,
    o: Option<&proto::MatchOptions>,
    limits: &Limits,
) -> Result<MatchOptions, ServiceError> {
    let default_iters = defaults.sinkhorn_iters;
    let mut opts = defaults;
    let Some(o) = o else { return Ok(opts) };
    if let Some(t) = o.threshold {
        opts.threshold = t;
        opts.rescored_threshold = Some(t);
    }
    if o.rescore.is_some() {
        opts.rescore = o.rescore;
    }
    if let Some(i) = o.sinkhorn_iterations {
        let i = usize::try_from(i).unwrap_or(usize::MAX);
        if i > limits.max_sinkhorn_iterations {
            return Err(ServiceError::invalid(
                "options.sinkhorn_iterations",
                format!(
                    "{i} exceeds this server's limit of {} (Sinkhorn stops early at its \
                     tolerance; the default budget is {})",
                    limits.max_sinkhorn_iterations, default_iters
                ),
            ));
        }
        opts.sinkhorn_iters = i;
    }
    if let Some(r) = o.sampling_ratio {
        opts.ratio = r;
    }
    if let Some(k) = o.k {
        opts.k = Some(
            usize::try_from(k)
                .map_err(|_| ServiceError::invalid("options.k", "does not fit this machine"))?,
        );
    }
    if let Some(t) = o.sinkhorn_tolerance {
        opts.sinkhorn_tol = t;
    }
    if let Some(t) = o.prune_threshold {
        opts.prune_threshold = t;
    }
    if let Some(t) = o.exit_confidence {
        opts.exit_confidence = t;
    }
    opts.return_indices = o.return_sampled_indices;
    Ok(opts)
}

/// Decode and validate a planned request (see [`plan_request`]).
pub fn decode_planned(
    model: &Model,
    req: proto::MatchRequest,
    plan: Plan,
) -> Result<DecodedRequest, ServiceError> {
    let dim = model.config().descriptor_dim;
    let a = decode_image("image0", req.image0, dim)?;
    let b = decode_image("image1", req.image1, dim)?;
    model.validate_image("image0", &a.as_input())?;
    model.validate_image("image1", &b.as_input())?;
    model.rescoring(&a.as_input(), &b.as_input(), &plan.options)?;
    Ok(DecodedRequest {
        id: req.id,
        images: [a, b],
        options: plan.options,
        cost: plan.cost,
    })
}

/// Check a MatchOneToMany call like [`plan_request`] checks a pair: the id, the number of
/// references, every image's keypoint count and the options; one [`Plan`] per reference.
pub fn plan_one_to_many(
    model: &Model,
    limits: &Limits,
    req: &proto::OneToManyRequest,
) -> Result<Vec<Plan>, ServiceError> {
    check_id(&req.id, limits)?;
    let k = req.references.len();
    let most = limits.max_references.min(limits.max_queued_requests);
    if k == 0 || k > most {
        return Err(ServiceError::invalid(
            "references",
            format!("{k} references; this server takes 1 to {most} per call"),
        ));
    }
    let n0 = keypoint_count("query", req.query.as_ref(), limits)?;
    let options = decode_options(model.default_options(), req.options.as_ref(), limits)?;
    model.validate_options(&options)?;
    let mut plans = Vec::with_capacity(k);
    let mut total = 0usize;
    for (i, r) in req.references.iter().enumerate() {
        let n1 = keypoint_count(&format!("references[{i}]"), Some(r), limits)?;
        let cost = request_cost(n0, n1, options.sinkhorn_iters);
        total = total.saturating_add(cost);
        plans.push(Plan {
            options: options.clone(),
            cost,
        });
    }
    if total > limits.max_queued_keypoints {
        return Err(ServiceError::invalid(
            "references",
            format!(
                "the {k} pairs cost {total} keypoint units together, more than this server ever \
                 admits at once ({}); send fewer references, keypoints or iterations",
                limits.max_queued_keypoints
            ),
        ));
    }
    Ok(plans)
}

/// Decode a planned MatchOneToMany call (see [`plan_one_to_many`]) into one request per
/// reference, `"<id>/<k>"`, each holding its own copy of the query decoded once.
pub fn decode_one_to_many(
    model: &Model,
    req: proto::OneToManyRequest,
    plans: Vec<Plan>,
) -> Result<Vec<DecodedRequest>, ServiceError> {
    let dim = model.config().descriptor_dim;
    let query = decode_image("query", req.query, dim)?;
    model.validate_image("query", &query.as_input())?;
    let mut out = Vec::with_capacity(plans.len());
    for (i, (r, plan)) in req.references.into_iter().zip(plans).enumerate() {
        let which = format!("references[{i}]");
        let b = decode_image(&which, Some(r), dim)?;
        model.validate_image(&which, &b.as_input())?;
        model
            .rescoring(&query.as_input(), &b.as_input(), &plan.options)
            .map_err(|e| match e {
                crate::engine::EngineError::InvalidInput { field, reason } => {
                    crate::engine::EngineError::invalid(field, format!("{which}: {reason}"))
                }
                e => e,
            })?;
        out.push(DecodedRequest {
            id: format!("{}/{i}", req.id),
            images: [query.clone(), b],
            options: plan.options,
            cost: plan.cost,
        });
    }
    Ok(out)
}

/// [`plan_request`] then [`decode_planned`]: one request, fully checked.
pub fn decode_request(
    model: &Model,
    limits: &Limits,
    req: proto::MatchRequest,
) -> Result<DecodedRequest, ServiceError> {
    let plan = plan_request(model, limits, &req)?;
    decode_planned(model, req, plan)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unset_options_keep_the_model_defaults_and_set_ones_override_them() {
        let calibrated = MatchOptions {
            threshold: 0.3,
            ..MatchOptions::default()
        };
        let limits = Limits::default();
        let got = decode_options(calibrated.clone(), None, &limits).expect("no options");
        assert_eq!(got, calibrated);
        let got = decode_options(
            calibrated.clone(),
            Some(&proto::MatchOptions::default()),
            &limits,
        )
        .expect("empty options");
        assert_eq!(got, calibrated);
        let got = decode_options(
            calibrated.clone(),
            Some(&proto::MatchOptions {
                threshold: Some(0.05),
                ..Default::default()
            }),
            &limits,
        )
        .expect("threshold set");
        assert_eq!(got.threshold, 0.05);
        let over = proto::MatchOptions {
            sinkhorn_iterations: Some(limits.max_sinkhorn_iterations as u32 + 1),
            ..Default::default()
        };
        let err = decode_options(calibrated, Some(&over), &limits).expect_err("over the cap");
        assert!(err.to_string().contains("limit"), "{err}");
    }

    #[test]
    fn cost_counts_keypoints_and_the_iteration_budget() {
        assert_eq!(request_cost(1024, 1024, 0), 2048);
        assert_eq!(request_cost(1024, 1024, 100), 2048 + 204);
        assert_eq!(
            request_cost(1000, 1000, SINKHORN_ITERATIONS_PER_FORWARD),
            4000
        );
        assert_eq!(request_cost(usize::MAX, 0, 10), usize::MAX);
    }
}
