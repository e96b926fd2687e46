"""Planar geometry helpers: orientation, self-intersection, point-in-polygon, the similarity pose.

All points are ``(n, 2)`` float64 ``(x, y)`` arrays (x = column, y = row).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def signed_area(polygon: np.ndarray) -> float:
    """Shoelace signed area; positive means counter-clockwise in (x, y) numbers."""
    points = np.asarray(polygon, dtype=np.float64)
    x, y = points[:, 0], points[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def vertex_normals(polygon: np.ndarray) -> np.ndarray:
    """Unit normals at the vertices of a closed polygon, from the central-difference tangent;
    outward for a counter-clockwise (positive-area) polygon."""
    tangent = np.roll(polygon, -1, axis=0) - np.roll(polygon, 1, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    return np.column_stack([tangent[:, 1], -tangent[:, 0]])


def turning_angles_deg(polygon: np.ndarray) -> np.ndarray:
    """Absolute turning angle at each vertex of a closed polygon, in degrees (0 = straight on)."""
    incoming = polygon - np.roll(polygon, 1, axis=0)
    outgoing = np.roll(polygon, -1, axis=0) - polygon
    cross = incoming[:, 0] * outgoing[:, 1] - incoming[:, 1] * outgoing[:, 0]
    dot = np.einsum("ij,ij->i", incoming, outgoing)
    return np.degrees(np.abs(np.arctan2(cross, dot)))


def _orient(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])


def _segments_meet(a, b, c, d, scale: float) -> np.ndarray:
    """Whether segments a-b and c-d (arrays of pairs) cross or touch."""
    d1, d2 = _orient(c, d, a), _orient(c, d, b)
    d3, d4 = _orient(a, b, c), _orient(a, b, d)
    crossing = (d1 * d2 < 0) & (d3 * d4 < 0)
    # Touching (one orientation exactly zero) is also invalid for a boundary: check collinear overlap.
    eps = 1e-12 * scale * scale

    def on_segment(p, q, r, o):  # r lies on segment pq given orientation o ~ 0
        return (np.abs(o) <= eps) & (np.minimum(p[:, 0], q[:, 0]) - 1e-12 <= r[:, 0]) & (
            r[:, 0] <= np.maximum(p[:, 0], q[:, 0]) + 1e-12) & (
            np.minimum(p[:, 1], q[:, 1]) - 1e-12 <= r[:, 1]) & (r[:, 1] <= np.maximum(p[:, 1], q[:, 1]) + 1e-12)

    touching = on_segment(c, d, a, d1) | on_segment(c, d, b, d2) | on_segment(a, b, c, d3) | on_segment(a, b, d, d4)
    return crossing | touching


def self_intersections(polygon: np.ndarray, chunk: int = 1_000_000) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, of non-adjacent edges that cross or touch, sorted; edge i joins
    vertex i to vertex i+1.

    Only edges whose bounding boxes share a cell of a uniform grid are tested (two edges that
    meet share the meeting point, hence its cell), so a contour of n roughly evenly spaced
    vertices costs O(n) candidate pairs instead of n²/2: 20 000 vertices take a fraction of a
    second. ``chunk`` bounds the pairs tested at once."""
    polygon = np.asarray(polygon, dtype=np.float64)
    n = len(polygon)
    if n < 4:
        return []
    start, end = polygon, np.roll(polygon, -1, axis=0)
    scale = max(float(np.ptp(polygon)), 1.0)
    i, j = _grid_candidate_pairs(start, end, scale)
    adjacent = (j - i == 1) | ((i == 0) & (j == n - 1))
    i, j = i[~adjacent], j[~adjacent]
    hits = np.concatenate([np.zeros(0, bool)] + [
        _segments_meet(start[i[k:k + chunk]], end[i[k:k + chunk]], start[j[k:k + chunk]],
                       end[j[k:k + chunk]], scale) for k in range(0, len(i), chunk)])
    return [(int(p), int(q)) for p, q in zip(i[hits], j[hits])]


