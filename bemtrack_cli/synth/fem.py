"""Plane-stress linear finite elements (scikit-fem, quadratic triangles) for synthetic ground truth.

This module is deliberately independent of the tracker's boundary-element code: the synthetic
sequences take their true deformation from here, so a BEM bug cannot hide inside the truth.

Pipeline: ``mesh_polygon`` (boundary samples + interior lattice, Delaunay, outside triangles
dropped) → ``solve_plane_stress`` (P2 vector Lagrange elements, clamp by condensation, tractions by a
facet linear form) → ``FemField.displacement`` (evaluation with the element basis, so any point —
fiducial, boundary sample — gets the FEM field, not a nodal interpolation of it).

Units are whatever the caller uses consistently (px and Pa per unit thickness in the generator);
the problem is linear, so solve once per unit load and scale with ``FemField.scaled``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay, cKDTree

from ..core.geometry import points_in_polygon, signed_area

__all__ = [
    "mesh_polygon",
    "boundary_loop",
    "points_in_polygon",
    "solve_plane_stress",
    "plane_stress_lame",
    "TractionEdge",
    "FemField",
    "rigid_work",
]

# A traction is a constant (tx, ty) or a function of the facet quadrature points and their outward
# unit normals, both shaped (2, ...), returning (2, ...) — the latter lets tests apply t = σ·n.
Traction = Sequence[float] | np.ndarray | Callable[[np.ndarray, np.ndarray], np.ndarray]
Segment = Sequence[Sequence[float]]  # ((x0, y0), (x1, y1))

_CONFORMING_PASSES = 12  # boundary-segment splits tried before giving up on a polygon


# --------------------------------------------------------------------------------------- meshing
def _distance_to_segments(points: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Distance of every point to its nearest segment, shape (n_points,)."""
    d = ends - starts
    length2 = np.maximum(np.sum(d * d, axis=1), np.finfo(float).tiny)
    rel = points[:, None, :] - starts[None, :, :]
    s = np.clip(np.sum(rel * d[None], axis=2) / length2[None], 0.0, 1.0)
    nearest = starts[None] + s[..., None] * d[None]
    return np.min(np.linalg.norm(points[:, None, :] - nearest, axis=2), axis=1)


def _sample_boundary(polygon: np.ndarray, h: float) -> np.ndarray:
    """Points along the polygon from vertex 0, every edge cut into ceil(L/h) equal pieces."""
    ends = np.roll(polygon, -1, axis=0)
    pieces = np.maximum(1, np.ceil(np.linalg.norm(ends - polygon, axis=1) / h).astype(int))
    samples = [a + np.arange(k)[:, None] / k * (b - a) for a, b, k in zip(polygon, ends, pieces)]
    return np.vstack(samples)


def _interior_lattice(polygon: np.ndarray, h: float) -> np.ndarray:
    """Equilateral lattice points inside the polygon and at least 0.6 h from its boundary.

    The 0.6 h margin keeps lattice points out of the diametral circles of boundary segments
    (radius ≤ h/2), which is what makes the Delaunay triangulation contain the boundary edges.
    """
    lo, hi = polygon.min(axis=0), polygon.max(axis=0)
    row_step = h * np.sqrt(3.0) / 2.0
    rows = np.arange(lo[1], hi[1] + row_step, row_step)
    cols = np.arange(lo[0] - h, hi[0] + h, h)
    gx, gy = np.meshgrid(cols, rows)
    gx = gx + 0.5 * h * (np.arange(rows.size) % 2)[:, None]  # shift odd rows for triangles
    lattice = np.column_stack([gx.ravel(), gy.ravel()])
    lattice = lattice[points_in_polygon(lattice, polygon)]
    far = _distance_to_segments(lattice, polygon, np.roll(polygon, -1, axis=0)) >= 0.6 * h
    return lattice[far]


