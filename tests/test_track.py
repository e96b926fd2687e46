"""The tracking engine: gradients, pose and deformation recovery, robustness (paper Sect. 2, 4, 6.1)."""

import dataclasses

import numpy as np
import pytest
from render_helpers import GRIPPER, GRIPPER_FIDUCIALS, render_scene

from bemtrack_cli.build import keep_modes
from bemtrack_cli.core import bem
from bemtrack_cli.core.edges import NearestEdge, NearestEdgeGrid, detect_edges
from bemtrack_cli.core.error import ErrorMeasure
from bemtrack_cli.core.geometry import apply_pose
from bemtrack_cli.core.mesh import build_mesh
from bemtrack_cli.core.model import build_model
from bemtrack_cli.core.optimize import Pose, TemplateProblem, _normal_equations
from bemtrack_cli.core.track import Tracker, TrackSettings, make_problem, template_xy, track_one

TRUE_POSE = Pose(324.3, 236.8, np.radians(2.0), 1.01)


@pytest.fixture(scope="module")
def model():
    full = build_model(build_mesh(GRIPPER, 90), bem.Material(2e11, 0.3), fiducials=GRIPPER_FIDUCIALS)
    return keep_modes(full, 40)


def _settings(**changes):
    base = dict(edge_low=40, edge_high=120, regularization=0.5, max_angle_deg=45.0,
                corner_clearance=1.0)
    base.update(changes)
    return TrackSettings(**base)


def _frame(pose=TRUE_POSE, noise=0.0, extra=()):
    return render_scene([(apply_pose(GRIPPER, pose), 60.0), *extra],
                        noise=noise)


def _fiducial_error(result, pose=TRUE_POSE):
    truth = apply_pose(GRIPPER_FIDUCIALS, pose)
    return np.linalg.norm(result.fiducials_xy - truth, axis=1)


# --- gradients ---------------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("measure", ["lse", "cauchy"])
@pytest.mark.parametrize("distance", ["point", "line"])
def test_analytic_gradient_matches_finite_differences(model, measure, distance):
    edges = detect_edges(_frame(), 40, 120)
    field = NearestEdge(edges.points, edges.normals)
    problem = TemplateProblem(model.template_points, model.template_map, model.mode_energy,
                              ErrorMeasure(measure), regularization=50.0, distance=distance,
                              gate_distance=1e9)
    rng = np.random.default_rng(3)
    z = problem.pack(Pose(322.0, 238.5, 0.02, 1.003), rng.normal(0, 0.3, model.n_modes))
    _, grad = problem.cost_and_gradient(z, field)
    h = 1e-6
    blocks = {"theta": [0], "scale": [1], "X": [2, 3], "modes": list(range(4, 4 + 6))}
    for name, indices in blocks.items():
        for i in indices:
            step = np.zeros_like(z)
            step[i] = h
            numeric = (problem.cost(z + step, field) - problem.cost(z - step, field)) / (2 * h)
            assert numeric == pytest.approx(grad[i], rel=1e-5, abs=1e-6 * (1 + abs(grad[i]))), name


@pytest.mark.slow
def test_gauss_newton_residual_jacobian_matches_finite_differences(model):
    edges = detect_edges(_frame(), 40, 120)
    field = NearestEdge(edges.points, edges.normals)
    problem = TemplateProblem(model.template_points, model.template_map, model.mode_energy,
                              ErrorMeasure("cauchy"), distance="line", gate_distance=1e9)
    z = problem.pack(Pose(323.0, 237.5, 0.03, 1.0), np.zeros(model.n_modes))
    r0, frame, _ = problem.residuals(z, field)
    J = problem.residual_jacobian(z, frame)
    h = 1e-6
    for i in (0, 1, 2, 3, 4, 9):
        step = np.zeros_like(z)
        step[i] = h
        plus, _, _ = problem.residuals(z + step, field)
        minus, _, _ = problem.residuals(z - step, field)
        assert np.allclose((plus - minus) / (2 * h), J[:, :, i], atol=1e-5)


