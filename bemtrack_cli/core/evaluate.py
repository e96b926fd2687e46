"""Accuracy metrics of a tracking result against ground truth (pure: arrays in, numbers out).

Points and polygons are ``(n, 2) float64`` arrays of ``(x, y)`` pixel coordinates.  A polygon
is closed implicitly (the last vertex joins the first; a repeated closing vertex is dropped) and
may run either way round.

Accuracy of each metric (documented because tests and users compare against closed forms):

* ``fiducial_errors``: exact Euclidean distances; a NaN point gives a NaN error.
* ``shape_errors``: the same distances after the least-squares similarity (shift, rotation,
  scale) that takes the prediction onto the truth, in closed form (exact up to rounding).
* Contour distances: each polygon's boundary is cut into pieces no longer than ``spacing``
  (default 0.25 px) and the distance from a sample to the *other* polygon is the exact
  point-to-polyline distance (to its original segments, not to samples).  Directed means are
  arc-length weighted midpoint-rule integrals, so they do not depend on how densely either
  polygon's vertices are spaced; the Hausdorff distance is the maximum over piece ends and
  midpoints, so it is at most ``spacing / 4`` below the true value (the distance is
  1-Lipschitz along the boundary) and exact when the maximum is at a vertex.
* Dice: exact (up to floating-point rounding) intersection area of the two enclosed regions,
  computed by vertical slabs (see :func:`overlap_areas`); regions follow the even-odd rule, so
  a self-intersecting contour (a lost track) still gets a well-defined Dice.
* ``area_pred`` / ``area_truth``: absolute shoelace areas (equal to the even-odd areas used
  for Dice whenever the polygon does not cross itself).
"""

from __future__ import annotations

import math

import numpy as np

from . import geometry
from .geometry import signed_area as polygon_area  # one shoelace area, re-exported for scoring

__all__ = ["DEFAULT_SPACING", "fiducial_errors", "shape_errors", "placement_error", "contour_metrics",
           "polygon_area",
           "boundary_samples", "distance_to_polygon", "overlap_areas"]

#: Boundary sampling step for contour distances, px.
DEFAULT_SPACING = 0.25

# Bound on the elements of one (points × segments) temporary: ~8 MB per float64 array.
_CHUNK_ELEMENTS = 1 << 20


# ----------------------------------------------------------------------------- inputs

def _as_polygon(name: str, polygon) -> np.ndarray:
    """A clean closed polygon: float64 (n, 2), no closing duplicate, no zero-length edges."""
    points = np.asarray(polygon, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"{name} must be an (n, 2) array of (x, y) points, got shape "
                         f"{points.shape}")
    if not np.isfinite(points).all():
        raise ValueError(f"{name} contains non-finite coordinates")
    keep = _distinct(points)
    points = points[keep] if keep.any() else points[:1]
    if len(points) < 3:
        raise ValueError(f"{name} needs at least 3 distinct vertices, got {len(points)}")
    return points


def _distinct(points: np.ndarray) -> np.ndarray:
    """Mask of the points that differ from their predecessor: repeated consecutive vertices (and
    a closing copy of the first) would be zero-length edges."""
    return np.any(points != np.roll(points, 1, axis=0), axis=1)


def self_crossing(polygon, labels=None) -> str | None:
    """Why ``polygon`` is not a simple closed outline (the first pair of crossing edges), or None.

    ``labels`` name the input points (e.g. a contour.csv's point ids; default: their row
    indices); repeated points are dropped before testing, as for scoring. Dice and contour
    distances of a figure-eight are meaningless (the even-odd area of its lobes), so a
    self-intersecting truth contour is refused rather than scored.
    """
    _as_polygon("polygon", polygon)               # the same checks as scoring (raises ValueError)
    points = np.asarray(polygon, dtype=np.float64)
    labels = np.arange(len(points)) if labels is None else np.asarray(labels)
    keep = _distinct(points)
    crossings = geometry.self_intersections(points[keep])
    if not crossings:
        return None
    return geometry.describe_crossing(crossings, int(keep.sum()), labels[keep])


