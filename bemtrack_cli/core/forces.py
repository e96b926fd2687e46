"""Boundary regions and the loads on them: where tractions may act, and their resultants.

Regions are inclusive vertex-index ranges ``(first, last)`` of the template contour *as given*
(``first > last`` wraps past vertex 0), as for ``template.match``. On the mesh a range is an arc
``[s_a, s_b]`` of the normalised (counter-clockwise) contour.

Resultant of the tractions over a region (reference geometry, reference axes):

    F = ∫ t dΓ,   M = ∫ (x t_y − y t_x) dΓ     (moment about the reference origin)

with t interpolated by the element shape functions, t(ξ) = Σ_b N_b(ξ) t_b, and dΓ = J(ξ) dξ, by
Gauss–Legendre quadrature on the part of each element inside the arc. This is ``Pᵀ t`` of the
equilibrium matrix (core/bem.py ``equilibrium_matrix``) restricted to the region.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from . import bem
from .errors import GeometryError
from .geometry import turning_angles_deg
from .mesh import Mesh, element_geometry, map_vertex_index, shape_functions
from .model import Model
from .prior import in_mode_basis

Range = tuple[int, int]

__all__ = ["range_arcs", "element_coverage", "traction_dof_mask", "region_operator",
           "region_operators", "default_regions", "resultants", "region_nodes", "clamp_modes",
           "support_rotation"]


def _element_arclength(mesh: Mesh) -> np.ndarray:
    """(N, 3) arc length of each element's start, mid and end node, increasing within the element."""
    s = mesh.node_arclength[mesh.elements].astype(np.float64).copy()
    s[s[:, 1] < s[:, 0], 1] += mesh.perimeter
    s[s[:, 2] < s[:, 0], 2] += mesh.perimeter
    return s


def range_arcs(mesh: Mesh, ranges: Sequence[Range]) -> list[tuple[float, float]]:
    """Arc-length intervals (s_a, s_b), s_a < s_b ≤ s_a + perimeter, of vertex ranges."""
    if mesh.has_holes:
        raise GeometryError("boundary regions are vertex ranges of one contour; not supported on "
                            "a body with holes")
    n = len(mesh.contour)
    arcs = []
    for first, last in ranges:
        a, b = map_vertex_index(first, n, mesh.flipped), map_vertex_index(last, n, mesh.flipped)
        if mesh.flipped:        # the range runs the other way round the normalised contour
            a, b = b, a
        sa, sb = float(mesh.vertex_arclength[a]), float(mesh.vertex_arclength[b])
        if sb <= sa:
            sb += mesh.perimeter
        arcs.append((sa, sb))
    return arcs


def _clip_xi(mesh: Mesh, arcs: Sequence[tuple[float, float]]) -> list[tuple[np.ndarray, ...]]:
    """For each arc, the elements it touches and the ξ interval [ξ0, ξ1] of each inside it.

    ξ ↔ s is piecewise linear between the start, mid and end nodes (as in ``sample_boundary``).
    """
    s_el = _element_arclength(mesh)
    out = []
    for sa, sb in arcs:
        elements, lo, hi = [], [], []
        for shift in (-mesh.perimeter, 0.0, mesh.perimeter):   # the arc may wrap past s = 0
            a, b = sa + shift, sb + shift
            start = np.maximum(s_el[:, 0], a)
            end = np.minimum(s_el[:, 2], b)
            inside = end - start > 1e-9 * mesh.perimeter
            for e in np.flatnonzero(inside):
                elements.append(e)
                lo.append(_xi_of(s_el[e], start[e]))
                hi.append(_xi_of(s_el[e], end[e]))
        out.append((np.array(elements, dtype=int), np.array(lo), np.array(hi)))
    return out


def _xi_of(s_nodes: np.ndarray, s: float) -> float:
    if s <= s_nodes[1]:
        return -1.0 + (s - s_nodes[0]) / (s_nodes[1] - s_nodes[0])
    return (s - s_nodes[1]) / (s_nodes[2] - s_nodes[1])


def element_coverage(mesh: Mesh, ranges: Sequence[Range]) -> np.ndarray:
    """(N,) fraction of each element's ξ interval lying inside the union of the ranges."""
    coverage = np.zeros(mesh.n_elements)
    for elements, lo, hi in _clip_xi(mesh, range_arcs(mesh, ranges)):
        np.add.at(coverage, elements, (hi - lo) / 2.0)
    return np.minimum(coverage, 1.0)


