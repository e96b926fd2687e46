"""Dense optical flow between consecutive frames, sampled at template points (motion targets).

Edges say where a boundary is in each frame; they do not say which boundary point is which, and
where the imaged edge and the boundary a person means differ from frame to frame (a trabeculated
endocardium, partial volume at an apical slice) edge tracking follows the edge. The intensity
pattern around the boundary moves with the tissue: Farnebäck's polynomial-expansion flow from the
previous frame to this one, sampled at the previous solution's template points, gives each point
a target that the fit pulls it towards (weight ``error.flow_weight``), with the edges and the
elastic model still in charge. Pure: arrays in, arrays out.
"""

from __future__ import annotations

import cv2
import numpy as np

CROP_MARGIN = 24      # px of image kept around the points (flow support, pyramid levels)


def _common_uint8(previous: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both frames on one 8-bit scale (the previous frame's 0.5–99.5 percentiles), so that a
    brightness change between frames stays a brightness change."""
    lo, hi = np.percentile(previous, [0.5, 99.5])
    span = max(float(hi - lo), 1e-6)

    def to_uint8(image):
        return np.clip((np.asarray(image, np.float64) - lo) * (255.0 / span), 0, 255).astype(np.uint8)
    return to_uint8(previous), to_uint8(current)


def _grey(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    return image.mean(axis=2) if image.ndim == 3 else image


def flow_at(previous: np.ndarray, current: np.ndarray, points: np.ndarray, window: int = 5,
            levels: int = 3) -> np.ndarray:
    """Displacement (M, 2) px of each point (x, y, pixel-centre coordinates) from ``previous`` to
    ``current``: Farnebäck flow on a crop around the points, bilinear at the points."""
    previous, current = _grey(previous), _grey(current)
    if previous.shape != current.shape:
        raise ValueError(f"frames differ in size: {previous.shape} vs {current.shape}")
    points = np.asarray(points, dtype=np.float64)
    height, width = previous.shape
    x0, y0 = np.maximum(np.floor(points.min(axis=0)).astype(int) - CROP_MARGIN, 0)
    x1, y1 = np.minimum(np.ceil(points.max(axis=0)).astype(int) + CROP_MARGIN + 1, [width, height])
    if x1 - x0 < 8 or y1 - y0 < 8:                  # points outside the frame: no motion known
        return np.zeros_like(points)
    a, b = _common_uint8(previous[y0:y1, x0:x1], current[y0:y1, x0:x1])
    flow = cv2.calcOpticalFlowFarneback(a, b, None, 0.5, levels, int(window), 5, 5, 1.1, 0)
    local = (points - [x0, y0]).astype(np.float32)
    fx = cv2.remap(flow[..., 0], local[:, 0], local[:, 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    fy = cv2.remap(flow[..., 1], local[:, 0], local[:, 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.column_stack([fx.ravel(), fy.ravel()]).astype(np.float64)
