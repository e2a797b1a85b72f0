//! `gemsmpc._core.SampleOcp` and `gemsmpc._core.MeanOcp`: the controllers' NLPs with exact
//! derivatives, for IPOPT callbacks.
//!
//! Array arguments must be float64 and C-contiguous (zero-copy views); anything else is a
//! `ValueError` naming the argument and the expected shape. Every evaluation releases the
//! GIL. Sparse values come in the order of `jac_sparsity()` / `hess_sparsity()` (compressed
//! columns; the Hessian as its lower triangle). The layouts are in the core docs
//! (`gemsmpc_core::ocp`).

use std::sync::{Arc, Mutex, MutexGuard, OnceLock};

use gemsmpc_core::model::BatchModel;
use gemsmpc_core::ocp::{
    cantelli_kappa as core_cantelli_kappa, decoder_latent_dim, identity, paper_kappa, Boxes,
    CovarianceMode, Dims, Evaluation, MeanOcp as CoreMean, MeanOcpConfig, MmdKernel, Nlp, PairTerm,
    SampleKind, SampleOcp as CoreSample, SampleOcpConfig, SampleSet, SampleSets, Slice, Sparsity,
    DEFAULT_BANDWIDTH, DEFAULT_FROBENIUS_WEIGHT, DEFAULT_KERNEL_SMOOTHING, DEFAULT_Q, DEFAULT_R,
    DEFAULT_RHO, DEFAULT_SIGMA_SMOOTHING, PAPER_EPS,
};
use numpy::{
    PyArray1, PyArray2, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PySlice};

use crate::arrays::{f64_view, slice_of, value_error, vec_of};
use crate::casadi_ext::{lock, Native, METHODS};
use crate::error::PyCoreErr;
use crate::mlp::Mlp;

/// A float64 vector of the system dimension `n` (named `sym`, e.g. "n_x"), or a ValueError
/// naming both: `x0: expected shape (2,) = (n_x,), got (3,)`.
fn dim_vec(obj: &Bound<'_, PyAny>, what: &str, n: usize, sym: &str) -> PyResult<Vec<f64>> {
    let v = f64_view(obj, what, &[None], &[sym])?;
    let got = v.shape()[0];
    if got != n {
        return Err(value_error(format!(
            "{what}: expected shape ({n},) = ({sym},), got ({got},)"
        )));
    }
    Ok(slice_of(&v, what)?.to_vec())
}

/// A float64 (n, n) matrix of the system dimension `n` (named `sym`), row-major.
fn dim_mat(obj: &Bound<'_, PyAny>, what: &str, n: usize, sym: &str) -> PyResult<Vec<f64>> {
    let v = f64_view(obj, what, &[None, None], &[sym, sym])?;
    let (r, c) = (v.shape()[0], v.shape()[1]);
    if (r, c) != (n, n) {
        return Err(value_error(format!(
            "{what}: expected shape ({n}, {n}) = ({sym}, {sym}), got ({r}, {c})"
        )));
    }
    Ok(slice_of(&v, what)?.to_vec())
}

/// The parameters `(x0, x_ref, u_trim)` of `set_parameters`: (n_x,), (n_x,), (n_u,).
fn params(
    dims: &Dims,
    x0: &Bound<'_, PyAny>,
    x_ref: &Bound<'_, PyAny>,
    u_trim: &Bound<'_, PyAny>,
) -> PyResult<[Vec<f64>; 3]> {
    Ok([
        dim_vec(x0, "x0", dims.nx(), "n_x")?,
        dim_vec(x_ref, "x_ref", dims.nx(), "n_x")?,
        dim_vec(u_trim, "u_trim", dims.nu(), "n_u")?,
    ])
}

