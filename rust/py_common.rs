//! Helpers shared by the binding modules: error mapping, argument conversion (numpy
//! arrays read zero-copy when they already have the right dtype and layout; numbers that
//! reach the range checks instead of raising OverflowError), and running kernels without
//! the GIL and without letting a panic reach Python.
use crate::error::CoreError;
use numpy::{PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::{PyMemoryError, PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyInt;
use pyo3::PyErr;
use std::panic::{catch_unwind, AssertUnwindSafe};

pub fn to_pyerr(e: CoreError) -> PyErr {
    match e {
        CoreError::InvalidType { .. } => PyTypeError::new_err(e.to_string()),
        CoreError::InvalidValue { .. } | CoreError::InvalidState { .. } => {
            PyValueError::new_err(e.to_string())
        }
        CoreError::OutOfMemory { .. } => PyMemoryError::new_err(e.to_string()),
        CoreError::Runtime { .. } => PyRuntimeError::new_err(e.to_string()),
    }
}

/// Extracts a number; Python ints out of `T`'s range saturate to `pos`/`neg`, so that huge
/// values reach the range checks (whose messages name the argument) instead of raising
/// OverflowError. Anything else is a TypeError.
fn extract_saturating<'py, T>(obj: Borrowed<'_, 'py, PyAny>, pos: T, neg: T, what: &str) -> PyResult<T>
where
    T: for<'a> FromPyObject<'a, 'py>,
{
    match obj.extract::<T>() {
        Ok(v) => Ok(v),
        Err(_) if obj.is_instance_of::<PyInt>() => Ok(if obj.gt(0)? { pos } else { neg }),
        Err(_) => Err(PyTypeError::new_err(format!("expected {what}, got {}", obj.get_type().name()?))),
    }
}

/// A Python int, saturated to the i64 range.
#[derive(Clone, Copy)]
pub struct Int(pub i64);

impl std::fmt::Display for Int {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0 {
            i64::MAX => write!(f, "an int >= 2**63 - 1"),
            i64::MIN => write!(f, "an int <= -2**63"),
            v => write!(f, "{v}"),
        }
    }
}

impl<'a, 'py> FromPyObject<'a, 'py> for Int {
    type Error = PyErr;
    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        extract_saturating(obj, i64::MAX, i64::MIN, "an int").map(Int)
    }
}

/// A Python real number; ints too large for a float become ±inf (then fail the finiteness
/// checks).
#[derive(Clone, Copy)]
pub struct Float(pub f64);

impl<'a, 'py> FromPyObject<'a, 'py> for Float {
    type Error = PyErr;
    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        extract_saturating(obj, f64::INFINITY, f64::NEG_INFINITY, "a real number").map(Float)
    }
}

fn type_name(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "?".into())
}

fn dtype_str(arr: &Bound<'_, PyUntypedArray>) -> String {
    arr.dtype().str().map(|s| s.to_string()).unwrap_or_else(|_| "?".into())
}

/// A float32 numpy array, borrowed read-only. C-contiguous input is used in place; any
/// other layout is copied once (`numpy.ascontiguousarray`). Other dtypes: `TypeError`.
pub fn f32_array<'py>(obj: &Bound<'py, PyAny>, arg: &str) -> PyResult<PyReadonlyArrayDyn<'py, f32>> {
    let arr = match obj.cast::<PyArrayDyn<f32>>() {
        Ok(arr) => arr.clone(),
        Err(_) => {
            let what = match obj.cast::<PyUntypedArray>() {
                Ok(untyped) => format!("an array of dtype {}", dtype_str(untyped)),
                Err(_) => format!("a {}", type_name(obj)),
            };
            return Err(PyTypeError::new_err(format!(
                "{arg}: must be a numpy float32 array, got {what}"
            )));
        }
    };
    let arr = if arr.is_c_contiguous() {
        arr
    } else {
        let numpy = obj.py().import("numpy")?;
        numpy.call_method1("ascontiguousarray", (arr,))?.cast_into::<PyArrayDyn<f32>>()?
    };
    arr.try_readonly()
        .map_err(|e| PyValueError::new_err(format!("{arg}: cannot be read ({e})")))
}

/// A real-valued array-like (float or integer; not bool or complex) as float64, with its
/// shape. Small inputs only (points, weights): always copied.
pub fn f64_values(obj: &Bound<'_, PyAny>, arg: &str) -> PyResult<(Vec<f64>, Vec<usize>)> {
    let numpy = obj.py().import("numpy")?;
    let arr = numpy.call_method1("asarray", (obj,)).map_err(|e| {
        PyTypeError::new_err(format!("{arg}: must be an array of real numbers ({e})"))
    })?;
    let untyped = arr.cast::<PyUntypedArray>()?;
    let kind = untyped.dtype().getattr("kind")?.extract::<String>()?;
    if !matches!(kind.as_str(), "f" | "i" | "u") {
        return Err(PyTypeError::new_err(format!(
            "{arg}: must hold real numbers (float64), got dtype {}",
            dtype_str(untyped)
        )));
    }
    let arr = numpy.call_method1("ascontiguousarray", (arr, "float64"))?;
    let arr = arr.cast::<PyArrayDyn<f64>>()?.readonly();
    let shape = arr.shape().to_vec();
    let values = arr.as_slice().map_err(|e| PyValueError::new_err(format!("{arg}: {e}")))?.to_vec();
    Ok((values, shape))
}

/// `[P, 2]` (row, col) points as a flat float64 vector.
pub fn point_values(obj: &Bound<'_, PyAny>, arg: &str) -> PyResult<Vec<f64>> {
    let (values, shape) = f64_values(obj, arg)?;
    if shape.len() != 2 || shape[1] != 2 {
        return Err(PyValueError::new_err(format!(
            "{arg}: must have shape [P, 2] (row, col), got {shape:?}"
        )));
    }
    Ok(values)
}

/// Optional 1-D weights.
pub fn weight_values(obj: Option<&Bound<'_, PyAny>>, arg: &str) -> PyResult<Option<Vec<f64>>> {
    let Some(obj) = obj.filter(|o| !o.is_none()) else { return Ok(None) };
    let (values, shape) = f64_values(obj, arg)?;
    if shape.len() != 1 {
        return Err(PyValueError::new_err(format!("{arg}: must be 1-D, got shape {shape:?}")));
    }
    Ok(Some(values))
}

/// Runs `work` with the GIL released; core errors become Python exceptions and a panic
/// (a bug, never expected) becomes `RuntimeError` instead of crossing into Python.
pub fn run_detached<T, F>(py: Python<'_>, work: F) -> PyResult<T>
where
    T: Send,
    F: FnOnce() -> Result<T, CoreError> + Send,
{
    let outcome = py.detach(|| catch_unwind(AssertUnwindSafe(work)));
    match outcome {
        Ok(result) => result.map_err(to_pyerr),
        Err(panic) => {
            let msg = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Err(PyRuntimeError::new_err(format!("vfmpc internal error: {msg}")))
        }
    }
}
