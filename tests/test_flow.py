"""Optical-flow motion targets (error.flow_weight): the flow itself, the objective's extra term,
and what it adds over edges alone (the turn of a round body, which no edge can show)."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from bemtrack_cli.build import keep_modes
from bemtrack_cli.core import bem
from bemtrack_cli.core.edges import NearestEdge, detect_edges
from bemtrack_cli.core.error import ErrorMeasure
from bemtrack_cli.core.flow import flow_at, flow_confidence
from bemtrack_cli.core.mesh import build_mesh
from bemtrack_cli.core.model import build_model
from bemtrack_cli.core.optimize import Pose, TemplateProblem
from bemtrack_cli.core.track import Tracker, TrackSettings

CENTRE = np.array([160.0, 120.0])
RADIUS = 50.0


def _texture(shape=(240, 320), seed=1) -> np.ndarray:
    """Smooth random texture, grey levels ~100 ± 12: flow can follow it, Canny (40/120) ignores it."""
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.normal(0.0, 1.0, shape), (0, 0), 2.5)
    return 100.0 + 12.0 * noise / noise.std()


def _warp(image: np.ndarray, angle_deg: float = 0.0, shift=(0.0, 0.0)) -> np.ndarray:
    """The image turned by angle_deg about CENTRE (positive: x towards y, as Pose.theta) and shifted."""
    matrix = cv2.getRotationMatrix2D((float(CENTRE[0]), float(CENTRE[1])), -angle_deg, 1.0)
    matrix[:, 2] += shift
    return cv2.warpAffine(image, matrix, image.shape[::-1], flags=cv2.INTER_CUBIC,
                          borderMode=cv2.BORDER_REFLECT)


def _textured_disk(angle_deg: float) -> np.ndarray:
    """A bright disk in a textured scene turned by angle_deg about the disk's centre: the texture
    moves, the disk's outline does not."""
    yy, xx = np.mgrid[0:240, 0:320].astype(float)
    inside = np.clip(RADIUS + 0.5 - np.hypot(xx - CENTRE[0], yy - CENTRE[1]), 0.0, 1.0)
    texture = _warp(_texture(), angle_deg) - 100.0
    return cv2.GaussianBlur(60.0 + 80.0 * inside + texture, (0, 0), 1.0)


@pytest.fixture(scope="module")
def disk_model():
    angles = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    contour = RADIUS * np.column_stack([np.cos(angles), np.sin(angles)])
    return keep_modes(build_model(build_mesh(contour, 40), bem.Material(1e4, 0.3)), 20)


def test_flow_recovers_a_known_subpixel_shift():
    before = _texture()
    after = _warp(before, shift=(1.3, -0.7))
    points = CENTRE + np.array([[0, 0], [30, 10], [-25, 20], [10, -35]], float)
    moved, confidence = flow_at(before, after, points)
    assert np.allclose(moved, [1.3, -0.7], atol=0.1)
    assert np.all(np.linalg.eigvalsh(confidence) > 0.05)    # texture: both directions measured


def test_flow_of_a_still_frame_is_zero_and_frames_must_match():
    image = _texture()
    assert np.abs(flow_at(image, image, CENTRE[None])[0]).max() < 1e-3
    with pytest.raises(ValueError, match="differ in size"):
        flow_at(image, image[:-1], CENTRE[None])


def test_confidence_keeps_only_the_normal_on_a_featureless_edge():
    """The aperture problem: on a straight edge of an untextured object only the normal motion
    is measured; in a flat region nothing is."""
    image = np.full((120, 160), 50.0)
    image[:, 80:] = 150.0                                    # vertical edge, normal along x
    image = cv2.GaussianBlur(image, (0, 0), 1.0)
    weights = flow_confidence(image, np.array([[79.5, 60.0], [20.0, 60.0]]))
    on_edge, flat = weights
    assert on_edge[0, 0] == pytest.approx(0.5, abs=0.05)    # across the edge: measured
    assert abs(on_edge[1, 1]) < 1e-3 and abs(on_edge[0, 1]) < 1e-3   # along it: not
    assert np.abs(flat).max() < 1e-3


@pytest.mark.slow
def test_flow_does_not_drag_an_untextured_body_along_its_edges():
    """The bundled gripper is uniformly grey: Farnebäck's tangential flow on its edges is off by
    ~4 px; weighted by the confidence, flow targets leave the track nearly as accurate as without."""
    import imageio.v3 as iio

    from bemtrack_cli.build import init_pose, model_for_tracking, settings_from_config
    from bemtrack_cli.config import load_config
    from bemtrack_cli.core.evaluate import fiducial_errors
    root = Path(__file__).resolve().parents[1]
    config = load_config(root / "configs" / "gripper.yaml", ["error.flow_weight=0.5"])
    model = model_for_tracking(config, None)
    settings = settings_from_config(config)
    folder = root / "sample_data" / "gripper" / "control"
    frames = [(k, iio.imread(folder / f"{k:03d}.png").astype(float)) for k in range(4)]
    results = _track_all(frames, Tracker(model, settings, init_pose(config)))
    truth = np.loadtxt(folder / "fiducials.csv", delimiter=",", skiprows=1, usecols=(2, 3)).reshape(-1, 6, 2)
    errors = np.concatenate([fiducial_errors(r.fiducials_xy, truth[r.label]) for r in results])
    assert errors.mean() < 0.1          # measured 0.036 px on these 4 frames (0.026 without flow)