def _grid_candidate_pairs(start: np.ndarray, end: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Unique pairs (i < j, sorted) of segments whose padded bounding boxes share a grid cell.

    The cell starts at twice the median segment length and doubles until the boxes cover at
    most 8 cells per segment on average (a few long edges among many short ones must not
    cover millions of cells); each segment is entered in every cell its box covers, and pairs
    are formed within each cell."""
    n = len(start)
    lo = np.minimum(start, end) - 1e-9 * scale      # padding: touching edges share a cell
    hi = np.maximum(start, end) + 1e-9 * scale
    size = hi - lo
    extent = float(np.max(hi.max(axis=0) - lo.min(axis=0)))
    cell = max(2.0 * float(np.median(np.linalg.norm(end - start, axis=1))), 1e-9 * scale)
    while cell < extent and np.sum((size[:, 0] // cell + 2) * (size[:, 1] // cell + 2)) > 8 * n:
        cell *= 2.0
    origin = lo.min(axis=0)
    first = np.floor((lo - origin) / cell).astype(np.int64)
    last = np.floor((hi - origin) / cell).astype(np.int64)
    span = last - first + 1
    counts = span[:, 0] * span[:, 1]
    segment = np.repeat(np.arange(n), counts)
    offset = np.arange(len(segment)) - np.repeat(np.cumsum(counts) - counts, counts)
    width = np.repeat(span[:, 0], counts)
    cx = np.repeat(first[:, 0], counts) + offset % width
    cy = np.repeat(first[:, 1], counts) + offset // width
    key = cx * (int(last[:, 1].max()) + 2) + cy
    order = np.lexsort((segment, key))
    key, segment = key[order], segment[order]
    pairs_i, pairs_j = [], []
    lag = 1
    while lag < len(key):                           # entry k with entry k + lag of the same cell
        same = key[lag:] == key[:-lag]
        if not same.any():
            break
        pairs_i.append(segment[:-lag][same])
        pairs_j.append(segment[lag:][same])
        lag += 1
    if not pairs_i:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    a, b = np.concatenate(pairs_i), np.concatenate(pairs_j)
    unique = np.unique(np.minimum(a, b) * n + np.maximum(a, b))
    return unique // n, unique % n


def describe_crossing(crossings: list[tuple[int, int]], n: int, labels=None) -> str:
    """'edge a-b crosses edge c-d (and k more)' for self_intersections' pairs of an n-gon;
    ``labels`` name the vertices (default: their indices)."""
    names = [str(v) for v in (range(n) if labels is None else labels)]
    i, j = crossings[0]
    more = f" (and {len(crossings) - 1} more)" if len(crossings) > 1 else ""
    return f"edge {names[i]}-{names[(i + 1) % n]} crosses edge {names[j]}-{names[(j + 1) % n]}{more}"


def loops_meet(first: np.ndarray, second: np.ndarray) -> bool:
    """Whether any edge of one closed polygon crosses or touches an edge of another (candidate
    pairs from the same grid as :func:`self_intersections`)."""
    first, second = np.asarray(first, dtype=np.float64), np.asarray(second, dtype=np.float64)
    start = np.vstack([first, second])
    end = np.vstack([np.roll(first, -1, axis=0), np.roll(second, -1, axis=0)])
    scale = max(float(np.ptp(start)), 1.0)
    i, j = _grid_candidate_pairs(start, end, scale)
    across = (i < len(first)) & (j >= len(first))
    i, j = i[across], j[across]
    return bool(_segments_meet(start[i], end[i], start[j], end[j], scale).any())


def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Boolean mask of points strictly inside a closed polygon (even-odd rule, vectorised in chunks)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    polygon = np.asarray(polygon, dtype=np.float64)
    x0, y0 = polygon[:, 0][None, :], polygon[:, 1][None, :]
    x1, y1 = np.roll(polygon[:, 0], -1)[None, :], np.roll(polygon[:, 1], -1)[None, :]
    inside = np.zeros(len(points), dtype=bool)
    chunk = max(1, 2_000_000 // max(len(polygon), 1))
    for s in range(0, len(points), chunk):
        px = points[s:s + chunk, 0][:, None]
        py = points[s:s + chunk, 1][:, None]
        straddles = (y0 > py) != (y1 > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
        inside[s:s + chunk] = np.count_nonzero(straddles & (px < x_cross), axis=1) % 2 == 1
    return inside


#: distance_to_polyline measures each point against this many segments, the nearest by their
#: midpoints, when that is certain to contain the nearest one (else against all of them) ...
NEAREST_SEGMENTS = 16
#: ... once there are more point-segment pairs than this (fewer: all pairs at once)
ALL_PAIRS_UP_TO = 65_536


def distance_to_polyline(points: np.ndarray, polyline: np.ndarray, closed: bool = True) -> np.ndarray:
    """Euclidean distance of each point to a polyline (closed by default).

    Exact, and the same numbers as measuring every segment: each point is measured against its
    :data:`NEAREST_SEGMENTS` segments nearest by midpoint (a k-d tree), which hold the nearest
    one whenever their best distance is below the k-th midpoint distance minus half the longest
    segment (no point of another segment can be nearer); points where that bound does not
    settle it try 16 times as many, then every segment. Measuring every pair took ~0.1 s a call
    on a dense truth contour: 43 of the 62 s that scoring the fidelity suite's 12 runs took
    (cProfile, 2026-12-15).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    a = polyline if closed else polyline[:-1]
    b = np.roll(polyline, -1, axis=0) if closed else polyline[1:]
    seg = b - a
    seg_len2 = np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-300)
    if len(points) * len(a) <= ALL_PAIRS_UP_TO or len(a) <= NEAREST_SEGMENTS:
        return _distance_to_segments(points, a, seg, seg_len2)
    from scipy.spatial import cKDTree
    tree = cKDTree(a + 0.5 * seg)
    half_longest = 0.5 * np.sqrt(seg_len2.max())
    out, todo = np.empty(len(points)), np.arange(len(points))
    # a far point's bound is loose (its k nearest midpoints are all about as far): more of them
    for k in (NEAREST_SEGMENTS, 16 * NEAREST_SEGMENTS):
        if k >= len(a) or not todo.size:
            break
        by_midpoint, near = tree.query(points[todo], k=k)
        best = np.sqrt(_squared_distances(points[todo, None, :], a[near], seg[near],
                                          seg_len2[near]).min(axis=1))
        # another segment's midpoint is at least by_midpoint[:, -1] away, its points at least
        # that minus half_longest; the margin keeps the rounding of the bound on the safe side
        sure = best < by_midpoint[:, -1] - half_longest - 1e-6 * (1.0 + best)
        out[todo[sure]] = best[sure]
        todo = todo[~sure]
    if todo.size:
        out[todo] = _distance_to_segments(points[todo], a, seg, seg_len2)
    return out


