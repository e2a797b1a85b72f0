//! Shared numpy-array helpers of the binding layer.

use gemsmpc_core::Error;
use numpy::{
    dtype, PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::error::PyCoreResult;

/// The data of a C-contiguous array. `as_slice` alone also accepts Fortran order, whose
/// flat data would be silently read transposed, so C order is checked explicitly.
pub fn contiguous<'a, T: numpy::Element, D: numpy::ndarray::Dimension>(
    what: &str,
    a: &'a numpy::PyReadonlyArray<'_, T, D>,
) -> PyCoreResult<&'a [T]> {
    let err = || Error::InvalidArgument(format!("{what}: array must be C-contiguous")).into();
    if !a.is_c_contiguous() {
        return Err(err());
    }
    a.as_slice().map_err(|_| err())
}

/// Formats a shape, `None` entries by their name in `names` (default "n").
pub fn shape_str(dims: &[Option<usize>], names: &[&str]) -> String {
    let parts: Vec<String> = dims
        .iter()
        .enumerate()
        .map(|(i, d)| match d {
            Some(v) => v.to_string(),
            None => names.get(i).copied().unwrap_or("n").to_string(),
        })
        .collect();
    if parts.len() == 1 {
        format!("({},)", parts[0])
    } else {
        format!("({})", parts.join(", "))
    }
}

pub fn value_error(msg: String) -> PyErr {
    PyValueError::new_err(msg)
}

/// A read-only view of `obj` as a float64 C-contiguous array of shape `expected` (`None`:
/// any length, shown by its name in `names`), or a `ValueError` naming `what`.
pub fn f64_view<'py>(
    obj: &Bound<'py, PyAny>,
    what: &str,
    expected: &[Option<usize>],
    names: &[&str],
) -> PyResult<PyReadonlyArrayDyn<'py, f64>> {
    let want = shape_str(expected, names);
    let Ok(arr) = obj.cast::<PyUntypedArray>() else {
        let ty = name_or_unknown(obj.get_type().name());
        return Err(value_error(format!(
            "{what}: expected a float64 numpy array of shape {want}, got {ty}"
        )));
    };
    let py = obj.py();
    if !arr.dtype().is_equiv_to(&dtype::<f64>(py)) {
        let got = name_or_unknown(arr.dtype().str());
        return Err(value_error(format!(
            "{what}: expected dtype float64, got {got} (convert with np.asarray({what}, dtype=np.float64))"
        )));
    }
    let shape = arr.shape();
    let matches = shape.len() == expected.len()
        && shape
            .iter()
            .zip(expected)
            .all(|(&s, e)| e.is_none_or(|e| e == s));
    if !matches {
        let got: Vec<Option<usize>> = shape.iter().map(|&s| Some(s)).collect();
        return Err(value_error(format!(
            "{what}: expected shape {want}, got {}",
            shape_str(&got, names)
        )));
    }
    if !arr.is_c_contiguous() {
        return Err(value_error(format!(
            "{what}: must be C-contiguous (got a strided or Fortran-ordered array; use np.ascontiguousarray({what}))"
        )));
    }
    let typed = arr
        .cast::<PyArrayDyn<f64>>()
        .map_err(|_| value_error(format!("{what}: expected a float64 array")))?;
    typed
        .try_readonly()
        .map_err(|e| value_error(format!("{what}: {e}")))
}

/// A Python name for an error message, "?" if it cannot be had.
fn name_or_unknown<T: std::fmt::Display>(name: PyResult<T>) -> String {
    name.map_or_else(|_| "?".to_string(), |n| n.to_string())
}

/// A float64 C-contiguous array of shape `expected` (as [`f64_view`]) copied into a `Vec`.
pub fn vec_of(
    obj: &Bound<'_, PyAny>,
    what: &str,
    expected: &[Option<usize>],
) -> PyResult<Vec<f64>> {
    let v = f64_view(obj, what, expected, &[])?;
    Ok(slice_of(&v, what)?.to_vec())
}

/// A new `(rows, cols)` numpy array owning `v` (row-major).
pub fn to_2d<T: numpy::Element>(
    py: Python<'_>,
    rows: usize,
    cols: usize,
    v: Vec<T>,
) -> PyCoreResult<Bound<'_, numpy::PyArray2<T>>> {
    let a = numpy::ndarray::Array2::from_shape_vec((rows, cols), v)
        .map_err(|e| Error::Numerical(format!("internal shape error: {e}")))?;
    Ok(numpy::IntoPyArray::into_pyarray(a, py))
}

/// The data of a read-only view (C-contiguous by construction of [`f64_view`]).
pub fn slice_of<'a>(v: &'a PyReadonlyArrayDyn<'_, f64>, what: &str) -> PyResult<&'a [f64]> {
    v.as_slice()
        .map_err(|e| value_error(format!("{what}: {e}")))
}
