"""Shared helpers for the BEM tests: exact meshes and exact elasticity fields (docs/numerics.md §10)."""

from __future__ import annotations

import numpy as np

from bemtrack_cli.core.mesh import Mesh, element_geometry

RECT = np.array([[0.0, 0.0], [40.0, 0.0], [40.0, 20.0], [0.0, 20.0]])


def circle_mesh(n_elements: int, radius: float = 10.0, center=(0.0, 0.0)) -> Mesh:
    """A disk mesh with every node exactly on the circle (so convergence is that of the BEM)."""
    n_nodes = 2 * n_elements
    angle = np.arange(n_nodes) * 2 * np.pi / n_nodes
    nodes = np.column_stack([center[0] + radius * np.cos(angle), center[1] + radius * np.sin(angle)])
    first = np.arange(n_elements) * 2
    elements = np.column_stack([first, first + 1, (first + 2) % n_nodes])
    return Mesh(nodes=nodes, elements=elements, corner=np.zeros(n_nodes, bool),
                node_arclength=angle * radius, contour=nodes.copy(),
                vertex_arclength=angle * radius, perimeter=2 * np.pi * radius, flipped=False)


def nodal_tractions_from_stress(mesh: Mesh, stress) -> np.ndarray:
    """t = σ(x_node)·n_e(ξ_node) with the discrete element normal, as (6N,)."""
    en = mesh.nodes[mesh.elements]
    t = np.zeros((mesh.n_elements, 3, 2))
    for local, xi in enumerate((-1.0, 0.0, 1.0)):
        x, _, n = element_geometry(en, np.full(len(en), xi))
        sig = stress(x)                       # (N, 2, 2)
        t[:, local] = np.einsum("eij,ej->ei", sig, n)
    return t.ravel()


def rigid_basis(points: np.ndarray) -> np.ndarray:
    basis = np.zeros((2 * len(points), 3))
    basis[0::2, 0] = 1
    basis[1::2, 1] = 1
    basis[0::2, 2] = -points[:, 1]
    basis[1::2, 2] = points[:, 0]
    return basis


def remove_rigid(u: np.ndarray, points: np.ndarray) -> np.ndarray:
    """u (2n,) minus its least-squares rigid motion (translation + infinitesimal rotation)."""
    basis = rigid_basis(points)
    coef, *_ = np.linalg.lstsq(basis, u, rcond=None)
    return u - basis @ coef


def relative_error(u: np.ndarray, exact: np.ndarray, points: np.ndarray) -> float:
    """Max nodal error / max deformation, both after removing rigid motion."""
    diff = remove_rigid(u - exact, points)
    ref = remove_rigid(exact, points)
    return float(np.abs(diff).max() / np.abs(ref).max())


def constant_stress(sxx=0.0, syy=0.0, sxy=0.0):
    def stress(x):
        s = np.zeros((len(x), 2, 2))
        s[:, 0, 0], s[:, 1, 1], s[:, 0, 1], s[:, 1, 0] = sxx, syy, sxy, sxy
        return s
    return stress
