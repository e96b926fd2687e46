"""Canny edges with sub-pixel refinement, and the nearest-edge field the error measures use.

The paper matches template points to Canny edge *pixels* (Eq. 2). Integer pixels bias every
point by up to half a pixel, so each Canny pixel is optionally moved to the peak of the gradient
magnitude along its gradient direction (a parabola through three samples). The nearest edge to
any sub-pixel query point is then found exactly with a KD-tree over the edge points.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from . import fastfit


@dataclass(frozen=True, eq=False)
class EdgeMap:
    pixels: np.ndarray     # (n, 2) int Canny pixels (x, y)
    points: np.ndarray     # (n, 2) float edge positions (sub-pixel when refined)
    normals: np.ndarray    # (n, 2) unit gradient directions (dark → bright)
    magnitude: np.ndarray  # (n,) gradient magnitude at the pixel
    shape: tuple[int, int]  # (rows, cols) of the image

    def __len__(self) -> int:
        return len(self.points)

    def subset(self, keep: np.ndarray) -> EdgeMap:
        """The edges where the boolean mask ``keep`` is set (this map itself when it keeps all)."""
        if keep.all():               # the common case in a band: no copies of five arrays
            return self
        return EdgeMap(self.pixels[keep], self.points[keep], self.normals[keep],
                       self.magnitude[keep], self.shape)


def smoothed_gradients(image: np.ndarray, sigma: float):
    """Gaussian pre-blur (σ px, 0 = none) then 3×3 Sobel derivatives, as float32 (gx, gy)."""
    img = image if image.dtype == np.float32 else image.astype(np.float32)
    if sigma > 0:
        img = gaussian_blur(img, sigma)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
    return gx, gy


def gaussian_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """cv2.GaussianBlur(image, (0, 0), σ) of a float32 image (replicated border), as the
    separable filter it is: cv2.sepFilter2D with GaussianBlur's own kernel (its size
    round(8σ + 1) | 1 for float images) gives the same pixels bit for bit and took 136 µs
    against 210 µs for a 228 × 480 window (σ = 1, OpenCV 5.1; tests/test_speed_band.py checks
    the equality). A single row or column goes to GaussianBlur itself, which treats it apart."""
    if min(image.shape[:2]) < 2:
        return cv2.GaussianBlur(image, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REPLICATE)
    kernel = _gaussian_kernel(float(sigma))
    return cv2.sepFilter2D(image, cv2.CV_32F, kernel, kernel, borderType=cv2.BORDER_REPLICATE)


@functools.lru_cache(maxsize=8)
def _gaussian_kernel(sigma: float) -> np.ndarray:
    """GaussianBlur's 1-D kernel for a float32 image and σ (OpenCV's createGaussianKernels)."""
    return cv2.getGaussianKernel(int(round(8.0 * sigma + 1.0)) | 1, sigma, cv2.CV_32F)


def _bilinear(field: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return _bilinear_many((field,), xy)[0]


def _bilinear_many(fields, xy: np.ndarray) -> list[np.ndarray]:
    """Bilinear samples of several same-shaped fields at the same points (one set of weights)."""
    rows, cols = fields[0].shape
    x = np.clip(xy[:, 0], 0, cols - 1.000001)
    y = np.clip(xy[:, 1], 0, rows - 1.000001)
    x0, y0 = np.floor(x).astype(np.intp), np.floor(y).astype(np.intp)
    fx, fy = x - x0, y - y0
    # flat indices and ndarray.take: the same samples as field[y0, x0] at a fraction of the cost;
    # the four corners' indices and the weights are shared by all fields
    top_left = y0 * cols + x0
    top_right, bottom_left = top_left + 1, top_left + cols
    bottom_right = bottom_left + 1
    left, upper = 1 - fx, 1 - fy         # weights of the left column and the upper row
    samples = []
    for field in fields:
        flat = field.ravel()
        top = flat.take(top_left) * left + flat.take(top_right) * fx
        bottom = flat.take(bottom_left) * left + flat.take(bottom_right) * fx
        samples.append(top * upper + bottom * fy)
    return samples


def detect_edges(image: np.ndarray, low: float, high: float, sigma: float = 1.0,
                 subpixel: bool = True, *, compiled: bool = False) -> EdgeMap:
    """Canny edges of a grey image (any numeric range; thresholds are in Sobel-gradient units).

    ``compiled``: the sub-pixel step by the compiled loop when Numba is there, the same points bit
    for bit (the tracker's choice, ``TrackSettings.compiled``; False does not load Numba)."""
    image = image if image.dtype == np.float32 else image.astype(np.float32)
    gx, gy = smoothed_gradients(image, sigma)
    as_int16 = (lambda g: g.astype(np.int16)) if _gradients_fit_int16(image) else _as_int16
    canny = cv2.Canny(as_int16(gx), as_int16(gy), float(low), float(high), L2gradient=True)
    found = cv2.findNonZero(canny)
    pixels = np.zeros((0, 2), np.int64) if found is None else found.reshape(-1, 2).astype(np.int64)
    if compiled and fastfit.AVAILABLE and len(pixels):
        points, normals, magnitude = _refined_compiled(pixels, gx, gy, subpixel)
    else:
        points, normals, magnitude = _refined(pixels, gx, gy, subpixel)
    return EdgeMap(pixels, points, normals, magnitude, tuple(image.shape[:2]))


def _refined(pixels: np.ndarray, gx: np.ndarray, gy: np.ndarray, subpixel: bool):
    """(points, unit normals, gradient magnitude) of the Canny pixels (n, 2): each pixel moved
    along its gradient to the peak of the magnitude when ``subpixel`` (numpy; the reference of
    :func:`_refined_compiled`)."""
    at = pixels[:, 1] * gx.shape[1] + pixels[:, 0]
    g = np.column_stack([gx.ravel().take(at), gy.ravel().take(at)]).astype(np.float64)
    magnitude = np.hypot(g[:, 0], g[:, 1])
    normals = g / np.maximum(magnitude, 1e-12)[:, None]
    points = pixels.astype(np.float64)
    if subpixel and len(points):
        points = points + _subpixel_offsets(gx, gy, points, normals, magnitude)[:, None] * normals
    return points, normals, magnitude


def _refined_compiled(pixels: np.ndarray, gx: np.ndarray, gy: np.ndarray, subpixel: bool):
    """:func:`_refined` by one compiled loop over the pixels (core/fastfit.py), the same
    arithmetic in the same order per pixel."""
    points = np.empty((len(pixels), 2))
    normals = np.empty((len(pixels), 2))
    magnitude = np.empty(len(pixels))
    _compiled_refine()(pixels, gx, gy, subpixel, points, normals, magnitude)
    return points, normals, magnitude


def _refine_py(pixels, gx, gy, subpixel, points, normals, magnitude):
    """Per pixel, the arithmetic of :func:`_refined` (and of :func:`_subpixel_offsets`,
    :func:`_bilinear_many` for the two samples at ∓ the normal), in the same order."""
    rows, cols = gx.shape
    samples = np.empty(2)
    for k in range(pixels.shape[0]):
        x, y = pixels[k, 0], pixels[k, 1]
        vx, vy = np.float64(gx[y, x]), np.float64(gy[y, x])
        centre = math.hypot(vx, vy)
        nx, ny = vx / max(centre, 1e-12), vy / max(centre, 1e-12)
        magnitude[k] = centre
        normals[k, 0], normals[k, 1] = nx, ny
        offset = 0.0
        if subpixel:
            for side in range(2):                  # behind (−n), ahead (+n)
                step = 2.0 * side - 1.0
                sx = min(max(x + step * nx, 0.0), cols - 1.000001)
                sy = min(max(y + step * ny, 0.0), rows - 1.000001)
                x0, y0 = int(math.floor(sx)), int(math.floor(sy))
                fx, fy = sx - x0, sy - y0
                left, upper = 1 - fx, 1 - fy
                top = np.float64(gx[y0, x0]) * left + np.float64(gx[y0, x0 + 1]) * fx
                bottom = np.float64(gx[y0 + 1, x0]) * left + np.float64(gx[y0 + 1, x0 + 1]) * fx
                along_x = top * upper + bottom * fy
                top = np.float64(gy[y0, x0]) * left + np.float64(gy[y0, x0 + 1]) * fx
                bottom = np.float64(gy[y0 + 1, x0]) * left + np.float64(gy[y0 + 1, x0 + 1]) * fx
                along_y = top * upper + bottom * fy
                samples[side] = math.hypot(along_x, along_y)
            behind, ahead = samples[0], samples[1]
            curvature = behind - 2.0 * centre + ahead
            if curvature < 0:
                offset = min(max(0.5 * (behind - ahead) / curvature, -0.5), 0.5)
        points[k, 0] = x + offset * nx
        points[k, 1] = y + offset * ny


_compiled_refine = fastfit.lazy_jit(_refine_py)


#: px of image kept around a window so that its edges are those of the whole frame: the
#: Gaussian (σ = 1: 4 px radius), Sobel (1), non-maximum suppression (1) and the sub-pixel
#: samples (±1 px along the normal, bilinear) all read pixels within 8 px of an edge pixel.
WINDOW_PAD = 16


def window_pad(sigma: float) -> int:
    """px of image a window needs around the edges it reports, for the Gaussian σ of :func:`detect_edges`.

    An edge pixel is the whole frame's when every pixel its value depends on is blurred as in the
    whole frame: OpenCV's kernel radius for σ (``ksize = round(8σ + 1) | 1`` for float images), one
    px for the Sobel derivative and one for the neighbours non-maximum suppression and the sub-pixel
    step compare. Two more: the sub-pixel point of a pixel up to ½ px outside a region is inside it,
    and one spare. σ = 1 gives 8 px (the 16 of :data:`WINDOW_PAD` cost ~10 % more window).
    Hysteresis is not local (see :func:`detect_edges_in`).
    """
    radius = 0 if sigma <= 0 else (int(round(8.0 * sigma + 1.0)) | 1) // 2
    return radius + 4


def window_box(lo: np.ndarray, hi: np.ndarray, shape: tuple[int, int], pad: float = WINDOW_PAD):
    """The pixel window around a region, clipped to the image.

    Parameters
    ----------
    lo, hi : array_like, (2,)
        Corners (x, y) of the region, image px (inclusive).
    shape : tuple
        (rows, cols) of the image.
    pad : float
        px added on every side (the support :func:`detect_edges_in` needs).

    Returns
    -------
    tuple of int or None
        (x0, y0, x1, y1), end-exclusive, or None when nothing of the window is in the image.
    """
    rows, cols = shape[:2]
    x0, y0 = np.maximum(np.floor(np.asarray(lo, float) - pad).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(np.asarray(hi, float) + pad).astype(int) + 1, [cols, rows])
    if x1 <= x0 or y1 <= y0:
        return None
    return int(x0), int(y0), int(x1), int(y1)


def detect_edges_in(image: np.ndarray, box: tuple[int, int, int, int], low: float, high: float,
                    sigma: float = 1.0, subpixel: bool = True, *, compiled: bool = False) -> EdgeMap:
    """Canny edges of one window of ``image``, in image coordinates.

    Only the window is converted, blurred, differentiated and thresholded, so the cost follows
    the window, not the frame. Blur, Sobel, non-maximum suppression and the sub-pixel step are
    local: edge pixels more than ``WINDOW_PAD`` px (for σ ≤ 2) inside the window are those of
    :func:`detect_edges` on the whole frame. Canny's hysteresis is not strictly local: a weak edge
    chain inside that reaches a strong pixel only through pixels outside the window is dropped
    here; a chain with a strong pixel of its own inside is kept as in the whole frame.

    Parameters
    ----------
    image : ndarray
        Grey frame (rows, cols).
    box : tuple of int
        (x0, y0, x1, y1), end-exclusive, e.g. from :func:`window_box`.
    low, high, sigma, subpixel
        As for :func:`detect_edges`.

    Returns
    -------
    EdgeMap
        Edges of the window with pixels and points in image coordinates and ``shape`` the frame's.
    """
    x0, y0, x1, y1 = box
    local = detect_edges(image[y0:y1, x0:x1], low, high, sigma, subpixel, compiled=compiled)
    origin = np.array([x0, y0])
    return EdgeMap(local.pixels + origin, local.points + origin, local.normals, local.magnitude,
                   tuple(image.shape[:2]))


def _gradients_fit_int16(image: np.ndarray) -> bool:
    """True when the 3×3 Sobel derivatives of the (blurred) float32 image fit int16 for sure.

    |Sobel| ≤ 4·(max − min) of the blurred image, whose range lies within the image's: one
    min/max pass over the image instead of one over each derivative (:func:`_as_int16`).
    """
    low, high, _, _ = cv2.minMaxLoc(image)
    return 4.0 * (high - low) < 32000.0


def _as_int16(gradient: np.ndarray) -> np.ndarray:
    """cv2.Canny on precomputed derivatives needs int16; clip only for >16-bit contrast."""
    low, high, _, _ = cv2.minMaxLoc(gradient)
    if max(-low, high) >= 32767:
        gradient = np.clip(gradient, -32767, 32767)
    return gradient.astype(np.int16)


def _magnitude_at(gx: np.ndarray, gy: np.ndarray, xy: np.ndarray) -> np.ndarray:
    sx, sy = _bilinear_many((gx, gy), xy)
    return np.hypot(sx, sy)


def _subpixel_offsets(gx, gy, points, normals, centre) -> np.ndarray:
    """Offset along the normal of the gradient-magnitude peak (parabola through −1, 0, +1)."""
    # both sides in one sampling pass
    behind, ahead = np.split(_magnitude_at(gx, gy, np.concatenate([points - normals, points + normals])), 2)
    curvature = behind - 2.0 * centre + ahead
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.where(curvature < 0, 0.5 * (behind - ahead) / curvature, 0.0)
    return np.clip(offset, -0.5, 0.5)


_FIELD_IDS = itertools.count()


class NearestEdge:
    """Exact Euclidean nearest edge point for arbitrary (sub-pixel) query points (paper Eq. 2)."""

    token: int   # unique per edge field, so solvers can cache queries safely

    def __init__(self, points: np.ndarray, normals: np.ndarray | None = None):
        self.points = np.asarray(points, dtype=np.float64)
        self.normals = None if normals is None else np.asarray(normals, dtype=np.float64)
        self._tree = cKDTree(self.points) if len(self.points) else None
        self.token = next(_FIELD_IDS)

    @classmethod
    def from_edges(cls, edges: EdgeMap, keep: np.ndarray | None = None) -> NearestEdge:
        if keep is None:
            return cls(edges.points, edges.normals)
        return cls(edges.points[keep], edges.normals[keep])

    def __len__(self) -> int:
        return len(self.points)

    def query(self, xy: np.ndarray):
        """(distances (M,), nearest edge points (M, 2), their normals (M, 2) or None)."""
        dist, index = self._tree.query(xy, k=1)
        normals = None if self.normals is None else self.normals[index]
        return dist, self.points[index], normals

    def nearest(self, xy: np.ndarray):
        """(nearest edge points (M, 2), their normals (M, 2) or None): :meth:`query` without the
        distances, which the fit computes itself from the offsets."""
        _, points, normals = self.query(xy)
        return points, normals


class NearestEdgeGrid(NearestEdge):
    """Nearest edge point by lookup in a distance-transform label map over a region of interest.

    One cv2.distanceTransformWithLabels per frame, then every query is an O(1) array lookup
    instead of a KD-tree search. The label map is computed from pixel centres, so for a sub-pixel
    query it may return an edge point a fraction of a pixel farther than the true nearest one; the
    distance itself is always computed exactly to the returned point. Queries outside (lo, hi)
    are answered at the nearest pixel of its border.

    Parameters
    ----------
    points, normals : ndarray
        Edge points (n, 2), image px, and their unit normals (n, 2) or None.
    lo, hi : ndarray
        (x, y) corners of the region the map answers for, image px.
    first : tuple of ndarray, optional
        (lo, hi) of where queries are expected. The map is then computed at first only over that
        box and the points' own (the transform's cost is its pixel count), and over all of
        (lo, hi) on the first query outside it, with the same answers either way: the chamfer
        distance between two pixels is that of a path inside their bounding box (any detour
        costs more), so as long as the map holds every edge pixel, its labels inside do not
        depend on how far it extends (tests/test_track.py checks this). That needs (lo, hi) to
        hold every point, as the tracker's region does.
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray | None, lo: np.ndarray, hi: np.ndarray,
                 first: tuple[np.ndarray, np.ndarray] | None = None):
        self.points = np.asarray(points, dtype=np.float64)
        self.normals = None if normals is None else np.asarray(normals, dtype=np.float64)
        self._tree = None
        self.token = next(_FIELD_IDS)
        self._lo, self._hi = np.floor(lo).astype(int), np.ceil(hi).astype(int)
        self.grown = first is None          # True once the map covers all of (lo, hi)
        if first is None:
            self._build(self._lo, self._hi)
        else:
            x, y = self.points[:, 0], self.points[:, 1]
            first_lo = np.minimum(np.floor(first[0]).astype(int), [np.floor(x.min()), np.floor(y.min())])
            first_hi = np.maximum(np.ceil(first[1]).astype(int), [np.ceil(x.max()), np.ceil(y.max())])
            self._build(np.maximum(first_lo, self._lo).astype(int), np.minimum(first_hi, self._hi).astype(int))

    def grow(self) -> None:
        """Compute the map over the whole region (lo, hi) from now on (a no-op once grown)."""
        if not self.grown:
            self.grown = True
            self._build(self._lo, self._hi)

    def _build(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """The label map over the integer box [lo, hi] (x, y, inclusive)."""
        self.origin = lo
        self._size = size = hi - lo + 1              # (width, height)
        self._origin_x, self._origin_y, self._width, self._height = (int(v) for v in (*lo, *size))
        seeds = self._pixel_index(self.points)      # the edge points' pixels, flat
        mask = np.full((self._height, self._width), 1, np.uint8)
        mask.ravel()[seeds] = 0
        _, labels = cv2.distanceTransformWithLabels(mask, cv2.DIST_L2, cv2.DIST_MASK_5,
                                                    labelType=cv2.DIST_LABEL_PIXEL)
        self._labels = labels.ravel()
        # Every pixel carries the label of an edge pixel, so the seeds' labels are all there are;
        # label → point goes through a small table at query time instead of a full-grid gather.
        seed_labels = self._labels.take(seeds)
        self._point_of_label = np.zeros(int(seed_labels.max()) + 1, dtype=np.int64)
        self._point_of_label[seed_labels] = np.arange(len(self.points))   # one point per pixel wins

    def _pixel_index(self, xy: np.ndarray) -> np.ndarray:
        """Flat index into the map of the pixel nearest each point (M, 2), clipped to the map."""
        return self._clipped_index(*self._map_pixels(xy))

    def _map_pixels(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(column, row) in the map of the pixel nearest each point (M, 2), not clipped."""
        # per column: (M, 2) integer arithmetic against a (2,) origin is several times slower
        ix = np.rint(xy[:, 0]).astype(np.intp)
        iy = np.rint(xy[:, 1]).astype(np.intp)
        ix -= self._origin_x               # Python ints: numpy scalars cost more in these small steps
        iy -= self._origin_y
        return ix, iy

    def _clipped_index(self, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
        """iy·width + ix for map columns and rows clipped to the map (ix, iy are overwritten)."""
        # np.maximum and np.minimum: half the cost of np.clip here
        np.maximum(ix, 0, out=ix)
        np.minimum(ix, self._width - 1, out=ix)
        np.maximum(iy, 0, out=iy)
        np.minimum(iy, self._height - 1, out=iy)
        iy *= self._width
        iy += ix
        return iy

    def query(self, xy: np.ndarray):
        nearest, normals = self.nearest(xy)
        offset = xy - nearest
        return np.hypot(offset[:, 0], offset[:, 1]), nearest, normals

    def nearest(self, xy: np.ndarray):
        ix, iy = self._map_pixels(xy)
        # a query beyond the first box (as unsigned, a negative index is beyond it too): the map
        # of the whole region from now on
        if not self.grown and (ix.view(np.uintp).max() >= self._width or iy.view(np.uintp).max() >= self._height):
            ix += self._origin_x - int(self._lo[0])
            iy += self._origin_y - int(self._lo[1])
            self.grow()
        # ndarray.take: a fraction of the cost of fancy indexing for these small gathers
        index = self._point_of_label.take(self._labels.take(self._clipped_index(ix, iy)))
        # two gathers rather than one of points and normals side by side: contiguous results make
        # the fit's arithmetic on them faster than the gather costs
        return self.points.take(index, axis=0), None if self.normals is None else self.normals.take(index, axis=0)
