//! Errors of the pure-Rust core. The binding layer maps `InvalidValue` to Python's
//! `ValueError` and `InvalidType` to `TypeError`; every message names the argument.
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
}

impl fmt::Display for CoreError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CoreError::InvalidValue { arg, msg } | CoreError::InvalidType { arg, msg } => {
                write!(f, "{arg}: {msg}")
            }
            CoreError::InvalidState { msg } => write!(f, "{msg}"),
        }
    }
}

impl std::error::Error for CoreError {}

pub type CoreResult<T> = Result<T, CoreError>;
