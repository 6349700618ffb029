//! Error types of the engine: loading weights, checking inputs, interrupted forwards.

use thiserror::Error;

/// A weights file that cannot be used. Every variant names what is wrong, for a clear start-up
/// failure instead of a panic.
#[derive(Debug, Error)]
pub enum WeightsError {
    #[error("cannot read weights file {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("not a valid safetensors file (truncated or corrupt?): {0}")]
    Format(String),
    #[error("weights metadata lacks `{0}` (is this a makegnn weights file?)")]
    MissingMetadata(&'static str),
    #[error("weights metadata `{key}` has an unusable value `{value}`")]
    BadMetadata { key: &'static str, value: String },
    #[error("tensor `{0}` is missing (wrong architecture for this config?)")]
    Missing(String),
    #[error("tensor `{name}` has shape {got:?}, expected {expected:?}")]
    Shape {
        name: String,
        expected: Vec<usize>,
        got: Vec<usize>,
    },
    #[error("tensor `{name}` has dtype {dtype}; only F32, F16 and BF16 are supported")]
    Dtype { name: String, dtype: String },
    #[error("tensor `{name}` holds a non-finite value")]
    NonFinite { name: String },
    #[error("tensor checksum mismatch: metadata says {expected}, data hashes to {got} (file corrupted?)")]
    Checksum { expected: String, got: String },
    #[error("unexpected tensors for this config (wrong architecture?): {0}")]
    Unexpected(String),
}

/// A forward that did not produce an answer. `field` names the offending input.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum EngineError {
    #[error("invalid {field}: {reason}")]
    InvalidInput { field: String, reason: String },
    /// The caller's [`crate::engine::Interrupt`] fired; the caller knows why.
    #[error("the forward was interrupted")]
    Interrupted,
}

impl EngineError {
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        EngineError::InvalidInput {
            field: field.into(),
            reason: reason.into(),
        }
    }
}
