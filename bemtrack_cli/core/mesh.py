"""Boundary-element mesh of a closed contour: 2N nodes, N quadratic elements (paper Sect. 3.3).

Corners (vertices turning by more than a threshold) are placed on element boundaries, because
quadratic elements are C0 only between elements; nodes are spread evenly by arc length between
corners. Element e uses nodes (2e, 2e+1, 2e+2 mod 2N): start, mid, end.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import GeometryError
from .geometry import (
    describe_crossing,
    loops_meet,
    points_in_polygon,
    self_intersections,
    signed_area,
    turning_angles_deg,
)


@dataclass(frozen=True, eq=False)
class Mesh:
    """One closed loop (build_mesh), or an outer loop followed by holes (join_loops)."""
    nodes: np.ndarray          # (2N, 2) node coordinates, reference px; outer loop CCW, holes CW
    elements: np.ndarray       # (N, 3) node indices (start, mid, end)
    corner: np.ndarray         # (2N,) True where a node sits on a contour corner
    node_arclength: np.ndarray  # (2N,) arc length of each node along its loop (holes: after the outer)
    contour: np.ndarray        # (n, 2) the (outer) contour after orientation normalisation
    vertex_arclength: np.ndarray  # (n,) arc length of each (normalised) outer contour vertex
    perimeter: float           # of all loops together
    flipped: bool              # True when the input contour was clockwise and has been reversed

    @property
    def n_elements(self) -> int:
        return len(self.elements)

    def loops(self) -> list[np.ndarray]:
        """Element indices of each closed loop, outer first (an element whose end node comes
        before its start node closes a loop)."""
        closing = np.flatnonzero(self.elements[:, 2] < self.elements[:, 0])
        starts = np.r_[0, closing[:-1] + 1]
        return [np.arange(a, b + 1) for a, b in zip(starts, closing)]

    @property
    def has_holes(self) -> bool:
        return int(np.count_nonzero(self.elements[:, 2] < self.elements[:, 0])) > 1


def check_contour(contour: np.ndarray) -> None:
    """Raise GeometryError naming the offending vertices of an unusable contour."""
    n = len(contour)
    if n < 3:
        raise GeometryError(f"template contour needs at least 3 vertices, got {n}")
    if not np.all(np.isfinite(contour)):
        bad = np.flatnonzero(~np.all(np.isfinite(contour), axis=1))
        raise GeometryError(f"template contour has non-finite coordinates at vertices {bad.tolist()}")
    edge_len = np.linalg.norm(np.roll(contour, -1, axis=0) - contour, axis=1)
    scale = max(float(np.ptp(contour)), 1e-300)
    short = np.flatnonzero(edge_len <= 1e-9 * scale)
    if short.size:
        pairs = ", ".join(f"{i}-{(i + 1) % n}" for i in short[:5])
        raise GeometryError(f"template contour has repeated vertices / zero-length edges at {pairs}; "
                            "remove the duplicates")
    crossings = self_intersections(contour)
    if crossings:
        raise GeometryError(f"template contour intersects itself: {describe_crossing(crossings, n)}; "
                            "the contour must be a simple closed polygon")
    if abs(signed_area(contour)) <= 1e-12 * scale * scale:
        raise GeometryError("template contour encloses no area")


def normalise_orientation(contour: np.ndarray) -> tuple[np.ndarray, bool]:
    """Return the contour counter-clockwise (positive signed area) and whether it was reversed.

    Reversal keeps vertex 0 first so vertex-index ranges stay easy to map.
    """
    if signed_area(contour) > 0:
        return contour.copy(), False
    return np.concatenate([contour[:1], contour[:0:-1]]), True


def map_vertex_index(index: int, n: int, flipped: bool) -> int:
    """Index of an input vertex in the normalised contour (see normalise_orientation)."""
    return index if not flipped else (-index) % n


def _allocate_elements(span_lengths: np.ndarray, n_elements: int) -> np.ndarray:
    """Elements per corner-to-corner span: at least one each, the rest by arc length."""
    k = len(span_lengths)
    counts = np.ones(k, dtype=int)
    extra = n_elements - k
    if extra > 0:
        share = span_lengths / span_lengths.sum() * n_elements - 1.0
        share = np.maximum(share, 0.0)
        share = share / share.sum() * extra if share.sum() > 0 else np.full(k, extra / k)
        base = np.floor(share).astype(int)
        counts += base
        remainder = extra - base.sum()
        order = np.argsort(-(share - base), kind="stable")
        counts[order[:remainder]] += 1
    return counts


def _interpolate_polyline(contour: np.ndarray, vertex_s: np.ndarray, perimeter: float,
                          s: np.ndarray) -> np.ndarray:
    closed = np.vstack([contour, contour[:1]])
    closed_s = np.append(vertex_s, perimeter)
    s = np.mod(s, perimeter)
    x = np.interp(s, closed_s, closed[:, 0])
    y = np.interp(s, closed_s, closed[:, 1])
    return np.column_stack([x, y])


def build_mesh(contour: np.ndarray, n_nodes: int, corner_angle_deg: float = 30.0) -> Mesh:
    """Mesh a closed contour with ``n_nodes`` (even) nodes, corners on element boundaries."""
    contour = np.asarray(contour, dtype=np.float64)
    check_contour(contour)
    if n_nodes < 6 or n_nodes % 2:
        raise GeometryError(f"mesh.nodes must be an even integer >= 6, got {n_nodes}")
    contour, flipped = normalise_orientation(contour)
    n_elements = n_nodes // 2
    edge_len = np.linalg.norm(np.roll(contour, -1, axis=0) - contour, axis=1)
    vertex_s = np.concatenate([[0.0], np.cumsum(edge_len)[:-1]])
    perimeter = float(edge_len.sum())

    corner_vertices = np.flatnonzero(turning_angles_deg(contour) > corner_angle_deg)
    if len(corner_vertices) > n_elements:
        raise GeometryError(
            f"the contour has {len(corner_vertices)} corners (turning > {corner_angle_deg:g} deg) but "
            f"mesh.nodes = {n_nodes} gives only {n_elements} elements; use mesh.nodes >= "
            f"{2 * len(corner_vertices)} or raise template.corner_angle_deg")
    anchors = vertex_s[corner_vertices] if len(corner_vertices) else np.array([0.0])
    span_ends = np.append(anchors[1:], anchors[0] + perimeter)
    span_lengths = span_ends - anchors
    counts = _allocate_elements(span_lengths, n_elements)

    node_s = np.concatenate([
        start + np.arange(2 * c) * (length / (2 * c))
        for start, length, c in zip(anchors, span_lengths, counts)])
    corner = np.zeros(n_nodes, dtype=bool)
    if len(corner_vertices):
        corner[np.concatenate([[0], np.cumsum(2 * counts)[:-1]])] = True
    # Start the node numbering at the node nearest vertex 0 so output node ids are stable.
    node_s = np.mod(node_s, perimeter)
    shift = int(np.argmin(np.minimum(node_s, perimeter - node_s)[::2])) * 2
    node_s = np.roll(node_s, -shift)
    corner = np.roll(corner, -shift)
    nodes = _interpolate_polyline(contour, vertex_s, perimeter, node_s)

    first = np.arange(n_elements) * 2
    elements = np.column_stack([first, first + 1, (first + 2) % n_nodes])
    return Mesh(nodes=nodes, elements=elements, corner=corner, node_arclength=node_s,
                contour=contour, vertex_arclength=vertex_s, perimeter=perimeter, flipped=flipped)


def reverse_loop(mesh: Mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A one-loop mesh's nodes in the opposite (clockwise) order, node 0 kept, with their corner
    flags and their arc lengths along the reversed loop. Even nodes stay element ends."""
    order = np.r_[0, np.arange(len(mesh.nodes) - 1, 0, -1)]
    s = np.mod(mesh.perimeter - mesh.node_arclength[order], mesh.perimeter)
    return mesh.nodes[order], mesh.corner[order], s


