//! `gemsmpc._core.SampleOcp` and `gemsmpc._core.MeanOcp`: the controllers' NLPs with exact
//! derivatives, for IPOPT callbacks.
//!
//! Array arguments must be float64 and C-contiguous (zero-copy views); anything else is a
//! `ValueError` naming the argument and the expected shape. Every evaluation releases the
//! GIL. Sparse values come in the order of `jac_sparsity()` / `hess_sparsity()` (compressed
//! columns; the Hessian as its lower triangle). The layouts are in the core docs
//! (`gemsmpc_core::ocp`).

use std::sync::Arc;

use gemsmpc_core::model::BatchModel;
use gemsmpc_core::ocp::{
    cantelli_kappa as core_cantelli_kappa, paper_kappa, Boxes, CovarianceMode, Evaluation,
    MeanOcp as CoreMean, MeanOcpConfig, MmdKernel, Nlp, PairTerm, SampleKind,
    SampleOcp as CoreSample, SampleOcpConfig, SampleSet, SampleSets, Slice, Sparsity,
    DEFAULT_BANDWIDTH, DEFAULT_FROBENIUS_WEIGHT, DEFAULT_KERNEL_SMOOTHING, DEFAULT_RHO,
    DEFAULT_SIGMA_SMOOTHING, PAPER_EPS,
};
use numpy::{
    PyArray1, PyArray2, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PySlice};

use crate::arrays::{array_of, f64_view, slice_of, value_error, vec_of};
use crate::error::PyCoreErr;
use crate::mlp::Mlp;

/// The parameters `(x0, x_ref, u_trim)` of `set_parameters`, (3,) each.
fn params3(
    x0: &Bound<'_, PyAny>,
    x_ref: &Bound<'_, PyAny>,
    u_trim: &Bound<'_, PyAny>,
) -> PyResult<[[f64; 3]; 3]> {
    Ok([
        array_of(x0, "x0", &[3])?,
        array_of(x_ref, "x_ref", &[3])?,
        array_of(u_trim, "u_trim", &[3])?,
    ])
}

/// A (3, 3) weight, row-major, or `default` if not given.
fn mat3(obj: Option<&Bound<'_, PyAny>>, what: &str, default: [f64; 9]) -> PyResult<[f64; 9]> {
    obj.map_or(Ok(default), |o| array_of(o, what, &[3, 3]))
}

/// The weights (Q, R, Q_T), (3, 3) each, or the `defaults` where not given.
fn weights(
    q: Option<&Bound<'_, PyAny>>,
    r: Option<&Bound<'_, PyAny>>,
    q_t: Option<&Bound<'_, PyAny>>,
    defaults: [[f64; 9]; 3],
) -> PyResult<[[f64; 9]; 3]> {
    Ok([
        mat3(q, "q", defaults[0])?,
        mat3(r, "r", defaults[1])?,
        mat3(q_t, "q_t", defaults[2])?,
    ])
}

fn boxes(
    x_lo: &Bound<'_, PyAny>,
    x_hi: &Bound<'_, PyAny>,
    u_lo: &Bound<'_, PyAny>,
    u_hi: &Bound<'_, PyAny>,
) -> PyResult<Boxes> {
    Ok(Boxes {
        x_lo: array_of(x_lo, "x_lo", &[3])?,
        x_hi: array_of(x_hi, "x_hi", &[3])?,
        u_lo: array_of(u_lo, "u_lo", &[3])?,
        u_hi: array_of(u_hi, "u_hi", &[3])?,
    })
}

fn sample_set(
    z: &Bound<'_, PyAny>,
    a: &Bound<'_, PyAny>,
    what: &str,
    dim: usize,
) -> PyResult<SampleSet> {
    let zv = f64_view(z, &format!("{what} draws"), &[None, Some(dim)], &[])?;
    let n = zv.shape()[0];
    let av = f64_view(a, &format!("{what} projection"), &[None, Some(n)], &[])?;
    let p = av.shape()[0];
    Ok(SampleSet::new(
        what,
        slice_of(&zv, what)?.to_vec(),
        n,
        dim,
        slice_of(&av, what)?.to_vec(),
        p,
    )
    .map_err(PyCoreErr::from)?)
}

// --- shared NLP glue -------------------------------------------------------------------------

