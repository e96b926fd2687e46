"""Which template points an occluder covers, read from the image (beyond the paper).

A template point on the body's boundary has the body's interior on its inner side. Where an
occluder lies over the boundary, the inner side shows the occluder instead, so the band of
samples just inside the contour (``core/polarity.py`` ``band_profiles``) departs from the
interior's level of the first frame. Measured on the previous frame's solution over its own
image, where that solution lies on the body, the test is not confused by this frame's motion
(on the frame being fitted, the template is still where the body was, and a bent beam's tip
samples the background; beam occlusion flagged 336 of 654 points at frame 1 against the
truth's 216, with the previous frame 210).

Only stretches of the outline count: runs shorter than ``min_run`` of the points (a thin fibre
crossing in front of the body) are left to the fit's robust cost, and each run is grown by
``grow`` points on both sides, since the occluder moves on between the two frames.
Arrays in, arrays out: no file access.
"""

from __future__ import annotations

import numpy as np

from .polarity import band_profiles

__all__ = ["COVERED_TOLERANCE", "interior_reference", "covered_points"]

#: Change of the inner band, in units of the first frame's contrast, above which a point counts
#: as covered (``optimizer.occlusion``). Set before measuring, halfway to the synthetic
#: occluders' 0.5 of the contrast (grey 130 between a body at 60 and a background at 200); the
#: round cells' occlusion sets are sensitive to it (README "Forces": 0.15 and 0.40 measured).
COVERED_TOLERANCE = 0.25


def _bands(image: np.ndarray, contour: np.ndarray, n_samples: int, step: float):
    """``band_profiles`` on the part of ``image`` around ``contour`` only: the samples reach
    n_samples·step px from it, so a crop with that margin (+2 px for the interpolation and the
    border) gives the same values (to 1e-4 grey levels) without converting the whole frame to
    float (the sampling itself 0.074 against 0.127 ms for the beam's 654 points on 640×480)."""
    contour = np.asarray(contour, dtype=np.float64)
    image = np.asarray(image)
    margin = n_samples * step + 2.0
    lo = np.maximum(np.floor(contour.min(axis=0) - margin).astype(int), 0)
    hi = np.minimum(np.ceil(contour.max(axis=0) + margin).astype(int) + 1, image.shape[1::-1])
    if np.any(hi <= lo):                 # the contour lies off the image: sample it whole
        lo, hi = np.zeros(2, int), np.array(image.shape[1::-1])
    crop = image[lo[1]:hi[1], lo[0]:hi[0]]
    crop = crop.astype(np.float32) if crop.ndim == 2 else crop.mean(axis=2, dtype=np.float32)
    return band_profiles(crop, contour - lo, n_samples, step)


def interior_reference(image: np.ndarray, contour: np.ndarray, n_samples: int = 4,
                       step: float = 1.0) -> tuple[float, float]:
    """(level, contrast): the median of the inner band along ``contour`` on ``image`` and its
    absolute difference from the outer band's median, the scale :func:`covered_points` uses.

    Examples
    --------
    >>> image = np.full((60, 60), 200.0)
    >>> image[20:40, 20:40] = 60.0
    >>> square = np.array([[20, 20], [40, 20], [40, 40], [20, 40]], float) - 0.5
    >>> edge = np.vstack([a + np.linspace(0, 1, 20, endpoint=False)[:, None] * (b - a)
    ...                   for a, b in zip(square, np.roll(square, -1, axis=0))])
    >>> level, contrast = interior_reference(image, edge)
    >>> float(level), float(contrast)
    (60.0, 140.0)
    """
    inside, outside = _bands(image, contour, n_samples, step)
    level = float(np.median(inside))
    return level, abs(level - float(np.median(outside)))


def covered_points(image: np.ndarray, contour: np.ndarray, reference: tuple[float, float],
                   tolerance: float = COVERED_TOLERANCE, min_run: float = 0.05, grow: int = 4,
                   n_samples: int = 4, step: float = 1.0) -> np.ndarray:
    """(M,) bool: the points of the closed ``contour`` whose inner band on ``image`` is more than
    ``tolerance`` × contrast away from the reference level, in runs of at least ``min_run`` of the
    points, each grown by ``grow`` points; all False when the reference has no contrast."""
    contour = np.asarray(contour, dtype=np.float64)
    level, contrast = reference
    if not contrast > 0 or len(contour) < 3:
        return np.zeros(len(contour), dtype=bool)
    inside, _ = _bands(image, contour, n_samples, step)
    off = np.abs(inside - level) > tolerance * contrast
    return _grown(_long_runs(off, int(np.ceil(min_run * len(off)))), grow)


def _long_runs(mask: np.ndarray, min_length: int) -> np.ndarray:
    """``mask`` with its circular runs of True shorter than ``min_length`` cleared."""
    if mask.all() or not mask.any():
        return mask.copy()
    start = int(np.flatnonzero(~mask)[0])          # roll so that no run wraps around the end
    rolled = np.roll(mask, -start)
    edges = np.diff(np.concatenate([[0], rolled.astype(np.int8), [0]]))
    begins, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    kept = np.zeros_like(rolled)
    for begin, end in zip(begins, ends):
        if end - begin >= min_length:
            kept[begin:end] = True
    return np.roll(kept, start)


def _grown(mask: np.ndarray, by: int) -> np.ndarray:
    """``mask`` dilated by ``by`` points along the closed contour."""
    if by <= 0 or not mask.any() or mask.all():
        return mask.copy()
    if 2 * by + 1 >= len(mask):
        return np.ones_like(mask)
    wrapped = np.concatenate([mask[-by:], mask, mask[:by]]).astype(np.int32)
    return np.convolve(wrapped, np.ones(2 * by + 1, np.int32), mode="valid") > 0
