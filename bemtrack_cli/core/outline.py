"""Template outlines from what users have: masks, label images and dense traced point lists.

A traced outline (the boundary pixels of a mask, an ImageJ wand or freehand ROI) is a pixel
staircase: every step turns by 45 or 90 degrees, so the mesher would take each step for a corner.
:func:`simplify_outline` turns it into the corner/arc structure the mesh needs: a polygon whose
true corners are single vertices (turning by more than the corner angle) and whose smooth parts
are densely sampled with small turning at every vertex.

Method (measured in ``tests/test_outline.py``):

1. resample the closed outline uniformly by arc length (``step`` px);
2. smooth it with a periodic Gaussian of ``smoothing`` px (removes the staircase);
3. find corners by the turning angle between chords ``window`` px long on either side; a corner
   keeps (nearly) its angle when the window doubles, an arc of curvature doubles it, so a vertex is
   a corner only where the turning exceeds ``corner_angle_deg`` at both the full and the half
   window and grows by less than half from the half to the full window;
4. put each corner where the straight lines fitted to the smoothed outline on its two sides meet
   (smoothing rounds corners; the intersection restores them) and drop the rounded points next to
   it;
5. for a mask outline (boundary-pixel centres, which lie 0.35–0.5 px inside the object's edge),
   move the smoothed outline out by that inset for each edge direction, then offset the polygon
   so its area equals the mask's pixel count.

Measured (``tests/test_outline.py``, masks rasterised from known outlines): mean distance to the
true outline 0.02 px for the gripper jaw (6 corners found), 0.06 px for a rotated rectangle,
0.09–0.13 px for ellipses 16–60 px across, against 0.43–0.47 px for the boundary-pixel chain.

Points are ``(n, 2)`` float64 ``(x, y)`` with pixel centres at integers; masks are ``[row, col]``.
No file access here (see :mod:`bemtrack_cli.readers`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d

from .geometry import signed_area, turning_angles_deg

__all__ = ["MaskObjects", "mask_objects", "outline_of_mask", "simplify_outline",
           "resample_closed", "windowed_turning_deg"]


@dataclass(frozen=True)
class MaskObjects:
    """The separate objects of a binary mask: count, pixel areas and outer outlines."""

    count: int
    areas: np.ndarray                   # (count,) pixels per object
    outlines: list[np.ndarray]          # outer boundary-pixel centres, (n, 2) (x, y), counter-clockwise


def mask_objects(mask: np.ndarray) -> MaskObjects:
    """Split a binary mask into 8-connected objects and trace each one's outer boundary.

    Parameters
    ----------
    mask : (rows, cols) array
        Non-zero = object.

    Returns
    -------
    MaskObjects
        Objects in order of decreasing area; each outline is the chain of boundary-pixel centres
        (``cv2.findContours``, no approximation), counter-clockwise in (x, y) numbers.
    """
    binary = (np.asarray(mask) != 0).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA].astype(np.int64)
    order = np.argsort(-areas, kind="stable")
    outlines = []
    for index in order:
        single = (labels == index + 1).astype(np.uint8)
        contours, _ = cv2.findContours(single, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        chain = max(contours, key=len).reshape(-1, 2).astype(np.float64)
        if len(chain) >= 3 and signed_area(chain) < 0:
            chain = chain[::-1].copy()
        outlines.append(chain)
    return MaskObjects(count=int(count - 1), areas=areas[order], outlines=outlines)


def resample_closed(points: np.ndarray, step: float) -> np.ndarray:
    """Points spaced ``step`` px apart (as near as an integer count allows) along a closed polyline."""
    points = np.asarray(points, dtype=np.float64)
    closed = np.vstack([points, points[:1]])
    lengths = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(lengths)])
    count = max(int(round(s[-1] / step)), 8)
    targets = np.arange(count) * (s[-1] / count)
    return np.column_stack([np.interp(targets, s, closed[:, 0]), np.interp(targets, s, closed[:, 1])])


def windowed_turning_deg(points: np.ndarray, k: int) -> np.ndarray:
    """Turning angle at each point of a uniformly sampled closed curve between the chords to the
    points ``k`` samples before and after it, in degrees (0 = straight on)."""
    before = points - np.roll(points, k, axis=0)
    after = np.roll(points, -k, axis=0) - points
    cross = before[:, 0] * after[:, 1] - before[:, 1] * after[:, 0]
    dot = np.einsum("ij,ij->i", before, after)
    return np.degrees(np.abs(np.arctan2(cross, dot)))


def _corner_samples(smooth: np.ndarray, k: int, corner_angle_deg: float) -> np.ndarray:
    """Sample indices of the corners of a smoothed, uniformly sampled closed curve."""
    full = windowed_turning_deg(smooth, k)
    half = windowed_turning_deg(smooth, max(k // 2, 1))
    # A corner turns as much at half the window as at the full one; an arc turns half as much.
    candidate = (full > corner_angle_deg) & (half > 0.5 * corner_angle_deg) & (full < 1.5 * half)
    # one corner per peak: the largest full-window turning within +-k samples
    n = len(smooth)
    offsets = np.arange(-k, k + 1)
    neighbourhood = full[(np.arange(n)[:, None] + offsets[None, :]) % n]
    peak = full >= neighbourhood.max(axis=1)
    found = np.flatnonzero(candidate & peak)
    # a flat-topped peak yields several neighbours: keep the strongest of each within +-k
    kept: list[int] = []
    for index in found[np.argsort(-full[found], kind="stable")]:
        if all(min(abs(index - other), n - abs(index - other)) > k for other in kept):
            kept.append(int(index))
    found = np.array(sorted(kept), dtype=int)
    return found


def _fit_line(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and unit direction of the total-least-squares line through ``points``."""
    centre = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centre, full_matrices=False)
    return centre, vt[0]