fn v_view<'py>(
    obj: &Bound<'py, PyAny>,
    n: usize,
    what: &str,
) -> PyResult<PyReadonlyArrayDyn<'py, f64>> {
    f64_view(obj, what, &[Some(n)], &[])
}

/// Views of a point v (n_vars) and the multipliers lam (n_cons).
fn point_views<'py>(
    nlp: &dyn Nlp,
    v: &Bound<'py, PyAny>,
    lam: &Bound<'py, PyAny>,
) -> PyResult<(PyReadonlyArrayDyn<'py, f64>, PyReadonlyArrayDyn<'py, f64>)> {
    Ok((
        v_view(v, nlp.n_vars(), "v")?,
        v_view(lam, nlp.n_cons(), "lam")?,
    ))
}

type Arr<'py> = Bound<'py, PyArray1<f64>>;
type Four<'py> = (Arr<'py>, Arr<'py>, Arr<'py>, Arr<'py>);

fn bounds_py<'py>(py: Python<'py>, nlp: &dyn Nlp) -> Four<'py> {
    let b = nlp.bounds();
    (
        PyArray1::from_vec(py, b.lbx),
        PyArray1::from_vec(py, b.ubx),
        PyArray1::from_vec(py, b.lbg),
        PyArray1::from_vec(py, b.ubg),
    )
}

type Pair<'py> = (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>);

fn sparsity_py<'py>(py: Python<'py>, sp: &Sparsity) -> Pair<'py> {
    let r: Vec<i64> = sp.rows.iter().map(|&x| x as i64).collect();
    let c: Vec<i64> = sp.cols.iter().map(|&x| x as i64).collect();
    (PyArray1::from_vec(py, r), PyArray1::from_vec(py, c))
}

fn eval_f_g_py<'py>(
    py: Python<'py>,
    nlp: &mut dyn Nlp,
    v: &Bound<'py, PyAny>,
) -> PyResult<(f64, Bound<'py, PyArray1<f64>>)> {
    let vv = v_view(v, nlp.n_vars(), "v")?;
    let vs = slice_of(&vv, "v")?;
    let mut g = vec![0.0; nlp.n_cons()];
    let f = py
        .detach(|| nlp.eval_f_g(vs, &mut g))
        .map_err(PyCoreErr::from)?;
    Ok((f, PyArray1::from_vec(py, g)))
}

fn eval_grad_jac_py<'py>(
    py: Python<'py>,
    nlp: &mut dyn Nlp,
    v: &Bound<'py, PyAny>,
) -> PyResult<(Arr<'py>, Arr<'py>)> {
    let vv = v_view(v, nlp.n_vars(), "v")?;
    let vs = slice_of(&vv, "v")?;
    let mut grad = vec![0.0; nlp.n_vars()];
    let mut jac = vec![0.0; nlp.jac_sparsity().nnz()];
    py.detach(|| nlp.eval_grad_jac(vs, &mut grad, &mut jac))
        .map_err(PyCoreErr::from)?;
    Ok((PyArray1::from_vec(py, grad), PyArray1::from_vec(py, jac)))
}

fn eval_hess_py<'py>(
    py: Python<'py>,
    nlp: &mut dyn Nlp,
    v: &Bound<'py, PyAny>,
    sigma: f64,
    lam: &Bound<'py, PyAny>,
) -> PyResult<Arr<'py>> {
    let (vv, lv) = point_views(nlp, v, lam)?;
    let (vs, ls) = (slice_of(&vv, "v")?, slice_of(&lv, "lam")?);
    let mut hess = vec![0.0; nlp.hess_sparsity().nnz()];
    py.detach(|| nlp.eval_hess(vs, sigma, ls, &mut hess))
        .map_err(PyCoreErr::from)?;
    Ok(PyArray1::from_vec(py, hess))
}

type All<'py> = (f64, Arr<'py>, Arr<'py>, Arr<'py>, Arr<'py>);