/// The weights (Q (n_x, n_x), R (n_u, n_u), Q_T (n_x, n_x)), or the defaults where not
/// given: the paper's diag(10, 10, 0.1) and diag(0.2, 1, 0.5) for the paper's dimensions
/// (n_x, n_u) = (3, 3), identities otherwise.
fn weights(
    dims: &Dims,
    q: Option<&Bound<'_, PyAny>>,
    r: Option<&Bound<'_, PyAny>>,
    q_t: Option<&Bound<'_, PyAny>>,
) -> PyResult<[Vec<f64>; 3]> {
    let (nx, nu) = (dims.nx(), dims.nu());
    let paper = (nx, nu) == (3, 3);
    let dq = || {
        if paper {
            DEFAULT_Q.to_vec()
        } else {
            identity(nx)
        }
    };
    let dr = || {
        if paper {
            DEFAULT_R.to_vec()
        } else {
            identity(nu)
        }
    };
    Ok([
        q.map_or_else(|| Ok(dq()), |o| dim_mat(o, "q", nx, "n_x"))?,
        r.map_or_else(|| Ok(dr()), |o| dim_mat(o, "r", nu, "n_u"))?,
        q_t.map_or_else(|| Ok(dq()), |o| dim_mat(o, "q_t", nx, "n_x"))?,
    ])
}

fn boxes(
    dims: &Dims,
    x_lo: &Bound<'_, PyAny>,
    x_hi: &Bound<'_, PyAny>,
    u_lo: &Bound<'_, PyAny>,
    u_hi: &Bound<'_, PyAny>,
) -> PyResult<Boxes> {
    let (nx, nu) = (dims.nx(), dims.nu());
    // The boxes are the first place where the dimensions read from f̂ meet the caller's:
    // say where they come from (a wrong f̂ shows up here).
    let origin = |e: PyErr| {
        value_error(format!(
            "{} (n_x = {nx}, n_u = {nu} from the prediction model fhat: {} -> {nx})",
            e.value(x_lo.py()),
            nx + nu
        ))
    };
    Ok(Boxes {
        x_lo: dim_vec(x_lo, "x_lo", nx, "n_x").map_err(origin)?,
        x_hi: dim_vec(x_hi, "x_hi", nx, "n_x").map_err(origin)?,
        u_lo: dim_vec(u_lo, "u_lo", nu, "n_u").map_err(origin)?,
        u_hi: dim_vec(u_hi, "u_hi", nu, "n_u").map_err(origin)?,
    })
}

/// The plant's (n_x, n_u) from the prediction model f̂: R^{n_x + n_u} → R^{n_x}.
fn plant_dims(fhat: &dyn BatchModel) -> PyResult<(usize, usize)> {
    let (ni, no) = (fhat.n_in(), fhat.n_out());
    if no == 0 || ni <= no {
        return Err(value_error(format!(
            "fhat: expected (n_in, n_out) = (n_x + n_u, n_x) with n_u >= 1, got ({ni}, {no})"
        )));
    }
    Ok((no, ni - no))
}

/// Checked dimensions from f̂ and the residual's state indices.
fn make_dims(fhat: &dyn BatchModel, residual: Vec<usize>) -> PyResult<Dims> {
    let (nx, nu) = plant_dims(fhat)?;
    Ok(Dims::new(nx, nu, residual).map_err(PyCoreErr::from)?)
}

/// The dimensions as a dict: nx, nu, residual (tuple), n_r and n_w (None if not applicable).
fn dims_dict<'py>(py: Python<'py>, d: &Dims, n_w: Option<usize>) -> PyResult<Bound<'py, PyDict>> {
    let out = PyDict::new(py);
    out.set_item("nx", d.nx())?;
    out.set_item("nu", d.nu())?;
    out.set_item("residual", pyo3::types::PyTuple::new(py, d.residual())?)?;
    out.set_item("n_r", d.nr())?;
    out.set_item("n_w", n_w)?;
    Ok(out)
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
    nlp: &Mutex<dyn Nlp>,
    v: &Bound<'py, PyAny>,
    lam: &Bound<'py, PyAny>,
) -> PyResult<(PyReadonlyArrayDyn<'py, f64>, PyReadonlyArrayDyn<'py, f64>)> {
    let (nv, nc) = sizes(nlp);
    Ok((v_view(v, nv, "v")?, v_view(lam, nc, "lam")?))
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
    nlp: &Mutex<dyn Nlp>,
    v: &Bound<'py, PyAny>,
) -> PyResult<(f64, Bound<'py, PyArray1<f64>>)> {
    let (nv, nc) = sizes(nlp);
    let vv = v_view(v, nv, "v")?;
    let vs = slice_of(&vv, "v")?;
    let mut g = vec![0.0; nc];
    let f = py
        .detach(|| lock(nlp).eval_f_g(vs, &mut g))
        .map_err(PyCoreErr::from)?;
    Ok((f, PyArray1::from_vec(py, g)))
}

