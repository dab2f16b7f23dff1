//! Errors of the pure-Rust core. The binding layer maps `InvalidValue` to Python's
//! `ValueError`, `InvalidType` to `TypeError`, `OutOfMemory` to `MemoryError` and `Runtime`
//! to `RuntimeError`; every message names the argument or the resource.
use std::fmt;

#[derive(Debug, Clone, PartialEq)]
pub enum CoreError {
    /// A value (shape, range, finiteness, consistency) is wrong: Python `ValueError`.
    InvalidValue { arg: &'static str, msg: String },
    /// A value has the wrong kind (dtype, object type): Python `TypeError`.
    InvalidType { arg: &'static str, msg: String },
    /// The object is not in a state that allows the call (e.g. `tell` before `ask`):
    /// Python `ValueError` too, kept apart so Rust callers can tell.
    InvalidState { msg: String },
    /// A result or scratch buffer of a valid request could not be allocated: Python
    /// `MemoryError` (reported instead of Rust's abort on allocation failure).
    OutOfMemory { what: &'static str, bytes: usize },
    /// The operating system refused a resource (e.g. worker threads): Python `RuntimeError`.
    Runtime { msg: String },
}

impl CoreError {
    pub fn value(arg: &'static str, msg: impl Into<String>) -> Self {
        CoreError::InvalidValue { arg, msg: msg.into() }
    }
    pub fn type_(arg: &'static str, msg: impl Into<String>) -> Self {
        CoreError::InvalidType { arg, msg: msg.into() }
    }
    pub fn state(msg: impl Into<String>) -> Self {
        CoreError::InvalidState { msg: msg.into() }
    }
    pub fn runtime(msg: impl Into<String>) -> Self {
        CoreError::Runtime { msg: msg.into() }
    }
}

/// A vector of `n` copies of `value`, or `OutOfMemory` naming `what` when the allocation
/// fails or its size overflows (a plain `vec!` would abort the process instead).
pub fn try_filled<T: Clone>(n: usize, value: T, what: &'static str) -> CoreResult<Vec<T>> {
    let bytes = n.saturating_mul(std::mem::size_of::<T>());
    let mut v = Vec::new();
    v.try_reserve_exact(n).map_err(|_| CoreError::OutOfMemory { what, bytes })?;
    v.resize(n, value);
    Ok(v)
}

impl fmt::Display for CoreError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CoreError::InvalidValue { arg, msg } | CoreError::InvalidType { arg, msg } => {
                write!(f, "{arg}: {msg}")
            }
            CoreError::InvalidState { msg } | CoreError::Runtime { msg } => write!(f, "{msg}"),
            CoreError::OutOfMemory { what, bytes } => {
                write!(f, "{what}: cannot allocate {bytes} bytes")
            }
        }
    }
}

impl std::error::Error for CoreError {}

pub type CoreResult<T> = Result<T, CoreError>;
