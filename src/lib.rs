//! The pyo3 binding layer of gemsmpc: `gemsmpc._core`.
//!
//! Thin by design: it converts numpy arrays (zero-copy read-only views where possible),
//! checks shapes, releases the GIL around real work and turns core errors into Python
//! exceptions. All numerics live in `gemsmpc-core`.

use pyo3::prelude::*;

mod arrays;
mod engine;
mod error;
mod mlp;
mod ocp;
mod pce;
mod policy;

pub use error::PyCoreErr;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    engine::register(m)?;
    mlp::register(m)?;
    pce::register(m)?;
    ocp::register(m)?;
    policy::register(m)?;
    Ok(())
}
