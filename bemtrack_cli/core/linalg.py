"""Small dense linear algebra shared by the fit (core/optimize.py) and its priors (core/prior.py).

Pure: arrays in, arrays out.
"""

from __future__ import annotations

import numpy as np


def gram(A: np.ndarray) -> np.ndarray:
    """AᵀA (float32 or float64 A of shape (rows, n)) by one BLAS gemm.

    The fit calls it under one BLAS thread (bemtrack_cli/threads.py ``one_blas_thread``, held
    by ``api.track_iter`` and batch rows). Multi-threaded, numpy's ``A.T @ A`` waited for a
    second thread on a loaded 2-core machine (0.38 ms for an 806×44 float32 JᵀWJ), which is why
    this was a syrk (half the arithmetic) plus a symmetrising copy; single-threaded the gemm is
    the faster of the two: 44–46 µs against 79–82 µs for a 1100×44 float32 A (3 runs,
    2026-12-22). Either memory order of A is used without a copy. The result is symmetric to
    rounding; its users (Cholesky, eigh) read one triangle.
    """
    return A.T @ A