def _edges(polygon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start points and vectors of the closed polygon's edges."""
    return polygon, np.roll(polygon, -1, axis=0) - polygon


# ----------------------------------------------------------------------------- fiducials

def fiducial_errors(pred, truth) -> np.ndarray:
    """Euclidean distance between matching rows of ``pred`` and ``truth`` (both (n, 2))."""
    pred = np.asarray(pred, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    if pred.shape != truth.shape or pred.ndim != 2 or pred.shape[1] != 2:
        raise ValueError(f"pred and truth must both be (n, 2), got {pred.shape} and "
                         f"{truth.shape}")
    return np.linalg.norm(pred - truth, axis=1)


def shape_errors(pred, truth) -> np.ndarray:
    """Fiducial errors once the whole prediction is placed best on the truth: the distances
    left after the least-squares similarity (shift, rotation, scale) from ``pred`` to ``truth``.

    They measure the shape alone, not where the body is: tractions and forces come from the
    deformation, which a misplaced body (a round cell turned about its centre, an occluded body
    shifted as a whole) can still have right. Rows with a NaN in either array are left out of
    the fit and get NaN; with fewer than three usable rows every error is NaN (two points fit
    any similarity exactly).

    Parameters
    ----------
    pred, truth : (n, 2) array_like
        Matching points, (x, y) px.

    Returns
    -------
    (n,) ndarray
        Distances in px. Their mean square never exceeds that of :func:`fiducial_errors` (the
        similarity includes the identity); one point's may.

    Examples
    --------
    >>> truth = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.0], [0.0, 5.0]])
    >>> turned = 3.0 + truth @ np.array([[0.0, 2.0], [-2.0, 0.0]])   # turned 90°, doubled, moved
    >>> np.round(shape_errors(turned, truth), 12)
    array([0., 0., 0., 0.])
    """
    usable, p, t = _usable_complex(pred, truth)
    errors = np.full(len(usable), np.nan)
    if p is None:
        return errors
    a, p_centred, t_centred = _similarity(p, t)
    errors[usable] = np.abs((0.0 if a is None else a) * p_centred - t_centred)
    return errors


def placement_error(pred, truth) -> tuple[float, float, float]:
    """Where the whole prediction sits against the truth: the least-squares similarity
    q ↦ a q + b from ``truth`` onto ``pred`` as (turn deg, scale − 1, shift px).

    The turn has the sign of the pose's ``rotation_deg`` (counter-clockwise in (x, y) numbers),
    so it is the predicted body's turn minus the true one; the shift is the distance between
    the two centroids. What :func:`shape_errors` leaves out: a round cell turned about its
    centre, an occluded body shrunk as a whole. NaN for all three with fewer than three usable
    rows (rows with a NaN in either array are left out).

    Examples
    --------
    >>> truth = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.0], [0.0, 5.0]])
    >>> turned = truth @ np.array([[0.0, 1.1], [-1.1, 0.0]]) + [2.0, 0.0]  # +90°, 10 % larger
    >>> [round(v, 9) for v in placement_error(turned, truth)]
    [90.0, 0.1, 6.485560886]
    """
    _, p, t = _usable_complex(pred, truth)
    a = None if p is None else _similarity(t, p)[0]
    if a is None:
        return math.nan, math.nan, math.nan
    return float(np.degrees(np.angle(a))), float(abs(a) - 1.0), float(abs(p.mean() - t.mean()))


def _similarity(source: np.ndarray, target: np.ndarray):
    """(a, source − its mean, target − its mean) of the least-squares similarity q ↦ a q + b
    from ``source`` onto ``target`` (complex x + iy), in closed form about the centroids:
    a = Σ conj(s̃) t̃ / Σ |s̃|²; a is None when the source has no spread."""
    source_centred, target_centred = source - source.mean(), target - target.mean()
    spread = np.vdot(source_centred, source_centred).real
    a = np.vdot(source_centred, target_centred) / spread if spread > 0 else None
    return a, source_centred, target_centred


def _usable_complex(pred, truth):
    """(usable rows (n,), pred and truth of those rows as complex x + iy) after the shape checks
    of :func:`fiducial_errors`; the complex arrays are None with fewer than three usable rows
    (two points fit any similarity exactly)."""
    pred = np.asarray(pred, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    fiducial_errors(pred, truth)                       # the same shape checks
    usable = np.isfinite(pred).all(axis=1) & np.isfinite(truth).all(axis=1)
    if usable.sum() < 3:
        return usable, None, None
    return usable, pred[usable, 0] + 1j * pred[usable, 1], truth[usable, 0] + 1j * truth[usable, 1]


# ----------------------------------------------------------------------------- areas

def _crossing_xs(starts: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """x of every proper crossing between any two of the given segments (self included), each
    crossing once from either segment's side.

    Two segments that cross have midpoints at most the longest segment apart, so only such
    pairs (a k-d tree's ``query_pairs``) are solved, with the same arithmetic as all pairs:
    the same numbers (for dense contours a few pairs a segment instead of all of them)."""
    n = len(starts)
    if n < 2:
        return np.empty(0)
    from scipy.spatial import cKDTree
    longest = float(np.sqrt(np.einsum("ij,ij->i", vectors, vectors).max()))
    extent = np.ptp(starts, axis=0)
    if np.pi * longest ** 2 > float(extent[0] * extent[1]) / 16:   # most pairs would be near
        return _all_crossing_xs(starts, vectors)
    pairs = cKDTree(starts + 0.5 * vectors).query_pairs(longest * (1 + 1e-9) + 1e-9,
                                                        output_type="ndarray")
    if len(pairs) > n * n // 16:       # long segments: nearly all pairs, cheaper in chunks
        return _all_crossing_xs(starts, vectors)
    first = np.concatenate([pairs[:, 0], pairs[:, 1]])
    second = np.concatenate([pairs[:, 1], pairs[:, 0]])
    return _crossings(starts[first], vectors[first], starts[second], vectors[second])


def _crossings(p: np.ndarray, r: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """x of the proper crossings of segments p + t·r and q + u·s (broadcast against each other)."""
    denom = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    qp = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]) / denom
        u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / denom
    # Strict bounds: crossings at segment ends are vertices, already slab boundaries.
    hit = (denom != 0) & (t > 0) & (t < 1) & (u > 0) & (u < 1)
    shape = hit.shape
    return np.broadcast_to(p[..., 0], shape)[hit] + t[hit] * np.broadcast_to(r[..., 0], shape)[hit]


def _all_crossing_xs(starts: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """:func:`_crossing_xs` over every pair of segments, in chunks."""
    n = len(starts)
    rows = max(1, _CHUNK_ELEMENTS // n)
    found = [_crossings(starts[lo:lo + rows, None, :], vectors[lo:lo + rows, None, :],
                        starts[None], vectors[None]) for lo in range(0, n, rows)]
    return np.concatenate(found) if found else np.empty(0)


def overlap_areas(poly_a, poly_b) -> tuple[float, float, float]:
    """Exact areas of region A, region B and A ∩ B (even-odd rule).

    Slabs: cut the plane by vertical lines through every vertex and every edge crossing.
    Inside a slab no two edges cross, so the length of the vertical cut through A, B and
    A ∩ B is a linear function of x, and the midpoint rule integrates it exactly.  Coincident
    edges (a square shifted along its own side) need no special case.
    """
    a = _as_polygon("poly_a", poly_a)
    b = _as_polygon("poly_b", poly_b)
    starts = np.vstack([a, b])
    vectors = np.vstack([_edges(a)[1], _edges(b)[1]])
    is_a = np.arange(len(starts)) < len(a)
    xs = np.unique(np.concatenate([starts[:, 0], _crossing_xs(starts, vectors)]))
    if len(xs) < 2:
        return 0.0, 0.0, 0.0
    mids, widths = 0.5 * (xs[:-1] + xs[1:]), np.diff(xs)
    x0, x1 = starts[:, 0], starts[:, 0] + vectors[:, 0]
    lo_x, hi_x = np.minimum(x0, x1), np.maximum(x0, x1)
    totals = np.zeros(3)
    rows = max(1, _CHUNK_ELEMENTS // len(starts))
    for lo in range(0, len(mids), rows):
        xm = mids[lo:lo + rows, None]
        spans = (lo_x < xm) & (xm < hi_x)               # vertical edges never span a slab
        with np.errstate(divide="ignore", invalid="ignore"):
            y = starts[:, 1] + (xm - x0) / vectors[:, 0] * vectors[:, 1]
        y = np.where(spans, y, np.inf)
        order = np.argsort(y, axis=1, kind="stable")
        y_sorted = np.take_along_axis(y, order, axis=1)
        valid = np.isfinite(y_sorted)
        from_a = is_a[order] & valid
        from_b = ~is_a[order] & valid
        # Parity after each crossing (bottom to top) says whether the gap above it is inside.
        inside_a = np.cumsum(from_a, axis=1)[:, :-1] % 2 == 1
        inside_b = np.cumsum(from_b, axis=1)[:, :-1] % 2 == 1
        gaps = np.diff(np.where(valid, y_sorted, 0.0), axis=1) * valid[:, 1:]
        cut = np.stack([(gaps * inside_a).sum(1), (gaps * inside_b).sum(1),
                        (gaps * (inside_a & inside_b)).sum(1)], axis=1)
        totals += widths[lo:lo + rows] @ cut
    return float(totals[0]), float(totals[1]), float(totals[2])


# ----------------------------------------------------------------------------- distances

def boundary_samples(polygon, spacing: float = DEFAULT_SPACING
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample a closed polygon's boundary at a step of at most ``spacing``.

    Returns ``(midpoints, weights, all_points)``: the midpoints of pieces no longer than
    ``spacing`` with the piece lengths as weights (for arc-length means), and the piece ends
    plus midpoints (for maxima, at most ``spacing / 2`` apart).
    """
    if not spacing > 0:
        raise ValueError(f"spacing must be > 0, got {spacing}")
    starts, vectors = _edges(_as_polygon("polygon", polygon))
    lengths = np.linalg.norm(vectors, axis=1)
    pieces = np.maximum(np.ceil(lengths / spacing).astype(np.int64), 1)
    # Half-piece steps along each edge: even steps are piece ends, odd steps are midpoints.
    halves = 2 * pieces
    edge = np.repeat(np.arange(len(starts)), halves)
    step = np.arange(halves.sum()) - np.repeat(np.cumsum(halves) - halves, halves)
    t = step / halves[edge]
    all_points = starts[edge] + t[:, None] * vectors[edge]
    is_mid = step % 2 == 1
    return all_points[is_mid], (lengths / pieces)[edge[is_mid]], all_points


def distance_to_polygon(points, polygon) -> np.ndarray:
    """Exact distance from each point to the closed polyline (boundary, not region)."""
    return geometry.distance_to_polygon(points, _as_polygon("polygon", polygon))


def _directed(from_polygon: np.ndarray, to_polygon: np.ndarray, spacing: float
              ) -> tuple[float, float]:
    """(arc-length mean, max) of the distance from one boundary to the other."""
    mids, weights, all_points = boundary_samples(from_polygon, spacing)
    d_mid = distance_to_polygon(mids, to_polygon)
    mean = float(np.dot(weights, d_mid) / weights.sum())
    # Midpoints are a subset of all_points; only the piece ends still need a distance.
    ends = all_points[::2]
    return mean, float(max(d_mid.max(), distance_to_polygon(ends, to_polygon).max()))


# ----------------------------------------------------------------------------- summary

def contour_metrics(pred_polygon, truth_polygon, pixel_size: float | None = None, *,
                    spacing: float = DEFAULT_SPACING) -> dict[str, float]:
    """Compare a tracked contour with the true one.

    Returns ``mean_distance`` (mean symmetric contour distance: the average of the two
    directed arc-length means), ``hausdorff`` (max of both directed maxima), ``dice``
    (2|P∩T| / (|P| + |T|) of the enclosed regions), ``area_pred`` and ``area_truth``
    (absolute shoelace areas, px²), plus the directed means ``mean_pred_to_truth`` and
    ``mean_truth_to_pred``.  With ``pixel_size`` (mm/px) also ``mean_distance_mm``,
    ``hausdorff_mm``, ``area_pred_mm2`` and ``area_truth_mm2``.  See the module docstring
    for the accuracy of each.
    """
    pred = _as_polygon("pred_polygon", pred_polygon)
    truth = _as_polygon("truth_polygon", truth_polygon)
    mean_pt, max_pt = _directed(pred, truth, spacing)
    mean_tp, max_tp = _directed(truth, pred, spacing)
    region_pred, region_truth, region_both = overlap_areas(pred, truth)
    total = region_pred + region_truth
    metrics = {
        "mean_distance": 0.5 * (mean_pt + mean_tp),
        "hausdorff": max(max_pt, max_tp),
        "dice": 2.0 * region_both / total if total > 0 else float("nan"),
        "area_pred": abs(polygon_area(pred)),
        "area_truth": abs(polygon_area(truth)),
        "mean_pred_to_truth": mean_pt,
        "mean_truth_to_pred": mean_tp,
    }
    if pixel_size is not None:
        if not pixel_size > 0:
            raise ValueError(f"pixel_size must be > 0 (mm per px), got {pixel_size}")
        metrics.update(mean_distance_mm=metrics["mean_distance"] * pixel_size,
                       hausdorff_mm=metrics["hausdorff"] * pixel_size,
                       area_pred_mm2=metrics["area_pred"] * pixel_size ** 2,
                       area_truth_mm2=metrics["area_truth"] * pixel_size ** 2)
    return metrics
