"""Small dense linear algebra shared by the fit (core/optimize.py) and its priors (core/prior.py).

Pure: arrays in, arrays out.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import blas as _blas


def gram(A: np.ndarray) -> np.ndarray:
    """AᵀA (float32 or float64 A of shape (rows, n)) by one BLAS syrk call, symmetrised.

    syrk is half the work of a general product. numpy's ``A.T @ A`` is a threaded gemm that waits
    for a second thread on a loaded 2-core machine; measured here under load for an 806×44
    float32 JᵀWJ: median 0.38 ms that way, 0.06 ms summed over row blocks, 0.03 ms by syrk.
    Either memory order of A is used without a copy.
    """
    syrk = _blas.ssyrk if A.dtype == np.float32 else _blas.dsyrk
    upper = syrk(1.0, A, trans=1) if A.flags.f_contiguous else syrk(1.0, A.T, trans=0)
    # syrk leaves the lower triangle zero: adding the transpose doubles only the diagonal
    # (cheaper than np.triu's mask for a 44×44 matrix)
    full = upper + upper.T
    full.flat[::len(full) + 1] = upper.flat[::len(full) + 1]
    return full