fn eval_all_py<'py>(
    py: Python<'py>,
    nlp: &mut dyn Nlp,
    v: &Bound<'py, PyAny>,
    sigma: f64,
    lam: &Bound<'py, PyAny>,
) -> PyResult<All<'py>> {
    let (vv, lv) = point_views(nlp, v, lam)?;
    let (vs, ls) = (slice_of(&vv, "v")?, slice_of(&lv, "lam")?);
    let mut out = Evaluation::new(&*nlp);
    py.detach(|| nlp.eval_all(vs, sigma, ls, &mut out))
        .map_err(PyCoreErr::from)?;
    Ok((
        out.f,
        PyArray1::from_vec(py, out.g),
        PyArray1::from_vec(py, out.grad),
        PyArray1::from_vec(py, out.jac),
        PyArray1::from_vec(py, out.hess),
    ))
}

fn layout_dict<'py>(py: Python<'py>, layout: &[Slice]) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for (name, start, len) in layout {
        d.set_item(
            name,
            PySlice::new(py, *start as isize, (*start + *len) as isize, 1),
        )?;
    }
    Ok(d)
}

fn as_model(m: &PyRef<'_, Mlp>) -> Arc<dyn BatchModel> {
    m.inner()
}

// --- the classes ----------------------------------------------------------------------------

/// One `#[pymethods]` block per class (pyo3 without `multiple-pymethods` takes one): the
/// class's own methods `$own`, then the [`Nlp`] methods both classes share.
macro_rules! nlp_pymethods {
    ($class:ident { $($own:tt)* }) => {
        #[pymethods]
        impl $class {
            $($own)*

            /// Horizon N.
            #[getter]
            fn horizon(&self) -> usize {
                self.inner.horizon()
            }

            fn n_vars(&self) -> usize {
                self.inner.n_vars()
            }

            fn n_cons(&self) -> usize {
                self.inner.n_cons()
            }

            fn bounds<'py>(&self, py: Python<'py>) -> Four<'py> {
                bounds_py(py, &self.inner)
            }

            fn jac_sparsity<'py>(&self, py: Python<'py>) -> Pair<'py> {
                sparsity_py(py, self.inner.jac_sparsity())
            }

            fn hess_sparsity<'py>(&self, py: Python<'py>) -> Pair<'py> {
                sparsity_py(py, self.inner.hess_sparsity())
            }

            fn layout<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
                layout_dict(py, &self.inner.var_layout())
            }

            fn var_layout(&self) -> Vec<Slice> {
                self.inner.var_layout()
            }

            fn con_layout(&self) -> Vec<Slice> {
                self.inner.con_layout()
            }

            fn eval_f_g<'py>(
                &mut self,
                py: Python<'py>,
                v: &Bound<'py, PyAny>,
            ) -> PyResult<(f64, Arr<'py>)> {
                eval_f_g_py(py, &mut self.inner, v)
            }

            fn eval_grad_jac<'py>(
                &mut self,
                py: Python<'py>,
                v: &Bound<'py, PyAny>,
            ) -> PyResult<(Arr<'py>, Arr<'py>)> {
                eval_grad_jac_py(py, &mut self.inner, v)
            }

            fn eval_hess<'py>(
                &mut self,
                py: Python<'py>,
                v: &Bound<'py, PyAny>,
                sigma: f64,
                lam: &Bound<'py, PyAny>,
            ) -> PyResult<Arr<'py>> {
                eval_hess_py(py, &mut self.inner, v, sigma, lam)
            }

            fn eval_all<'py>(
                &mut self,
                py: Python<'py>,
                v: &Bound<'py, PyAny>,
                sigma: f64,
                lam: &Bound<'py, PyAny>,
            ) -> PyResult<All<'py>> {
                eval_all_py(py, &mut self.inner, v, sigma, lam)
            }
        }
    };
}

/// The GEM-SMPC / PC-SMPC NLP (kind "gem" | "pc"); see the stubs for the layout.
#[pyclass(module = "gemsmpc._core", name = "SampleOcp")]
pub struct PySampleOcp {
    inner: CoreSample,
}

