//! The vfmpc planner core: flow propagation and scoring (`flow`, `score`) and the CEM
//! planner (`cem`), pure Rust with no pyo3 types, so `cargo test` and `cargo bench` run them
//! with no Python at all.
//!
//! With the `python` feature (on in the wheel: pyproject's `[tool.maturin] features`) the
//! `py_*` modules add the extension module `vfmpc._core`: argument conversion and
//! validation, GIL release and error mapping only.
pub mod cem;
pub mod error;
pub mod flow;
pub mod score;
pub mod threads;

#[cfg(feature = "python")]
mod py_cem;
#[cfg(feature = "python")]
mod py_common;
#[cfg(feature = "python")]
mod py_flow;
#[cfg(feature = "python")]
mod py_module;
