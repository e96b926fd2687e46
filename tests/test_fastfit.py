"""The compiled per-point pass of the fit (core/fastfit.py) gives the numpy path's numbers."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from render_helpers import GRIPPER, GRIPPER_FIDUCIALS, render_scene

from bemtrack_cli.build import keep_modes
from bemtrack_cli.core import bem, fastfit
from bemtrack_cli.core.edges import NearestEdge, NearestEdgeGrid, detect_edges
from bemtrack_cli.core.error import ErrorMeasure
from bemtrack_cli.core.geometry import apply_pose
from bemtrack_cli.core.mesh import build_mesh
from bemtrack_cli.core.model import build_model
from bemtrack_cli.core.optimize import Pose, _normal_equations
from bemtrack_cli.core.track import Tracker, TrackSettings, make_problem

pytestmark = pytest.mark.skipif(not fastfit.AVAILABLE, reason="numba missing or BEMTRACK_NUMBA=0")

TRUE_POSE = Pose(324.3, 236.8, np.radians(2.0), 1.01)


@pytest.fixture(scope="module")
def model():
    full = build_model(build_mesh(GRIPPER, 90), bem.Material(2e11, 0.3), fiducials=GRIPPER_FIDUCIALS)
    return keep_modes(full, 40)


@pytest.fixture(scope="module")
def edges():
    image = render_scene([(apply_pose(GRIPPER, TRUE_POSE), 60.0)], noise=2.0)
    return detect_edges(image, 40, 120)


def _grid(edges, first=None):
    lo, hi = edges.points.min(axis=0) - 24, edges.points.max(axis=0) + 24
    return NearestEdgeGrid(edges.points, edges.normals, lo, hi, first=first)


def _numpy_terms(problem, field, z, n):
    """cost, JᵀWJ, JᵀWr and d² of the numpy path (the compiled pass switched off)."""
    saved, fastfit.AVAILABLE = fastfit.AVAILABLE, False
    try:
        problem._terms_cache = []
        H, g = _normal_equations(problem, field, z, n)
        return problem.cost(z, field, n), H, g, problem.squared_distances(z, field)
    finally:
        fastfit.AVAILABLE = saved


def _compiled_terms(problem, field, z, n):
    problem._terms_cache = []
    cost = problem.cost(z, field, n)
    assert problem._terms_cache, "the compiled pass did not run"
    H, g = _normal_equations(problem, field, z, n)
    return cost, H, g, problem.squared_distances(z, field)


@pytest.mark.parametrize("case", ["cauchy, gated", "lse, no gate", "corner weights 0", "pose only"])
def test_compiled_pass_gives_the_numpy_cost_normal_equations_and_distances(model, edges, case):
    settings = TrackSettings(edge_low=40, edge_high=120, regularization=0.5, corner_clearance=1.0,
                             max_angle_deg=None if case == "lse, no gate" else 45.0,
                             measure=ErrorMeasure("lse" if case == "lse, no gate" else "cauchy"))
    if case != "corner weights 0":
        settings = dataclasses.replace(settings, corner_clearance=0.0)
    problem = make_problem(model, settings)
    rng = np.random.default_rng(7)
    # off the truth by a few px and a little deformed: matched, sliding and unmatched points
    z = problem.pack(Pose(322.0, 238.0, np.radians(1.0), 1.0), rng.normal(0, 0.5, model.n_modes))
    n = 4 if case == "pose only" else len(z)
    field = _grid(edges)
    want = _numpy_terms(problem, field, z, n)
    got = _compiled_terms(problem, field, z, n)
    assert got[0] == pytest.approx(want[0], rel=1e-12)
    np.testing.assert_allclose(got[1], want[1], rtol=2e-5, atol=2e-5 * np.abs(want[1]).max())
    np.testing.assert_allclose(got[2], want[2], rtol=1e-9, atol=1e-9 * np.abs(want[2]).max())
    np.testing.assert_allclose(got[3], want[3], rtol=1e-12, atol=1e-12)
    # the case exercises every branch: matched and unmatched points, and tangent rows for the
    # matched points that slide past their edge point (more rows than matched points)
    matched = int(np.sum(want[3] < problem.gate_sq))
    rows = problem.line_terms(z, field, n).rows
    assert 0 < matched < len(want[3])
    assert matched < len(rows) if case != "corner weights 0" else len(rows) > 0


def test_compiled_pass_grows_a_first_box_map_as_the_numpy_lookup_does(model, edges):
    settings = TrackSettings(edge_low=40, edge_high=120, corner_clearance=0.0)
    problem = make_problem(model, settings)
    z = problem.pack(Pose(330.0, 236.8, np.radians(2.0), 1.01), np.zeros(model.n_modes))  # 6 px right
    template = problem.transform(z)
    first = (template.min(axis=0) - 20, template.max(axis=0) - 2)       # the right edge sticks out
    lazy, whole = _grid(edges, first=first), _grid(edges)
    assert not lazy.grown
    got = _compiled_terms(problem, lazy, z, len(z))
    assert lazy.grown
    want = _numpy_terms(problem, whole, z, len(z))
    assert got[0] == pytest.approx(want[0], rel=1e-12)
    np.testing.assert_allclose(got[3], want[3], rtol=1e-12, atol=1e-12)


def test_configurations_it_does_not_cover_take_the_numpy_path(model, edges):
    problem = make_problem(model, TrackSettings(edge_low=40, edge_high=120))
    z = problem.pack(TRUE_POSE, np.zeros(model.n_modes))
    assert problem.line_terms(z, NearestEdge(edges.points, edges.normals), 8) is None   # KD-tree
    point = make_problem(model, TrackSettings(edge_low=40, edge_high=120, distance="point"))
    assert point.line_terms(z, _grid(edges), 8) is None
    assert problem.line_terms(z, _grid(edges), 8) is not None


@pytest.mark.parametrize("first_box", [False, True])
def test_compiled_pose_stage_is_the_numpy_stage(model, edges, monkeypatch, first_box):
    """The pose-only stage as one compiled call (fastfit.pose_stage) takes the numpy stage's
    steps: the same end point, iterations, evaluations and stop. With a first-box map (only the
    left part's edges, the template 5 px left of them) the template walks out of the map's first
    box during the stage: the map grows at a trial, and the stage goes on from that trial as
    the numpy one does."""
    from bemtrack_cli.core import optimize

    problem = make_problem(model, TrackSettings(edge_low=40, edge_high=120, corner_clearance=0.0))
    z0 = problem.pack(Pose(TRUE_POSE.x - 5.0, TRUE_POSE.y, TRUE_POSE.theta, TRUE_POSE.scale),
                      np.zeros(model.n_modes))
    template = problem.transform(z0).copy()
    left = edges.points[:, 0] < np.median(edges.points[:, 0])
    points, normals = edges.points[left], edges.normals[left]
    lo = np.minimum(points.min(axis=0), template.min(axis=0)) - 24
    hi = np.maximum(points.max(axis=0), template.max(axis=0)) + 24
    first = (template.min(axis=0) - 2, template.max(axis=0) + 2) if first_box else None
    compiled_stage = fastfit.pose_stage
    runs = {}
    for name in ("numpy", "compiled"):
        monkeypatch.setattr(fastfit, "pose_stage",
                            compiled_stage if name == "compiled" else lambda *args, **kwargs: None)
        field = NearestEdgeGrid(points, normals, lo, hi, first=first)
        grown_at_start = field.grown
        problem._terms_cache, problem._residual_cache = [], []
        stats = {"iterations": 0, "evaluations": 0}
        z, converged = optimize._lm_stage(problem, field, z0.copy(), 4, 5, 0.05, stats)
        runs[name] = (z, converged, stats, grown_at_start, field.grown)
    numpy_run, compiled_run = runs["numpy"], runs["compiled"]
    np.testing.assert_allclose(compiled_run[0], numpy_run[0], rtol=0, atol=1e-10)
    assert compiled_run[1:] == numpy_run[1:]
    z, _, stats, grown_at_start, grown = numpy_run
    assert stats["iterations"] >= 2 and z[2] - z0[2] > 4.0          # it moved most of the 5 px back
    assert grown_at_start == (not first_box) and grown


def test_compiled_transform_is_the_numpy_one(model):
    """A new deformation goes through the compiled pass (q, R q, X + S R q); a new pose of the
    same deformation through numpy's rotation. Both give the numpy path's points to rounding."""
    problem = make_problem(model, TrackSettings(edge_low=40, edge_high=120))
    z = problem.pack(TRUE_POSE, np.random.default_rng(2).normal(0, 2.0, model.n_modes))
    turned = z.copy()
    turned[[0, 2]] += [0.3, 1.5]
    got = [problem.transform(z).copy(), problem._rotated_reference(z).copy(), problem.transform(turned).copy()]
    assert problem._reference_key == z[4:].tobytes()
    saved, fastfit.AVAILABLE = fastfit.AVAILABLE, False
    try:
        numpy_problem = make_problem(model, TrackSettings(edge_low=40, edge_high=120))
        want = [numpy_problem.transform(z), numpy_problem._rotated_reference(z), numpy_problem.transform(turned)]
    finally:
        fastfit.AVAILABLE = saved
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10)
    assert np.abs(got[0] - problem.ref).max() > 1.0        # a deformation that moves points


def test_tracking_with_the_compiled_pass_follows_the_numpy_path(model):
    """The same frames tracked both ways: the same iterations, fiducials equal to 1e-6 px."""
    poses = [TRUE_POSE, Pose(326.0, 238.0, np.radians(3.0), 1.02), Pose(329.0, 239.5, np.radians(4.5), 1.0)]
    frames = [render_scene([(apply_pose(GRIPPER, p), 60.0)], noise=2.0) for p in poses]
    settings = TrackSettings(edge_low=40, edge_high=120, regularization=0.5, max_angle_deg=45.0)
    runs = {}
    for compiled in (False, True):
        saved, fastfit.AVAILABLE = fastfit.AVAILABLE, compiled
        try:
            tracker = Tracker(model, settings, Pose(323.0, 237.5, np.radians(1.5), 1.0))
            runs[compiled] = [tracker.step(k, frame) for k, frame in enumerate(frames)]
        finally:
            fastfit.AVAILABLE = saved
    for numpy_result, compiled_result in zip(runs[False], runs[True]):
        assert compiled_result.iterations == numpy_result.iterations
        assert np.abs(compiled_result.fiducials_xy - numpy_result.fiducials_xy).max() < 1e-6
        assert compiled_result.quality == numpy_result.quality


@pytest.mark.parametrize("subpixel", [True, False])
def test_compiled_edge_refinement_is_the_numpy_one_bit_for_bit(subpixel):
    from bemtrack_cli.core import edges as edges_mod

    image = render_scene([(apply_pose(GRIPPER, TRUE_POSE), 60.0)], noise=3.0)
    gx, gy = edges_mod.smoothed_gradients(image.astype(np.float32), 1.0)
    canny = edges_mod.cv2.Canny(gx.astype(np.int16), gy.astype(np.int16), 40.0, 120.0, L2gradient=True)
    pixels = edges_mod.cv2.findNonZero(canny).reshape(-1, 2).astype(np.int64)
    pixels = np.vstack([pixels, [[0, 0], [image.shape[1] - 1, image.shape[0] - 1]]])   # the clipped corners
    for want, got in zip(edges_mod._refined(pixels, gx, gy, subpixel),
                         edges_mod._refined_compiled(pixels, gx, gy, subpixel)):
        assert np.array_equal(want, got)


def test_a_run_compiles_only_when_it_is_long_enough_to_pay_for_it():
    """optimizer.compiled: auto compares frames × template points with the break-even; 'always'
    and 'never' decide alone."""
    import bemtrack_cli as bt
    from bemtrack_cli import api

    assert not fastfit.worth_compiling(8, 799)
    assert fastfit.worth_compiling(1000, 799) and fastfit.worth_compiling(1, fastfit.BREAK_EVEN_POINT_FRAMES)
    control = Path(__file__).resolve().parents[1] / "sample_data" / "gripper" / "control"
    config_path = control.parents[2] / "configs" / "gripper.yaml"
    for choice, want in (("auto", False), ("always", True), ("never", False)):
        config = bt.load_config(config_path, [f"optimizer.compiled={choice}"])
        tracker = api.new_tracker(config)
        results = list(bt.track_iter(bt.open_sequence(control, frames="0-1"), config, tracker=tracker))
        assert tracker.problem.compiled is want and tracker.settings.compiled is want
        assert not any(r.lost for r in results)


def test_a_short_run_does_not_load_numba():
    """Loading the compiled code costs ~0.9 s a process: an 8-frame run must not pay it."""
    repo = Path(__file__).resolve().parents[1]
    code = ("import sys, bemtrack_cli as bt; "
            f"list(bt.track_iter(bt.open_sequence({str(repo / 'sample_data/gripper/control')!r}), "
            f"bt.load_config({str(repo / 'configs/gripper.yaml')!r}))); print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "False", out.stderr


@pytest.mark.parametrize("max_angle_deg", [45.0, None])
def test_the_hold_reads_the_numpy_gates_from_the_compiled_pass(model, edges, monkeypatch,
                                                                max_angle_deg):
    """FrameHold._matches takes matched points and distances from the compiled pass (unmatched
    points carry exactly gate_distance² there), with and without the orientation gate; they are
    the numpy residuals' gates and distances, and the full stage's first cost at the same z
    makes no second pass."""
    from bemtrack_cli.core.prior import FrameHold
    settings = TrackSettings(edge_low=40, edge_high=120, regularization=0.5,
                             max_angle_deg=max_angle_deg)
    problem = make_problem(model, settings)
    rng = np.random.default_rng(3)
    z = problem.pack(Pose(322.0, 238.0, np.radians(1.0), 1.0), rng.normal(0, 0.5, model.n_modes))
    field = _grid(edges)
    problem._terms_cache, problem._residual_cache = [], []
    passes = []
    counted = fastfit.line_terms
    monkeypatch.setattr(fastfit, "line_terms", lambda *args: passes.append(1) or counted(*args))
    matched, sq = FrameHold._matches(problem, field, z)
    problem.cost(z, field, len(z))                           # the full stage's first evaluation
    assert len(passes) == 1
    _, frame, want_sq = problem.residuals(z, field)
    np.testing.assert_array_equal(matched, frame[3])
    assert 0 < matched.sum() < len(matched)
    np.testing.assert_allclose(sq, want_sq, rtol=1e-12, atol=1e-12)
    saved, fastfit.AVAILABLE = fastfit.AVAILABLE, False      # the numpy path, from scratch
    try:
        problem._terms_cache, problem._residual_cache = [], []
        numpy_matched, numpy_sq = FrameHold._matches(problem, field, z)
    finally:
        fastfit.AVAILABLE = saved
    assert len(passes) == 1
    np.testing.assert_array_equal(numpy_matched, matched)
    np.testing.assert_allclose(numpy_sq, sq, rtol=1e-12, atol=1e-12)
