//! The one error type of the core.

use std::fmt;

/// What went wrong, with enough context to name the problem to a user.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// An array had the wrong shape. `what` names the argument.
    Shape {
        what: String,
        expected: String,
        got: String,
    },
    /// An input held NaN or infinity. `what` names the argument.
    NonFinite { what: String },
    /// An argument is outside its valid range.
    InvalidArgument(String),
    /// A numerical procedure failed (singular matrix, no convergence, ...).
    Numerical(String),
}

impl Error {
    /// Shape error helper.
    pub fn shape(
        what: impl Into<String>,
        expected: impl Into<String>,
        got: impl Into<String>,
    ) -> Self {
        Error::Shape {
            what: what.into(),
            expected: expected.into(),
            got: got.into(),
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Shape {
                what,
                expected,
                got,
            } => {
                write!(f, "{what}: expected shape {expected}, got {got}")
            }
            Error::NonFinite { what } => write!(f, "{what}: contains NaN or infinity"),
            Error::InvalidArgument(msg) => write!(f, "invalid argument: {msg}"),
            Error::Numerical(msg) => write!(f, "numerical failure: {msg}"),
        }
    }
}

impl std::error::Error for Error {}

/// Result alias of the core.
pub type Result<T> = std::result::Result<T, Error>;

/// Fails with [`Error::NonFinite`] if any value is NaN or infinite.
pub fn check_finite(what: &str, values: &[f64]) -> Result<()> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(Error::NonFinite { what: what.into() })
    }
}

/// Fails with [`Error::Shape`] unless `len` is that of an (n, width) row-major batch.
pub(crate) fn check_rows(what: &str, len: usize, n: usize, width: usize) -> Result<()> {
    if len == n * width {
        Ok(())
    } else {
        Err(Error::shape(
            what,
            format!("({n}, {width})"),
            format!("{len} values"),
        ))
    }
}
