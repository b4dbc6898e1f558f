//! Typed errors. Every variant names the file, tensor, field or input involved, so a message alone tells
//! a user what to fix; nothing on a user-input path panics.

use std::path::PathBuf;

/// The error type of every fallible call in the runtime.
#[derive(Debug, thiserror::Error)]
pub enum NinaError {
    // The OS's reason is in the message (the server and Python show only the message), so it is
    // not also a `source` (which `{:#}` would print twice).
    /// A file could not be opened or read (missing, unreadable, over a size bound, not UTF-8).
    #[error("cannot read {path}: {cause}")]
    Io {
        /// The file that was being read.
        path: PathBuf,
        /// The operating system's reason.
        cause: std::io::Error,
    },

    /// A file (e.g. a saved model) could not be written.
    #[error("cannot write {path}: {cause}")]
    Write {
        /// The file that was being written.
        path: PathBuf,
        /// The operating system's reason.
        cause: std::io::Error,
    },

    /// The bytes are not a valid safetensors container (bad header, offsets or serialisation).
    #[error("{path}: not a valid safetensors file: {reason}")]
    Malformed {
        /// The file (or in-memory source label) that failed to parse.
        path: String,
        /// What the safetensors parser rejected.
        reason: String,
    },

    /// A tensor the model layout requires is absent from the file.
    #[error("{file}: missing tensor `{name}`")]
    MissingTensor {
        /// The model file.
        file: String,
        /// The state-dict key that was looked up.
        name: String,
    },

    /// A tensor is present but its shape disagrees with the one the config implies.
    #[error("{file}: tensor `{name}` has shape {found:?}, expected {expected:?}")]
    Shape {
        /// The model file.
        file: String,
        /// The state-dict key of the tensor.
        name: String,
        /// The shape the config implies.
        expected: Vec<usize>,
        /// The shape stored in the file.
        found: Vec<usize>,
    },

    /// A tensor is stored with an element type the loader does not accept for it.
    #[error("{file}: tensor `{name}` has dtype {found}, expected {expected}")]
    DType {
        /// The model file.
        file: String,
        /// The state-dict key of the tensor.
        name: String,
        /// The accepted dtype(s), as text.
        expected: &'static str,
        /// The dtype stored in the file.
        found: String,
    },

    /// A weight tensor contains a NaN or infinity.
    #[error("{file}: tensor `{name}` has a non-finite value ({value}) at flat index {index}")]
    NonFiniteWeight {
        /// The model file.
        file: String,
        /// The state-dict key of the tensor.
        name: String,
        /// Row-major flat index of the first non-finite element.
        index: usize,
        /// The offending value.
        value: f32,
    },

    /// A stored `perm`/`inv_perm` buffer is not a permutation of `0..len` (or the pair are not inverses).
    #[error("{file}: tensor `{name}` is not a valid permutation: {reason}")]
    Permutation {
        /// The model file.
        file: String,
        /// The state-dict key of the buffer.
        name: String,
        /// What is wrong (out of range, repeated index, not each other's inverse).
        reason: String,
    },

    /// The file is readable but does not describe a usable model (metadata, layout or kind is wrong).
    #[error("{file}: {reason}")]
    Model {
        /// The model file (or source label).
        file: String,
        /// What is wrong with it.
        reason: String,
    },

    /// A configuration field has an invalid or inconsistent value.
    #[error("config field `{field}`: {reason}")]
    Config {
        /// The offending field's name.
        field: String,
        /// Why the value is rejected.
        reason: String,
    },

    /// A caller-supplied input (array, shape, option) is invalid.
    #[error("input `{name}`: {reason}")]
    Input {
        /// The input's name, as the front end calls it.
        name: String,
        /// Why it is rejected.
        reason: String,
    },

    /// A request whose buffers this machine cannot allocate, whatever the limits allow (Python:
    /// `MemoryError`); worded as the input that asked for it.
    #[error("input `{name}`: {reason}")]
    Memory {
        /// The input whose size asked for the allocation.
        name: String,
        /// What could not be allocated.
        reason: String,
    },

    /// A NaN or infinity in a result: never returned as a success.
    #[error("non-finite result: {reason}")]
    NonFiniteOutput {
        /// Where the non-finite value appeared.
        reason: String,
    },

    /// An execution backend could not be created or failed while running.
    #[error("backend {backend}: {reason}")]
    Backend {
        /// The backend's name (e.g. `cpu`, `wgpu`, `burn`).
        backend: String,
        /// What went wrong.
        reason: String,
    },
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

/// `std::result::Result` with [`NinaError`] as the default error type.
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
