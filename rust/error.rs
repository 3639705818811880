//! The core's error type. Fallible functions return `Result<_, Error>`; the binding layer
//! (`py/`) maps every variant to a Python `ValueError` naming the argument.

use std::fmt;

#[derive(Clone, Debug, PartialEq)]
pub enum Error {
    /// An argument is unusable: `name` is the argument, `expected` says what was expected.
    InvalidArgument { name: String, expected: String },
    /// The computation itself failed (e.g. a singular system); the input was valid.
    Numerical(String),
}

impl Error {
    pub fn invalid(name: impl Into<String>, expected: impl Into<String>) -> Self {
        Error::InvalidArgument { name: name.into(), expected: expected.into() }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::InvalidArgument { name, expected } => write!(f, "{name}: {expected}"),
            Error::Numerical(msg) => write!(f, "numerical failure: {msg}"),
        }
    }
}

impl std::error::Error for Error {}

pub type Result<T> = std::result::Result<T, Error>;
