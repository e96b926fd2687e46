"""A tiny anti-aliased polygon renderer for tracker tests (independent of the tracker's code)."""

from __future__ import annotations

import cv2
import numpy as np

GRIPPER = np.array([[-160, -25], [110, -25], [150, -60], [175, -45], [135, 25], [-160, 25]], float)
GRIPPER_FIDUCIALS = np.array([[-130, 0], [-60, 0], [0, 0], [60, 0], [110, 0], [150, -45]], float)


def render_polygons(polygons, shape=(480, 640), background=200.0, supersample=8, blur=1.0,
                    noise=0.0, rng=None) -> np.ndarray:
    """polygons: list of ((n, 2) xy array, intensity). Pixel centres at integer coordinates."""
    rows, cols = shape
    canvas = np.full((rows * supersample, cols * supersample), background, np.float32)
    shift = 4
    for poly, value in polygons:
        # a big-pixel centre (x) maps to supersample*x + (supersample-1)/2 in the fine grid
        fine = (np.asarray(poly) * supersample + (supersample - 1) / 2.0) * (1 << shift)
        cv2.fillPoly(canvas, [np.round(fine).astype(np.int32)], float(value), lineType=cv2.LINE_8, shift=shift)
    image = cv2.resize(canvas, (cols, rows), interpolation=cv2.INTER_AREA).astype(np.float64)
    if blur > 0:
        image = cv2.GaussianBlur(image, (0, 0), blur)
    if noise > 0:
        image = image + (rng or np.random.default_rng(0)).normal(0, noise, image.shape)
    return np.clip(image, 0, 255)


def densify(poly: np.ndarray, spacing: float = 0.5) -> np.ndarray:
    out = []
    for a, b in zip(poly, np.roll(poly, -1, axis=0)):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing)))
        out.append(a + (b - a) * (np.arange(n) / n)[:, None])
    return np.vstack(out)
