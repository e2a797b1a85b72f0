//! Monte Carlo MMD binding: `mc_mmd2_to_point` (the plan check's estimator).

use gemsmpc_core::ocp::{mc_mmd2_to_point as core_mc_mmd2, MmdKernel};
use numpy::{PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::arrays::contiguous;
use crate::error::PyCoreResult;

/// Unbiased Monte Carlo MMD² of i.i.d. draws `xs (n, d)` (C-contiguous float64) to the point
/// `x_ref (d,)`: `φ(0) + (1/S) Σ_s mean_j φ(‖x_j − x_{(j−s) mod n}‖²) − 2 mean_j φ(‖x_j −
/// x_ref‖²)` over `shifts` = S cyclic shifts (1 ≤ S < n), with the OCP's kernel `kernel`
/// ("gaussian", "energy", "laplacian") of bandwidth `bandwidth` and smoothing `smoothing`
/// (δ = smoothing · bandwidth). ValueError naming a bad shape, shift count, parameter or a
/// non-finite value.
#[pyfunction]
fn mc_mmd2_to_point(
    py: Python<'_>,
    xs: PyReadonlyArray2<'_, f64>,
    x_ref: PyReadonlyArray1<'_, f64>,
    kernel: &str,
    bandwidth: f64,
    smoothing: f64,
    shifts: usize,
) -> PyCoreResult<f64> {
    let kind = MmdKernel::from_name(kernel)?;
    let [n, d] = [xs.shape()[0], xs.shape()[1]];
    let xv = contiguous("xs", &xs)?;
    let rv = contiguous("x_ref", &x_ref)?;
    Ok(py.detach(|| core_mc_mmd2(xv, n, d, rv, kind, bandwidth, smoothing, shifts))?)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(mc_mmd2_to_point, m)?)?;
    Ok(())
}
