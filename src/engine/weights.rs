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

fn widen(dtype: Dtype, bytes: &[u8]) -> Vec<f32> {
    match dtype {
        Dtype::F32 => bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        Dtype::F16 => bytes
            .chunks_exact(2)
            .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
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
    let mut lin = |v: &mut Vec<(String, Vec<usize>)>, p: &str, i: usize, o: usize| {
        v.push((format!("{p}.weight"), vec![o, i]));
        v.push((format!("{p}.bias"), vec![o]));
    };
    let bn = |v: &mut Vec<(String, Vec<usize>)>, p: &str, c: usize| {
        for s in ["weight", "bias", "running_mean", "running_var"] {
            v.push((format!("{p}.{s}"), vec![c]));
        }
    };
    let mut mlp = |v: &mut Vec<(String, Vec<usize>)>, p: &str, ch: &[usize]| {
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
    let mut prop = |v: &mut Vec<(String, Vec<usize>)>, p: &str| {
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
            v.push((format!("bcas.{l}.pred.cn.{u}.lin.weight"), vec![ch[u + 1], ch[u]]));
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

/// A complete weights file (f32) for `cfg` with PyTorch-style random initialisation, for
/// benchmarks and tests that need a full-size model but no trained one.
pub fn random_weights(cfg: &ModelConfig, seed: u64) -> Vec<u8> {
    use safetensors::tensor::TensorView;
    let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407) | 1;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    };
    let specs = tensor_specs(cfg);
    let mut data: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, shape) in specs {
        let numel: usize = shape.iter().product();
        let vals: Vec<f32> = if name.ends_with("running_var") || (name.contains(".bn") && name.ends_with(".weight")) {
            vec![1.0; numel]
        } else if name.ends_with("running_mean") || name.contains(".bns.") || name.contains(".bn.") {
            vec![0.0; numel]
        } else if name == "bin_score" {
            vec![1.0]
        } else {
            let fan_in = if shape.len() == 2 { shape[1] } else { numel.max(1) };
            let bound = 1.0 / (fan_in as f32).sqrt();
            (0..numel).map(|_| next() * bound).collect()
        };
        data.push((name, shape, vals.iter().flat_map(|v| v.to_le_bytes()).collect()));
    }
    data.sort_by(|a, b| a.0.cmp(&b.0));
    let mut h = Sha256::new();
    for (name, shape, bytes) in &data {
        hash_tensor(&mut h, name, "float32", shape, bytes);
    }
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), "makegnn".to_string());
    meta.insert("format_version".to_string(), "1".to_string());
    meta.insert("model_name".to_string(), "random".to_string());
    meta.insert("model_version".to_string(), format!("seed-{seed}"));
    meta.insert("descriptor_dim".to_string(), cfg.descriptor_dim.to_string());
    meta.insert("heads".to_string(), cfg.heads.to_string());
    meta.insert("ica_layers".to_string(), cfg.ica_layers.to_string());
    meta.insert("bcas_layers".to_string(), cfg.bcas_layers.to_string());
    let enc: Vec<String> = cfg.encoder_channels.iter().map(|c| c.to_string()).collect();
    meta.insert("encoder_channels".to_string(), enc.join(","));
    meta.insert("encoder_scores".to_string(), cfg.encoder_scores.to_string());
    meta.insert("tensors_sha256".to_string(), hex(&h.finalize()));
    let views: Vec<(String, TensorView<'_>)> = data
        .iter()
        .filter_map(|(n, s, b)| TensorView::new(Dtype::F32, s.clone(), b).ok().map(|v| (n.clone(), v)))
        .collect();
    // Serialising in-memory views of consistent shapes cannot fail.
    safetensors::serialize(views, Some(meta)).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::Model;

    #[test]
    fn random_weights_load_for_both_architectures() {
        for cfg in [ModelConfig::paper(), ModelConfig::superglue()] {
            let bytes = random_weights(&cfg, 7);
            let model = Model::from_bytes(&bytes).expect("loads");
            assert_eq!(model.config(), &cfg);
        }
    }

    #[test]
    fn corrupt_files_are_refused_with_a_reason() {
        let cfg = ModelConfig { ica_layers: 1, bcas_layers: 1, ..ModelConfig::paper() };
        let bytes = random_weights(&cfg, 1);
        // truncated
        assert!(matches!(Model::from_bytes(&bytes[..bytes.len() / 2]), Err(WeightsError::Format(_))));
        // a flipped bit in the tensor data
        let mut flipped = bytes.clone();
        let at = flipped.len() - 100;
        flipped[at] ^= 0x10;
        assert!(matches!(Model::from_bytes(&flipped), Err(WeightsError::Checksum { .. })));
        // garbage
        assert!(Model::from_bytes(b"not a weights file").is_err());
    }
}
