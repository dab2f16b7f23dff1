//! Helpers shared by the binding modules: error mapping.
use crate::error::CoreError;
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::PyErr;

pub fn to_pyerr(e: CoreError) -> PyErr {
    match e {
        CoreError::InvalidType { .. } => PyTypeError::new_err(e.to_string()),
        CoreError::InvalidValue { .. } | CoreError::InvalidState { .. } => {
            PyValueError::new_err(e.to_string())
        }
    }
}
