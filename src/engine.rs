//! Virtual-engine bindings: `engine_f`, `engine_residual`, `engine_stress`, `engine_step`,
//! `engine_steady_state`, `engine_centring` and the `ENGINE_*` constants.

use gemsmpc_core::engine;
use gemsmpc_core::Error;
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods,
};
use pyo3::prelude::*;

use crate::arrays::{contiguous, to_2d};
use crate::error::PyCoreResult;

/// The flat row-major data of a `(n, width)` array, checking the width and contiguity.
fn rows<'a>(
    what: &str,
    a: &'a PyReadonlyArray2<'_, f64>,
    width: usize,
) -> PyCoreResult<(usize, &'a [f64])> {
    let [n, w] = [a.shape()[0], a.shape()[1]];
    if w != width {
        return Err(Error::shape(what, format!("(n, {width})"), format!("({n}, {w})")).into());
    }
    Ok((n, contiguous(what, a)?))
}

fn same_rows(what: &str, n: usize, m: usize, width: usize) -> PyCoreResult<()> {
    if n == m {
        Ok(())
    } else {
        Err(Error::shape(what, format!("({n}, {width})"), format!("({m}, {width})")).into())
    }
}

/// Deterministic part f(x, u): `x (n, 3)`, `u (n, 3)` -> `(n, 3)`; u clipped to the box.
#[pyfunction]
fn engine_f<'py>(
    py: Python<'py>,
    x: PyReadonlyArray2<'py, f64>,
    u: PyReadonlyArray2<'py, f64>,
) -> PyCoreResult<Bound<'py, PyArray2<f64>>> {
    batch_of_pairs(py, ("x", &x), ("u", &u), 3, engine::f_batch)
}

/// Residual r(x, w): `x (n, 2)` (CA50, IMEP), `w (n, 2)` -> `(n, 2)`.
#[pyfunction]
fn engine_residual<'py>(
    py: Python<'py>,
    x: PyReadonlyArray2<'py, f64>,
    w: PyReadonlyArray2<'py, f64>,
) -> PyCoreResult<Bound<'py, PyArray2<f64>>> {
    batch_of_pairs(py, ("x", &x), ("w", &w), 2, engine::residual_batch)
}

/// A core batch function `(a, b, n, out)` of two `(n, width)` inputs into `(n, width)`.
type PairMap = fn(&[f64], &[f64], usize, &mut [f64]) -> gemsmpc_core::Result<()>;

/// A core batch map of two `(n, width)` arrays to an `(n, width)` array, without the GIL.
fn batch_of_pairs<'py>(
    py: Python<'py>,
    (name_a, a): (&str, &PyReadonlyArray2<'py, f64>),
    (name_b, b): (&str, &PyReadonlyArray2<'py, f64>),
    width: usize,
    map: PairMap,
) -> PyCoreResult<Bound<'py, PyArray2<f64>>> {
    let (n, a) = rows(name_a, a, width)?;
    let (m, b) = rows(name_b, b, width)?;
    same_rows(name_b, n, m, width)?;
    let out = py.detach(|| {
        let mut out = vec![0.0; width * n];
        map(a, b, n, &mut out).map(|()| out)
    })?;
    to_2d(py, n, width, out)
}

/// Stress b(θ, I): `x (n, 2)` -> `(n,)`.
#[pyfunction]
fn engine_stress<'py>(
    py: Python<'py>,
    x: PyReadonlyArray2<'py, f64>,
) -> PyCoreResult<Bound<'py, PyArray1<f64>>> {
    let (n, xs) = rows("x", &x, 2)?;
    let out = py.detach(|| {
        let mut out = vec![0.0; n];
        engine::stress_batch(xs, n, &mut out).map(|()| out)
    })?;
    Ok(out.into_pyarray(py))
}

