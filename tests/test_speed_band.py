"""Edges in a window around the predicted template (issue 13): the same edges, the same fit."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from bemtrack_cli import build, readers
from bemtrack_cli.config import load_config
from bemtrack_cli.core.edges import (
    WINDOW_PAD,
    detect_edges,
    detect_edges_in,
    window_box,
)
from bemtrack_cli.core.track import make_problem, template_xy, track_one

REPO = Path(__file__).resolve().parents[1]


def _sequence(name):
    source = readers.open_sequence(REPO / "sample_data" / "gripper" / name)
    return [source.read(i) for i in range(len(source))]


def _inside(points, lo, hi):
    return np.all((points >= lo) & (points <= hi), axis=1)


@pytest.mark.parametrize("name", ["control", "spurious", "occlusion"])
def test_window_edges_equal_whole_frame_edges_inside_the_window(name):
    image = _sequence(name)[3]
    lo, hi = np.array([150.0, 120.0]), np.array([520.0, 330.0])
    full = detect_edges(image, 40, 120, 1.0, True)
    box = window_box(lo, hi, image.shape)
    window = detect_edges_in(image, box, 40, 120, 1.0, True)
    a, b = _inside(full.pixels, lo, hi), _inside(window.pixels, lo, hi)
    assert a.sum() > 500
    assert np.array_equal(full.pixels[a], window.pixels[b])
    # the same sub-pixel step; only the window's origin is added in another order
    np.testing.assert_allclose(full.points[a], window.points[b], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(full.normals[a], window.normals[b])
    assert window.shape == image.shape


def test_window_box_is_clipped_to_the_image_and_none_outside_it():
    assert window_box([-50, -50], [10, 20], (100, 200)) == (0, 0, 10 + WINDOW_PAD + 1, 20 + WINDOW_PAD + 1)
    assert window_box([500, 10], [600, 20], (100, 200)) is None


@pytest.mark.parametrize("kind", ["none", "intensity"])
def test_band_tracking_matches_whole_frame_tracking(kind):
    config = load_config(REPO / "configs" / "gripper.yaml", [f"classifier.kind={kind}"])
    model = build.model_for_tracking(config, None)
    settings = build.settings_from_config(config)
    edge_filter = build.edge_filter_from_config(config, None)
    results = {}
    for band in (True, False):
        chosen = dataclasses.replace(settings, band=band)
        problem = make_problem(model, chosen)
        pose, coeffs, fiducials = build.init_pose(config), np.zeros(model.n_modes), []
        for label, image in enumerate(_sequence("spurious")):
            result = track_one(image, label, model, problem, chosen, pose, coeffs, edge_filter)
            pose, coeffs = result.pose, result.coeffs
            fiducials.append(result.fiducials_xy)
        results[band] = np.array(fiducials)
    np.testing.assert_allclose(results[True], results[False], atol=1e-9)


def test_a_window_that_loses_the_object_falls_back_to_the_whole_frame():
    config = load_config(REPO / "configs" / "gripper.yaml")
    model = build.model_for_tracking(config, None)
    settings = dataclasses.replace(build.settings_from_config(config),
                                   roi_margin=5.0)
    problem = make_problem(model, settings)
    image = _sequence("control")[0]
    # predicted 40 px off: the 5 px window holds no edge of the object, the whole frame does
    start = build.init_pose(config)
    off = dataclasses.replace(start, y=start.y + 40)
    template = template_xy(model, off, np.zeros(model.n_modes))
    assert template.min(axis=0)[1] > 240 - 30
    result = track_one(image, 0, model, problem, settings, off, np.zeros(model.n_modes))
    whole = track_one(image, 0, model, problem, dataclasses.replace(settings, band=False), off,
                      np.zeros(model.n_modes))
    assert result.lost == whole.lost
    np.testing.assert_allclose(result.fiducials_xy, whole.fiducials_xy, atol=1e-9)