def _missing_boundary_segments(boundary: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Indices i whose boundary segment (i, i+1) is not an edge of any triangle."""
    n = boundary.shape[0]
    edges = np.sort(np.vstack([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    edge_keys = set(map(tuple, edges.tolist()))
    wanted = np.sort(np.column_stack([np.arange(n), (np.arange(n) + 1) % n]), axis=1)
    return np.array([i for i, key in enumerate(map(tuple, wanted.tolist())) if key not in edge_keys], dtype=int)


def _triangulate_inside(points: np.ndarray, polygon: np.ndarray, h: float) -> np.ndarray:
    triangles = Delaunay(points).simplices
    corners = points[triangles]
    centroids = corners.mean(axis=1)
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    triangle_area = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    keep = points_in_polygon(centroids, polygon) & (np.abs(triangle_area) > 1e-10 * h * h)
    triangles = triangles[keep]
    flip = triangle_area[keep] < 0  # make every triangle counter-clockwise in (x, y)
    triangles[flip] = triangles[flip][:, [0, 2, 1]]
    return triangles


def mesh_polygon(polygon_xy: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate a simple polygon with element size about ``h``.

    Returns ``points`` (m, 2) and counter-clockwise ``triangles`` (t, 3). ``points[0]`` is polygon
    vertex 0 and the boundary samples come first, in order along the polygon (every polygon vertex is
    a sample), followed by interior lattice points; ``boundary_loop`` recovers the boundary order.
    Raises ``ValueError`` when the triangulation does not conform to the polygon.
    """
    polygon = np.asarray(polygon_xy, dtype=np.float64).reshape(-1, 2)
    if polygon.shape[0] < 3 or not h > 0:
        raise ValueError(f"mesh_polygon: need ≥ 3 vertices and h > 0 (got {polygon.shape[0]}, h={h})")
    boundary = _sample_boundary(polygon, h)
    interior = _interior_lattice(polygon, h)
    for _ in range(_CONFORMING_PASSES):
        points = np.vstack([boundary, interior])
        triangles = _triangulate_inside(points, polygon, h)
        missing = _missing_boundary_segments(boundary, triangles)
        if missing.size == 0:
            break
        # Split each encroached boundary segment; shorter segments have smaller diametral circles.
        midpoints = 0.5 * (boundary[missing] + boundary[(missing + 1) % boundary.shape[0]])
        boundary = np.insert(boundary, missing + 1, midpoints, axis=0)
    else:
        raise ValueError(f"mesh_polygon: could not make the triangulation follow the boundary (h={h})")
    corners = points[triangles]
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    mesh_area = 0.5 * float(np.sum(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]))
    if not np.isclose(mesh_area, abs(signed_area(polygon)), rtol=1e-9):
        raise ValueError(f"mesh_polygon: mesh area {mesh_area} differs from polygon area (h={h})")
    return points, triangles