/// (n_vars, n_cons).
fn sizes(nlp: &Mutex<dyn Nlp>) -> (usize, usize) {
    let g = lock(nlp);
    (g.n_vars(), g.n_cons())
}

fn eval_grad_jac_py<'py>(
    py: Python<'py>,
    nlp: &Mutex<dyn Nlp>,
    v: &Bound<'py, PyAny>,
) -> PyResult<(Arr<'py>, Arr<'py>)> {
    let (nv, nnz) = {
        let g = lock(nlp);
        (g.n_vars(), g.jac_sparsity().nnz())
    };
    let vv = v_view(v, nv, "v")?;
    let vs = slice_of(&vv, "v")?;
    let mut grad = vec![0.0; nv];
    let mut jac = vec![0.0; nnz];
    py.detach(|| lock(nlp).eval_grad_jac(vs, &mut grad, &mut jac))
        .map_err(PyCoreErr::from)?;
    Ok((PyArray1::from_vec(py, grad), PyArray1::from_vec(py, jac)))
}

fn eval_hess_py<'py>(
    py: Python<'py>,
    nlp: &Mutex<dyn Nlp>,
    v: &Bound<'py, PyAny>,
    sigma: f64,
    lam: &Bound<'py, PyAny>,
) -> PyResult<Arr<'py>> {
    let (vv, lv) = point_views(nlp, v, lam)?;
    let (vs, ls) = (slice_of(&vv, "v")?, slice_of(&lv, "lam")?);
    let mut hess = vec![0.0; lock(nlp).hess_sparsity().nnz()];
    py.detach(|| lock(nlp).eval_hess(vs, sigma, ls, &mut hess))
        .map_err(PyCoreErr::from)?;
    Ok(PyArray1::from_vec(py, hess))
}

type All<'py> = (f64, Arr<'py>, Arr<'py>, Arr<'py>, Arr<'py>);

fn eval_all_py<'py>(
    py: Python<'py>,
    nlp: &Mutex<dyn Nlp>,
    v: &Bound<'py, PyAny>,
    sigma: f64,
    lam: &Bound<'py, PyAny>,
) -> PyResult<All<'py>> {
    let (vv, lv) = point_views(nlp, v, lam)?;
    let (vs, ls) = (slice_of(&vv, "v")?, slice_of(&lv, "lam")?);
    let mut out = Evaluation::new(&*lock(nlp));
    py.detach(|| lock(nlp).eval_all(vs, sigma, ls, &mut out))
        .map_err(PyCoreErr::from)?;
    Ok((
        out.f,
        PyArray1::from_vec(py, out.g),
        PyArray1::from_vec(py, out.grad),
        PyArray1::from_vec(py, out.jac),
        PyArray1::from_vec(py, out.hess),
    ))
}

