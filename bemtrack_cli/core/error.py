"""Error measures on point-to-nearest-edge distances (paper Eq. 2/28 and Eq. 34/35).

Each measure is written as a function of the squared distance q = d², which keeps the gradient
simple: ∂E/∂p = Σ ρ'(q_i) · 2 (r'_i − w_i)ᵀ ∂r'_i/∂p. ρ'(q) is also the IRLS weight used by the
Gauss–Newton solver.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ErrorMeasure:
    kind: str = "cauchy"   # 'lse' (Eq. 2) or 'cauchy' (Eq. 35)
    scale: float = 1.0     # px; the paper's Cauchy measure is scale 1: log(1 + d²/2)

    def rho(self, sq: np.ndarray) -> np.ndarray:
        if self.kind == "lse":
            return sq
        return np.log1p(0.5 * sq / self.scale**2)

    def weight(self, sq: np.ndarray) -> np.ndarray:
        """dρ/d(d²)."""
        if self.kind == "lse":
            return np.ones_like(sq)
        return 1.0 / (2.0 * self.scale**2 + sq)
