"""Tests for bemtrack_cli.core.occlusion (covered template points read from the image) and for how
the tracker and the per-frame hold use them (core/track.py Tracker.covered, core/prior.py
FrameHold.observed_weights)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bemtrack_cli.config import load_config
from bemtrack_cli.core.occlusion import _grown, _long_runs, covered_points, interior_reference
from bemtrack_cli.errors import ConfigError

REPO = Path(__file__).resolve().parent.parent
BLOCK = REPO / "configs" / "block.yaml"

BODY, BACKGROUND, OCCLUDER = 60.0, 200.0, 130.0     # the synthetic sets' greys


def dense_square(lo: float, hi: float, per_side: int = 50) -> np.ndarray:
    """A closed square outline, ``per_side`` points a side, counter-clockwise in the image."""
    corners = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]])
    t = np.linspace(0.0, 1.0, per_side, endpoint=False)[:, None]
    return np.vstack([a + t * (b - a) for a, b in zip(corners, np.roll(corners, -1, axis=0))])


def scene(occluder_right: float | None = None, line_x: float | None = None) -> np.ndarray:
    """A dark square body (px 40..160) on a bright background, with an occluder covering x <
    ``occluder_right`` and/or a 3 px line of the occluder's grey crossing it at ``line_x``."""
    image = np.full((200, 200), BACKGROUND)
    image[40:160, 40:160] = BODY
    if occluder_right is not None:
        image[:, : int(occluder_right)] = OCCLUDER
    if line_x is not None:
        image[:, int(line_x) - 1: int(line_x) + 2] = OCCLUDER
    return image


OUTLINE = dense_square(39.5, 159.5)           # on the body's edge (pixel centres at integers)


def test_the_reference_is_the_first_frame_interior_and_its_contrast():
    level, contrast = interior_reference(scene(), OUTLINE)
    assert level == pytest.approx(BODY) and contrast == pytest.approx(BACKGROUND - BODY)


def test_an_occluder_over_a_third_of_the_body_covers_the_points_under_it():
    reference = interior_reference(scene(), OUTLINE)
    covered = covered_points(scene(occluder_right=80.0), OUTLINE, reference, grow=0)
    x = OUTLINE[:, 0]
    # every point whose inner band lies under the occluder, none well clear of its edge
    assert covered[x < 76.0].all()
    assert not covered[x > 84.0].any()
    grown = covered_points(scene(occluder_right=80.0), OUTLINE, reference, grow=4)
    # one run (top face end, left face, bottom face end, across the outline's start), 4 more
    # points at each of its ends
    assert grown.sum() == covered.sum() + 2 * 4
    assert not covered_points(scene(), OUTLINE, reference).any()     # nothing over it: nothing


def test_a_thin_line_across_the_body_is_left_to_the_fit():
    reference = interior_reference(scene(), OUTLINE)
    image = scene(line_x=100.0)
    assert not covered_points(image, OUTLINE, reference).any()        # runs < 5 % of the points
    short = covered_points(image, OUTLINE, reference, min_run=0.0, grow=0)
    assert 0 < short.sum() <= 12 and (np.abs(OUTLINE[short, 0] - 100.0) <= 4.0).all()


def test_no_contrast_means_no_test():
    flat = np.full((200, 200), BODY)
    assert not covered_points(scene(occluder_right=80.0), OUTLINE, (BODY, 0.0)).any()
    assert interior_reference(flat, OUTLINE)[1] == 0.0


def test_runs_and_growth_wrap_around_the_closed_contour():
    mask = np.zeros(20, bool)
    mask[[18, 19, 0, 1]] = True                 # one run of 4 across the end
    mask[9] = True                              # one run of 1
    np.testing.assert_array_equal(np.flatnonzero(_long_runs(mask, 3)), [0, 1, 18, 19])
    np.testing.assert_array_equal(np.flatnonzero(_grown(_long_runs(mask, 3), 2)),
                                  [0, 1, 2, 3, 16, 17, 18, 19])
    assert _long_runs(np.ones(5, bool), 9).all()          # the whole outline is one run
    assert not _long_runs(np.zeros(5, bool), 1).any()


def test_occlusion_is_a_config_key_checked_like_the_others():
    from bemtrack_cli.build import settings_from_config
    settings = settings_from_config(load_config(BLOCK))
    assert settings.occlusion == 0.25
    assert settings.contact_elements == tuple(range(12))  # loads.contact [[0, 1]]: the top face
    assert settings_from_config(load_config(BLOCK, ["loads.contact=null"])).contact_elements == ()
    assert settings_from_config(load_config(BLOCK, ["optimizer.prior=energy"])).contact_elements is None
    with pytest.raises(ConfigError) as info:
        load_config(BLOCK, ["optimizer.occlusion=1.5"])
    assert any(p.startswith("optimizer.occlusion:") for p in info.value.problems), info.value.problems


def _block_tracker(*overrides):
    import bemtrack_cli as bt
    from bemtrack_cli import build
    from bemtrack_cli.core.track import Tracker
    config = bt.load_config(BLOCK, list(overrides))
    model = build.model_for_tracking(config, None)
    return Tracker(model, build.settings_from_config(config), build.init_pose(config))


