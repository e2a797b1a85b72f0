//! `gemsmpc._core.Mlp`: batched MLPs with analytic Jacobians and contracted Hessians.
//!
//! Inputs are zero-copy read-only views of float64 C-contiguous arrays; anything else is a
//! `ValueError` naming the argument and the expected shape. The GIL is released during
//! compute. Other binding code (the OCP) takes a `PyRef<Mlp>` and shares the core model
//! through [`Mlp::inner`].

use std::sync::Arc;

use gemsmpc_core::mlp::{Activation, Mlp as CoreMlp, MlpOutputs};
use gemsmpc_core::model::BatchModel;
use numpy::{PyArray, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyList, PyTuple};

use crate::arrays::{f64_view, slice_of, value_error};
use crate::error::{PyCoreErr, PyCoreResult};

/// A multilayer perceptron y = m(x) with analytic first and second derivatives.
///
/// Built from torch-style parameters: `weights[l]` of shape (out, in) as `nn.Linear.weight`,
/// `biases[l]` of shape (out,), `activations[l]` in {"identity", "relu", "tanh",
/// "softplus", "silu"} applied after layer l.
#[pyclass(module = "gemsmpc._core", name = "Mlp", frozen)]
pub struct Mlp {
    inner: Arc<CoreMlp>,
}

impl Mlp {
    /// The core model, shared (for the OCP binding).
    pub fn inner(&self) -> Arc<CoreMlp> {
        Arc::clone(&self.inner)
    }

    /// The input batch `x` (n, n_in) as a view, and n.
    fn inputs<'py>(
        &self,
        x: &Bound<'py, PyAny>,
    ) -> PyResult<(PyReadonlyArrayDyn<'py, f64>, usize)> {
        let xv = f64_view(x, "x", &[None, Some(self.inner.n_in())], &["n"])?;
        let n = xv.shape()[0];
        Ok((xv, n))
    }

    /// `f(model, x, n, out)` for the input batch `x` into a new array of shape `shape(n)`.
    fn map_inputs<'py, const D: usize>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        shape: impl FnOnce(usize) -> [usize; D],
        f: impl FnOnce(&CoreMlp, &[f64], usize, &mut [f64]) -> gemsmpc_core::Result<()> + Send,
    ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        let (xv, n) = self.inputs(x)?;
        let xs = slice_of(&xv, "x")?;
        let m = &*self.inner;
        compute_into(py, shape(n), |out| f(m, xs, n, out))
    }

    /// The Hessian weights `lam` (n, n_out) as a view.
    fn weights_of<'py>(
        &self,
        lam: &Bound<'py, PyAny>,
        n: usize,
    ) -> PyResult<PyReadonlyArrayDyn<'py, f64>> {
        f64_view(lam, "lam", &[Some(n), Some(self.inner.n_out())], &[])
    }
}

/// A new zeroed float64 array of `shape` and its data, filled by `f` without the GIL.
fn compute_into<'py, const D: usize>(
    py: Python<'py>,
    shape: [usize; D],
    f: impl FnOnce(&mut [f64]) -> Result<(), gemsmpc_core::Error> + Send,
) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    let out = PyArray::<f64, _>::zeros(py, shape.to_vec(), false);
    {
        let mut rw = out
            .try_readwrite()
            .map_err(|e| value_error(e.to_string()))?;
        let slice = rw.as_slice_mut().map_err(|e| value_error(e.to_string()))?;
        py.detach(|| f(slice)).map_err(PyCoreErr::from)?;
    }
    Ok(out)
}

fn build(
    dims: &[usize],
    weights: Vec<Vec<f64>>,
    biases: Vec<Vec<f64>>,
    activations: Vec<Activation>,
) -> PyCoreResult<Mlp> {
    let inner = CoreMlp::new(dims, weights, biases, activations)?;
    Ok(Mlp {
        inner: Arc::new(inner),
    })
}

#[pymethods]
impl Mlp {
    #[new]
    #[pyo3(signature = (weights, biases, activations))]
    fn py_new(
        weights: Vec<Bound<'_, PyAny>>,
        biases: Vec<Bound<'_, PyAny>>,
        activations: Vec<String>,
    ) -> PyResult<Self> {
        if weights.is_empty() {
            return Err(value_error(
                "weights: an MLP needs at least one layer, got an empty list".into(),
            ));
        }
        let nl = weights.len();
        if biases.len() != nl || activations.len() != nl {
            return Err(value_error(format!(
                "expected as many biases and activations as weights ({nl}), got {} biases and {} activations",
                biases.len(),
                activations.len()
            )));
        }
        let mut dims = Vec::with_capacity(nl + 1);
        let mut ws = Vec::with_capacity(nl);
        let mut bs = Vec::with_capacity(nl);
        for (l, w) in weights.iter().enumerate() {
            let what = format!("weights[{l}]");
            let prev = dims.last().copied();
            // The second dimension must chain with the previous layer's output width.
            let view = f64_view(w, &what, &[None, prev], &["out", "in"])?;
            let shape = view.shape().to_vec();
            if prev.is_none() {
                dims.push(shape[1]);
            }
            dims.push(shape[0]);
            ws.push(slice_of(&view, &what)?.to_vec());
            let what = format!("biases[{l}]");
            let bview = f64_view(&biases[l], &what, &[Some(shape[0])], &[])?;
            bs.push(slice_of(&bview, &what)?.to_vec());
        }
        let acts = activations
            .iter()
            .enumerate()
            .map(|(l, a)| {
                a.parse::<Activation>()
                    .map_err(|e| value_error(format!("activations[{l}]: {e}")))
            })
            .collect::<PyResult<Vec<_>>>()?;
        Ok(build(&dims, ws, bs, acts)?)
    }