def traction_dof_mask(mesh: Mesh, ranges: Sequence[Range]) -> np.ndarray:
    """(6N,) True for the traction DOFs (element, local node, x/y) of elements mostly inside
    the ranges: where loads may act. Corners sit on element ends, so ranges between corners are
    whole elements."""
    inside = element_coverage(mesh, ranges) > 0.5
    return np.repeat(inside, 6)


def _whole_elements(mesh: Mesh, region: Sequence[Range]) -> list[tuple[np.ndarray, ...]]:
    """The elements ``traction_dof_mask`` loads for these ranges, each over its whole ξ ∈ [−1, 1]."""
    elements = np.flatnonzero(element_coverage(mesh, region) > 0.5)
    return [(elements, -np.ones(len(elements)), np.ones(len(elements)))]


def region_operator(mesh: Mesh, region: Sequence[Range], n_gauss: int = 8,
                    whole_elements: bool = False) -> np.ndarray:
    """R (3, 6N) with R t = (F_x, F_y, M) over the region, t ordered as ``Model.mode_tractions``.

    ``whole_elements``: integrate the elements that ``traction_dof_mask`` counts as the range's
    (mostly inside it) whole, instead of the exact arc. With declared loads the tractions live on
    exactly those elements, so where a range ends inside an element (a round cell has no corners
    to end it on) the exact arc cuts a loaded element short and drops part of the load.
    """
    g, w = np.polynomial.legendre.leggauss(n_gauss)
    R = np.zeros((3, mesh.n_elements, 3, 2))
    pieces = _whole_elements(mesh, region) if whole_elements else _clip_xi(mesh, range_arcs(mesh, region))
    for elements, lo, hi in pieces:
        if not len(elements):
            continue
        half = 0.5 * (hi - lo)
        xi = 0.5 * (hi + lo)[:, None] + half[:, None] * g[None, :]          # (k, q)
        x, jac, _ = element_geometry(mesh.nodes[mesh.elements[elements]][:, None], xi)
        weight = jac * w[None, :] * half[:, None]                            # (k, q): dΓ
        shp = shape_functions(xi)                                            # (k, q, 3)
        m0 = np.einsum("kq,kqb->kb", weight, shp)
        mx = np.einsum("kq,kqb->kb", weight * x[..., 0], shp)
        my = np.einsum("kq,kqb->kb", weight * x[..., 1], shp)
        np.add.at(R[0], (elements, slice(None), 0), m0)
        np.add.at(R[1], (elements, slice(None), 1), m0)
        np.add.at(R[2], (elements, slice(None), 0), -my)
        np.add.at(R[2], (elements, slice(None), 1), mx)
    return R.reshape(3, -1)


Region = tuple[str, tuple[Range, ...]]   # a name and the vertex ranges it covers


def region_operators(mesh: Mesh, regions: Sequence[Region], whole_elements: bool = False) -> np.ndarray:
    """(R, 3, 6N): one ``region_operator`` per named region."""
    return np.stack([region_operator(mesh, ranges, whole_elements=whole_elements)
                     for _, ranges in regions]) if regions \
        else np.zeros((0, 3, 6 * mesh.n_elements))


