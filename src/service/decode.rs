//! Request decoding and validation: proto messages to owned engine inputs, with
//! INVALID_ARGUMENT naming the field on any problem. The engine's own checks
//! (`Model::validate_image`, `Model::validate_options`) run here, on the request path, so a bad
//! request never reaches the queue.

use super::config::Limits;
use super::error::ServiceError;
use super::proto;
use crate::engine::{ImageInput, MatchOptions, Model};

/// One image, decoded and owned.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OwnedImage {
    pub keypoints: Vec<f32>,
    pub descriptors: Vec<f32>,
    pub scores: Option<Vec<f32>>,
    pub width: f32,
    pub height: f32,
}

impl OwnedImage {
    pub fn as_input(&self) -> ImageInput<'_> {
        ImageInput {
            keypoints: &self.keypoints,
            descriptors: &self.descriptors,
            scores: self.scores.as_deref(),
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
}

impl DecodedRequest {
    /// Admission and batching cost: keypoints of both images.
    pub fn cost(&self) -> usize {
        self.images[0].len() + self.images[1].len()
    }
}

fn decode_image(
    which: &str,
    img: Option<proto::Image>,
    dim: usize,
    limits: &Limits,
) -> Result<OwnedImage, ServiceError> {
    let img = img.ok_or_else(|| ServiceError::invalid(which, "missing"))?;
    let f = |name: &str| format!("{which}.{name}");
    if img.keypoints.len() % 2 != 0 {
        return Err(ServiceError::invalid(
            f("keypoints"),
            format!(
                "{} values is not a list of (x, y) pairs",
                img.keypoints.len()
            ),
        ));
    }
    let n = img.keypoints.len() / 2;
    if n > limits.max_keypoints_per_image {
        return Err(ServiceError::invalid(
            f("keypoints"),
            format!(
                "{n} keypoints exceed the server limit of {} per image",
                limits.max_keypoints_per_image
            ),
        ));
    }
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
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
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
            b.chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect()
        }
    };
    let scores = if img.scores.is_empty() {
        None
    } else {
        Some(img.scores)
    };
    Ok(OwnedImage {
        keypoints: img.keypoints,
        descriptors,
        scores,
        width: img.width,
        height: img.height,
    })
}

/// Proto options over `defaults` (the model's: `Model::default_options`); unset fields keep them.
pub fn decode_options(
    defaults: MatchOptions,
    o: Option<proto::MatchOptions>,
) -> Result<MatchOptions, ServiceError> {
    let mut opts = defaults;
    let Some(o) = o else { return Ok(opts) };
    if let Some(t) = o.threshold {
        opts.threshold = t;
    }
    if let Some(i) = o.sinkhorn_iterations {
        opts.sinkhorn_iters = usize::try_from(i).map_err(|_| {
            ServiceError::invalid("options.sinkhorn_iterations", "does not fit this machine")
        })?;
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
    opts.return_indices = o.return_sampled_indices;
    Ok(opts)
}

/// Decode and fully validate one request.
pub fn decode_request(
    model: &Model,
    limits: &Limits,
    req: proto::MatchRequest,
) -> Result<DecodedRequest, ServiceError> {
    if req.id.len() > limits.max_id_bytes {
        return Err(ServiceError::invalid(
            "id",
            format!(
                "{} bytes exceed the limit of {}",
                req.id.len(),
                limits.max_id_bytes
            ),
        ));
    }
    let dim = model.config().descriptor_dim;
    let a = decode_image("image0", req.image0, dim, limits)?;
    let b = decode_image("image1", req.image1, dim, limits)?;
    let options = decode_options(model.default_options(), req.options)?;
    model.validate_image("image0", &a.as_input())?;
    model.validate_image("image1", &b.as_input())?;
    model.validate_options(&options)?;
    Ok(DecodedRequest {
        id: req.id,
        images: [a, b],
        options,
    })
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
        let got = decode_options(calibrated.clone(), None).expect("no options");
        assert_eq!(got, calibrated);
        let got = decode_options(calibrated.clone(), Some(proto::MatchOptions::default()))
            .expect("empty options");
        assert_eq!(got, calibrated);
        let got = decode_options(
            calibrated,
            Some(proto::MatchOptions {
                threshold: Some(0.05),
                ..Default::default()
            }),
        )
        .expect("threshold set");
        assert_eq!(got.threshold, 0.05);
    }
}
