"""One BLAS thread for the small dense problems whose last bits depend on the thread count.

OpenBLAS (the BLAS of the numpy and scipy wheels) takes a threaded code path in some level-2
kernels whatever the size: `dtpmv` (packed triangular matrix times vector, lower, not
transposed), which scipy's SLSQP calls in its LDLᵀ update, splits the product over the
threads and adds the partial sums in another order than the one-thread kernel. With n = 4
the results differ in the last bit in about three cases in four. So SLSQP's iterates, and
with them the trim of f̂ and every number of a closed-loop run, depended on
OPENBLAS_NUM_THREADS / OMP_NUM_THREADS and the core count (a Dask nanny sets them to 1;
OpenBLAS in the calling process uses one thread per core): measured up to 3.4e-14 apart in
16 columns of NMPC and GEM-SMPC runs in-process and on Dask.

`one_blas_thread()` sets every loaded BLAS to one thread for the block (threadpoolctl) and
restores it after: the numbers no longer depend on the environment, and problems this small
gain nothing from threads.
"""

from __future__ import annotations

from threadpoolctl import threadpool_limits


def one_blas_thread() -> threadpool_limits:
    """Context manager: every BLAS loaded in this process runs on one thread inside it."""
    return threadpool_limits(limits=1, user_api="blas")