def _problem_with_targets(model, weight):
    problem = TemplateProblem(model.template_points, model.template_map, model.mode_energy,
                              ErrorMeasure("cauchy"), regularization=5.0, gate_distance=1e9)
    rng = np.random.default_rng(4)
    z = problem.pack(Pose(161.0, 119.0, 0.03, 1.01), rng.normal(0, 0.2, model.n_modes))
    problem.targets = problem.transform(z) + rng.normal(0, 1.0, (len(model.template_points), 2))
    problem.target_weight = weight
    # a symmetric positive semi-definite 2×2 confidence per point, like flow_confidence's
    directions = rng.normal(size=(len(model.template_points), 2, 2))
    problem.target_metric = np.einsum("mij,mkj->mik", directions, directions) / 4.0
    return problem, z


def test_target_term_gradient_matches_finite_differences(disk_model):
    field = NearestEdge(*_disk_edges(0.0))
    problem, z = _problem_with_targets(disk_model, 0.7)
    _, grad = problem.cost_and_gradient(z, field)
    h = 1e-6
    for i in (0, 1, 2, 3, 4, 10):
        step = np.zeros_like(z)
        step[i] = h
        numeric = (problem.cost(z + step, field) - problem.cost(z - step, field)) / (2 * h)
        assert numeric == pytest.approx(grad[i], rel=1e-5, abs=1e-6 * (1 + abs(grad[i])))


def test_target_term_enters_the_normal_equations(disk_model):
    """LM's target terms are half the target energy's gradient and its Gauss–Newton Hessian."""
    field = NearestEdge(*_disk_edges(0.0))
    problem, z = _problem_with_targets(disk_model, 0.7)
    H_target, g_target = problem.target_terms(z, len(z))

    def target_energy(zz):                 # the cost with targets minus the cost without
        with_targets = problem.cost(zz, field)
        saved, problem.targets = problem.targets, None
        without = problem.cost(zz, field)
        problem.targets = saved
        return with_targets - without
    h = 1e-6
    for i in (0, 1, 2, 3, 4, 10):
        step = np.zeros_like(z)
        step[i] = h
        numeric = (target_energy(z + step) - target_energy(z - step)) / (2 * h)
        assert numeric == pytest.approx(2 * g_target[i], rel=1e-5, abs=1e-6)
    J = problem.jacobian(z)
    expected = sum(J[m].T @ problem.target_metric[m] @ J[m] for m in range(len(J)))
    assert np.allclose(H_target, 0.7 * expected)
    problem.targets = None
    assert not problem.target_terms(z, len(z))[0].any()


def _disk_edges(angle_deg):
    edges = detect_edges(_textured_disk(angle_deg), 40, 120)
    return edges.points, edges.normals


def test_textured_disk_edges_only_show_the_outline():
    points, _ = _disk_edges(0.0)
    distance_from_rim = np.abs(np.linalg.norm(points - CENTRE, axis=1) - RADIUS)
    assert len(points) > 200 and distance_from_rim.max() < 2.0     # no texture edges inside


@pytest.mark.parametrize("weight, expected_deg", [(0.0, 0.0), (0.5, 4.0)])
def test_flow_sees_the_turn_of_a_round_body_that_edges_cannot(disk_model, weight, expected_deg):
    """A textured disk turning 4° per frame: its outline never changes, so the edge fit keeps the
    rotation it started with; with the flow targets the pose follows the texture."""
    settings = TrackSettings(edge_low=40, edge_high=120, regularization=0.5,
                             max_angle_deg=45.0, flow_weight=weight)
    frames = [(k, _textured_disk(4.0 * k)) for k in range(3)]
    start = Pose(CENTRE[0], CENTRE[1], 0.0, 1.0)
    results = _track_all(frames, Tracker(disk_model, settings, start))
    assert not any(r.lost for r in results)
    turned = [np.degrees(r.pose.theta) for r in results]
    assert turned[0] == pytest.approx(0.0, abs=0.5)          # no previous frame: edges only
    # (measured: 0.3° over two frames on edges alone, 7.3° of 8° with the flow)
    assert turned[2] - turned[0] == pytest.approx(2 * expected_deg, abs=1.0)
    radius = np.linalg.norm(results[2].template_xy - CENTRE, axis=1)
    assert np.abs(radius - RADIUS).max() < 0.5                  # and the outline still fits


def test_no_flow_targets_across_frames_of_different_sizes(disk_model):
    from bemtrack_cli.core.track import make_problem, motion_targets
    settings = TrackSettings(flow_weight=1.0)
    problem = make_problem(disk_model, settings)
    start = Pose(CENTRE[0], CENTRE[1], 0.0, 1.0)
    coeffs = np.zeros(disk_model.n_modes)
    image = _textured_disk(0.0)
    targets, confidence = motion_targets(problem, start, coeffs, image, _textured_disk(2.0), settings)
    assert targets.shape == (len(disk_model.template_points), 2) and confidence.shape[1:] == (2, 2)
    assert motion_targets(problem, start, coeffs, image[:-10], image, settings) == (None, None)
    assert motion_targets(problem, start, coeffs, None, image, settings) == (None, None)


def _track_all(frames, tracker):
    """Each (label, image) tracked in turn from the previous solution."""
    return [tracker.step(label, image) for label, image in frames]