@pytest.mark.parametrize("distance", ["point", "line"])
def test_normal_equations_equal_the_float64_jacobian_products(model, distance):
    """JᵀWJ (float32 inside) to float32 precision and JᵀWr exactly, against residual_jacobian."""
    edges = detect_edges(_frame(noise=2.0), 40, 120)
    settings = _settings(distance=distance)
    problem = make_problem(model, settings)
    field = NearestEdge(edges.points, edges.normals)
    z = problem.pack(Pose(322.0, 238.5, 0.02, 1.003), np.random.default_rng(4).normal(0, 0.3, model.n_modes))
    r, frame, sq = problem.residuals(z, field)
    w = problem.measure.weight(sq) * problem.point_weights
    J = problem.residual_jacobian(z, frame)                       # (M, 2, n) float64
    H_ref = np.einsum("mik,m,mil->kl", J, w, J)
    g_ref = np.einsum("mik,m,mi->k", J, w, r)
    for n_active in (4, len(z)):
        H, g = _normal_equations(problem, field, z, n_active)
        assert H.dtype == g.dtype == np.float64
        scale = np.abs(H_ref[:n_active, :n_active]).max()
        assert np.abs(H - H_ref[:n_active, :n_active]).max() <= 1e-5 * scale
        assert np.allclose(g, g_ref[:n_active], rtol=1e-10, atol=1e-10 * np.abs(g_ref).max())


# --- recovery ----------------------------------------------------------------------------------

@pytest.mark.parametrize("noise, limit", [(0.0, 0.05), (3.0, 0.2)])
def test_pose_only_frame_recovered(model, noise, limit):
    settings = _settings()
    result = track_one(_frame(noise=noise), 0, model, make_problem(model, settings), settings,
                       Pose(320.0, 240.0, 0.0, 1.0), np.zeros(model.n_modes))
    assert result.converged and not result.lost
    assert _fiducial_error(result).max() <= limit
    assert abs(np.degrees(result.pose.theta) - 2.0) < 0.05
    assert abs(result.pose.scale - 1.01) < 1e-3


def test_kdtree_and_grid_nearest_edges_agree_on_the_fit(model):
    image = _frame(noise=3.0)
    results = {}
    for nearest in ("kdtree", "grid"):
        settings = _settings(nearest=nearest)
        results[nearest] = track_one(image, 0, model, make_problem(model, settings), settings,
                                     Pose(320.0, 240.0, 0.0, 1.0), np.zeros(model.n_modes))
    diff = np.abs(results["kdtree"].fiducials_xy - results["grid"].fiducials_xy).max()
    assert diff < 0.05


def test_grid_returns_a_near_nearest_edge_point():
    rng = np.random.default_rng(0)
    points = rng.uniform(20, 180, (400, 2))
    exact = NearestEdge(points)
    grid = NearestEdgeGrid(points, None, np.array([0.0, 0.0]), np.array([200.0, 200.0]))
    queries = rng.uniform(10, 190, (500, 2))
    d_exact, _, _ = exact.query(queries)
    d_grid, nearest, _ = grid.query(queries)
    assert np.allclose(d_grid, np.linalg.norm(queries - nearest, axis=1))   # exact distance to it
    assert np.all(d_grid >= d_exact - 1e-12)
    assert np.all(d_grid <= d_exact + 1.5)   # within about a pixel of the true nearest


@pytest.mark.parametrize("layout", ["scattered", "contour"])
def test_grid_computed_over_a_first_box_answers_as_the_whole_grid(layout):
    """The map is computed first over the expected query box (and the points' own) only; labels
    inside do not depend on the map's extent, and a query outside grows it to the whole region."""
    rng = np.random.default_rng(2)
    if layout == "scattered":
        points = rng.uniform(40, 160, (300, 2))
    else:
        t = np.linspace(0, 2 * np.pi, 400, endpoint=False)
        points = np.column_stack([100 + 50 * np.cos(t), 100 + 20 * np.sin(t)]) + rng.normal(0, 0.3, (400, 2))
    lo, hi = np.array([0.0, 0.0]), np.array([200.0, 200.0])
    normals = rng.normal(size=points.shape)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    whole = NearestEdgeGrid(points, normals, lo, hi)
    lazy = NearestEdgeGrid(points, normals, lo, hi, first=(np.array([60.0, 70.0]), np.array([140.0, 130.0])))
    assert not lazy.grown and lazy._labels.size < whole._labels.size
    inside = rng.uniform(points.min(axis=0), points.max(axis=0), (3000, 2))
    for got, want in zip(lazy.nearest(inside), whole.nearest(inside)):
        assert np.array_equal(got, want)
    assert not lazy.grown
    beyond = rng.uniform(-20, 220, (3000, 2))         # outside the first box and the whole region
    for got, want in zip(lazy.nearest(beyond), whole.nearest(beyond)):
        assert np.array_equal(got, want)
    assert lazy.grown