/// `casadi_stats()`: {"calls": {method: n}, "ns": {method: ns}, "last_error": str | None}.
fn native_stats<'py>(
    py: Python<'py>,
    native: Option<&Arc<Native>>,
) -> PyResult<Bound<'py, PyDict>> {
    let (calls, ns, err) = native.map_or(([0; 3], [0; 3], None), |n| n.stats());
    let (c, t) = (PyDict::new(py), PyDict::new(py));
    for (k, name) in METHODS.iter().enumerate() {
        c.set_item(name, calls[k])?;
        t.set_item(name, ns[k])?;
    }
    let out = PyDict::new(py);
    out.set_item("calls", c)?;
    out.set_item("ns", t)?;
    out.set_item("last_error", err)?;
    Ok(out)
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
    ($class:ident($core:ty) { $($own:tt)* }) => {
        impl $class {
            /// The NLP, locked: briefly, never across a wait for the GIL, and once per
            /// statement (a second `nlp()` while the first guard lives waits forever).
            fn nlp(&self) -> MutexGuard<'_, $core> {
                lock(&self.inner)
            }

            /// Drops the CasADi functions' cached point (after new parameters).
            fn invalidate_native(&self) {
                if let Some(n) = self.native.get() {
                    n.invalidate();
                }
            }

            fn native(&self) -> PyResult<&Arc<Native>> {
                if let Some(n) = self.native.get() {
                    return Ok(n);
                }
                let shared: Arc<Mutex<dyn Nlp>> = self.inner.clone();
                let n = Native::register(shared).map_err(value_error)?;
                Ok(self.native.get_or_init(|| n))
            }
        }

        #[pymethods]
        impl $class {
            $($own)*

            /// The handle of this NLP for the CasADi external functions of `gemsmpc._core`
            /// (`gemsmpc_nlp_fg`, `gemsmpc_nlp_grad_f`, `gemsmpc_nlp_jac_g`,
            /// `gemsmpc_nlp_hess_l`; their parameter p is the handle), made the pending one:
            /// `casadi.external` reads this NLP's patterns until `casadi_end()`.
            fn casadi_begin(&self) -> PyResult<u64> {
                let n = self.native()?;
                Native::set_pending(Some(n.clone()));
                Ok(n.id())
            }

            /// Ends `casadi_begin`: no pending patterns.
            fn casadi_end(&self) {
                Native::set_pending(None);
            }

            /// Zeroes the CasADi functions' counters and last error, drops their cached point.
            fn casadi_reset(&self) {
                if let Some(n) = self.native.get() {
                    n.reset();
                }
            }

            /// The CasADi functions' NLP evaluations since `casadi_reset`:
            /// {"calls": {"eval_f_g", "eval_grad_jac", "eval_hess": count},
            /// "ns": {same keys: wall time in ns}, "last_error": str or None}.
            fn casadi_stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
                native_stats(py, self.native.get())
            }

            /// Horizon N.
            #[getter]
            fn horizon(&self) -> usize {
                self.nlp().horizon()
            }

            fn n_vars(&self) -> usize {
                self.nlp().n_vars()
            }

            fn n_cons(&self) -> usize {
                self.nlp().n_cons()
            }

            fn bounds<'py>(&self, py: Python<'py>) -> Four<'py> {
                bounds_py(py, &*self.nlp())
            }

            fn jac_sparsity<'py>(&self, py: Python<'py>) -> Pair<'py> {
                sparsity_py(py, self.nlp().jac_sparsity())
            }

            fn hess_sparsity<'py>(&self, py: Python<'py>) -> Pair<'py> {
                sparsity_py(py, self.nlp().hess_sparsity())
            }

            fn layout<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
                layout_dict(py, &self.nlp().var_layout())
            }

            fn var_layout(&self) -> Vec<Slice> {
                self.nlp().var_layout()
            }

            fn con_layout(&self) -> Vec<Slice> {
                self.nlp().con_layout()
            }

            fn eval_f_g<'py>(
                &mut self,
                py: Python<'py>,
                v: &Bound<'py, PyAny>,
            ) -> PyResult<(f64, Arr<'py>)> {
                eval_f_g_py(py, &*self.inner, v)
            }

            fn eval_grad_jac<'py>(
                &mut self,
                py: Python<'py>,
                v: &Bound<'py, PyAny>,
            ) -> PyResult<(Arr<'py>, Arr<'py>)> {
                eval_grad_jac_py(py, &*self.inner, v)
            }

            fn eval_hess<'py>(
                &mut self,
                py: Python<'py>,
                v: &Bound<'py, PyAny>,
                sigma: f64,
                lam: &Bound<'py, PyAny>,
            ) -> PyResult<Arr<'py>> {
                eval_hess_py(py, &*self.inner, v, sigma, lam)
            }

            fn eval_all<'py>(
                &mut self,
                py: Python<'py>,
                v: &Bound<'py, PyAny>,
                sigma: f64,
                lam: &Bound<'py, PyAny>,
            ) -> PyResult<All<'py>> {
                eval_all_py(py, &*self.inner, v, sigma, lam)
            }
        }
    };
}