nlp_pymethods!(PySampleOcp {
    #[new]
    #[pyo3(signature = (
        kind, fhat, decoder, z0, a0, z, a, x_lo, x_hi, u_lo, u_hi, *,
        kappa_x = paper_kappa(), kappa_u = paper_kappa(), rho = DEFAULT_RHO,
        bandwidth = DEFAULT_BANDWIDTH, kernel = "gaussian",
        kernel_smoothing = DEFAULT_KERNEL_SMOOTHING, sigma_smoothing = DEFAULT_SIGMA_SMOOTHING,
        covariance = "equality", frobenius_weight = DEFAULT_FROBENIUS_WEIGHT, q = None,
        r = None, q_t = None, pair_term = "paper", saturation = None, jitter = 0.0
    ))]
    #[allow(clippy::too_many_arguments)]
    fn py_new(
        kind: &str,
        fhat: PyRef<'_, Mlp>,
        decoder: PyRef<'_, Mlp>,
        z0: &Bound<'_, PyAny>,
        a0: &Bound<'_, PyAny>,
        z: Vec<Bound<'_, PyAny>>,
        a: Vec<Bound<'_, PyAny>>,
        x_lo: &Bound<'_, PyAny>,
        x_hi: &Bound<'_, PyAny>,
        u_lo: &Bound<'_, PyAny>,
        u_hi: &Bound<'_, PyAny>,
        kappa_x: f64,
        kappa_u: f64,
        rho: f64,
        bandwidth: f64,
        kernel: &str,
        kernel_smoothing: f64,
        sigma_smoothing: f64,
        covariance: &str,
        frobenius_weight: f64,
        q: Option<&Bound<'_, PyAny>>,
        r: Option<&Bound<'_, PyAny>>,
        q_t: Option<&Bound<'_, PyAny>>,
        pair_term: &str,
        saturation: Option<&Bound<'_, PyAny>>,
        jitter: f64,
    ) -> PyResult<Self> {
        let kind = match kind {
            "gem" => SampleKind::Gem,
            "pc" => SampleKind::Pc,
            other => {
                return Err(value_error(format!(
                    "kind: expected 'gem' or 'pc', got {other:?}"
                )))
            }
        };
        let mut cfg = SampleOcpConfig::new(kind, boxes(x_lo, x_hi, u_lo, u_hi)?);
        cfg.covariance = match covariance {
            "equality" => CovarianceMode::Equality,
            "frobenius" => CovarianceMode::Frobenius {
                weight: frobenius_weight,
            },
            other => {
                return Err(value_error(format!(
                    "covariance: expected 'equality' or 'frobenius', got {other:?}"
                )))
            }
        };
        cfg.kappa_x = kappa_x;
        cfg.kappa_u = kappa_u;
        cfg.rho = rho;
        cfg.bandwidth = bandwidth;
        cfg.kernel = MmdKernel::from_name(kernel).map_err(PyCoreErr::from)?;
        cfg.kernel_smoothing = kernel_smoothing;
        cfg.sigma_smoothing = sigma_smoothing;
        [cfg.q, cfg.r, cfg.q_t] = weights(q, r, q_t, [cfg.q, cfg.r, cfg.q_t])?;
        cfg.pair_term = match pair_term {
            "paper" => PairTerm::Paper,
            "product" => PairTerm::Product,
            other => {
                return Err(value_error(format!(
                    "pair_term: expected 'paper' or 'product', got {other:?}"
                )))
            }
        };
        cfg.saturation = saturation
            .map(|o| array_of(o, "saturation", &[3]))
            .transpose()?;
        cfg.jitter = jitter;
        let n_w = decoder.inner().n_in().saturating_sub(2);
        if z.len() != a.len() {
            return Err(value_error(format!(
                "z and a: one projection per step, got {} draw sets and {} projections",
                z.len(),
                a.len()
            )));
        }
        let step0 = sample_set(z0, a0, "step 0", n_w)?;
        let steps = z
            .iter()
            .zip(&a)
            .enumerate()
            .map(|(i, (zi, ai))| sample_set(zi, ai, &format!("step {}", i + 1), 3 + n_w))
            .collect::<PyResult<Vec<_>>>()?;
        let inner = CoreSample::new(
            cfg,
            as_model(&fhat),
            as_model(&decoder),
            SampleSets { step0, steps },
        )
        .map_err(PyCoreErr::from)?;
        Ok(PySampleOcp { inner })
    }

    /// "gem" or "pc".
    #[getter]
    fn kind(&self) -> &'static str {
        match self.inner.config().kind {
            SampleKind::Gem => "gem",
            SampleKind::Pc => "pc",
        }
    }

    /// "paper" or "product" (the MMD's pair term).
    #[getter]
    fn pair_term(&self) -> &'static str {
        match self.inner.config().pair_term {
            PairTerm::Paper => "paper",
            PairTerm::Product => "product",
        }
    }

    /// "gaussian", "energy" or "laplacian" (the MMD's kernel).
    #[getter]
    fn kernel(&self) -> &'static str {
        self.inner.config().kernel.name()
    }

    /// The MMD kernel's bandwidth h (normalised units).
    #[getter]
    fn bandwidth(&self) -> f64 {
        self.inner.config().bandwidth
    }

    /// The smoothing ε = δ/h of the energy and Laplacian kernels.
    #[getter]
    fn kernel_smoothing(&self) -> f64 {
        self.inner.config().kernel_smoothing
    }

    /// The saturation half-widths δ (3,) of the sample inputs (normalised), or None.
    #[getter]
    fn saturation<'py>(&self, py: Python<'py>) -> Option<Arr<'py>> {
        self.inner
            .config()
            .saturation
            .map(|d| PyArray1::from_slice(py, &d))
    }

    /// ε added to the diagonal of the matched covariance.
    #[getter]
    fn jitter(&self) -> f64 {
        self.inner.config().jitter
    }

    /// "equality" or "frobenius".
    #[getter]
    fn covariance(&self) -> &'static str {
        match self.inner.config().covariance {
            CovarianceMode::Equality => "equality",
            CovarianceMode::Frobenius { .. } => "frobenius",
        }
    }

    fn set_parameters(
        &mut self,
        x0: &Bound<'_, PyAny>,
        x_ref: &Bound<'_, PyAny>,
        u_trim: &Bound<'_, PyAny>,
    ) -> PyResult<()> {
        let [a, b, c] = params3(x0, x_ref, u_trim)?;
        let inner = &mut self.inner;
        x0.py()
            .detach(|| inner.set_parameters(&a, &b, &c))
            .map_err(PyCoreErr::from)?;
        Ok(())
    }

    fn parameters<'py>(&self, py: Python<'py>) -> (Arr<'py>, Arr<'py>, Arr<'py>) {
        let (a, b, c) = self.inner.parameters();
        (
            PyArray1::from_slice(py, &a),
            PyArray1::from_slice(py, &b),
            PyArray1::from_slice(py, &c),
        )
    }

    fn terminal_moments<'py>(
        &mut self,
        py: Python<'py>,
        v: &Bound<'py, PyAny>,
    ) -> PyResult<(Arr<'py>, Bound<'py, PyArray2<f64>>)> {
        let vv = v_view(v, self.inner.n_vars(), "v")?;
        let vs = slice_of(&vv, "v")?;
        let inner = &mut self.inner;
        let (m, c) = py
            .detach(|| inner.terminal_moments(vs))
            .map_err(PyCoreErr::from)?;
        let cov = PyArray1::from_slice(py, &c).reshape([3, 3])?;
        Ok((PyArray1::from_slice(py, &m), cov))
    }

    fn samples<'py>(
        &mut self,
        py: Python<'py>,
        v: &Bound<'py, PyAny>,
    ) -> PyResult<Vec<Bound<'py, PyArray2<f64>>>> {
        let vv = v_view(v, self.inner.n_vars(), "v")?;
        let vs = slice_of(&vv, "v")?;
        let inner = &mut self.inner;
        let all = py.detach(|| inner.samples(vs)).map_err(PyCoreErr::from)?;
        rows_of_three(py, all)
    }

    fn sample_inputs<'py>(
        &mut self,
        py: Python<'py>,
        v: &Bound<'py, PyAny>,
    ) -> PyResult<Vec<Bound<'py, PyArray2<f64>>>> {
        let vv = v_view(v, self.inner.n_vars(), "v")?;
        let vs = slice_of(&vv, "v")?;
        let inner = &mut self.inner;
        let all = py
            .detach(|| inner.sample_inputs(vs))
            .map_err(PyCoreErr::from)?;
        rows_of_three(py, all)
    }
});

