//! The runtime's errors as Python exceptions, with the runtime's own message (the text `nina` prints
//! after `error:` and its context). The classes live in `nina/_errors.py` so that each can derive from
//! both `nina.NinaError` and the builtin a Python caller expects (ValueError for a refused request,
//! OSError / FileNotFoundError for a file that cannot be read, RuntimeError for a device failure).

use nina_runtime::NinaError;
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::PyType;

/// Which class of `nina._errors` an error becomes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Class {
    /// A request the policy's rules refuse: shapes, lengths, NaN, limits, task ids, temperature.
    Input,
    /// A file that is not a model this build can run (format, tensors, shapes, dtypes, metadata).
    Model,
    /// A hyperparameter or option value (config.json fields, an unknown backend name).
    Config,
    /// A result that would hold a NaN or infinity.
    NonFinite,
    /// A file that cannot be read or written.
    File,
    /// `File` where the OS said the file does not exist.
    MissingFile,
    /// An execution path that failed or is not compiled into this build.
    Backend,
    /// A request whose buffers this machine cannot allocate (a `MemoryError`).
    Memory,
}

impl Class {
    fn name(self) -> &'static str {
        match self {
            Class::Input => "InputError",
            Class::Model => "ModelError",
            Class::Config => "ConfigError",
            Class::NonFinite => "NonFiniteError",
            Class::File => "FileError",
            Class::MissingFile => "MissingFileError",
            Class::Backend => "BackendError",
            Class::Memory => "OutOfMemoryError",
        }
    }

    const ALL: [Class; 8] = [
        Class::Input,
        Class::Model,
        Class::Config,
        Class::NonFinite,
        Class::File,
        Class::MissingFile,
        Class::Backend,
        Class::Memory,
    ];
}

/// The classification of a runtime error, and its OS error number where it has one.
pub fn classify(e: &NinaError) -> (Class, Option<i32>) {
    match e {
        NinaError::Io { cause, .. } | NinaError::Write { cause, .. } => {
            let class = if cause.kind() == std::io::ErrorKind::NotFound {
                Class::MissingFile
            } else {
                Class::File
            };
            (class, cause.raw_os_error())
        }
        NinaError::Input { .. } => (Class::Input, None),
        NinaError::Memory { .. } => (Class::Memory, None),
        NinaError::Config { .. } => (Class::Config, None),
        NinaError::NonFiniteOutput { .. } => (Class::NonFinite, None),
        NinaError::Backend { .. } => (Class::Backend, None),
        NinaError::Malformed { .. }
        | NinaError::MissingTensor { .. }
        | NinaError::Shape { .. }
        | NinaError::DType { .. }
        | NinaError::NonFiniteWeight { .. }
        | NinaError::Permutation { .. }
        | NinaError::Model { .. } => (Class::Model, None),
    }
}

static CLASSES: PyOnceLock<Vec<Py<PyType>>> = PyOnceLock::new();

fn class_type<'py>(py: Python<'py>, class: Class) -> Option<Bound<'py, PyType>> {
    let all = CLASSES
        .get_or_try_init(py, || -> PyResult<Vec<Py<PyType>>> {
            let m = py.import("nina._errors")?;
            Class::ALL
                .iter()
                .map(|c| Ok(m.getattr(c.name())?.cast_into::<PyType>()?.unbind()))
                .collect()
        })
        .ok()?;
    let i = Class::ALL.iter().position(|c| *c == class)?;
    Some(all[i].bind(py).clone())
}

/// A Python exception of `class` with `message` (and `errno` set where the OS gave one).
pub fn raise(py: Python<'_>, class: Class, message: String, errno: Option<i32>) -> PyErr {
    let Some(ty) = class_type(py, class) else {
        // `nina._errors` could not be imported (the extension used on its own): the builtins.
        return match class {
            Class::File | Class::MissingFile => PyOSError::new_err(message),
            Class::Backend => PyRuntimeError::new_err(message),
            Class::Memory => pyo3::exceptions::PyMemoryError::new_err(message),
            _ => PyValueError::new_err(message),
        };
    };
    match ty.call1((message.clone(),)) {
        Ok(exc) => {
            if let Some(n) = errno {
                // Only `errno`: setting `filename` would change the message (OSError's __str__).
                let _ = exc.setattr("errno", n);
            }
            PyErr::from_value(exc)
        }
        Err(_) => PyValueError::new_err(message),
    }
}

/// The Python exception for a runtime error.
pub fn to_py(py: Python<'_>, e: NinaError) -> PyErr {
    let (class, errno) = classify(&e);
    let mut message = e.to_string();
    if message.contains("without the cargo feature `burn`") {
        message.push_str(
            "; build the Python package with burn: MATURIN_PEP517_ARGS=\"--features burn\" pip install ./python",
        );
    }
    raise(py, class, message, errno)
}

/// A refused input named the runtime's way (`input `NAME`: REASON`), for the checks only the binding
/// can make (array ranks and the chunk's trailing axes).
pub fn input(py: Python<'_>, name: &str, reason: impl std::fmt::Display) -> PyErr {
    raise(py, Class::Input, format!("input `{name}`: {reason}"), None)
}

/// An argument of the wrong kind altogether (not an array of numbers).
pub fn type_error(name: &str, reason: impl std::fmt::Display) -> PyErr {
    PyTypeError::new_err(format!("input `{name}`: {reason}"))
}
