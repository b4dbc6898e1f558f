//! numpy in and out. Inputs: a C-contiguous float32 numpy array is borrowed as a slice for the whole
//! call (no copy); float64, other real dtypes, strided arrays and anything with `__array__` (lists,
//! torch tensors on the CPU) are converted to float32 once. Results: the runtime's `Vec<f32>` becomes
//! the numpy array's buffer (moved, not copied), reshaped to the caller's shape.

use crate::errors;
use numpy::ndarray::{Array, IxDyn};
use numpy::{
    PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::PyDict;

/// An input array as float32, borrowed where the layout allows.
pub enum Floats<'py> {
    /// A C-contiguous float32 numpy array, read in place.
    View(PyReadonlyArrayDyn<'py, f32>),
    /// A converted copy and its shape.
    Owned(Vec<f32>, Vec<usize>),
}

impl Floats<'_> {
    pub fn data(&self) -> &[f32] {
        match self {
            // C-contiguity was checked when the view was taken.
            Floats::View(a) => a.as_slice().unwrap_or(&[]),
            Floats::Owned(v, _) => v,
        }
    }

    pub fn shape(&self) -> &[usize] {
        match self {
            Floats::View(a) => a.shape(),
            Floats::Owned(_, s) => s,
        }
    }

    /// Whether the values are read in place (for the tests of the zero-copy path).
    pub fn borrowed(&self) -> bool {
        matches!(self, Floats::View(_))
    }
}

static ASARRAY: PyOnceLock<Py<PyAny>> = PyOnceLock::new();

fn asarray(py: Python<'_>) -> PyResult<&Bound<'_, PyAny>> {
    ASARRAY.import(py, "numpy", "asarray")
}

/// Reads `obj` as float32 values; `name` is the argument, for the messages.
pub fn floats<'py>(name: &str, obj: &Bound<'py, PyAny>) -> PyResult<Floats<'py>> {
    let py = obj.py();
    if let Some(f) = from_numpy(name, obj)? {
        return Ok(f);
    }
    // Anything numpy can read (lists, scalars, objects with `__array__`): once through numpy.asarray.
    let arr = asarray(py)?.call1((obj,)).map_err(|e| {
        errors::type_error(
            name,
            format!("expected an array of float32 or float64 values ({e})"),
        )
    })?;
    if let Some(f) = from_numpy(name, &arr)? {
        return Ok(f);
    }
    let kind = arr
        .cast::<PyUntypedArray>()
        .map(|a| a.dtype().kind())
        .unwrap_or(b'O');
    if !matches!(kind, b'f' | b'i' | b'u') {
        let dtype = arr
            .getattr("dtype")
            .and_then(|d| d.str().map(|s| s.to_string()))
            .unwrap_or_else(|_| "?".into());
        return Err(errors::type_error(
            name,
            format!("expected float32 or float64 values, got an array of dtype {dtype}"),
        ));
    }
    // Integers and float16 / long double: converted exactly as numpy converts them.
    let kw = PyDict::new(py);
    kw.set_item("dtype", "float32")?;
    let arr = asarray(py)?.call((arr,), Some(&kw))?;
    from_numpy(name, &arr)?
        .ok_or_else(|| errors::type_error(name, "numpy did not produce a float32 array"))
}

/// A numpy array of float32 or float64, else None.
fn from_numpy<'py>(name: &str, obj: &Bound<'py, PyAny>) -> PyResult<Option<Floats<'py>>> {
    let borrow_err =
        |e: numpy::BorrowError| errors::type_error(name, format!("cannot read the array: {e}"));
    if let Ok(a) = obj.cast::<PyArrayDyn<f32>>() {
        let r = a.try_readonly().map_err(borrow_err)?;
        if a.is_c_contiguous() {
            return Ok(Some(Floats::View(r)));
        }
        let v = r.as_array();
        return Ok(Some(Floats::Owned(
            v.iter().copied().collect(),
            v.shape().to_vec(),
        )));
    }
    if let Ok(a) = obj.cast::<PyArrayDyn<f64>>() {
        let r = a.try_readonly().map_err(borrow_err)?;
        let v = r.as_array();
        return Ok(Some(Floats::Owned(
            v.iter().map(|&x| x as f32).collect(),
            v.shape().to_vec(),
        )));
    }
    Ok(None)
}

/// A float32 numpy array of `shape` that takes over `values` as its buffer.
pub fn to_numpy<'py>(
    py: Python<'py>,
    values: Vec<f32>,
    shape: Vec<usize>,
) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let a = Array::from_shape_vec(IxDyn(&shape), values).map_err(|e| {
        pyo3::exceptions::PyRuntimeError::new_err(format!(
            "internal: the result does not have the shape {shape:?}: {e}"
        ))
    })?;
    Ok(PyArrayDyn::from_owned_array(py, a))
}

/// Task ids: one int for every observation, or one per observation (a sequence or an array).
pub fn tasks(py: Python<'_>, obj: Option<&Bound<'_, PyAny>>, n_obs: usize) -> PyResult<Vec<usize>> {
    let one = |t: i64| -> PyResult<usize> {
        usize::try_from(t).map_err(|_| {
            errors::input(
                py,
                "task",
                format!("task ids are non-negative integers, got {t}"),
            )
        })
    };
    let Some(obj) = obj else {
        return Ok(vec![0; n_obs]);
    };
    if let Ok(t) = obj.extract::<i64>() {
        return Ok(vec![one(t)?; n_obs]);
    }
    let arr = asarray(py)?.call1((obj,))?;
    let flat = arr.call_method1("reshape", (-1,))?.call_method0("tolist")?;
    let ids: Vec<i64> = flat.extract().map_err(|_| {
        errors::type_error("task", "expected an integer task id or one per observation")
    })?;
    ids.into_iter().map(one).collect()
}
