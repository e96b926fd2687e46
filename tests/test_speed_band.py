"""Edges in a window around the predicted template (issue 13): the same edges, the same fit."""

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from bemtrack_cli import build, readers
from bemtrack_cli.config import load_config
from bemtrack_cli.core.edges import (
    WINDOW_PAD,
    detect_edges,
    detect_edges_in,
    gaussian_blur,
    window_box,
    window_pad,
)
from bemtrack_cli.core.track import _band_box, _band_edges, _roi_edges, make_problem, template_xy, track_one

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


@pytest.mark.parametrize("sigma", [0.0, 0.7, 1.0, 2.0, 3.3])
def test_window_pad_holds_the_blur_kernel_radius_plus_four(sigma):
    impulse = np.zeros((81, 81), np.float32)
    impulse[40, 40] = 1.0
    blurred = impulse if sigma == 0 else cv2.GaussianBlur(impulse, (0, 0), sigmaX=sigma, sigmaY=sigma)
    radius = int(np.flatnonzero(blurred[40]).max()) - 40
    assert window_pad(sigma) == radius + 4
    assert window_pad(1.0) == 8


@pytest.mark.parametrize("sigma", [0.5, 1.0, 1.3, 2.0, 3.3])
@pytest.mark.parametrize("shape", [(228, 480), (9, 9), (2, 50), (1, 50), (50, 1)])
def test_gaussian_blur_is_cv2_gaussian_blur(sigma, shape):
    """The separable blur of the edge step gives GaussianBlur's pixels: bit for bit on the
    OpenCV this was measured on, and to float32 rounding on any build (a build whose GaussianBlur
    takes another path, e.g. IPP, may round differently)."""
    image = (np.random.default_rng(3).random(shape) * 255).astype(np.float32)
    want = cv2.GaussianBlur(image, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REPLICATE)
    got = gaussian_blur(image, sigma)
    assert got.dtype == np.float32 and got.shape == image.shape
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)
    if cv2.__version__.startswith("5.1") and min(shape) > 1:
        np.testing.assert_array_equal(got, want)


def _tracker_band(sigma, pad=None):
    """The gripper tracker's settings (σ, band pad) and its template at the start pose."""
    config = load_config(REPO / "configs" / "gripper.yaml")
    model = build.model_for_tracking(config, None)
    settings = dataclasses.replace(build.settings_from_config(config), edge_sigma=sigma, band_pad=pad)
    return settings, template_xy(model, build.init_pose(config), np.zeros(model.n_modes))


def _same_edges(a, b):
    return (np.array_equal(a.pixels, b.pixels) and np.array_equal(a.normals, b.normals)
            and np.allclose(a.points, b.points, rtol=0, atol=1e-12))


@pytest.mark.parametrize("sigma", [0.7, 1.0, 2.0])
def test_band_pad_of_sigma_gives_the_edges_of_a_wide_pad_in_the_region_the_fit_reads(sigma):
    """window_pad(σ) around the tracker's ROI: the ROI's edges (the only ones the fit reads) are
    those of a 48 px pad, on every frame of the three gripper sets."""
    settings, template = _tracker_band(sigma)
    wide = dataclasses.replace(settings, band_pad=48.0)
    for name in ("control", "spurious", "occlusion"):
        for image in _sequence(name):
            edges, _, _ = _band_edges(image, _band_box(template, image.shape, settings), template, settings, None)
            reference, _, _ = _band_edges(image, _band_box(template, image.shape, wide), template, wide, None)
            assert len(edges) > 500 and _same_edges(edges, reference)


@pytest.mark.parametrize("name", ["control", "spurious", "occlusion"])
def test_band_edges_are_the_whole_frames_in_the_region_the_fit_reads(name):
    """With the config's σ = 1 (8 px pad) the ROI's edges of the band are the whole frame's there
    on every frame: no chain the fit sees is cut by hysteresis at the window's border."""
    settings, template = _tracker_band(1.0)
    margin = settings.roi_margin + 1.0
    assert _band_box(template, (480, 640), settings) == window_box(
        template.min(0) - margin, template.max(0) + margin, (480, 640), 8)
    for image in _sequence(name):
        edges, _, _ = _band_edges(image, _band_box(template, image.shape, settings), template, settings, None)
        full = detect_edges(image, settings.edge_low, settings.edge_high, 1.0, True)
        assert _same_edges(edges, full.subset(_roi_edges(full, template, settings.roi_margin + 1.0)))


def test_window_box_is_clipped_to_the_image_and_none_outside_it():
    assert window_box([-50, -50], [10, 20], (100, 200)) == (0, 0, 10 + WINDOW_PAD + 1, 20 + WINDOW_PAD + 1)
    assert window_box([500, 10], [600, 20], (100, 200)) is None


@pytest.mark.slow
@pytest.mark.parametrize(("kind", "samples"), [("none", 5), ("intensity", 5), ("intensity", 30)])
def test_band_tracking_matches_whole_frame_tracking(kind, samples):
    config = load_config(REPO / "configs" / "gripper.yaml",
                         [f"classifier.kind={kind}", f"classifier.samples={samples}"])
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


@pytest.mark.slow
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


def _far_contrast_filter(samples):
    """A keep mask that flips with about any change in the samples farthest from the edge (a
    parity of their sum: a test probe, not a classifier)."""
    from bemtrack_cli.core.edge_samples import sample_along_normals

    def keep(image, edges):
        S_plus, S_minus = sample_along_normals(image, edges.pixels.astype(float), edges.normals, samples)
        return np.floor(S_plus[:, -1] + S_minus[:, -1]) % 2 == 0
    return keep


@pytest.mark.slow
@pytest.mark.parametrize(("pad", "same"), [(None, True), (16.0, False)])
def test_classifier_on_the_window_sees_what_it_sees_on_the_whole_frame(pad, same):
    """Edges next to the ROI's border on a textured frame: the window is padded by the classifier's
    sampling reach (classifier.samples px along the normals), so its keep mask is the whole frame's
    (and with the bare 16 px pad it is not: the test can tell)."""
    from bemtrack_cli.core.track import _band_box, _band_edges

    config = load_config(REPO / "configs" / "gripper.yaml", ["classifier.kind=intensity",
                                                            "classifier.samples=30"])
    model = build.model_for_tracking(config, None)
    settings = build.settings_from_config(config)
    assert settings.band_pad >= 33
    if pad is not None:
        settings = dataclasses.replace(settings, band_pad=pad)
    edge_filter = _far_contrast_filter(config.classifier.samples)
    rng = np.random.default_rng(5)
    image = _sequence("spurious")[2] + rng.normal(0, 15, (480, 640))
    template = template_xy(model, build.init_pose(config), np.zeros(model.n_modes))
    box = _band_box(template, image.shape, settings)
    edges, keep, _ = _band_edges(image, box, template, settings, edge_filter)
    assert len(edges) > 1000 and 0 < keep.sum() < len(edges)
    assert np.array_equal(keep, edge_filter(image, edges)) == same