def _squared_distances(p: np.ndarray, a: np.ndarray, seg: np.ndarray, seg_len2: np.ndarray) -> np.ndarray:
    """Squared distance of points p (..., 1 or k, 2) to segments a + t·seg, t in [0, 1] (..., k, 2)."""
    t = np.clip(np.einsum("...ij,...ij->...i", p - a, seg) / seg_len2, 0.0, 1.0)
    return np.sum((p - (a + t[..., None] * seg)) ** 2, axis=-1)


def _distance_to_segments(points: np.ndarray, a: np.ndarray, seg: np.ndarray, seg_len2: np.ndarray
                          ) -> np.ndarray:
    """Distance of each point to the nearest of all the segments, in chunks of ~2M pairs."""
    out = np.empty(len(points))
    chunk = max(1, 2_000_000 // max(len(a), 1))
    for s in range(0, len(points), chunk):
        squared = _squared_distances(points[s:s + chunk, None, :], a[None], seg[None], seg_len2[None])
        out[s:s + chunk] = np.sqrt(np.min(squared, axis=1))
    return out


def distance_to_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Euclidean distance of each point to the boundary of a closed polygon."""
    polygon = np.asarray(polygon, dtype=np.float64)
    if polygon.ndim != 2 or polygon.shape[1] != 2 or len(polygon) < 3:
        raise ValueError(f"polygon must be an (m >= 3, 2) array of (x, y), got shape {polygon.shape}")
    return distance_to_polyline(np.asarray(points, dtype=np.float64).reshape(-1, 2), polygon, closed=True)


def rotation(theta: float) -> np.ndarray:
    """2x2 rotation matrix R(θ) acting on (x, y) column vectors."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


@dataclass(frozen=True)
class Pose:
    """Similarity pose r' = X + S·R(θ)·r: translation (x, y) px, rotation ``theta`` in radians
    (positive turns +x towards +y), scale S. Configs, CSV files and printed output give the
    rotation in degrees: :meth:`from_degrees` and :attr:`rotation_deg` convert at those edges."""

    x: float
    y: float
    theta: float   # radians
    scale: float

    @classmethod
    def from_degrees(cls, x: float, y: float, rotation_deg: float, scale: float) -> Pose:
        return cls(float(x), float(y), float(np.deg2rad(rotation_deg)), float(scale))

    @property
    def rotation_deg(self) -> float:
        return float(np.rad2deg(self.theta))


def apply_pose(points: np.ndarray, pose: Pose) -> np.ndarray:
    """r' = X + S·R(θ)·r for reference points r (already deformed if wanted)."""
    return np.array([pose.x, pose.y]) + pose.scale * (np.asarray(points, float) @ rotation(pose.theta).T)