    /// Input dimension.
    #[getter]
    fn n_in(&self) -> usize {
        self.inner.n_in()
    }

    /// Output dimension.
    #[getter]
    fn n_out(&self) -> usize {
        self.inner.n_out()
    }

    /// Layer widths [n_in, h_1, ..., n_out].
    #[getter]
    fn dims(&self) -> Vec<usize> {
        self.inner.dims().to_vec()
    }

    /// Activation names, one per layer.
    #[getter]
    fn activations(&self) -> Vec<&'static str> {
        self.inner
            .activations()
            .iter()
            .map(|a| a.as_str())
            .collect()
    }

    /// Copies of the weights, each (out, in).
    fn weights<'py>(&self, py: Python<'py>) -> PyResult<Vec<Bound<'py, PyAny>>> {
        let d = self.inner.dims();
        self.inner
            .weights()
            .iter()
            .enumerate()
            .map(|(l, w)| {
                Ok(PyArray::from_slice(py, w)
                    .reshape([d[l + 1], d[l]])?
                    .into_any())
            })
            .collect()
    }

    /// Copies of the biases, each (out,).
    fn biases<'py>(&self, py: Python<'py>) -> Vec<Bound<'py, PyAny>> {
        self.inner
            .biases()
            .iter()
            .map(|b| PyArray::from_slice(py, b).into_any())
            .collect()
    }

    /// Outputs y (n, n_out) for inputs x (n, n_in).
    fn forward<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        let no = self.inner.n_out();
        self.map_inputs(py, x, |n| [n, no], |m, xs, n, y| m.forward(xs, n, y))
    }

    /// Jacobians (n, n_out, n_in), `jac[j, o, i] = ∂y_o/∂x_i` at x[j].
    fn jacobian<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        let (ni, no) = (self.inner.n_in(), self.inner.n_out());
        self.map_inputs(
            py,
            x,
            |n| [n, no, ni],
            |m, xs, n, jac| {
                let out = MlpOutputs {
                    jac: Some(jac),
                    ..MlpOutputs::default()
                };
                m.evaluate(xs, n, None, out)
            },
        )
    }

    /// Contracted Hessians (n, n_in, n_in), `hess[j] = Σ_o lam[j, o] ∇²y_o(x[j])`; `lam` is
    /// (n, n_out).
    fn hessian_contracted<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        lam: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        let ni = self.inner.n_in();
        let (xv, n) = self.inputs(x)?;
        let lv = self.weights_of(lam, n)?;
        let (xs, ls) = (slice_of(&xv, "x")?, slice_of(&lv, "lam")?);
        let m = &*self.inner;
        compute_into(py, [n, ni, ni], |h| m.hessian_contracted(xs, n, ls, h))
    }

    /// Outputs (n, n_out), Jacobians (n, n_out, n_in) and contracted Hessians
    /// (n, n_in, n_in) in one pass (cheaper than three calls).
    fn forward_jacobian_hessian<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        lam: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        let (ni, no) = (self.inner.n_in(), self.inner.n_out());
        let (xv, n) = self.inputs(x)?;
        let lv = self.weights_of(lam, n)?;
        let (xs, ls) = (slice_of(&xv, "x")?, slice_of(&lv, "lam")?);
        let m = &*self.inner;
        let y = PyArray::<f64, _>::zeros(py, vec![n, no], false);
        let jac = PyArray::<f64, _>::zeros(py, vec![n, no, ni], false);
        let hess = PyArray::<f64, _>::zeros(py, vec![n, ni, ni], false);
        {
            let err = |e: numpy::BorrowError| value_error(e.to_string());
            let (mut yw, mut jw, mut hw) = (
                y.try_readwrite().map_err(err)?,
                jac.try_readwrite().map_err(err)?,
                hess.try_readwrite().map_err(err)?,
            );
            let slice_err = |e: numpy::AsSliceError| value_error(e.to_string());
            let ys = yw.as_slice_mut().map_err(slice_err)?;
            let js = jw.as_slice_mut().map_err(slice_err)?;
            let hs = hw.as_slice_mut().map_err(slice_err)?;
            py.detach(|| m.forward_jacobian_hessian(xs, n, ls, ys, js, hs))
                .map_err(PyCoreErr::from)?;
        }
        PyTuple::new(py, [y.into_any(), jac.into_any(), hess.into_any()])
    }

    fn __repr__(&self) -> String {
        let acts: Vec<&str> = self
            .inner
            .activations()
            .iter()
            .map(|a| a.as_str())
            .collect();
        format!("Mlp(dims={:?}, activations={acts:?})", self.inner.dims())
    }

    /// Pickle support (e.g. for dask workers): rebuilt from copies of the parameters.
    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyTuple>> {
        let py = slf.py();
        let me = slf.get();
        let args = PyTuple::new(
            py,
            [
                PyList::new(py, me.weights(py)?)?.into_any(),
                PyList::new(py, me.biases(py))?.into_any(),
                PyList::new(py, me.activations())?.into_any(),
            ],
        )?;
        PyTuple::new(py, [slf.get_type().into_any(), args.into_any()])
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Mlp>()?;
    Ok(())
}
