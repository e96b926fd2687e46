"""The cardiac failure detector (bemtrack_cli.cardiac: suspect_frames, flow_carried_contours,
detector_features, detector_report) on synthetic short-axis slices with known motion: a bright
pool in a dark wall in bright fat, the pool contracting, and tracked contours that either follow
the pool edge or jump onto the outer wall edge on one side (the failure of docs/cardiac.md,
section 6). No patient data needed."""

import numpy as np
import pytest

from bemtrack_cli import cardiac

CENTRE = np.array([64.0, 64.0])


def slice_image(pool_radius, centre=CENTRE, wall=6.0, pool=200.0, myocardium=60.0, fat=160.0):
    """Smooth (1 px ramps) pool / wall / fat rings with a texture, so that optical flow has
    something to follow; the texture moves with the centre."""
    ys, xs = np.mgrid[0:128, 0:128].astype(np.float64)
    r = np.hypot(xs - centre[0], ys - centre[1])
    inner = np.clip(pool_radius + 0.5 - r, 0, 1)
    outer = np.clip(pool_radius + wall + 0.5 - r, 0, 1)
    texture = 8 * np.sin((xs - centre[0]) / 2.3) * np.cos((ys - centre[1]) / 3.1)
    return fat + (myocardium - fat) * outer + (pool - myocardium) * inner + texture


def circle(radius, centre=CENTRE, n=60):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return centre + radius * np.column_stack([np.cos(t), np.sin(t)])


def _zeros(n):
    return np.zeros(n)


# --- the rule ---------------------------------------------------------------------------------

def test_quiet_features_are_not_suspect():
    n = 5
    flags = cardiac.suspect_frames(_zeros(n), _zeros(n), _zeros(n), np.full(n, 1.0), np.full(n, 3.0))
    assert flags.dtype == bool and not flags.any()


@pytest.mark.parametrize("column, value", [
    ("area_change", cardiac.MAX_AREA_STEP + 0.01), ("area_change", -cardiac.MAX_AREA_STEP - 0.01),
    ("outside_shift", cardiac.MAX_OUTSIDE_BRIGHTENING + 0.01),
    ("inside_shift", -cardiac.MAX_INSIDE_DARKENING - 0.01)])
def test_each_band_or_area_rule_flags_only_its_frame(column, value):
    features = {c: _zeros(4) for c in ("area_change", "inside_shift", "outside_shift",
                                       "flow_gap_mm", "flow_motion_mm")}
    features[column][2] = value
    assert cardiac.suspect_frames(**features).tolist() == [False, False, True, False]
    features[column][2] = value - 0.02 * np.sign(value)        # just inside the threshold
    assert not cardiac.suspect_frames(**features).any()


def test_flow_gap_needs_both_the_absolute_and_the_relative_threshold():
    gap = cardiac.MAX_FLOW_GAP_MM + 0.1
    features = {c: _zeros(3) for c in ("area_change", "inside_shift", "outside_shift")}
    # frame 0: far from the flow, which hardly moved -> suspect; frame 1: as far, but the flow
    # moved a basal slice a lot (gap under the fraction of it) -> not; frame 2: small gap -> not
    features["flow_gap_mm"] = np.array([gap, gap, cardiac.MAX_FLOW_GAP_MM - 0.1])
    features["flow_motion_mm"] = np.array([0.5, gap / cardiac.MAX_FLOW_GAP_FRACTION + 0.1, 0.1])
    assert cardiac.suspect_frames(**features).tolist() == [True, False, False]


def test_nan_features_never_flag():
    nan = np.full(2, np.nan)
    assert not cardiac.suspect_frames(nan, nan, nan, nan, nan).any()


# --- the features on synthetic motion -----------------------------------------------------------

def test_flow_carries_a_contour_with_a_translating_slice():
    shift = np.array([1.0, -0.6])
    images = [slice_image(20, CENTRE + k * shift) for k in range(4)]
    carried = cardiac.flow_carried_contours(images, circle(20))
    assert len(carried) == 4 and np.array_equal(carried[0], circle(20))
    moved = carried[-1] - carried[0]
    assert np.allclose(np.median(moved, axis=0), 3 * shift, atol=0.35), np.median(moved, axis=0)


RADII = np.linspace(20, 18, 5)     # the pool contracts by 0.5 px a frame (2.6 mm in all at 1.3 mm/px)


def _contracting():
    radii = RADII
    return [slice_image(r) for r in radii], [circle(r) for r in radii]


def test_a_contour_that_follows_the_pool_is_not_suspect():
    images, contours = _contracting()
    features = cardiac.detector_features(images, contours, pixel_size=1.3)
    assert set(features) == set(cardiac.SUSPECT_COLUMNS) - {"suspect"}
    assert all(len(v) == 5 for v in features.values())
    assert features["area_change"][0] == 0.0
    assert np.all(features["area_change"][1:] < 0)
    assert features["flow_gap_mm"][0] == pytest.approx(0.0, abs=1e-9)
    assert features["flow_gap_mm"].max() < cardiac.MAX_FLOW_GAP_MM
    assert not cardiac.suspect_frames(**features).any()


def test_a_one_sided_jump_onto_the_outer_wall_edge_is_suspect():
    """The heart contracts, but from frame 3 on the right half of the tracked contour sits on the
    outer wall edge (fat outside, myocardium inside): the contour grows on one side only."""
    images, contours = _contracting()
    jumped = [c.copy() for c in contours]
    for k in (3, 4):
        right = jumped[k][:, 0] > CENTRE[0]
        radius = np.linalg.norm(jumped[k] - CENTRE, axis=1)
        outer = (jumped[k] - CENTRE) / radius[:, None] * (RADII[k] + 6)
        jumped[k][right] = CENTRE + outer[right]
    features = cardiac.detector_features(images, jumped, pixel_size=1.3)
    flags = cardiac.suspect_frames(**features)
    assert flags.tolist() == [False, False, False, True, True], features
    assert features["flow_gap_mm"][3] > cardiac.MAX_FLOW_GAP_MM
    # the median band shifts alone miss it: only half of the points see the wall inside
    assert features["inside_shift"][3] > -cardiac.MAX_INSIDE_DARKENING


# --- the report against the 2.5 mm criterion --------------------------------------------------------

def test_detector_report_counts_hits_misses_and_false_alarms():
    rows = [{"slice": 1, "bwd_mm": 3.0, "bwd_suspect": 2},      # hit
            {"slice": 2, "bwd_mm": 2.6, "bwd_suspect": 0},      # missed
            {"slice": 3, "bwd_mm": 1.0, "bwd_suspect": 1},      # false alarm
            {"slice": 4, "bwd_mm": 2.5, "bwd_suspect": 0}]      # at the limit: not a failure
    report = cardiac.detector_report(rows, "bwd")
    assert report == {"failure_mm": 2.5, "flagged": [1, 3], "failed": [1, 2], "hits": [1],
                      "missed": [2], "false_alarms": [3]}
    line = cardiac.format_detector(report, "backward")
    assert line == ("failure detector (backward): flagged slices 1,3; ES error > 2.5 mm on 1,2: "
                    "1 flagged, 1 missed (2); 1 false alarm(s) (3)")
    quiet = cardiac.detector_report([{"slice": 5, "bwd_mm": 1.0, "bwd_suspect": 0}], "bwd")
    assert "flagged slices none" in cardiac.format_detector(quiet)
