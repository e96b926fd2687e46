"""A synthetic cluttered scene for classifier tests, benchmarks and demos: a dark gripper-jaw-like
body on a bright background with blobs and lines of look-alike intensities around it."""

from __future__ import annotations

import numpy as np

from ..core.geometry import distance_to_polygon, points_in_polygon

OBJECT_INTENSITY = 60.0
BACKGROUND_INTENSITY = 200.0


def _jaw_polygon(center_xy: np.ndarray, angle: float, size: float) -> np.ndarray:
    """A gripper-jaw-like counter-clockwise polygon (an L-shaped arm with a tip), in (x, y)."""
    unit = np.array([[-1.0, -0.35], [0.55, -0.35], [0.55, -0.15], [1.0, -0.15], [1.0, 0.12],
                     [0.2, 0.12], [0.2, 0.45], [-1.0, 0.45]])
    c, s = np.cos(angle), np.sin(angle)
    rotation = np.array([[c, -s], [s, c]])
    return center_xy + size * unit @ rotation.T


def _fill(canvas: np.ndarray, polygon_xy: np.ndarray, value: float) -> None:
    import cv2
    shift = 4                                                       # sub-pixel vertices (1/16 px)
    pts = np.round(polygon_xy * (1 << shift)).astype(np.int32)[None]
    cv2.fillPoly(canvas, pts, float(value), lineType=cv2.LINE_AA, shift=shift)


def _blob(rng: np.random.Generator, center_xy: np.ndarray, radius: float) -> np.ndarray:
    """A random star-shaped blob polygon around ``center_xy``."""
    angles = np.sort(rng.uniform(0, 2 * np.pi, 9))
    radii = radius * rng.uniform(0.6, 1.0, angles.size)
    return center_xy + np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)


def _clutter_value(rng: np.random.Generator) -> float:
    """Clutter on the plain background: 20–220 but at least ~15 levels from the object's band.

    The object spans about 50–70 (60 ± 8 ramp ± texture); a blob inside 35–95 on the object's
    own background would be the object as far as any edge-sample classifier can tell.
    """
    while True:
        value = rng.uniform(20.0, 220.0)
        if not 35.0 <= value <= 95.0 and abs(value - BACKGROUND_INTENSITY) > 25.0:
            return value


def _line_clear_of_object(rng: np.random.Generator, boundary: np.ndarray, cols: int, rows: int
                          ) -> tuple[np.ndarray, np.ndarray]:
    """End points of a clutter line that stays off the object; about 30 % end touching it."""
    for _attempt in range(100):
        touching = rng.random() < 0.3
        start = np.array([rng.uniform(0, cols), rng.uniform(0, rows)])
        if touching:
            # End 2 px outside a boundary vertex, pointing away from the object's centroid.
            vertex = boundary[rng.integers(len(boundary))]
            outward = vertex - boundary.mean(axis=0)
            end = vertex + 2.0 * outward / np.hypot(*outward)
        else:
            end = start + rng.uniform(-0.5, 0.5, 2) * np.array([cols, rows])
        along = start + np.linspace(0.0, 1.0, 64)[:, None] * (end - start)
        if touching:
            # Only the last few pixels may come near the object.
            along = along[np.hypot(*(along - end).T) > 6.0]
        clear = (distance_to_polygon(along, boundary) > 4.0) & ~points_in_polygon(along, boundary)
        if clear.all():
            return start, end
    return start, start + 1.0                                       # give up: a dot-sized line


