//! The extension module `vfmpc._core` and its thread-pool functions.
use crate::error::CoreError;
use crate::py_common::{to_pyerr, Int};
use crate::{py_cem, py_flow, threads};
use pyo3::prelude::*;

#[pyfunction]
#[pyo3(signature = (n=Int(0)))]
/// Resize the worker pool used by every kernel (0: `VFMPC_THREADS` or all cores).
fn set_num_threads(n: Int) -> PyResult<()> {
    let count = usize::try_from(n.0).ok().filter(|&c| c <= threads::MAX_THREADS).ok_or_else(|| {
        let msg = format!("must be in [0, {}], got {n}", threads::MAX_THREADS);
        to_pyerr(CoreError::value("n", msg))
    })?;
    threads::set_num_threads(count).map_err(to_pyerr)
}

#[pyfunction]
/// Number of worker threads the kernels run on.
fn num_threads() -> PyResult<usize> {
    threads::num_threads().map_err(to_pyerr)
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(set_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(num_threads, m)?)?;
    py_flow::register(m)?;
    py_cem::register(m)?;
    Ok(())
}