/// Plant step: `x (n, 3)`, `u (n, 3)`, `w (n, 2)` -> (`x_next (n, 3)`, `misfire (n,)` bool).
#[pyfunction]
#[allow(clippy::type_complexity)]
fn engine_step<'py>(
    py: Python<'py>,
    x: PyReadonlyArray2<'py, f64>,
    u: PyReadonlyArray2<'py, f64>,
    w: PyReadonlyArray2<'py, f64>,
) -> PyCoreResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<bool>>)> {
    let (n, xs) = rows("x", &x, 3)?;
    let (m, us) = rows("u", &u, 3)?;
    same_rows("u", n, m, 3)?;
    let (m, ws) = rows("w", &w, 2)?;
    same_rows("w", n, m, 2)?;
    let (xn, mf) = py.detach(|| {
        let mut xn = vec![0.0; 3 * n];
        let mut mf = vec![false; n];
        engine::step_batch(xs, us, ws, n, &mut xn, &mut mf).map(|()| (xn, mf))
    })?;
    Ok((to_2d(py, n, 3, xn)?, mf.into_pyarray(py)))
}

/// Attracting steady state for `u (3,)` -> `(3,)`.
///
/// With `require_stable=False` a converged but non-attracting fixed point is returned too.
#[pyfunction]
#[pyo3(signature = (u, require_stable = true))]
fn engine_steady_state<'py>(
    py: Python<'py>,
    u: PyReadonlyArray1<'py, f64>,
    require_stable: bool,
) -> PyCoreResult<Bound<'py, PyArray1<f64>>> {
    let s = contiguous("u", &u)?;
    let u: engine::Vec3 = s
        .try_into()
        .map_err(|_| Error::shape("u", "(3,)", format!("({},)", s.len())))?;
    let x = py.detach(|| {
        if require_stable {
            engine::steady_state(u)
        } else {
            engine::fixed_point(u, engine::STEADY_STATE_START).map(|fp| fp.x)
        }
    })?;
    Ok(x.to_vec().into_pyarray(py))
}

/// Centring constants (m_S, s_S, m_h, m_v, m_w) at stress values `b (n,)` -> `(n, 5)`.
#[pyfunction]
fn engine_centring<'py>(
    py: Python<'py>,
    b: PyReadonlyArray1<'py, f64>,
) -> PyCoreResult<Bound<'py, PyArray2<f64>>> {
    let bs = contiguous("b", &b)?;
    let n = bs.len();
    let out = py.detach(|| {
        let mut out = vec![0.0; 5 * n];
        engine::centring_batch(bs, &mut out).map(|()| out)
    })?;
    to_2d(py, n, 5, out)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("ENGINE_VERSION", engine::VERSION)?;
    m.add("ENGINE_INPUT_LOW", engine::INPUT_LOW)?;
    m.add("ENGINE_INPUT_HIGH", engine::INPUT_HIGH)?;
    m.add("ENGINE_STATE_LOW", engine::STATE_LOW)?;
    m.add("ENGINE_STATE_HIGH", engine::STATE_HIGH)?;
    m.add("ENGINE_SAFE_INPUT", engine::SAFE_INPUT)?;
    m.add("ENGINE_MISFIRE_IMEP", engine::MISFIRE_IMEP)?;
    m.add("ENGINE_CA50_SET_POINT", engine::CA50_SET_POINT)?;
    m.add("ENGINE_IMEP_REFERENCES", engine::IMEP_REFERENCES)?;
    m.add("ENGINE_W_CLIP", engine::W_CLIP)?;
    m.add_function(wrap_pyfunction!(engine_f, m)?)?;
    m.add_function(wrap_pyfunction!(engine_residual, m)?)?;
    m.add_function(wrap_pyfunction!(engine_stress, m)?)?;
    m.add_function(wrap_pyfunction!(engine_step, m)?)?;
    m.add_function(wrap_pyfunction!(engine_steady_state, m)?)?;
    m.add_function(wrap_pyfunction!(engine_centring, m)?)?;
    Ok(())
}