def synthetic_cluttered_scene(rng: np.random.Generator | int, shape: tuple[int, int] = (240, 320),
                              *, n_blobs: int = 10, n_lines: int = 8, n_decoys: int = 3,
                              blur_sigma: float = 1.0, noise_sigma: float = 3.0
                              ) -> tuple[np.ndarray, np.ndarray]:
    """A cluttered frame ``(image uint8 (rows, cols), object_boundary_xy (m, 2))``.

    The object is a dark gripper-jaw polygon (intensity ≈ 60 with a ±8 gradient and mild
    texture) on a light background (200). Clutter: blobs with intensities 20–220 (outside the
    object's band widened to 35–95, and the background's ±25), some drawn under the object so
    they touch it; thin lines (1–3 px, any intensity 40–220) that may end on the object; and ``n_decoys``
    look-alikes — a region of the object's own intensity lying on a different background
    (dark 10–35 or mid 100–125), so only the *pair* of sides differs from the object's edge.
    The frame is blurred (Gaussian ``blur_sigma``) and gets Gaussian noise ``noise_sigma``.
    Clutter touching the object is kept lighter than 150 so it never recreates a decoy's pair.
    """
    import cv2
    rng = np.random.default_rng(rng)
    rows, cols = shape
    canvas = np.full(shape, BACKGROUND_INTENSITY, dtype=np.float32)
    size = 0.28 * min(rows, cols) * rng.uniform(0.9, 1.1)
    center = np.array([cols * rng.uniform(0.42, 0.58), rows * rng.uniform(0.42, 0.58)])
    boundary = _jaw_polygon(center, rng.uniform(-0.4, 0.4), size)
    margin = size * 1.15

    def far_from_object(point: np.ndarray, radius: float) -> bool:
        return np.hypot(*(point - center)) > margin + radius

    # Decoys first (they are background structure): a patch of another background, a 60-region on it.
    for _ in range(n_decoys):
        for _attempt in range(50):
            radius = rng.uniform(0.10, 0.16) * min(rows, cols)
            spot = np.array([rng.uniform(radius, cols - radius), rng.uniform(radius, rows - radius)])
            if far_from_object(spot, radius):
                break
        patch_value = rng.uniform(10.0, 35.0) if rng.random() < 0.5 else rng.uniform(100.0, 125.0)
        patch = _blob(rng, spot, radius)
        _fill(canvas, patch, patch_value)
        # The patch shrunk about its centre stays inside it (star-shaped), so the look-alike
        # never touches the plain background and never has the object's own pair of sides.
        _fill(canvas, spot + 0.5 * (patch - spot), OBJECT_INTENSITY + rng.uniform(-5, 5))

    for index in range(n_blobs):
        radius = rng.uniform(0.04, 0.09) * min(rows, cols)
        touching = index < n_blobs // 3
        if touching:
            # Put it on the object's boundary; the object is drawn on top, so it only touches.
            vertex = boundary[rng.integers(len(boundary))]
            spot = vertex + rng.normal(0.0, 0.3 * radius, 2)
            value = rng.uniform(150.0, 185.0) if rng.random() < 0.5 else rng.uniform(225.0, 245.0)
        else:
            for _attempt in range(50):
                spot = np.array([rng.uniform(0, cols), rng.uniform(0, rows)])
                if far_from_object(spot, radius):
                    break
            value = _clutter_value(rng)
        _fill(canvas, _blob(rng, spot, radius), value)

    # The object: 60 with a gentle linear gradient and low-frequency texture.
    mask = np.zeros(shape, dtype=np.float32)
    _fill(mask, boundary, 1.0)
    yy, xx = np.mgrid[0:rows, 0:cols].astype(np.float32)
    direction = rng.uniform(0, 2 * np.pi)
    ramp = ((xx - center[0]) * np.cos(direction) + (yy - center[1]) * np.sin(direction)) / size
    texture = cv2.GaussianBlur(rng.normal(0.0, 1.0, shape).astype(np.float32), (0, 0), 3.0)
    texture *= 3.0 / max(float(texture.std()), 1e-6)
    object_image = OBJECT_INTENSITY + 8.0 * np.clip(ramp, -1, 1) + texture
    canvas = canvas * (1 - mask) + object_image * mask

    for _ in range(n_lines):
        start, end = _line_clear_of_object(rng, boundary, cols, rows)
        value = rng.uniform(40.0, 220.0)
        width = int(rng.integers(1, 4))
        cv2.line(canvas, tuple(int(v) for v in np.round(start)), tuple(int(v) for v in np.round(end)),
                 float(value), thickness=width, lineType=cv2.LINE_AA)

    canvas = cv2.GaussianBlur(canvas, (0, 0), blur_sigma)
    canvas += rng.normal(0.0, noise_sigma, shape).astype(np.float32)
    return np.clip(np.rint(canvas), 0, 255).astype(np.uint8), boundary