/// The GEM-SMPC / PC-SMPC NLP (kind "gem" | "pc"); see the stubs for the layout.
#[pyclass(module = "gemsmpc._core", name = "SampleOcp")]
pub struct PySampleOcp {
    inner: Arc<Mutex<CoreSample>>,
    native: OnceLock<Arc<Native>>,
}

nlp_pymethods!(PySampleOcp(CoreSample) {
    #[new]
    #[pyo3(signature = (
        kind, fhat, decoder, z0, a0, z, a, x_lo, x_hi, u_lo, u_hi, *,
        kappa_x = paper_kappa(), kappa_u = paper_kappa(), rho = DEFAULT_RHO,
        bandwidth = DEFAULT_BANDWIDTH, kernel = "gaussian",
        kernel_smoothing = DEFAULT_KERNEL_SMOOTHING, sigma_smoothing = DEFAULT_SIGMA_SMOOTHING,
        covariance = "equality", frobenius_weight = DEFAULT_FROBENIUS_WEIGHT, q = None,
        r = None, q_t = None, pair_term = "paper", saturation = None, jitter = 0.0,
        residual = None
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
        residual: Option<Vec<usize>>,
    ) -> PyResult<Self> {
        let (fm, dm) = (as_model(&fhat), as_model(&decoder));
        let residual = residual.unwrap_or_else(|| (0..dm.n_out()).collect());
        let dims = make_dims(&*fm, residual)?;
        let n_w = decoder_latent_dim(&dims, &*dm).map_err(PyCoreErr::from)?;
        let kind = match kind {
            "gem" => SampleKind::Gem,
            "pc" => SampleKind::Pc,
            other => {
                return Err(value_error(format!(
                    "kind: expected 'gem' or 'pc', got {other:?}"
                )))
            }
        };
        let bx = boxes(&dims, x_lo, x_hi, u_lo, u_hi)?;
        let mut cfg = SampleOcpConfig::with_dims(kind, dims.clone(), bx);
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
        [cfg.q, cfg.r, cfg.q_t] = weights(&dims, q, r, q_t)?;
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
            .map(|o| dim_vec(o, "saturation", dims.nu(), "n_u"))
            .transpose()?;
        cfg.jitter = jitter;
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
            .map(|(i, (zi, ai))| {
                sample_set(zi, ai, &format!("step {}", i + 1), dims.nx() + n_w)
            })
            .collect::<PyResult<Vec<_>>>()?;
        let inner = CoreSample::new(cfg, fm, dm, SampleSets { step0, steps })
            .map_err(PyCoreErr::from)?;
        Ok(PySampleOcp {
            inner: Arc::new(Mutex::new(inner)),
            native: OnceLock::new(),
        })
    }

    /// The dimensions: {"nx", "nu", "residual", "n_r", "n_w"}.
    #[getter]
    fn dims<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let nlp = self.nlp(); // one lock: a second in this statement would wait on the first
        dims_dict(py, nlp.dims(), Some(nlp.n_w()))
    }

    /// "gem" or "pc".
    #[getter]
    fn kind(&self) -> &'static str {
        match self.nlp().config().kind {
            SampleKind::Gem => "gem",
            SampleKind::Pc => "pc",
        }
    }

    /// "paper" or "product" (the MMD's pair term).
    #[getter]
    fn pair_term(&self) -> &'static str {
        match self.nlp().config().pair_term {
            PairTerm::Paper => "paper",
            PairTerm::Product => "product",
        }
    }

    /// "gaussian", "energy" or "laplacian" (the MMD's kernel).
    #[getter]
    fn kernel(&self) -> &'static str {
        self.nlp().config().kernel.name()
    }

    /// The MMD kernel's bandwidth h (normalised units).
    #[getter]
    fn bandwidth(&self) -> f64 {
        self.nlp().config().bandwidth
    }

    /// The smoothing ε = δ/h of the energy and Laplacian kernels.
    #[getter]
    fn kernel_smoothing(&self) -> f64 {
        self.nlp().config().kernel_smoothing
    }

    /// The saturation half-widths δ (n_u,) of the sample inputs (normalised), or None.
    #[getter]
    fn saturation<'py>(&self, py: Python<'py>) -> Option<Arr<'py>> {
        self.nlp()
            .config()
            .saturation
            .as_ref()
            .map(|d| PyArray1::from_slice(py, d))
    }

    /// ε added to the diagonal of the matched covariance.
    #[getter]
    fn jitter(&self) -> f64 {
        self.nlp().config().jitter
    }

    /// "equality" or "frobenius".
    #[getter]
    fn covariance(&self) -> &'static str {
        match self.nlp().config().covariance {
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
        let [a, b, c] = params(self.nlp().dims(), x0, x_ref, u_trim)?;
        let inner = &*self.inner;
        x0.py()
            .detach(|| lock(inner).set_parameters(&a, &b, &c))
            .map_err(PyCoreErr::from)?;
        self.invalidate_native();
        Ok(())
    }

    /// Threads of the evaluations' stage passes (1: the calling thread); the results are
    /// bitwise the same for every count.
    #[getter]
    fn threads(&self) -> usize {
        self.nlp().threads()
    }

    fn set_threads(&mut self, n: i64) -> PyResult<()> {
        let n = usize::try_from(n)
            .map_err(|_| PyValueError::new_err(format!("threads: must be >= 1, got {n}")))?;
        self.nlp().set_threads(n).map_err(PyCoreErr::from)?;
        Ok(())
    }

    fn parameters<'py>(&self, py: Python<'py>) -> (Arr<'py>, Arr<'py>, Arr<'py>) {
        let nlp = self.nlp();
        let (a, b, c) = nlp.parameters();
        (
            PyArray1::from_slice(py, a),
            PyArray1::from_slice(py, b),
            PyArray1::from_slice(py, c),
        )
    }

    fn terminal_moments<'py>(
        &mut self,
        py: Python<'py>,
        v: &Bound<'py, PyAny>,
    ) -> PyResult<(Arr<'py>, Bound<'py, PyArray2<f64>>)> {
        let vv = v_view(v, self.nlp().n_vars(), "v")?;
        let vs = slice_of(&vv, "v")?;
        let inner = &*self.inner;
        let (m, c) = py
            .detach(|| lock(inner).terminal_moments(vs))
            .map_err(PyCoreErr::from)?;
        let nx = self.nlp().dims().nx();
        let cov = PyArray1::from_slice(py, &c).reshape([nx, nx])?;
        Ok((PyArray1::from_slice(py, &m), cov))
    }

    fn samples<'py>(
        &mut self,
        py: Python<'py>,
        v: &Bound<'py, PyAny>,
    ) -> PyResult<Vec<Bound<'py, PyArray2<f64>>>> {
        let vv = v_view(v, self.nlp().n_vars(), "v")?;
        let vs = slice_of(&vv, "v")?;
        let inner = &*self.inner;
        let all = py.detach(|| lock(inner).samples(vs)).map_err(PyCoreErr::from)?;
        rows_of(py, all, self.nlp().dims().nx())
    }

    fn stage_samples<'py>(
        &mut self,
        py: Python<'py>,
        v: &Bound<'py, PyAny>,
        stage: usize,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let vv = v_view(v, self.nlp().n_vars(), "v")?;
        let vs = slice_of(&vv, "v")?;
        let inner = &*self.inner;
        let xs = py
            .detach(|| lock(inner).stage_samples(vs, stage))
            .map_err(PyCoreErr::from)?;
        let nx = self.nlp().dims().nx();
        Ok(rows_of(py, vec![xs], nx)?.remove(0))
    }

    fn sample_inputs<'py>(
        &mut self,
        py: Python<'py>,
        v: &Bound<'py, PyAny>,
    ) -> PyResult<Vec<Bound<'py, PyArray2<f64>>>> {
        let vv = v_view(v, self.nlp().n_vars(), "v")?;
        let vs = slice_of(&vv, "v")?;
        let inner = &*self.inner;
        let all = py
            .detach(|| lock(inner).sample_inputs(vs))
            .map_err(PyCoreErr::from)?;
        rows_of(py, all, self.nlp().dims().nu())
    }
});