def _intersect(p: np.ndarray, u: np.ndarray, q: np.ndarray, v: np.ndarray) -> np.ndarray | None:
    """Where the lines p + a u and q + b v meet, or None when they are (nearly) parallel."""
    matrix = np.column_stack([u, -v])
    if abs(np.linalg.det(matrix)) < 1e-6:
        return None
    a, _ = np.linalg.solve(matrix, q - p)
    return p + a * u


def _miter_offsets(polygon: np.ndarray) -> np.ndarray:
    """Per-vertex displacement moving every edge of a counter-clockwise polygon 1 px outwards."""
    incoming = polygon - np.roll(polygon, 1, axis=0)
    outgoing = np.roll(polygon, -1, axis=0) - polygon
    n_in = np.column_stack([incoming[:, 1], -incoming[:, 0]]) / np.linalg.norm(incoming, axis=1)[:, None]
    n_out = np.column_stack([outgoing[:, 1], -outgoing[:, 0]]) / np.linalg.norm(outgoing, axis=1)[:, None]
    cosine = np.einsum("ij,ij->i", n_in, n_out)
    return (n_in + n_out) / np.maximum(1.0 + cosine, 0.2)[:, None]   # capped for very sharp spikes


def simplify_outline(points: np.ndarray, *, corner_angle_deg: float = 30.0, smoothing: float = 1.5,
                     window: float = 6.0, step: float = 0.5, spacing: float = 2.0,
                     pixel_centres: bool = False,
                     area: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A traced (staircase or noisy) closed outline as a polygon of true corners and smooth arcs.

    Parameters
    ----------
    points : (n, 2) array
        Closed outline, (x, y), any orientation, at most a few px between points.
    corner_angle_deg : float
        Corners turn by more than this over ``window`` (the mesher's ``template.corner_angle_deg``).
    smoothing : float
        Gaussian sigma along the outline, px; 1–2 px removes a pixel staircase.
    window : float
        Chord length, px, over which corners are measured and next to which rounded points are
        replaced by the corner.
    step : float
        Resampling step of the working outline, px.
    spacing : float
        Vertex spacing of the returned arcs, px.
    pixel_centres : bool
        The outline runs through the centres of a mask's boundary pixels (``mask_objects``): move
        it out onto the object's edge by the mean inset of such centres for each edge direction.
    area : float, optional
        The object's true area (a mask's pixel count); the result is then offset along its
        normals to enclose exactly that (the residual after ``pixel_centres``). Leave both out
        for outlines that already lie on the object's edge (ImageJ traced ROIs, drawn polygons).

    Returns
    -------
    polygon : (m, 2) float64
        Counter-clockwise polygon; every vertex that is not a corner turns by less than the
        corner angle.
    corner : (m,) bool
        Which vertices are corners.
    """
    points = np.asarray(points, dtype=np.float64)
    if signed_area(points) < 0:
        points = points[::-1]
    dense = resample_closed(points, step)
    smooth = gaussian_filter1d(dense, sigma=smoothing / step, axis=0, mode="wrap")
    if pixel_centres:
        smooth = smooth + _pixel_centre_offsets(smooth)
    k = max(int(round(window / step)), 2)
    corners = _corner_samples(smooth, k, corner_angle_deg)
    polygon, corner = _assemble(smooth, corners, k, step, spacing)
    # Tight curves sampled every `spacing` px would turn like corners: sample them more densely
    # until every other vertex turns by less than half the corner angle.
    while spacing > step and max_turning_deg(polygon, corner) > 0.5 * corner_angle_deg:
        spacing = max(spacing / 2, step)
        polygon, corner = _assemble(smooth, corners, k, step, spacing)
    if area is not None and len(polygon) >= 3:
        polygon = _offset_to_area(polygon, area)
    return polygon, corner


def _assemble(smooth: np.ndarray, corners: np.ndarray, k: int, step: float,
              spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Corners (line intersections) joined by the smoothed arcs between them."""
    n = len(smooth)
    every = max(int(round(spacing / step)), 1)
    if len(corners) == 0:
        arc = smooth[::every]
        return arc, np.zeros(len(arc), dtype=bool)
    pieces, flags = [], []
    count = len(corners)
    for j in range(count):
        start, end = corners[j], corners[(j + 1) % count]
        span = (end - start) % n or n
        index = (start + np.arange(span)) % n
        pieces.append([_corner_point(smooth, start, k, corners)])
        flags.append([True])
        # points within k samples of either corner are rounded by the smoothing: leave them out
        inner = index[k:span - k + 1][::every] if span > 2 * k else index[:0]
        pieces.append(smooth[inner])
        flags.append(np.zeros(len(inner), dtype=bool))
    return np.vstack(pieces), np.concatenate(flags)


def _corner_point(smooth: np.ndarray, at: int, k: int, corners: np.ndarray) -> np.ndarray:
    """The corner at sample ``at``: where lines fitted to its two sides meet (from k to 3k samples
    away, but not past the neighbouring corners)."""
    n = len(smooth)
    gaps = np.sort((corners - at) % n)
    ahead = gaps[1] if len(gaps) > 1 else n
    behind = n - gaps[-1] if len(gaps) > 1 else n
    reach_ahead = max(min(3 * k, ahead - k), k + 2)
    reach_behind = max(min(3 * k, behind - k), k + 2)
    after = smooth[(at + np.arange(k, reach_ahead)) % n]
    before = smooth[(at - np.arange(k, reach_behind)) % n]
    p, u = _fit_line(before)
    q, v = _fit_line(after)
    meet = _intersect(p, u, q, v)
    if meet is None or np.linalg.norm(meet - smooth[at]) > 2 * k:
        return smooth[at].copy()
    return meet


def _pixel_centre_offsets(curve: np.ndarray) -> np.ndarray:
    """How far the boundary-pixel centres of a binary mask lie inside the object's edge, as a
    displacement along the outward normal of a smoothed counter-clockwise outline.

    For an edge with unit normal n, an inside pixel is a boundary pixel (it has an outside
    4-neighbour) when its centre is within max(|n_x|, |n_y|) of the edge, and those centres are
    spread evenly over that distance: on average max(|n_x|, |n_y|) / 2 inside (0.5 px for an edge
    along the pixel grid, 0.35 px at 45 degrees).
    """
    tangent = np.roll(curve, -1, axis=0) - np.roll(curve, 1, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1), 1e-12)[:, None]
    normal = np.column_stack([tangent[:, 1], -tangent[:, 0]])      # outward for counter-clockwise
    return normal * (0.5 * np.abs(normal).max(axis=1))[:, None]