/// Flat row-major (n, 3) buffers as (n, 3) arrays.
fn rows_of_three<'py>(
    py: Python<'py>,
    all: Vec<Vec<f64>>,
) -> PyResult<Vec<Bound<'py, PyArray2<f64>>>> {
    all.into_iter()
        .map(|s| {
            let n = s.len() / 3;
            PyArray1::from_vec(py, s).reshape([n, 3])
        })
        .collect()
}

/// The mean-only NLP of NMPC and Gaussian SMPC; see the stubs for the layout.
#[pyclass(module = "gemsmpc._core", name = "MeanOcp")]
pub struct PyMeanOcp {
    inner: CoreMean,
}

nlp_pymethods!(PyMeanOcp {
    #[new]
    #[pyo3(signature = (
        fhat, horizon, x_lo, x_hi, u_lo, u_hi, *, rho = DEFAULT_RHO, q = None, r = None,
        q_t = None, residual_a = None, residual_b = None
    ))]
    #[allow(clippy::too_many_arguments)]
    fn py_new(
        fhat: PyRef<'_, Mlp>,
        horizon: usize,
        x_lo: &Bound<'_, PyAny>,
        x_hi: &Bound<'_, PyAny>,
        u_lo: &Bound<'_, PyAny>,
        u_hi: &Bound<'_, PyAny>,
        rho: f64,
        q: Option<&Bound<'_, PyAny>>,
        r: Option<&Bound<'_, PyAny>>,
        q_t: Option<&Bound<'_, PyAny>>,
        residual_a: Option<&Bound<'_, PyAny>>,
        residual_b: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let mut cfg = MeanOcpConfig::new(horizon, boxes(x_lo, x_hi, u_lo, u_hi)?);
        cfg.rho = rho;
        [cfg.q, cfg.r, cfg.q_t] = weights(q, r, q_t, [cfg.q, cfg.r, cfg.q_t])?;
        if let Some(a) = residual_a {
            cfg.residual_a = array_of(a, "residual_a", &[2])?;
        }
        if let Some(b) = residual_b {
            cfg.residual_b = array_of(b, "residual_b", &[2, 2])?;
        }
        let inner = CoreMean::new(cfg, as_model(&fhat)).map_err(PyCoreErr::from)?;
        Ok(PyMeanOcp { inner })
    }

    #[pyo3(signature = (x0, x_ref, u_trim, backoffs = None))]
    fn set_parameters(
        &mut self,
        x0: &Bound<'_, PyAny>,
        x_ref: &Bound<'_, PyAny>,
        u_trim: &Bound<'_, PyAny>,
        backoffs: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<()> {
        let [a, b, c] = params3(x0, x_ref, u_trim)?;
        let nb = self.inner.horizon() - 1;
        let bo = match backoffs {
            None => vec![0.0; 12 * nb],
            Some(o) => {
                // (N−1, 12) or flat (12 (N−1),).
                let shape = o
                    .cast::<PyUntypedArray>()
                    .map(|a| a.shape().len())
                    .unwrap_or(2);
                if shape == 1 {
                    vec_of(o, "backoffs", &[Some(12 * nb)])?
                } else {
                    vec_of(o, "backoffs", &[Some(nb), Some(12)])?
                }
            }
        };
        self.inner
            .set_parameters(&a, &b, &c, &bo)
            .map_err(PyCoreErr::from)?;
        Ok(())
    }
});

/// Cantelli factor `κ = sqrt((1 − ε)/ε)` for a chance level ε in (0, 1] (ValueError
/// otherwise); `cantelli_kappa(PAPER_EPS)` is the default of both factors of `SampleOcp`.
#[pyfunction]
fn cantelli_kappa(eps: f64) -> PyResult<f64> {
    Ok(core_cantelli_kappa(eps).map_err(PyCoreErr::from)?)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("PAPER_EPS", PAPER_EPS)?;
    // The MMD kernels' names and default smoothing, from their one home in the core.
    let names: Vec<&str> = MmdKernel::ALL.iter().map(|k| k.name()).collect();
    m.add("MMD_KERNELS", pyo3::types::PyTuple::new(m.py(), names)?)?;
    m.add("DEFAULT_KERNEL_SMOOTHING", DEFAULT_KERNEL_SMOOTHING)?;
    m.add_function(wrap_pyfunction!(cantelli_kappa, m)?)?;
    m.add_class::<PySampleOcp>()?;
    m.add_class::<PyMeanOcp>()?;
    Ok(())
}
