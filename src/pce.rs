//! Polynomial chaos bindings: `pce_multi_indices`, `pce_basis`, `pce_projection_matrix`.

use gemsmpc_core::pce::{self, MultiIndices, ProjectionMethod};
use gemsmpc_core::Error;
use numpy::{PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::arrays::{contiguous, to_2d};
use crate::error::PyCoreResult;

/// `(P, dim)` int64 table -> core multi-index set, rejecting negative exponents.
fn to_indices(indices: &PyReadonlyArray2<'_, i64>) -> PyCoreResult<MultiIndices> {
    let [p, dim] = [indices.shape()[0], indices.shape()[1]];
    let flat = contiguous("indices", indices)?;
    let data = flat
        .iter()
        .map(|&a| usize::try_from(a))
        .collect::<Result<Vec<usize>, _>>()
        .map_err(|_| Error::InvalidArgument("indices: exponents must be >= 0".into()))?;
    if p == 0 {
        return Err(
            Error::shape("indices", "(P, dim) with P >= 1", format!("({p}, {dim})")).into(),
        );
    }
    Ok(MultiIndices::from_flat(dim, data)?)
}

/// All multi-indices with total degree `<= degree`, `(P, dim)` int64, graded and within a
/// degree in descending lexicographic order.
#[pyfunction]
fn pce_multi_indices(
    py: Python<'_>,
    dim: usize,
    degree: usize,
) -> PyCoreResult<Bound<'_, PyArray2<i64>>> {
    let idx = pce::multi_indices(dim, degree)?;
    let data = idx
        .as_flat()
        .iter()
        .map(|&a| i64::try_from(a).map_err(|_| Error::Numerical("exponent overflow".into())))
        .collect::<Result<Vec<i64>, _>>()?;
    to_2d(py, idx.len(), dim, data)
}

/// Orthonormal Hermite basis `(n, P)` at the draws `z (n, dim)`.
#[pyfunction]
fn pce_basis<'py>(
    py: Python<'py>,
    z: PyReadonlyArray2<'py, f64>,
    indices: PyReadonlyArray2<'py, i64>,
) -> PyCoreResult<Bound<'py, PyArray2<f64>>> {
    let [n, dim] = [z.shape()[0], z.shape()[1]];
    let zs = contiguous("z", &z)?;
    let idx = to_indices(&indices)?;
    let p = idx.len();
    let phi = py.detach(|| pce::hermite_basis(zs, n, dim, &idx))?;
    to_2d(py, n, p, phi)
}

/// Ridge projection matrix `A (P, n)` of eq. `ls_solution` (Γ peak-normalised).
#[pyfunction]
#[pyo3(signature = (z, indices, lam, degree_weights, method = "auto"))]
fn pce_projection_matrix<'py>(
    py: Python<'py>,
    z: PyReadonlyArray2<'py, f64>,
    indices: PyReadonlyArray2<'py, i64>,
    lam: f64,
    degree_weights: PyReadonlyArray1<'py, f64>,
    method: &str,
) -> PyCoreResult<Bound<'py, PyArray2<f64>>> {
    let method: ProjectionMethod = method.parse()?;
    let [n, dim] = [z.shape()[0], z.shape()[1]];
    let zs = contiguous("z", &z)?;
    let wd = contiguous("degree_weights", &degree_weights)?;
    let idx = to_indices(&indices)?;
    let p = idx.len();
    let a = py.detach(|| pce::projection_matrix(zs, n, dim, &idx, lam, wd, method))?;
    to_2d(py, p, n, a)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(pce_multi_indices, m)?)?;
    m.add_function(wrap_pyfunction!(pce_basis, m)?)?;
    m.add_function(wrap_pyfunction!(pce_projection_matrix, m)?)?;
    Ok(())
}
