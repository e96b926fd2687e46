"""Quadrature rules: Gauss–Legendre and the log-weighted Gauss rule ∫₀¹ f(x) ln(1/x) dx ≈ Σ wᵢ f(xᵢ).

The log-weighted nodes/weights are those of docs/numerics.md §3 (the widely copied 1-point table with
x = 0.5 is wrong; the right one is x = 0.25, w = 1).
"""

from __future__ import annotations

from functools import cache

import numpy as np

_LOG_RULES = {
    1: (np.array([0.25]), np.array([1.0])),
    4: (np.array([0.041448480199383, 0.245274914320602, 0.556165453560276, 0.848982394532985]),
        np.array([0.383464068145135, 0.386875317774763, 0.190435126950142, 0.039225487129960])),
    8: (np.array([0.013320244160892, 0.079750429013895, 0.197871029326188, 0.354153994351909,
                  0.529458575234917, 0.701814529939100, 0.849379320441107, 0.953326450056360]),
        np.array([0.164416604728003, 0.237525610023306, 0.226841984431919, 0.175754079006070,
                  0.112924030246759, 0.057872210717782, 0.020979073742133, 0.003686407104028])),
}


@cache
def gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """n-point Gauss–Legendre nodes and weights on [-1, 1] (full double precision)."""
    x, w = np.polynomial.legendre.leggauss(n)
    x.setflags(write=False)
    w.setflags(write=False)
    return x, w


def gauss_unit(n: int) -> tuple[np.ndarray, np.ndarray]:
    """n-point Gauss–Legendre rule on [0, 1]."""
    x, w = gauss_legendre(n)
    return 0.5 * (x + 1.0), 0.5 * w


def log_gauss(n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Rule for ∫₀¹ f(x) ln(1/x) dx; n in {1, 4, 8}."""
    try:
        return _LOG_RULES[n]
    except KeyError:
        raise ValueError(f"log-weighted Gauss rule available for n in {sorted(_LOG_RULES)}, got {n}") from None