def test_nearest_is_query_without_the_distances():
    rng = np.random.default_rng(1)
    points = rng.uniform(20, 180, (300, 2))
    angles = rng.uniform(0, 2 * np.pi, 300)
    normals = np.column_stack([np.cos(angles), np.sin(angles)])
    queries = rng.uniform(10, 190, (200, 2))
    for field in (NearestEdge(points, normals),
                  NearestEdgeGrid(points, normals, np.array([0.0, 0.0]), np.array([200.0, 200.0]))):
        _, nearest, nearest_normals = field.query(queries)
        only_points, only_normals = field.nearest(queries)
        assert np.array_equal(only_points, nearest) and np.array_equal(only_normals, nearest_normals)


@pytest.mark.parametrize("theta_deg", [0.0, 25.0])
def test_orientation_gate_keeps_edges_within_the_angle_of_either_polarity(model, theta_deg):
    problem = make_problem(model, _settings(max_angle_deg=45.0))
    z = problem.pack(Pose(320.0, 240.0, np.radians(theta_deg), 1.0), np.zeros(model.n_modes))
    ref = problem.ref_normals[:4]
    # edge normals at these angles from each template normal turned by θ: |cos| ≥ cos 45° keeps
    offsets = np.radians([30.0, 60.0, 150.0, 100.0])
    turned = np.arctan2(ref[:, 1], ref[:, 0]) + np.radians(theta_deg) + offsets
    edge_normals = np.column_stack([np.cos(turned), np.sin(turned)])
    gate = problem._orientation_gate(z, np.vstack([edge_normals, problem.ref_normals[4:]]))
    assert gate[:4].tolist() == [True, False, True, False]


# --- robustness: occlusion and empty frames ---------------------------------------------------

def _occluded_sequence(n=3):
    tube = np.array([[40.0, 150.0], [262.0, 150.0], [262.0, 320.0], [40.0, 320.0]])
    poses = [Pose(320.0 + 1.5 * k, 240.0 - 1.0 * k, np.radians(0.5 * k), 1.0) for k in range(n)]
    return poses, [(k, _frame(pose, noise=3.0, extra=[(tube, 130.0)])) for k, pose in enumerate(poses)]


@pytest.mark.slow
def test_least_squares_fails_and_cauchy_holds_under_occlusion(model):
    """The paper's Fig. 12: a large occluder drags the LSE fit away; the Cauchy fit stays."""
    poses, frames = _occluded_sequence()
    errors = {}
    paper = dict(distance="point", max_angle_deg=None)      # Eq. 2 distances, no gates
    for name, changes in {"lse": dict(measure=ErrorMeasure("lse"), **paper),
                          "cauchy": dict(measure=ErrorMeasure("cauchy"), **paper),
                          "default": {}}.items():
        settings = _settings(**changes)
        results = _track_all(frames, Tracker(model, settings, Pose(320.0, 240.0, 0.0, 1.0)))
        errors[name] = np.mean([_fiducial_error(r, p).mean() for r, p in zip(results, poses)])
    assert errors["cauchy"] < 1.0
    assert errors["lse"] > 5.0 * errors["cauchy"] and errors["lse"] > 5.0
    assert errors["default"] < errors["cauchy"] and errors["default"] < 0.5, errors


def test_frame_without_edges_is_lost_not_an_exception(model):
    settings = _settings()
    blank = np.full((480, 640), 128.0)
    result = track_one(blank, 4, model, make_problem(model, settings), settings,
                       Pose(320.0, 240.0, 0.0, 1.0), np.zeros(model.n_modes))
    assert result.lost and not result.converged
    assert "no edges" in result.message
    assert result.fiducials_xy.shape == (6, 2)