/// Flat row-major (n, cols) buffers as (n, cols) arrays.
fn rows_of<'py>(
    py: Python<'py>,
    all: Vec<Vec<f64>>,
    cols: usize,
) -> PyResult<Vec<Bound<'py, PyArray2<f64>>>> {
    all.into_iter()
        .map(|s| {
            let n = s.len() / cols;
            PyArray1::from_vec(py, s).reshape([n, cols])
        })
        .collect()
}

/// The mean-only NLP of NMPC and Gaussian SMPC; see the stubs for the layout.
#[pyclass(module = "gemsmpc._core", name = "MeanOcp")]
pub struct PyMeanOcp {
    inner: Arc<Mutex<CoreMean>>,
    native: OnceLock<Arc<Native>>,
}

nlp_pymethods!(PyMeanOcp(CoreMean) {
    #[new]
    #[pyo3(signature = (
        fhat, horizon, x_lo, x_hi, u_lo, u_hi, *, rho = DEFAULT_RHO, q = None, r = None,
        q_t = None, residual_a = None, residual_b = None, residual = None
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
        residual: Option<Vec<usize>>,
    ) -> PyResult<Self> {
        let fm = as_model(&fhat);
        let (nx, _) = plant_dims(&*fm)?;
        // Default residual states: as many as a (or B) has, else every state (a zero
        // residual mean then, whichever the states).
        let a = residual_a
            .map(|o| f64_view(o, "residual_a", &[None], &["n_r"]).map(|v| v.shape()[0]))
            .transpose()?;
        let b = residual_b
            .map(|o| f64_view(o, "residual_b", &[None, None], &["n_r", "n_r"]).map(|v| v.shape()[0]))
            .transpose()?;
        let residual = residual.unwrap_or_else(|| (0..a.or(b).unwrap_or(nx)).collect());
        let dims = make_dims(&*fm, residual)?;
        let bx = boxes(&dims, x_lo, x_hi, u_lo, u_hi)?;
        let mut cfg = MeanOcpConfig::with_dims(dims.clone(), horizon, bx);
        cfg.rho = rho;
        [cfg.q, cfg.r, cfg.q_t] = weights(&dims, q, r, q_t)?;
        let nr = dims.nr();
        if let Some(a) = residual_a {
            cfg.residual_a = dim_vec(a, "residual_a", nr, "n_r")?;
        }
        if let Some(b) = residual_b {
            cfg.residual_b = dim_mat(b, "residual_b", nr, "n_r")?;
        }
        let inner = CoreMean::new(cfg, fm).map_err(PyCoreErr::from)?;
        Ok(PyMeanOcp {
            inner: Arc::new(Mutex::new(inner)),
            native: OnceLock::new(),
        })
    }

    #[pyo3(signature = (x0, x_ref, u_trim, backoffs = None))]
    fn set_parameters(
        &mut self,
        x0: &Bound<'_, PyAny>,
        x_ref: &Bound<'_, PyAny>,
        u_trim: &Bound<'_, PyAny>,
        backoffs: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<()> {
        let [a, b, c] = params(self.nlp().dims(), x0, x_ref, u_trim)?;
        let nb = self.nlp().horizon() - 1;
        let rows = self.nlp().dims().box_rows();
        let bo = match backoffs {
            None => vec![0.0; rows * nb],
            Some(o) => {
                // (N−1, 2 n_x + 2 n_u) or flat ((2 n_x + 2 n_u) (N−1),).
                let shape = o
                    .cast::<PyUntypedArray>()
                    .map(|a| a.shape().len())
                    .unwrap_or(2);
                if shape == 1 {
                    vec_of(o, "backoffs", &[Some(rows * nb)])?
                } else {
                    vec_of(o, "backoffs", &[Some(nb), Some(rows)])?
                }
            }
        };
        self.nlp()
            .set_parameters(&a, &b, &c, &bo)
            .map_err(PyCoreErr::from)?;
        self.invalidate_native();
        Ok(())
    }

    /// The dimensions: {"nx", "nu", "residual", "n_r", "n_w": None}.
    #[getter]
    fn dims<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        dims_dict(py, self.nlp().dims(), None)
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