def join_loops(outer: Mesh, holes: list[Mesh]) -> Mesh:
    """One body with holes: ``outer`` (counter-clockwise) and each hole's mesh run clockwise.

    The boundary-element equations need nothing more: with every loop oriented so the body lies
    on its left, the element normals point out of the body (into the holes), and the rigid-body
    diagonal, the Neumann solve and the equilibrium constraints hold as for one loop (docs/numerics.md §10,
    the Lamé ring). Node and element numbers run loop after loop (``Mesh.loops``). The holes' arc
    lengths are offset past the outer loop's; ``template.match`` is not supported with holes.
    """
    nodes, elements, arclength = [outer.nodes], [outer.elements], [outer.node_arclength]
    corners = [outer.corner]
    offset, s0 = len(outer.nodes), outer.perimeter
    for hole in holes:
        hole_nodes, hole_corner, hole_s = reverse_loop(hole)
        n = len(hole_nodes)
        first = np.arange(n // 2) * 2
        elements.append(np.column_stack([first, first + 1, (first + 2) % n]) + offset)
        nodes.append(hole_nodes)
        corners.append(hole_corner)
        arclength.append(hole_s + s0)
        offset, s0 = offset + n, s0 + hole.perimeter
    return Mesh(nodes=np.vstack(nodes), elements=np.vstack(elements), corner=np.concatenate(corners),
                node_arclength=np.concatenate(arclength), contour=outer.contour,
                vertex_arclength=outer.vertex_arclength, perimeter=s0, flipped=outer.flipped)


def build_mesh_with_holes(outer: np.ndarray, holes: list[np.ndarray], n_nodes: int,
                          hole_nodes: list[int], corner_angle_deg: float = 30.0) -> Mesh:
    """Mesh a body bounded by ``outer`` with ``holes`` inside it (any orientation given).

    Refuses holes that are not strictly inside the outer contour, touch it, or overlap another
    hole (GeometryError naming the hole)."""
    if len(hole_nodes) != len(holes):
        raise GeometryError(f"{len(holes)} holes but {len(hole_nodes)} node counts")
    outer_mesh = build_mesh(outer, n_nodes, corner_angle_deg)
    hole_meshes = []
    for k, (hole, n) in enumerate(zip(holes, hole_nodes)):
        if n < 6 or n % 2:
            raise GeometryError(f"hole {k}: needs an even number of nodes >= 6, got {n}")
        try:
            hole_meshes.append(build_mesh(hole, n, corner_angle_deg))
        except GeometryError as exc:
            raise GeometryError(f"hole {k}: {exc}") from None
    loops = [outer_mesh.contour] + [m.contour for m in hole_meshes]
    for k in range(1, len(loops)):
        for j in range(k):
            if loops_meet(loops[k], loops[j]):
                what = "the outer contour" if j == 0 else f"hole {j - 1}"
                raise GeometryError(f"hole {k - 1} touches or crosses {what}")
        if not points_in_polygon(loops[k], loops[0]).all():
            raise GeometryError(f"hole {k - 1} is not inside the outer contour")
        for j in range(1, k):
            nested = points_in_polygon(loops[k][:1], loops[j]) | points_in_polygon(loops[j][:1], loops[k])
            if nested.any():
                raise GeometryError(f"hole {k - 1} overlaps hole {j - 1}")
    return join_loops(outer_mesh, hole_meshes)


# --- element interpolation ------------------------------------------------------------------

def shape_functions(xi: np.ndarray) -> np.ndarray:
    """Quadratic shape functions N_b(ξ), b = start, mid, end; shape (..., 3)."""
    xi = np.asarray(xi, dtype=np.float64)
    return np.stack([0.5 * xi * (xi - 1.0), 1.0 - xi * xi, 0.5 * xi * (xi + 1.0)], axis=-1)


def shape_derivatives(xi: np.ndarray) -> np.ndarray:
    """dN_b/dξ; shape (..., 3)."""
    xi = np.asarray(xi, dtype=np.float64)
    return np.stack([xi - 0.5, -2.0 * xi, xi + 0.5], axis=-1)


def element_geometry(element_nodes: np.ndarray, xi: np.ndarray):
    """Position, Jacobian and outward normal at ξ.

    element_nodes: (..., 3, 2) node coordinates of the element for each evaluation; xi: (...).
    Returns x (..., 2), J (...), n (..., 2) with n = (y', -x')/J (outward for CCW).
    """
    shp = shape_functions(xi)
    dshp = shape_derivatives(xi)
    x = np.einsum("...b,...bk->...k", shp, element_nodes)
    dx = np.einsum("...b,...bk->...k", dshp, element_nodes)
    jac = np.hypot(dx[..., 0], dx[..., 1])
    normal = np.stack([dx[..., 1], -dx[..., 0]], axis=-1) / jac[..., None]
    return x, jac, normal


def element_lengths(mesh: Mesh, n_gauss: int = 8) -> np.ndarray:
    g, w = np.polynomial.legendre.leggauss(n_gauss)
    en = mesh.nodes[mesh.elements]  # (N, 3, 2)
    _, jac, _ = element_geometry(en[:, None], g[None, :])
    return jac @ w


def node_normals(mesh: Mesh) -> np.ndarray:
    """Outward unit normal at each node (average of the adjacent elements' normals at corners)."""
    en = mesh.nodes[mesh.elements]
    normals = np.zeros_like(mesh.nodes)
    for local, xi in enumerate((-1.0, 0.0, 1.0)):
        _, _, n = element_geometry(en, np.full(len(en), xi))
        np.add.at(normals, mesh.elements[:, local], n)
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def sample_boundary(mesh: Mesh, spacing: float = 1.0):
    """Points about ``spacing`` px apart along every element (on the element geometry).

    Returns (points (M, 2), element (M,), xi (M,), arclength (M,)): each point tied to its element and
    local coordinate so its displacement is the element's shape-function interpolation. The arc
    length is along the contour of a single-loop mesh (it only serves ``match_mask``).
    """
    lengths = element_lengths(mesh)
    counts = np.maximum(1, np.ceil(lengths / spacing).astype(int))
    element = np.repeat(np.arange(mesh.n_elements), counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    xi = -1.0 + (offsets + 0.5) * 2.0 / counts[element]
    points, _, _ = element_geometry(mesh.nodes[mesh.elements[element]], xi)
    # Arc length along the normalised contour: piecewise-linear in ξ between node arc lengths.
    s_nodes = mesh.node_arclength[mesh.elements[element]].copy()
    s_nodes[s_nodes[:, 2] < s_nodes[:, 0], 2] += mesh.perimeter
    s_nodes[s_nodes[:, 1] < s_nodes[:, 0], 1] += mesh.perimeter
    s = np.where(xi < 0, s_nodes[:, 0] + (xi + 1) * (s_nodes[:, 1] - s_nodes[:, 0]),
                 s_nodes[:, 1] + xi * (s_nodes[:, 2] - s_nodes[:, 1]))
    return points, element, xi, np.mod(s, mesh.perimeter)


def match_mask(mesh: Mesh, arclength: np.ndarray, match) -> np.ndarray:
    """Which boundary samples lie in the ``template.match`` vertex-index ranges (None = all)."""
    if not match:
        return np.ones(len(arclength), dtype=bool)
    if mesh.has_holes:
        raise GeometryError("template.match selects vertex ranges of one contour; it is not "
                            "supported on a body with holes")
    n = len(mesh.contour)
    keep = np.zeros(len(arclength), dtype=bool)
    for first, last in match:
        a = map_vertex_index(first, n, mesh.flipped)
        b = map_vertex_index(last, n, mesh.flipped)
        if mesh.flipped:  # the range runs the other way round the normalised contour
            a, b = b, a
        sa, sb = mesh.vertex_arclength[a], mesh.vertex_arclength[b]
        if sb >= sa:
            keep |= (arclength >= sa) & (arclength <= sb)
        else:  # wraps past vertex 0
            keep |= (arclength >= sa) | (arclength <= sb)
    return keep


def boundary_from_nodes(nodes: np.ndarray, samples_per_element: int = 8) -> np.ndarray:
    """Dense closed boundary through (deformed) nodes, each element a quadratic through 3 nodes
    (one loop: the nodes of a single-loop mesh, in order)."""
    n_el = len(nodes) // 2
    first = np.arange(n_el) * 2
    element_nodes = nodes[np.column_stack([first, first + 1, (first + 2) % len(nodes)])]
    xi = np.linspace(-1.0, 1.0, samples_per_element + 1)[:-1]
    x, _, _ = element_geometry(np.repeat(element_nodes[:, None], len(xi), axis=1),
                               np.broadcast_to(xi, (n_el, len(xi))))
    return x.reshape(-1, 2)
