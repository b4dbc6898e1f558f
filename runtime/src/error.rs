//! Typed errors. Every variant names the file, tensor, field or input involved, so a message alone tells
//! a user what to fix; nothing on a user-input path panics.

use std::path::PathBuf;

/// The error type of every fallible call in the runtime.
#[derive(Debug, thiserror::Error)]
pub enum NinaError {
    // The OS's reason is in the message (the server and Python show only the message), so it is
    // not also a `source` (which `{:#}` would print twice).
    #[error("cannot read {path}: {cause}")]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },

    #[error("cannot write {path}: {cause}")]
    Write {
        path: PathBuf,
        cause: std::io::Error,
    },

    #[error("{path}: not a valid safetensors file: {reason}")]
    Malformed { path: String, reason: String },

    #[error("{file}: missing tensor `{name}`")]
    MissingTensor { file: String, name: String },

    #[error("{file}: tensor `{name}` has shape {found:?}, expected {expected:?}")]
    Shape {
        file: String,
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },

    #[error("{file}: tensor `{name}` has dtype {found}, expected {expected}")]
    DType {
        file: String,
        name: String,
        expected: &'static str,
        found: String,
    },

    #[error("{file}: tensor `{name}` has a non-finite value ({value}) at flat index {index}")]
    NonFiniteWeight {
        file: String,
        name: String,
        index: usize,
        value: f32,
    },

    #[error("{file}: tensor `{name}` is not a valid permutation: {reason}")]
    Permutation {
        file: String,
        name: String,
        reason: String,
    },

    #[error("{file}: {reason}")]
    Model { file: String, reason: String },

    #[error("config field `{field}`: {reason}")]
    Config { field: String, reason: String },

    #[error("input `{name}`: {reason}")]
    Input { name: String, reason: String },

    /// A request whose buffers this machine cannot allocate, whatever the limits allow (Python:
    /// `MemoryError`); worded as the input that asked for it.
    #[error("input `{name}`: {reason}")]
    Memory { name: String, reason: String },

    /// A NaN or infinity in a result: never returned as a success.
    #[error("non-finite result: {reason}")]
    NonFiniteOutput { reason: String },

    #[error("backend {backend}: {reason}")]
    Backend { backend: String, reason: String },
}

impl NinaError {
    pub(crate) fn config(field: impl Into<String>, reason: impl Into<String>) -> Self {
        NinaError::Config {
            field: field.into(),
            reason: reason.into(),
        }
    }

    pub(crate) fn input(name: impl Into<String>, reason: impl Into<String>) -> Self {
        NinaError::Input {
            name: name.into(),
            reason: reason.into(),
        }
    }

    pub(crate) fn backend(backend: impl Into<String>, reason: impl Into<String>) -> Self {
        NinaError::Backend {
            backend: backend.into(),
            reason: reason.into(),
        }
    }
}

pub type Result<T, E = NinaError> = std::result::Result<T, E>;

/// Checks that every value of an input array is finite, naming the first offender by its
/// multi-dimensional index.
pub fn check_finite(name: &str, data: &[f32], shape: &[usize]) -> Result<()> {
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        let mut idx = vec![0usize; shape.len()];
        let mut rem = i;
        for d in (0..shape.len()).rev() {
            let n = shape[d].max(1);
            idx[d] = rem % n;
            rem /= n;
        }
        return Err(NinaError::input(
            name,
            format!("non-finite value {} at index {:?}", data[i], idx),
        ));
    }
    Ok(())
}