def test_the_tracker_tests_for_cover_only_with_the_hold():
    template_image = np.full((480, 640), BACKGROUND)
    template_image[185:295, 240:400] = BODY       # the block at its init pose (160 x 110 px)
    covered_image = template_image.copy()
    covered_image[:, :300] = OCCLUDER
    tracker = _block_tracker()
    template = tracker.template()
    covered = tracker.covered(covered_image, template)         # frame 0: its own image
    assert covered is not None and covered[template[:, 0] < 296].all()
    assert not covered[template[:, 0] > 310].any()
    for off in ("optimizer.hold=0", "optimizer.occlusion=0"):
        assert _block_tracker(off).covered(covered_image, template) is None


def test_the_hold_counts_covered_points_only_where_loads_may_act():
    """Covered points off loads.contact leave O (their part follows from the visible loads);
    covered points on it stay in O with visibility 0 (held)."""
    from types import SimpleNamespace

    from bemtrack_cli.core.prior import FrameHold
    hold = FrameHold.__new__(FrameHold)
    hold.contact_points = np.array([True, True, False, False])
    fitted, full = np.array([1.0, 1.0, 0.0, 1.0]), np.ones(4)
    off_contact = SimpleNamespace(covered=np.array([False, False, True, False]),
                                  point_weights=fitted, full_weights=full)
    assert hold.observed_weights(off_contact) is fitted
    on_contact = SimpleNamespace(covered=np.array([False, True, True, False]),
                                 point_weights=np.array([1.0, 0.0, 0.0, 1.0]), full_weights=full)
    assert hold.observed_weights(on_contact) is full
    none = SimpleNamespace(covered=None, point_weights=fitted, full_weights=None)
    assert hold.observed_weights(none) is fitted


def test_the_scale_is_held_with_the_stiffness_of_the_points_that_do_not_see_it():
    """|F_sᵀ Δz|² = Σ_i (1 − v_i) J_i1² Δz_1²: only the scale column, only the unseen share."""
    from bemtrack_cli.core.prior import FrameHold
    hold = FrameHold.__new__(FrameHold)
    hold.columns = np.arange(6)
    rng = np.random.default_rng(5)
    J = rng.normal(size=(9, 6))
    visibility = np.array([1.0, 1.0, 0.0, 0.0, 0.5, 1.0, 0.2, 1.0, 1.0])
    F = hold.scale_factor(J, visibility)
    for dz in rng.normal(size=(3, 6)):
        want = float(np.sum((1.0 - visibility) * J[:, 1] ** 2)) * dz[1] ** 2
        assert float(np.sum((F.T @ dz) ** 2)) == pytest.approx(want, rel=1e-12)
    assert not hold.scale_factor(J, np.ones(9)).any()              # all seen: nothing held


def test_an_interior_that_changed_as_a_whole_covers_nothing():
    """A lighting drift or bleaching moves the whole interior off the first frame's level: the
    test then reports nothing rather than leave the fit without points."""
    template_image = np.full((480, 640), BACKGROUND)
    template_image[185:295, 240:400] = BODY
    tracker = _block_tracker()
    template = tracker.template()
    assert tracker.covered(template_image, template) is None       # frame 0 teaches the level
    brighter = template_image.copy()
    brighter[185:295, 240:400] = BODY + 0.5 * (BACKGROUND - BODY)   # every point's band moves
    assert covered_points(brighter, template, tracker._interior).all()
    assert tracker.covered(brighter, template) is None


def test_after_a_frame_with_every_point_seen_the_next_test_is_skipped():
    """The test reads the last frame; a fit that saw every point there and had none covered
    leaves nothing to find, so the next frame skips it (its cost on the control sets)."""
    import cv2
    image = np.full((480, 640), BACKGROUND)
    image[185:295, 240:400] = BODY
    image = cv2.GaussianBlur(image, (0, 0), 1.0)          # a blurred edge, as the sets draw it
    tracker = _block_tracker()
    result = tracker.step(0, image)
    assert not result.lost and tracker.problem.frame_prior.saw_hidden is False
    covered_image = image.copy()
    covered_image[:, :300] = OCCLUDER
    tracker.previous_image = covered_image     # the test reads the kept solution's own image
    assert tracker.covered(covered_image, tracker.template()) is None        # skipped
    tracker._look_for_cover = True
    assert tracker.covered(covered_image, tracker.template()) is not None    # would find it


def test_under_an_occluder_the_weak_directions_pose_part_is_held_at_the_threshold_stiffness():
    """|F_pᵀ Δz|² = τ μ_max Σ_j (v_j,poseᵀ Δz_pose)² over the weak eigenvectors v_j of O; the
    mode parts are left to the weak-direction energy."""
    from bemtrack_cli.core.prior import FrameHold
    hold = FrameHold.__new__(FrameHold)
    hold.columns, hold.weak_threshold = np.arange(7), 3e-4
    rng = np.random.default_rng(9)
    V, _ = np.linalg.qr(rng.normal(size=(7, 7)))
    mu = np.array([1e-9, 2e-5, 1e-4, 5e-2, 0.3, 0.7, 1.0])       # three below 3e-4 × 1.0
    F = hold.weak_pose_factor((mu, V))
    assert F.shape == (7, 3) and not F[4:].any()
    for dz in rng.normal(size=(3, 7)):
        want = 3e-4 * sum(float(V[:4, j] @ dz[:4]) ** 2 for j in range(3))
        assert float(np.sum((F.T @ dz) ** 2)) == pytest.approx(want, rel=1e-12)
