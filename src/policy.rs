//! `gemsmpc._core.Policy`: the learned approximate policy (ensemble MLP, box-saturated
//! output, guard), `gemsmpc_core::policy`.
//!
//! `decide_into` is the closed loop's path: one call, preallocated arrays, no allocation.

use gemsmpc_core::policy::Policy as CorePolicy;
use numpy::{PyArray1, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use crate::arrays::{f64_view, slice_of, to_2d, value_error, vec_of};
use crate::error::PyCoreErr;
use crate::mlp::Mlp;

/// An ensemble policy u = mean_m(lo + (hi − lo)·logistic(net_m((f − mean)/scale))) with a
/// guard: distance of the normalised features to the nearest anchor and the ensemble's
/// normalised disagreement (see `gemsmpc_core::policy`).
#[pyclass(module = "gemsmpc._core", name = "Policy", frozen)]
pub struct Policy {
    inner: CorePolicy,
}

/// The writable data of a float64 C-contiguous array of shape (len,), or a ValueError.
fn with_out<R>(
    obj: &Bound<'_, PyAny>,
    what: &str,
    len: usize,
    f: impl FnOnce(&mut [f64]) -> PyResult<R>,
) -> PyResult<R> {
    let arr = obj.cast::<PyArray1<f64>>().map_err(|_| {
        value_error(format!(
            "{what}: expected a writable float64 numpy array of shape ({len},)"
        ))
    })?;
    if arr.len() != len || !arr.is_c_contiguous() {
        return Err(value_error(format!(
            "{what}: expected a C-contiguous float64 array of shape ({len},), got shape {:?}",
            arr.shape()
        )));
    }
    let mut rw = arr
        .try_readwrite()
        .map_err(|e| value_error(format!("{what}: {e}")))?;
    let s = rw
        .as_slice_mut()
        .map_err(|e| value_error(format!("{what}: {e}")))?;
    f(s)
}

#[pymethods]
impl Policy {
    #[new]
    #[pyo3(signature = (members, feat_mean, feat_scale, u_lo, u_hi, anchors, max_distance, max_disagreement))]
    #[allow(clippy::too_many_arguments)]
    fn py_new(
        members: Vec<PyRef<'_, Mlp>>,
        feat_mean: &Bound<'_, PyAny>,
        feat_scale: &Bound<'_, PyAny>,
        u_lo: &Bound<'_, PyAny>,
        u_hi: &Bound<'_, PyAny>,
        anchors: &Bound<'_, PyAny>,
        max_distance: f64,
        max_disagreement: f64,
    ) -> PyResult<Self> {
        let nets: Vec<_> = members.iter().map(|m| (*m.inner()).clone()).collect();
        let anchors = f64_view(anchors, "anchors", &[None, None], &["n_anchors", "n_in"])?;
        let anchors = slice_of(&anchors, "anchors")?.to_vec();
        let inner = CorePolicy::new(
            nets,
            vec_of(feat_mean, "feat_mean", &[None])?,
            vec_of(feat_scale, "feat_scale", &[None])?,
            vec_of(u_lo, "u_lo", &[None])?,
            vec_of(u_hi, "u_hi", &[None])?,
            anchors,
            max_distance,
            max_disagreement,
        )
        .map_err(PyCoreErr::from)?;
        Ok(Policy { inner })
    }

    /// Feature width n_in.
    #[getter]
    fn n_in(&self) -> usize {
        self.inner.n_in()
    }

    /// Output width n_u.
    #[getter]
    fn n_u(&self) -> usize {
        self.inner.n_u()
    }

    /// Number of ensemble members.
    #[getter]
    fn n_members(&self) -> usize {
        self.inner.n_members()
    }

    /// Number of anchors.
    #[getter]
    fn n_anchors(&self) -> usize {
        self.inner.n_anchors()
    }

    /// (max_distance, max_disagreement).
    #[getter]
    fn thresholds(&self) -> (f64, f64) {
        self.inner.thresholds()
    }

    /// Decide for `features` (n_in,) into `u_out` (n_u,) and `guard_out` (2,) = (distance,
    /// disagreement); returns whether the state is inside the trained region. One call, no
    /// allocation (the closed loop's path). ValueError for bad shapes or non-finite features.
    fn decide_into(
        &self,
        features: &Bound<'_, PyAny>,
        u_out: &Bound<'_, PyAny>,
        guard_out: &Bound<'_, PyAny>,
    ) -> PyResult<bool> {
        let f = f64_view(features, "features", &[Some(self.inner.n_in())], &[])?;
        let fs = slice_of(&f, "features")?;
        let g = with_out(u_out, "u_out", self.inner.n_u(), |u| {
            Ok(self.inner.decide(fs, u).map_err(PyCoreErr::from)?)
        })?;
        with_out(guard_out, "guard_out", 2, |s| {
            s[0] = g.distance;
            s[1] = g.disagreement;
            Ok(())
        })?;
        Ok(g.inside)
    }

    /// Decisions for a batch `features` (n, n_in): (u (n, n_u), distance (n,),
    /// disagreement (n,)).
    fn decide_batch<'py>(
        &self,
        py: Python<'py>,
        features: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        let f = f64_view(
            features,
            "features",
            &[None, Some(self.inner.n_in())],
            &["n", "n_in"],
        )?;
        let n = f.shape()[0];
        let fs = slice_of(&f, "features")?;
        let n_u = self.inner.n_u();
        let mut u = vec![0.0; n * n_u];
        let mut d = vec![0.0; n];
        let mut a = vec![0.0; n];
        py.detach(|| self.inner.decide_batch(fs, n, &mut u, &mut d, &mut a))
            .map_err(PyCoreErr::from)?;
        let u = to_2d(py, n, n_u, u)?;
        let d = PyArray1::from_vec(py, d);
        let a = PyArray1::from_vec(py, a);
        PyTuple::new(py, [u.into_any(), d.into_any(), a.into_any()])
    }

    fn __repr__(&self) -> String {
        let (d, a) = self.inner.thresholds();
        format!(
            "Policy(n_in={}, n_u={}, members={}, anchors={}, max_distance={d}, max_disagreement={a})",
            self.inner.n_in(),
            self.inner.n_u(),
            self.inner.n_members(),
            self.inner.n_anchors()
        )
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Policy>()?;
    Ok(())
}