def boundary_loop(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Boundary node indices in counter-clockwise order, starting at node 0 (must be on the boundary).

    Works for triangles of either orientation: the boundary edges (used by one triangle) are chained
    as an undirected loop, and the loop is reversed if its shoelace area is negative.
    """
    edges = np.sort(np.vstack([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    boundary = unique[counts == 1]
    neighbours: dict[int, list[int]] = {}
    for a, b in boundary.tolist():
        neighbours.setdefault(a, []).append(b)
        neighbours.setdefault(b, []).append(a)
    if 0 not in neighbours:
        raise ValueError("boundary_loop: node 0 is not on the boundary")
    if any(len(v) != 2 for v in neighbours.values()):
        raise ValueError("boundary_loop: the boundary is not a simple closed curve")
    loop = [0, neighbours[0][0]]
    while len(loop) <= len(neighbours):
        a, b = neighbours[loop[-1]]
        nxt = b if a == loop[-2] else a
        if nxt == 0:
            break
        loop.append(nxt)
    if len(loop) != len(neighbours):
        raise ValueError("boundary_loop: the boundary is not a single closed loop")
    loop = np.asarray(loop, dtype=int)
    if signed_area(np.asarray(points, float)[loop]) < 0:
        loop = np.concatenate([[0], loop[:0:-1]])
    return loop


# --------------------------------------------------------------------------------------- solving
def plane_stress_lame(E: float, nu: float) -> tuple[float, float]:
    """(λ*, μ) for plane stress: λ* = 2λμ/(λ + 2μ) = Eν/(1 − ν²), μ = E/(2(1 + ν))."""
    mu = E / (2.0 * (1.0 + nu))
    lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    return 2.0 * lam * mu / (lam + 2.0 * mu), mu


@dataclass(frozen=True)
class TractionEdge:
    """A traction applied on the boundary facets lying on the segment ``start``–``end``."""

    start: Sequence[float]
    end: Sequence[float]
    traction: Traction


def _facets_on_segment(mesh, facets: np.ndarray, start, end, tol: float) -> np.ndarray:
    """Those of ``facets`` whose both end nodes lie within ``tol`` of the segment."""
    a, b = np.asarray(start, float), np.asarray(end, float)
    ends_xy = mesh.p[:, mesh.facets[:, facets]]  # (2, 2 ends, n_facets)
    on = np.ones(facets.size, dtype=bool)
    for k in range(2):
        xy = ends_xy[:, k, :].T
        on &= _distance_to_segments(xy, a[None], b[None]) <= tol
    return facets[on]


def _rigid_pin_dofs(basis, points: np.ndarray) -> np.ndarray:
    """Three DOFs that remove the rigid modes: both components at node a, one at node b far away."""
    a = 0
    b = int(np.argmax(np.linalg.norm(points - points[a], axis=1)))
    dx, dy = np.abs(points[b] - points[a])
    b_component = 1 if dx >= dy else 0  # fix the displacement across the a→b line
    return np.array([basis.nodal_dofs[0, a], basis.nodal_dofs[1, a], basis.nodal_dofs[b_component, b]])


def solve_plane_stress(
    points: np.ndarray,
    triangles: np.ndarray,
    E: float,
    nu: float,
    clamped_edges: Sequence[Segment] = (),
    traction_edges: Sequence[TractionEdge] = (),
) -> FemField:
    """Solve plane-stress linear elasticity with P2 triangles (unit thickness).

    ``clamped_edges``: segments ``((x0, y0), (x1, y1))`` whose boundary facets get u = 0.
    ``traction_edges``: ``TractionEdge`` loads. With no clamp the loads must be in equilibrium;
    three DOFs are then pinned to remove the rigid modes (the field is exact up to rigid motion).
    """
    # scikit-fem is imported here, not at module level: it is a test/dev extra, needed only by the
    # synthetic-data generator, and the rest of the core must import without it.
    from skfem import Basis, ElementTriP2, ElementVector, FacetBasis, MeshTri, asm, condense, solve
    from skfem.models.elasticity import linear_elasticity

    points = np.asarray(points, dtype=np.float64)
    mesh = MeshTri(points.T.copy(), np.asarray(triangles).T.copy())
    element = ElementVector(ElementTriP2())
    basis = Basis(mesh, element, intorder=4)
    lam_star, mu = plane_stress_lame(E, nu)
    stiffness = asm(linear_elasticity(lam_star, mu), basis)

    boundary = mesh.boundary_facets()
    tol = 1e-9 * float(np.ptp(points, axis=0).max())
    load = np.zeros(basis.N)
    for edge in traction_edges:
        facets = _facets_on_segment(mesh, boundary, edge.start, edge.end, tol)
        if facets.size == 0:
            raise ValueError(f"solve_plane_stress: no boundary facets on traction edge {edge.start}→{edge.end}")
        load += asm(_traction_form(edge.traction), FacetBasis(mesh, element, facets=facets, intorder=6))

    clamped = [_facets_on_segment(mesh, boundary, a, b, tol) for a, b in clamped_edges]
    if clamped and any(f.size == 0 for f in clamped):
        raise ValueError("solve_plane_stress: a clamped edge has no boundary facets on it")
    if clamped:
        fixed = basis.get_dofs(facets=np.concatenate(clamped)).flatten()
    else:
        fixed = _rigid_pin_dofs(basis, points)
    u = np.asarray(solve(*condense(stiffness, load, D=fixed)), dtype=np.float64)
    # Nodal reactions K u − f: non-zero only on the clamped (or pinned) DOFs, where the supports
    # act on the body. Their rigid work (rigid_work) is the supports' resultant force and moment.
    reaction = np.zeros(basis.N)
    reaction[fixed] = (stiffness @ u - load)[fixed]
    return FemField(basis=basis, u=u, E=float(E), nu=float(nu), load=load, reaction=reaction)


def _traction_form(traction: Traction):
    """The facet linear form ∫ t·v ds for a constant or point/normal-dependent traction."""
    from skfem import LinearForm
    from skfem.helpers import dot

    if callable(traction):
        @LinearForm
        def form(v, w):
            return dot(traction(w.x, w.n), v)
    else:
        t = np.asarray(traction, dtype=np.float64).reshape(2, 1, 1)

        @LinearForm
        def form(v, w):
            return dot(t + 0.0 * w.x, v)
    return form


# --------------------------------------------------------------------------------------- the field
@dataclass(frozen=True)
class FemField:
    """A solved displacement field: ``u`` is the scikit-fem DOF vector on ``basis``."""

    basis: object
    u: np.ndarray
    E: float
    nu: float
    load: np.ndarray | None = None      # consistent nodal loads of the applied tractions
    reaction: np.ndarray | None = None  # nodal support reactions K u − f (zero on free DOFs)

    @property
    def points(self) -> np.ndarray:
        """Mesh vertices (m, 2)."""
        return self.basis.mesh.p.T

    @property
    def triangles(self) -> np.ndarray:
        return self.basis.mesh.t.T

    def scaled(self, factor: float) -> FemField:
        """The field of the load times ``factor`` (linear elasticity)."""
        factor = float(factor)
        return FemField(self.basis, self.u * factor, self.E, self.nu,
                        None if self.load is None else self.load * factor,
                        None if self.reaction is None else self.reaction * factor)

    def displacement(self, query_xy: np.ndarray) -> np.ndarray:
        """u at ``query_xy`` (n, 2) → (n, 2), evaluated with the P2 basis of the containing element."""
        query = np.asarray(query_xy, dtype=np.float64).reshape(-1, 2)
        cells = self._containing_cells(query)
        mapping = self.basis.mapping
        local = mapping.invF(query.T[:, :, None], tind=cells)
        values = np.zeros((2, query.shape[0]))
        dofs = self.basis.element_dofs[:, cells]  # (n_basis_functions, n)
        for k in range(self.basis.Nbfun):
            phi = np.asarray(self.basis.elem.gbasis(mapping, local, k, tind=cells)[0])  # (2, n, 1)
            values += phi[:, :, 0] * self.u[dofs[k]][None, :]
        return values.T

    def _containing_cells(self, query: np.ndarray) -> np.ndarray:
        """The element containing each point; points on shared edges/boundary get any touching one.

        scikit-fem's own finder uses a machine-epsilon inside test, which rejects boundary samples
        computed in floating point; here the most-inside of the nearest candidates wins, with a
        small tolerance, and points clearly outside the mesh are an error.
        """
        corners = self.points[self.triangles]  # (t, 3, 2)
        tree = cKDTree(corners.mean(axis=1))
        k = min(12, corners.shape[0])
        _, candidates = tree.query(query, k)
        candidates = candidates.reshape(query.shape[0], k)
        worst = self._min_barycentric(corners[candidates], query[:, None, :])  # (n, k)
        best = np.argmax(worst, axis=1)
        cells = candidates[np.arange(query.shape[0]), best]
        score = worst[np.arange(query.shape[0]), best]
        retry = np.flatnonzero(score < -1e-9)
        if retry.size:  # far from a centroid (long thin elements): search every element
            all_worst = self._min_barycentric(corners[None], query[retry][:, None, :])
            cells[retry] = np.argmax(all_worst, axis=1)
            score[retry] = np.max(all_worst, axis=1)
        if np.any(score < -1e-6):
            bad = query[np.argmin(score)]
            raise ValueError(f"FemField.displacement: point ({bad[0]:.6g}, {bad[1]:.6g}) is outside the mesh")
        return cells

    def applied_resultant(self, about=(0.0, 0.0)) -> np.ndarray:
        """(F_x, F_y, M) of the applied tractions (moment about ``about``, counter-clockwise in x, y)."""
        return rigid_work(self.basis, self.load, about)

    def reaction_resultant(self, about=(0.0, 0.0)) -> np.ndarray:
        """(F_x, F_y, M) the supports exert on the body; equals −applied_resultant in equilibrium."""
        return rigid_work(self.basis, self.reaction, about)

    @staticmethod
    def _min_barycentric(corners: np.ndarray, query: np.ndarray) -> np.ndarray:
        """Smallest barycentric coordinate of each query in each triangle (broadcast over leading axes)."""
        a, b, c = corners[..., 0, :], corners[..., 1, :], corners[..., 2, :]
        v0, v1, vq = b - a, c - a, query - a
        det = v0[..., 0] * v1[..., 1] - v0[..., 1] * v1[..., 0]
        l1 = (vq[..., 0] * v1[..., 1] - vq[..., 1] * v1[..., 0]) / det
        l2 = (v0[..., 0] * vq[..., 1] - v0[..., 1] * vq[..., 0]) / det
        return np.minimum(np.minimum(l1, l2), 1.0 - l1 - l2)


def rigid_work(basis, nodal_forces: np.ndarray, about=(0.0, 0.0)) -> np.ndarray:
    """(F_x, F_y, M): the work of nodal forces on the unit rigid motions (1, 0), (0, 1), (−y, x).

    Exact for consistent nodal loads: rigid motions are in the P2 space, so f·v(rigid) = ∫ t·v dΓ.
    """
    xy = np.asarray(basis.doflocs, dtype=np.float64)  # (2, n_dofs): where each DOF sits
    component = np.zeros(basis.N, dtype=int)
    component[_component_dofs(basis, 1)] = 1
    f = np.asarray(nodal_forces, dtype=np.float64)
    fx, fy = np.where(component == 0, f, 0.0), np.where(component == 1, f, 0.0)
    rx, ry = xy[0] - about[0], xy[1] - about[1]
    return np.array([fx.sum(), fy.sum(), float(np.sum(rx * fy - ry * fx))])


def _component_dofs(basis, component: int) -> np.ndarray:
    """The DOFs of one displacement component (0 = x, 1 = y) of an ElementVector(P2) basis."""
    parts = [basis.nodal_dofs[component]]
    if basis.facet_dofs.size:
        parts.append(basis.facet_dofs[component])
    return np.concatenate([p.ravel() for p in parts])
