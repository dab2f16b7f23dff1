//! Python bindings for the vfmpc planner core (`vfmpc._core`).
//!
//! Only argument conversion and validation, GIL release and error mapping live in the
//! `py_*` modules; the kernels (`flow`, `score`, `cem`) are pure Rust with no pyo3 types,
//! so `cargo test` and `cargo bench` exercise them directly.
use pyo3::prelude::*;

pub mod cem;
pub mod error;
pub mod flow;
pub mod score;
pub mod threads;

mod py_cem;
mod py_common;
mod py_flow;

#[pyfunction]
#[pyo3(signature = (n=0))]
/// Resize the worker pool used by every kernel (0: `VFMPC_THREADS` or all cores).
fn set_num_threads(n: usize) {
    threads::set_num_threads(n)
}

#[pyfunction]
/// Number of worker threads the kernels run on.
fn num_threads() -> usize {
    threads::num_threads()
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
