//! Shared numpy-array helpers of the binding layer.

use gemsmpc_core::Error;
use numpy::PyUntypedArrayMethods;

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
