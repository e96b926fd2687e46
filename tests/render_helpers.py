"""Test scenes for the tracker: the gripper jaw rendered with the generator's exact area renderer."""

from __future__ import annotations

import numpy as np

from bemtrack_cli.synth.sequences import render

GRIPPER = np.array([[-160, -25], [110, -25], [150, -60], [175, -45], [135, 25], [-160, 25]], float)
GRIPPER_FIDUCIALS = np.array([[-130, 0], [-60, 0], [0, 0], [60, 0], [110, 0], [150, -45]], float)


def render_scene(polygons, shape=(480, 640), noise=0.0, seed=0) -> np.ndarray:
    """polygons: list of ((n, 2) xy, grey); anti-aliased, blurred (σ 1 px), optional noise."""
    rng = np.random.default_rng(seed)
    return render(polygons, shape=shape, blur=1.0, noise=noise, rng=rng).astype(np.float64)