def default_regions(mesh: Mesh, corner_angle_deg: float = 30.0) -> list[Region]:
    """One region per contour edge between corners, named ``edge<k>`` after the corner it starts
    at (vertex ranges of the input contour); a contour with fewer than two corners is one
    region ``boundary`` (the whole loop, as two half ranges)."""
    n = len(mesh.contour)
    corners = np.flatnonzero(turning_angles_deg(mesh.contour) > corner_angle_deg)
    if len(corners) < 2:
        start = int(corners[0]) if len(corners) else 0
        half = (start + n // 2) % n
        return [("boundary", (_input_range(mesh, start, half), _input_range(mesh, half, start)))]
    spans = [(int(a), int(b)) for a, b in zip(corners, np.roll(corners, -1))]
    return [(f"edge{_input_range(mesh, a, b)[0]}", (_input_range(mesh, a, b),)) for a, b in spans]


def _input_range(mesh: Mesh, a: int, b: int) -> Range:
    """The input-contour vertex range of the normalised-contour range a → b."""
    n = len(mesh.contour)
    if not mesh.flipped:
        return a, b
    return map_vertex_index(b, n, True), map_vertex_index(a, n, True)


def resultants(operators: np.ndarray, tractions: np.ndarray) -> np.ndarray:
    """(R, 3) region resultants of tractions (6N,) or (N, 3, 2) (reference axes)."""
    return operators @ np.asarray(tractions, dtype=np.float64).reshape(-1)


def region_nodes(mesh: Mesh, ranges: Sequence[Range], tol: float = 1e-6) -> np.ndarray:
    """Indices of the mesh nodes on the ranges' arcs, ends included (within ``tol`` × perimeter).

    The exact arcs, not ``traction_dof_mask``'s whole elements: a range ending inside an element
    (a round cell's) would otherwise clamp up to half an element more than the range says."""
    s = np.asarray(mesh.node_arclength, dtype=np.float64)
    slack = tol * mesh.perimeter
    inside = np.zeros(len(s), dtype=bool)
    for sa, sb in range_arcs(mesh, ranges):
        offset = np.mod(s - sa + slack, mesh.perimeter) - slack      # arc length past s_a
        inside |= offset <= sb - sa + slack
    return np.flatnonzero(inside)


def clamp_modes(model: Model, support: Sequence[Range], rel_tol: float = 1e-9) -> Model:
    """The model's modes restricted to those that move the support only rigidly (a clamp).

    A support holds the body: in the body's own frame its nodes do not move, and the rigid
    motion of the whole body is the pose's. The modes are orthogonal to the rigid motions of
    the whole boundary, so a clamped field appears in them as u = u_clamped + (a rigid motion);
    the constraint is therefore that the support nodes' displacement is a rigid motion of those
    nodes: (I − Q Qᵀ) D_s c = 0, with Q an orthonormal basis of the support nodes' rigid
    motions and D_s the modes' rows there. The kept subspace (the null space of that matrix,
    from its SVD) is re-diagonalised for the strain energy, ascending, as ``build_model``
    orders it.

    Without it the support may slide and stretch along itself, unseen by the edges (a flat
    support face, a round cell's held arc), and with it every hidden face that depends on it;
    the FEM truth of the synthetic sets is clamped the same way (synth/fem.py).
    """
    nodes = region_nodes(model.mesh, support)
    if len(nodes) < 2:
        raise GeometryError("loads.support covers too few mesh nodes to clamp; widen it or use "
                            "more mesh nodes")
    rigid = bem.rigid_modes(model.mesh.nodes[nodes])                   # (2n_s, 3), orthonormal
    rows = np.stack([2 * nodes, 2 * nodes + 1], axis=1).ravel()
    support_motion = model.modes[rows]
    strain = support_motion - rigid @ (rigid.T @ support_motion)        # non-rigid part, (2n_s, m)
    _, sigma, Vt = np.linalg.svd(strain, full_matrices=True)
    rank = int(np.count_nonzero(sigma > rel_tol * sigma[0])) if sigma.size and sigma[0] > 0 else 0
    kept = Vt[rank:].T                                                  # (m, k)
    if kept.shape[1] == 0:
        raise GeometryError("clamping loads.support leaves no deformation mode; widen "
                            "loads.contact or set loads.clamp: false")
    stiffness = kept.T @ (np.asarray(model.mode_energy)[:, None] * kept)
    energy, rotation = np.linalg.eigh(0.5 * (stiffness + stiffness.T))
    return in_mode_basis(model, kept @ rotation, energy)


def support_rotation(ref_nodes: np.ndarray, displacement: np.ndarray) -> float:
    """The rotation (rad) of a clamped support in the fit's displacement: ω of the body's axes.

    ``ref_nodes`` (n, 2) are the support's mesh nodes (:func:`region_nodes`), ``displacement``
    (n, 2) theirs. The modes are orthogonal to the rigid motions of the whole boundary
    (:func:`clamp_modes`), so a clamped body's u carries the support's rigid motion, and the pose
    is that of the whole boundary, not of the support. The body's own axes, the ones its loads
    are defined in, are the support's: turned by θ + ω in the image. ω is the least-squares small
    rotation of the nodes about their centroid, ω = Σ (x̃ u_y − ỹ u_x) / Σ (x̃² + ỹ²), exact for
    a rigid u there (the clamp makes it rigid). On configs/beam.yaml's control set the pose turns
    5.4° at the last frame against the truth's −0.5°: without ω the tip force came out turned by
    6° (README "Forces").
    """
    centred = ref_nodes - ref_nodes.mean(axis=0)
    u = np.asarray(displacement, dtype=np.float64)
    return float(np.sum(centred[:, 0] * u[:, 1] - centred[:, 1] * u[:, 0]) / np.sum(centred ** 2))
