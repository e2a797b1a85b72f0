//! The pyo3 binding layer of gemsmpc: `gemsmpc._core`.
//!
//! Thin by design: it converts numpy arrays (zero-copy read-only views where possible),
//! checks shapes, releases the GIL around real work and turns core errors into Python
//! exceptions. All numerics live in `gemsmpc-core`.

use pyo3::prelude::*;

mod arrays;
mod casadi_ext;
mod engine;
mod error;
mod mlp;
mod mmd;
mod ocp;
mod pce;
mod policy;

pub use error::PyCoreErr;

/// The build of the core's run-time dispatched kernels in this process: `"avx512"`,
/// `"avx2"` or `"portable"` (the CPU's best, capped by the environment variable
/// `GEMSMPC_SIMD`).
#[pyfunction]
fn simd_level() -> &'static str {
    gemsmpc_core::simd::level().name()
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // A GEMSMPC_SIMD value the core would ignore is refused at import, naming the value.
    gemsmpc_core::simd::requested().map_err(pyo3::exceptions::PyValueError::new_err)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(simd_level, m)?)?;
    engine::register(m)?;
    mlp::register(m)?;
    mmd::register(m)?;
    pce::register(m)?;
    ocp::register(m)?;
    policy::register(m)?;
    Ok(())
}