def test_tracker_starts_each_frame_from_the_kept_solutions_template(model):
    """The template a frame's band and gates start from is the last good result's (kept, not
    recomputed): equal to the template of the kept pose and deformation, not changed by what the
    caller does with the result, and the kept one again after a lost frame."""
    tracker = Tracker(model, _settings(), Pose(320.0, 240.0, 0.0, 1.0))
    first = tracker.step(0, _frame())
    np.testing.assert_array_equal(tracker.template(), template_xy(model, tracker.pose, tracker.coeffs))
    kept = tracker.template().copy()
    first.template_xy[:] = 0.0                  # the caller's array, not the tracker's
    lost = tracker.step(1, np.full((480, 640), 128.0))
    assert lost.lost and not first.lost
    np.testing.assert_array_equal(tracker.template(), kept)
    tracker.pose = Pose(300.0, 240.0, 0.0, 1.0)   # a solution set from outside is not stale
    np.testing.assert_array_equal(tracker.template(), template_xy(model, tracker.pose, tracker.coeffs))


def test_tracker_that_loses_the_object_says_so(model):
    """The object is gone; only a small unrelated disk is left: too few template points end on an
    edge, and the frame is flagged lost rather than reported as a fit."""
    settings = _settings()
    angle = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    disk = np.column_stack([100 + 20 * np.cos(angle), 80 + 20 * np.sin(angle)])
    image = render_scene([(disk, 60.0)], noise=3.0)
    result = track_one(image, 0, model, make_problem(model, settings), settings,
                       Pose(320.0, 240.0, 0.0, 1.0), np.zeros(model.n_modes))
    assert result.lost and "lost" in result.message, (result.quality, result.message)


def test_tangential_gate_is_what_keeps_occluded_points_from_dragging(model):
    poses, frames = _occluded_sequence()
    errors = {}
    for gate in (3.0, 1e6):
        settings = _settings(gate=gate)
        results = _track_all(frames, Tracker(model, settings, Pose(320.0, 240.0, 0.0, 1.0)))
        errors[gate] = np.mean([_fiducial_error(r, p).mean() for r, p in zip(results, poses)])
    assert errors[3.0] < 0.7 * errors[1e6], errors


def test_edge_offset_tracks_a_boundary_drawn_outside_the_edge():
    """A template drawn 1.5 px outside the imaged edge (like expert endocardial contours): with
    edges.offset the fit keeps the drawing; 'auto' measures the offset on the first frame."""
    from bemtrack_cli.core.track import calibrate_edge_offset
    box = np.array([[-100.0, -30.0], [100.0, -30.0], [100.0, 30.0], [-100.0, 30.0]])
    drawn = box * np.array([101.5 / 100.0, 31.5 / 30.0])        # every side 1.5 px further out
    image = render_scene([(box + [320.0, 240.0], 60.0)], noise=2.0)
    box_model = keep_modes(build_model(build_mesh(drawn, 40), bem.Material(1e4, 0.3)), 20)
    start = Pose(320.0, 240.0, 0.0, 1.0)
    settings = _settings(regularization=0.5)
    offset = calibrate_edge_offset(image, box_model, settings, start)
    assert offset == pytest.approx(1.5, abs=0.1)
    half_width = {}
    for used in (0.0, offset):
        tuned = dataclasses.replace(settings, edge_offset=used)
        result = track_one(image, 0, box_model, make_problem(box_model, tuned), tuned, start,
                           np.zeros(box_model.n_modes))
        half_width[used] = 0.5 * np.ptp(result.template_xy[:, 1])
    assert half_width[offset] == pytest.approx(31.5, abs=0.15)     # the drawing is kept
    assert half_width[0.0] < 31.0                                   # without: pulled onto the edge


def _track_all(frames, tracker):
    """Each (label, image) tracked in turn from the previous solution."""
    return [tracker.step(label, image) for label, image in frames]


