//! Core errors as Python exceptions (as polars' `PyPolarsErr`).

use gemsmpc_core::Error;
use pyo3::exceptions::{PyArithmeticError, PyValueError};
use pyo3::PyErr;

/// Local wrapper so that `?` turns a core error into the right Python exception:
/// shape, non-finite and argument errors become `ValueError`, numerical failures
/// `ArithmeticError`.
#[derive(Debug)]
pub struct PyCoreErr(pub Error);

impl From<Error> for PyCoreErr {
    fn from(e: Error) -> Self {
        PyCoreErr(e)
    }
}

impl From<PyCoreErr> for PyErr {
    fn from(e: PyCoreErr) -> PyErr {
        let msg = e.0.to_string();
        match e.0 {
            Error::Numerical(_) => PyArithmeticError::new_err(msg),
            _ => PyValueError::new_err(msg),
        }
    }
}

/// Shorthand for binding functions.
pub type PyCoreResult<T> = Result<T, PyCoreErr>;
