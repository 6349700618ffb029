//! Reading a safetensors weights file: tensors by name with shape and dtype checks, the config
//! metadata, and the checksum over all tensor data (docs/weights.md).

use super::config::ModelConfig;
use super::error::WeightsError;
use safetensors::tensor::{Dtype, SafeTensors};
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, BTreeSet, HashMap};

/// Identity of a loaded weights file.
#[derive(Clone, Debug)]
pub struct ModelInfo {
    pub name: String,
    pub version: String,
    /// sha256 of the whole file, hex.
    pub file_sha256: String,
    /// All metadata entries of the file.
    pub metadata: BTreeMap<String, String>,
}

/// The tensors of one file, widened to f32, taken out one by one so unused ones can be reported.
pub struct Tensors {
    tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
    taken: BTreeSet<String>,
}

fn dtype_name(d: Dtype) -> Option<&'static str> {
    match d {
        Dtype::F32 => Some("float32"),
        Dtype::F16 => Some("float16"),
        Dtype::BF16 => Some("bfloat16"),
        _ => None,
    }
}

/// Little-endian float32 bytes as values (a trailing partial value is ignored).
pub fn f32_from_le(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// Little-endian float16 bytes widened to float32 (exact: every f16 is an f32).
pub fn f32_from_f16_le(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(2)
        .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
        .collect()
}

fn widen(dtype: Dtype, bytes: &[u8]) -> Vec<f32> {
    match dtype {
        Dtype::F32 => f32_from_le(bytes),
        Dtype::F16 => f32_from_f16_le(bytes),
        Dtype::BF16 => bytes
            .chunks_exact(2)
            .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        _ => Vec::new(),
    }
}

/// Parse a weights file from bytes: config, identity and tensors. Verifies `tensors_sha256` when
/// the metadata carries it.
pub fn parse(bytes: &[u8]) -> Result<(ModelConfig, ModelInfo, Tensors), WeightsError> {
    let (_, meta) =
        SafeTensors::read_metadata(bytes).map_err(|e| WeightsError::Format(e.to_string()))?;
    let st = SafeTensors::deserialize(bytes).map_err(|e| WeightsError::Format(e.to_string()))?;
    let metadata: HashMap<String, String> = meta.metadata().clone().unwrap_or_default();
    match metadata.get("format").map(String::as_str) {
        Some("makegnn") => {}
        Some(other) => {
            return Err(WeightsError::BadMetadata {
                key: "format",
                value: other.to_string(),
            })
        }
        None => return Err(WeightsError::MissingMetadata("format")),
    }
    let cfg = ModelConfig::from_metadata(&metadata)?;

    let mut names: Vec<String> = st.names().into_iter().map(|s| s.to_string()).collect();
    names.sort();
    let mut hasher = Sha256::new();
    let mut tensors = HashMap::new();
    for name in names {
        let view = st
            .tensor(&name)
            .map_err(|e| WeightsError::Format(e.to_string()))?;
        let dn = dtype_name(view.dtype()).ok_or_else(|| WeightsError::Dtype {
            name: name.clone(),
            dtype: format!("{:?}", view.dtype()),
        })?;
        let shape = view.shape().to_vec();
        hash_tensor(&mut hasher, &name, dn, &shape, view.data());
        let data = widen(view.dtype(), view.data());
        if data.iter().any(|v| !v.is_finite()) {
            return Err(WeightsError::NonFinite { name });
        }
        tensors.insert(name, (shape, data));
    }
    let got = hex(&hasher.finalize());
    if let Some(expected) = metadata.get("tensors_sha256") {
        if !expected.eq_ignore_ascii_case(&got) {
            return Err(WeightsError::Checksum {
                expected: expected.clone(),
                got,
            });
        }
    }
    let info = ModelInfo {
        name: metadata
            .get("model_name")
            .cloned()
            .unwrap_or_else(|| "makegnn".into()),
        version: metadata
            .get("model_version")
            .cloned()
            .unwrap_or_else(|| "0".into()),
        file_sha256: hex(&Sha256::digest(bytes)),
        metadata: metadata.into_iter().collect(),
    };
    Ok((
        cfg,
        info,
        Tensors {
            tensors,
            taken: BTreeSet::new(),
        },
    ))
}

pub(crate) fn hex(d: &[u8]) -> String {
    d.iter().map(|b| format!("{b:02x}")).collect()
}

impl Tensors {
    /// Take a tensor, checking its shape.
    pub fn take(&mut self, name: &str, shape: &[usize]) -> Result<Vec<f32>, WeightsError> {
        let (got, data) = self
            .tensors
            .remove(name)
            .ok_or_else(|| WeightsError::Missing(name.to_string()))?;
        if got != shape {
            return Err(WeightsError::Shape {
                name: name.into(),
                expected: shape.to_vec(),
                got,
            });
        }
        self.taken.insert(name.to_string());
        Ok(data)
    }

    /// Fail if tensors remain that the config does not use.
    pub fn finish(self) -> Result<(), WeightsError> {
        if self.tensors.is_empty() {
            return Ok(());
        }
        let mut left: Vec<&String> = self.tensors.keys().collect();
        left.sort();
        let shown: Vec<&str> = left.iter().take(5).map(|s| s.as_str()).collect();
        let more = if left.len() > 5 {
            format!(" and {} more", left.len() - 5)
        } else {
            String::new()
        };
        Err(WeightsError::Unexpected(format!(
            "{}{more}",
            shown.join(", ")
        )))
    }
}

/// One tensor's contribution to `tensors_sha256` (same as train/export.py `tensor_checksum`):
/// name, dtype name, shape as JSON, little-endian bytes; tensors in sorted name order.
fn hash_tensor(h: &mut Sha256, name: &str, dtype: &str, shape: &[usize], data: &[u8]) {
    h.update(name.as_bytes());
    h.update(dtype.as_bytes());
    let shape_s: Vec<String> = shape.iter().map(|s| s.to_string()).collect();
    h.update(format!("[{}]", shape_s.join(", ")).as_bytes());
    h.update(data);
}

/// Every tensor a config needs, with its shape (the naming scheme of docs/weights.md).
pub fn tensor_specs(cfg: &ModelConfig) -> Vec<(String, Vec<usize>)> {
    let d = cfg.descriptor_dim;
    let mut v: Vec<(String, Vec<usize>)> = Vec::new();
    let lin = |v: &mut Vec<(String, Vec<usize>)>, p: &str, i: usize, o: usize| {
        v.push((format!("{p}.weight"), vec![o, i]));
        v.push((format!("{p}.bias"), vec![o]));
    };
    let bn = |v: &mut Vec<(String, Vec<usize>)>, p: &str, c: usize| {
        for s in ["weight", "bias", "running_mean", "running_var"] {
            v.push((format!("{p}.{s}"), vec![c]));
        }
    };
    let mlp = |v: &mut Vec<(String, Vec<usize>)>, p: &str, ch: &[usize]| {
        for i in 0..ch.len() - 1 {
            lin(v, &format!("{p}.lins.{i}"), ch[i], ch[i + 1]);
            if i + 2 < ch.len() {
                bn(v, &format!("{p}.bns.{i}"), ch[i + 1]);
            }
        }
    };
    let mut enc = vec![if cfg.encoder_scores { 3 } else { 2 }];
    enc.extend_from_slice(&cfg.encoder_channels);
    enc.push(d);
    mlp(&mut v, "kenc", &enc);
    let prop = |v: &mut Vec<(String, Vec<usize>)>, p: &str| {
        for n in ["q", "k", "v", "merge"] {
            v.push((format!("{p}.attn.{n}.weight"), vec![d, d]));
            v.push((format!("{p}.attn.{n}.bias"), vec![d]));
        }
        mlp(v, &format!("{p}.mlp"), &[2 * d, 2 * d, d]);
    };
    for l in 0..cfg.ica_layers {
        prop(&mut v, &format!("ica.{l}.self_attn"));
        prop(&mut v, &format!("ica.{l}.cross_attn"));
    }
    for l in 0..cfg.bcas_layers {
        let ch = [3 * d, 3 * d, d, d, 1];
        for u in 0..4 {
            bn(&mut v, &format!("bcas.{l}.pred.cn.{u}.bn"), ch[u]);
            v.push((
                format!("bcas.{l}.pred.cn.{u}.lin.weight"),
                vec![ch[u + 1], ch[u]],
            ));
            v.push((format!("bcas.{l}.pred.cn.{u}.lin.bias"), vec![ch[u + 1]]));
        }
        v.push((format!("bcas.{l}.pred.shortcut.weight"), vec![1, 3 * d]));
        v.push((format!("bcas.{l}.pred.shortcut.bias"), vec![1]));
    }
    for l in 0..cfg.bcas_layers {
        for g in ["infuse", "refine", "intra", "inter"] {
            prop(&mut v, &format!("mkaca.{l}.{g}"));
        }
    }
    v.push(("final_proj.weight".into(), vec![d, d]));
    v.push(("final_proj.bias".into(), vec![d]));
    v.push(("bin_score".into(), vec![1]));
    v
}

/// One tensor to write: name, shape, dtype, little-endian bytes.
pub type RawTensor = (String, Vec<usize>, Dtype, Vec<u8>);

/// PyTorch-style random initial values for every tensor of `cfg` (f32), for benchmarks and
/// tests that need a full-size model but no trained one.
pub fn random_tensors(cfg: &ModelConfig, seed: u64) -> Vec<RawTensor> {
    let mut rng = super::Rng::new(seed);
    let mut next = move || rng.next_f32() * 2.0 - 1.0;
    let mut out = Vec::new();
    for (name, shape) in tensor_specs(cfg) {
        let numel: usize = shape.iter().product();
        let is_bn = name.contains(".bns.") || name.contains(".bn.");
        let vals: Vec<f32> =
            if is_bn && (name.ends_with("running_var") || name.ends_with(".weight")) {
                vec![1.0; numel]
            } else if is_bn {
                vec![0.0; numel]
            } else if name == "bin_score" {
                vec![1.0]
            } else {
                let fan_in = if shape.len() == 2 {
                    shape[1]
                } else {
                    numel.max(1)
                };
                let bound = 1.0 / (fan_in as f32).sqrt();
                (0..numel).map(|_| next() * bound).collect()
            };
        out.push((
            name,
            shape,
            Dtype::F32,
            vals.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ));
    }
    out
}

/// Serialise tensors as a weights file for `cfg`, with the metadata and checksum of this format.
pub fn write_weights(
    cfg: &ModelConfig,
    tensors: &[RawTensor],
    name: &str,
    version: &str,
) -> Vec<u8> {
    write_weights_with(cfg, tensors, name, version, &[])
}

/// [`write_weights`] with further metadata entries (`train_steps`, `match_threshold`, ...).
pub fn write_weights_with(
    cfg: &ModelConfig,
    tensors: &[RawTensor],
    name: &str,
    version: &str,
    extra: &[(&str, &str)],
) -> Vec<u8> {
    use safetensors::tensor::TensorView;
    let mut sorted: Vec<&RawTensor> = tensors.iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(&b.0));
    let mut h = Sha256::new();
    for (n, shape, dtype, bytes) in &sorted {
        hash_tensor(
            &mut h,
            n,
            dtype_name(*dtype).unwrap_or("other"),
            shape,
            bytes,
        );
    }
    let enc: Vec<String> = cfg.encoder_channels.iter().map(|c| c.to_string()).collect();
    let meta: HashMap<String, String> = [
        ("format", "makegnn".to_string()),
        ("format_version", "1".to_string()),
        ("model_name", name.to_string()),
        ("model_version", version.to_string()),
        ("descriptor_dim", cfg.descriptor_dim.to_string()),
        ("heads", cfg.heads.to_string()),
        ("ica_layers", cfg.ica_layers.to_string()),
        ("bcas_layers", cfg.bcas_layers.to_string()),
        ("encoder_channels", enc.join(",")),
        ("encoder_scores", cfg.encoder_scores.to_string()),
        ("tensors_sha256", hex(&h.finalize())),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .chain(extra.iter().map(|(k, v)| (k.to_string(), v.to_string())))
    .collect();
    let views: Vec<(String, TensorView<'_>)> = sorted
        .iter()
        .filter_map(|(n, s, d, b)| {
            TensorView::new(*d, s.clone(), b)
                .ok()
                .map(|v| (n.clone(), v))
        })
        .collect();
    // Views whose byte length does not fit their shape were dropped above; serialising the rest
    // of an in-memory set cannot fail.
    safetensors::serialize(views, Some(meta)).unwrap_or_default()
}

/// A complete random weights file for `cfg` (see [`random_tensors`]).
pub fn random_weights(cfg: &ModelConfig, seed: u64) -> Vec<u8> {
    write_weights(
        cfg,
        &random_tensors(cfg, seed),
        "random",
        &format!("seed-{seed}"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::{MatchOptions, Model};

    #[test]
    fn random_weights_load_for_both_architectures() {
        for cfg in [ModelConfig::paper(), ModelConfig::superglue()] {
            let bytes = random_weights(&cfg, 7);
            let model = Model::from_bytes(&bytes).expect("loads");
            assert_eq!(model.config(), &cfg);
        }
    }

    /// The paper architecture with one ICA and one BCAS layer: small, every tensor kind.
    fn one_layer_each() -> ModelConfig {
        ModelConfig {
            ica_layers: 1,
            bcas_layers: 1,
            ..ModelConfig::paper()
        }
    }

    #[test]
    fn corrupt_files_are_refused_with_a_reason() {
        let cfg = one_layer_each();
        let bytes = random_weights(&cfg, 1);
        // truncated
        assert!(matches!(
            Model::from_bytes(&bytes[..bytes.len() / 2]),
            Err(WeightsError::Format(_))
        ));
        // a flipped bit in the tensor data
        let mut flipped = bytes.clone();
        let at = flipped.len() - 100;
        flipped[at] ^= 0x10;
        assert!(matches!(
            Model::from_bytes(&flipped),
            Err(WeightsError::Checksum { .. })
        ));
        // garbage
        assert!(Model::from_bytes(b"not a weights file").is_err());
    }

    #[test]
    fn a_calibrated_match_threshold_becomes_the_default_and_a_bad_one_is_refused() {
        let cfg = one_layer_each();
        let t = random_tensors(&cfg, 5);
        let load = |extra: &[(&str, &str)]| {
            Model::from_bytes(&write_weights_with(&cfg, &t, "t", "0", extra))
        };
        let plain = load(&[]).expect("loads");
        assert_eq!(plain.default_options(), MatchOptions::default());
        let calibrated = load(&[("match_threshold", "0.3")]).expect("loads");
        assert_eq!(calibrated.default_options().threshold, 0.3);
        assert_eq!(
            MatchOptions {
                threshold: 0.2,
                ..calibrated.default_options()
            },
            MatchOptions::default()
        );
        for bad in ["1.5", "-0.1", "NaN", "inf", "0.3x", ""] {
            assert!(
                matches!(
                    load(&[("match_threshold", bad)]),
                    Err(WeightsError::BadMetadata {
                        key: "match_threshold",
                        ..
                    })
                ),
                "{bad:?} accepted"
            );
        }
    }

    fn with(cfg: &ModelConfig, f: impl FnOnce(&mut Vec<RawTensor>)) -> Result<Model, WeightsError> {
        let mut t = random_tensors(cfg, 3);
        f(&mut t);
        Model::from_bytes(&write_weights(cfg, &t, "t", "0"))
    }

    #[test]
    fn missing_misshapen_wrong_dtype_and_extra_tensors_are_named() {
        let cfg = one_layer_each();
        let err = with(&cfg, |t| {
            t.retain(|x| x.0 != "mkaca.0.refine.attn.v.weight")
        })
        .unwrap_err();
        assert!(
            matches!(&err, WeightsError::Missing(n) if n == "mkaca.0.refine.attn.v.weight"),
            "{err}"
        );
        let err = with(&cfg, |t| {
            let x = t.iter_mut().find(|x| x.0 == "final_proj.bias").unwrap();
            x.1 = vec![64];
            x.3.truncate(64 * 4);
        })
        .unwrap_err();
        assert!(
            matches!(&err, WeightsError::Shape { name, .. } if name == "final_proj.bias"),
            "{err}"
        );
        let err = with(&cfg, |t| {
            let x = t.iter_mut().find(|x| x.0 == "bin_score").unwrap();
            x.2 = Dtype::I32;
        })
        .unwrap_err();
        assert!(
            matches!(&err, WeightsError::Dtype { name, .. } if name == "bin_score"),
            "{err}"
        );
        // weights of a deeper model than the metadata says: wrong architecture
        let deeper = ModelConfig {
            bcas_layers: 2,
            ..cfg.clone()
        };
        let bytes = write_weights(&cfg, &random_tensors(&deeper, 1), "t", "0");
        assert!(matches!(
            Model::from_bytes(&bytes),
            Err(WeightsError::Unexpected(_))
        ));
        // half-precision storage loads
        let half: Vec<RawTensor> = random_tensors(&cfg, 5)
            .into_iter()
            .map(|(n, s, _, b)| {
                let h: Vec<u8> = b
                    .chunks_exact(4)
                    .flat_map(|c| {
                        half::f16::from_f32(f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                            .to_le_bytes()
                    })
                    .collect();
                (n, s, Dtype::F16, h)
            })
            .collect();
        assert!(Model::from_bytes(&write_weights(&cfg, &half, "h", "0")).is_ok());
    }
}