def test_the_tracker_knows_whether_it_still_starts_from_the_init(model, tmp_path):
    """Tracker.from_init (the first-frame hold of core/prior.py init_pose_factor): True until a
    frame is kept; a lost frame keeps it; a resumed run restores what state.json recorded."""
    from bemtrack_cli.files import read_json
    from bemtrack_cli.pipeline import _resumed_tracker_state, _write_state

    tracker = Tracker(model, _settings(), TRUE_POSE)
    assert tracker.from_init
    blank = np.full_like(_frame(), 200.0)
    assert tracker.step(0, blank).lost and tracker.from_init
    assert not tracker.step(1, _frame()).lost and not tracker.from_init
    assert not Tracker(model, _settings(), TRUE_POSE, coeffs=np.zeros(model.n_modes)).from_init
    for at_init in (True, False):
        _write_state(tmp_path, {0}, TRUE_POSE, np.zeros(model.n_modes), 0.0,
                     carried={"from_init": at_init})
        state = _resumed_tracker_state(read_json(tmp_path / "state.json"))
        assert Tracker(model, _settings(), **state).from_init is at_init
    older = {"pose": list(dataclasses.astuple(TRUE_POSE)), "coeffs": [0.0] * model.n_modes}
    assert Tracker(model, _settings(), **_resumed_tracker_state(older)).from_init is False


def test_the_tracker_keeps_the_modes_last_change(model, tmp_path):
    """Tracker.trend (the hold of a covered loaded part follows it, core/prior.py
    FrameHold.centre): None until a frame is kept, then that frame's change of the modes; None
    again after a lost or skipped frame; a resumed run restores what state.json recorded, an
    older state file reads as None and a damaged one is refused with one line."""
    from bemtrack_cli.errors import BemtrackError
    from bemtrack_cli.files import read_json
    from bemtrack_cli.pipeline import _resume_state, _resumed_tracker_state, _write_state

    start = np.full(model.n_modes, 0.25)
    tracker = Tracker(model, _settings(), TRUE_POSE, coeffs=start)
    assert tracker.trend is None
    kept = tracker.step(0, _frame())
    assert not kept.lost
    np.testing.assert_allclose(tracker.trend, kept.coeffs - start)
    assert tracker.step(1, np.full_like(_frame(), 200.0)).lost and tracker.trend is None
    tracker.step(2, _frame())
    assert tracker.trend is not None
    tracker.skip(3, "unreadable")
    assert tracker.trend is None
    trend = np.linspace(-1.0, 1.0, model.n_modes)
    for saved in (trend, None):
        carried = Tracker(model, _settings(), TRUE_POSE, trend=saved).carried()
        _write_state(tmp_path, {0}, TRUE_POSE, np.zeros(model.n_modes), 0.0, carried=carried)
        state = read_json(tmp_path / "state.json")
        restored = Tracker(model, _settings(), **_resumed_tracker_state(state)).trend
        assert (restored is None) if saved is None else np.array_equal(restored, trend)
    older = {"pose": list(dataclasses.astuple(TRUE_POSE)), "coeffs": [0.0] * model.n_modes}
    assert Tracker(model, _settings(), **_resumed_tracker_state(older)).trend is None
    # the covered-point test's first-frame level and whether it looks, through state.json
    carried = Tracker(model, _settings(), TRUE_POSE, interior=(60.0, 140.0),
                      look_for_cover=False).carried()
    _write_state(tmp_path, {0}, TRUE_POSE, np.zeros(model.n_modes), 0.0, carried=carried)
    resumed = Tracker(model, _settings(), **_resumed_tracker_state(read_json(tmp_path / "state.json")))
    assert resumed.carried() == carried
    assert Tracker(model, _settings(), **_resumed_tracker_state(older)).carried()["look_for_cover"]
    for damaged in ({"trend": list(trend[:3])}, {"interior": [60.0, "x"]}):
        _write_state(tmp_path, {0}, TRUE_POSE, np.zeros(model.n_modes), 0.0, carried=damaged)
        with pytest.raises(BemtrackError, match=f"{next(iter(damaged))} is not a list"):
            _resume_state(tmp_path, model, {"config_digest": None, "sequence": None})
