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
        hasher.update(name.as_bytes());
        hasher.update(dn.as_bytes());
        let shape_s: Vec<String> = shape.iter().map(|s| s.to_string()).collect();
        hasher.update(format!("[{}]", shape_s.join(", ")).as_bytes());
        hasher.update(view.data());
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
