"""Deformation priors that act only where the edges cannot see (no bias on what they do see).

The strain-energy penalty α Σ λ_j c_j² (core/optimize.py) pulls every mode towards the undeformed
shape, so a large deformation comes out shrunk. Edges, however, measure only the displacement
*normal* to the boundary; what they leave undetermined is the poorly observed subspace of the
modes (tangential sliding along straight or round edges and its interior consequences). This
module rotates the mode basis so that the prior can act there alone:

    O = Σ_i B_iᵀ n_i n_iᵀ B_i     (m × m: normal displacement of template point i per mode)

Eigen-directions of O with μ_j ≤ τ · max μ are *unobserved*; the strain energy is kept as the
prior on them (diagonalised within that subspace), and the observed directions get no prior at
all. The returned model's ``mode_energy`` holds those per-mode prior weights, so the optimiser's
penalty α Σ w_j c_j² is unchanged in form.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .model import Model

__all__ = ["observability", "unobserved_prior"]


def observability(template_map: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """O (m, m) = Σ_i B_iᵀ n_i n_iᵀ B_i for template map B (2M, m) and unit normals (M, 2)."""
    B = np.asarray(template_map, dtype=np.float64).reshape(len(normals), 2, -1)
    normal_rows = np.einsum("ik,ikm->im", normals, B)        # (M, m): n_iᵀ B_i
    return normal_rows.T @ normal_rows


def unobserved_prior(model: Model, normals: np.ndarray, threshold: float = 1e-2,
                     observed_weight: float = 0.0) -> tuple[Model, int]:
    """The model in a mode basis split into observed (prior weight 0) and unobserved directions
    (prior weight = strain-energy stiffness within that subspace); also the number unobserved.

    ``threshold`` τ: relative observability below which a direction counts as unobserved.
    ``observed_weight`` ε: the observed directions keep ε times their strain energy (0 = none),
    a hold for frames where occlusion hides part of the outline.
    """
    seen = observability(model.template_map, normals)
    mu, V = np.linalg.eigh(0.5 * (seen + seen.T))
    unobserved = mu <= threshold * mu.max()
    K = np.diag(model.mode_energy)
    Vu = V[:, unobserved]
    ku, Ru = np.linalg.eigh(Vu.T @ K @ Vu)
    Vo = V[:, ~unobserved]
    ko, Ro = np.linalg.eigh(Vo.T @ K @ Vo)
    rotation = np.hstack([Vo @ Ro, Vu @ Ru])
    weights = np.concatenate([observed_weight * np.maximum(ko, 0.0), np.maximum(ku, 0.0)])
    n_fid = len(model.fiducials)
    rotated = dataclasses.replace(
        model, modes=model.modes @ rotation, mode_tractions=model.mode_tractions @ rotation,
        mode_energy=weights, template_map=model.template_map @ rotation,
        fiducial_map=model.fiducial_map @ rotation if n_fid else model.fiducial_map[:, :len(weights)])
    return rotated, int(unobserved.sum())