def _offset_to_area(polygon: np.ndarray, area: float) -> np.ndarray:
    """Move the edges of a counter-clockwise polygon along their normals until it encloses
    ``area`` (two Newton steps on area(d) ≈ A + L d)."""
    miter = _miter_offsets(polygon)
    result = polygon
    for _ in range(2):
        perimeter = float(np.linalg.norm(np.roll(result, -1, axis=0) - result, axis=1).sum())
        distance = (area - signed_area(result)) / max(perimeter, 1e-12)
        result = result + distance * miter
    return result


def outline_of_mask(mask: np.ndarray, *, corner_angle_deg: float = 30.0,
                    smoothing: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """The simplified outline of the single object of a binary mask (see :func:`simplify_outline`).

    Raises ValueError when the mask holds no object or more than one (callers name the file)."""
    objects = mask_objects(mask)
    if objects.count != 1:
        raise ValueError(f"the mask holds {objects.count} objects, expected 1")
    return simplify_outline(objects.outlines[0], corner_angle_deg=corner_angle_deg,
                            smoothing=smoothing, pixel_centres=True, area=float(objects.areas[0]))


def max_turning_deg(polygon: np.ndarray, corner: np.ndarray) -> float:
    """Largest turning angle at a vertex that is not a corner (what the mesher would see)."""
    angles = turning_angles_deg(polygon)
    return float(angles[~corner].max()) if (~corner).any() else 0.0
