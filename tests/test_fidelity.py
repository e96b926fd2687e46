"""Deformation fidelity (issue 11): loads/forces config, region forces, restricted-traction modes,
the unobserved-subspace prior, and end-to-end runs on the synthetic block against FEM truth."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner
from fidelity_helpers import synthetic_set, track_and_evaluate

from bemtrack_cli.cli import main
from bemtrack_cli.config import load_config
from bemtrack_cli.core import bem, forces
from bemtrack_cli.core.mesh import build_mesh
from bemtrack_cli.core.model import build_model
from bemtrack_cli.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
BLOCK = REPO / "configs" / "block.yaml"
RECTANGLE = np.array([[-80, -55], [80, -55], [80, 55], [-80, 55]], float)


# --------------------------------------------------------------------------- config errors
@pytest.mark.parametrize("override, key, words", [
    ("forces.regions=[[0, 5]]", "forces.regions[0]", "outside the contour"),
    ("forces.regions=[[0, 2], [1, 3]]", "forces.regions[1]", "overlaps forces.regions[0]"),
    ("forces.regions={top: [0, 1], bad: [4, 1]}", "forces.regions.bad", "outside the contour"),
    ("loads.contact=[[1, 1]]", "loads.contact[0]", "covers no edge"),
    ("loads.support=[[0, 2]]", "loads.support[0]", "overlaps loads.contact[0]"),
])
def test_bad_ranges_name_the_key(override, key, words):
    with pytest.raises(ConfigError) as info:
        load_config(BLOCK, [override])
    problems = [p for p in info.value.problems if p.startswith(key + ":")]
    assert problems and words in problems[0], info.value.problems


def test_forces_without_youngs_modulus_is_one_error_line(tmp_path):
    config = yaml.safe_load(BLOCK.read_text())
    del config["material"]["E"]
    config["forces"] = {"regions": {"top": [0, 1]}}
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(config))
    result = CliRunner().invoke(main, ["mesh", "--config", str(path), "-o", str(tmp_path / "m.json")])
    assert result.exit_code == 1
    assert result.output.startswith("Error:") and "forces.regions" in result.output
    assert "material.E" in result.output and "Traceback" not in result.output


def test_named_and_listed_regions_parse():
    config = load_config(BLOCK, ["forces.regions={top: [0, 1], side: [1, 2]}"])
    assert config.forces.regions == (("top", (0, 1)), ("side", (1, 2)))
    config = load_config(BLOCK, ["forces.regions=[[3, 1]]"])     # wraps past vertex 0
    assert config.forces.regions == (("region0", (3, 1)),)


def test_declared_loads_keep_all_modes_and_pick_the_unobserved_prior():
    assert load_config(BLOCK).optimizer.modes is None
    assert load_config(BLOCK, ["loads.contact=null", "loads.support=null"]).optimizer.modes == 40


# --------------------------------------------------------------------------- region forces
def test_region_operator_integrates_a_constant_traction_exactly():
    mesh = build_mesh(RECTANGLE, 40)
    top = forces.region_operator(mesh, [(0, 1)])
    t = np.zeros((mesh.n_elements, 3, 2))
    t[..., 1] = 2.5                                   # t = (0, 2.5) everywhere
    fx, fy, moment = top @ t.ravel()
    assert fx == pytest.approx(0.0, abs=1e-9)
    assert fy == pytest.approx(2.5 * 160.0, rel=1e-12)
    assert moment == pytest.approx(0.0, abs=1e-7)     # symmetric about x = 0
    whole = sum(forces.region_operator(mesh, [pair]) for _, (pair,) in forces.default_regions(mesh))
    np.testing.assert_allclose(whole, bem.equilibrium_matrix(mesh).T, atol=1e-9)


def test_a_partial_range_integrates_only_its_arc():
    contour = np.array([[-80, -55], [-30, -55], [30, -55], [80, -55], [80, 55], [-80, 55]], float)
    mesh = build_mesh(contour, 48)
    t = np.zeros((mesh.n_elements, 3, 2))
    t[..., 0] = 1.0
    t[..., 1] = 1.0
    fx, fy, moment = forces.region_operator(mesh, [(1, 2)]) @ t.ravel()
    assert fx == pytest.approx(60.0, rel=1e-9) and fy == pytest.approx(60.0, rel=1e-9)
    # M = ∫ (x t_y − y t_x) dx over x ∈ [−30, 30] at y = −55 = 55 · 60
    assert moment == pytest.approx(55.0 * 60.0, rel=1e-9)


def test_default_regions_are_the_edges_between_corners():
    mesh = build_mesh(RECTANGLE, 40)
    assert forces.default_regions(mesh) == [("edge0", ((0, 1),)), ("edge1", ((1, 2),)),
                                            ("edge2", ((2, 3),)), ("edge3", ((3, 0),))]
    clockwise = build_mesh(RECTANGLE[::-1].copy(), 40)
    names = [name for name, _ in forces.default_regions(clockwise)]
    assert len(names) == 4


def test_restricted_modes_carry_no_traction_off_the_declared_ranges():
    mesh = build_mesh(RECTANGLE, 40)
    mask = forces.traction_dof_mask(mesh, [(0, 1), (2, 3)])
    model = build_model(mesh, bem.Material(1e4, 0.3), load_mask=mask)
    off = model.mode_tractions[~mask]
    assert np.abs(off).max() == 0.0
    # every mode is self-balanced (equilibrium kept through P restricted to the loaded DOFs)
    np.testing.assert_allclose(model.P.T @ model.mode_tractions, 0.0,
                               atol=1e-8 * np.abs(model.mode_tractions).max() * mesh.perimeter)
    assert np.all(model.mode_energy > 0)        # continuous tractions: no near-null jump modes


def test_whole_element_regions_carry_all_of_a_restricted_models_load():
    """A round cell: ranges end inside elements (96 vertices, 48 elements, no corners). The
    restricted modes put traction on whole elements, so contact + support of every mode balance
    only when each region is integrated over those same elements (issue 11: the exact arcs
    dropped 27 % of the cell's support force)."""
    angles = np.radians(3.75 * np.arange(96))
    contour = 70.0 * np.column_stack([np.cos(angles), np.sin(angles)])
    mesh = build_mesh(contour, 48)
    contact, support = [(94, 2)], [(43, 53)]
    mask = forces.traction_dof_mask(mesh, contact + support)
    model = build_model(mesh, bem.Material(1e4, 0.45), load_mask=mask)
    scale = np.abs(model.mode_tractions).max() * mesh.perimeter
    for whole, balanced in ((True, True), (False, False)):
        both = sum(forces.region_operator(mesh, ranges, whole_elements=whole)
                   for ranges in (contact, support)) @ model.mode_tractions
        assert (np.abs(both[:2]).max() < 1e-8 * scale) == balanced, whole
    # where a range is whole elements (between corners) the two integrals agree
    square = build_mesh(RECTANGLE, 40)
    np.testing.assert_allclose(forces.region_operator(square, [(0, 1)], whole_elements=True),
                               forces.region_operator(square, [(0, 1)]), atol=1e-9)


# --------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def block_set(tmp_path_factory):
    return synthetic_set(tmp_path_factory, "block", "control")


def _track(folder: Path, out: Path, *overrides: str) -> dict:
    return track_and_evaluate(folder, BLOCK, out, *overrides)


def _dent_error(out: Path, folder: Path) -> float:
    """Last-frame error of the dent-centre fiducial (reference (0, −55)), px."""
    def last(path):
        rows = list(csv.DictReader(open(path)))
        frame = max(int(r["frame"]) for r in rows)
        return np.array([[float(r["x"]), float(r["y"])] for r in rows
                         if int(r["frame"]) == frame and int(r["id"]) == 0][0])
    return float(np.linalg.norm(last(out / "fiducials.csv") - last(folder / "fiducials.csv")))


@pytest.mark.slow
def test_block_is_tracked_without_shrinkage_and_its_forces_match(block_set, tmp_path):
    scored = _track(block_set, tmp_path / "run")
    summary = scored["summary"]
    assert summary["fiducial_mean_px"] <= 0.3
    assert summary["fiducial_max_px"] <= 1.0
    assert summary["hausdorff_max_px"] <= 1.5
    assert summary["force_error_contact_last"] <= 0.05
    assert summary["force_error_contact_loaded_max"] <= 0.10
    assert summary["force_unloaded_max_frac"] <= 0.05
    truth = json.loads((block_set / "truth.json").read_text())
    assert truth["fem"]["max_boundary_displacement_at_load_1_px"] >= 11.0
    assert _dent_error(tmp_path / "run", block_set) <= 0.5       # the dent is not shrunk
    header = (tmp_path / "run" / "forces.csv").read_text().splitlines()[0]
    assert header == "frame,region,fx,fy,moment"


@pytest.mark.slow
def test_the_strain_energy_prior_shrinks_the_dent(block_set, tmp_path):
    """The check above fails when a strain-energy-style shrinkage comes back."""
    _track(block_set, tmp_path / "run", "optimizer.prior=energy")
    assert _dent_error(tmp_path / "run", block_set) > 0.5


@pytest.mark.slow
def test_a_deformation_beyond_the_mesh_is_flagged_poor_fit(block_set, tmp_path):
    # 4 straight elements per face at most cannot form a 25 px wide dent on a 160 px face
    _track(block_set, tmp_path / "run", "mesh.nodes=8", "loads.contact=null", "loads.support=null",
           "optimizer.prior=energy")
    rows = list(csv.DictReader(open(tmp_path / "run" / "poses.csv")))
    assert rows[0]["poor_fit"] == "false"
    assert rows[-1]["poor_fit"] == "true" and rows[-1]["lost"] == "false"


@pytest.mark.slow
def test_fidelity_suite_checks_its_thresholds(block_set, tmp_path):
    """configs/fidelity.yaml, restricted to the sets it sets limits on that CI builds (block)."""
    suite = yaml.safe_load((REPO / "configs" / "fidelity.yaml").read_text())
    suite["config"] = str(BLOCK)
    suite["sets"] = [{"name": "block-control", "path": str(block_set), "config": str(BLOCK)}]
    suite["thresholds"] = {"default": {"block-control": suite["thresholds"]["default"]["block-control"]}}
    path = tmp_path / "fidelity.yaml"
    path.write_text(yaml.safe_dump(suite))
    result = CliRunner().invoke(main, ["evaluate", "--suite", str(path), "-o", str(tmp_path / "out"),
                                       "--check", "--json"])
    assert result.exit_code == 0, result.output
    # and the same suite fails --check when the limit is out of reach (the CLI's exit code for a
    # failed --check is today 1, one Error: line naming the metric)
    suite["thresholds"]["default"]["block-control"]["hausdorff_max_px"] = 0.01
    path.write_text(yaml.safe_dump(suite))
    result = CliRunner().invoke(main, ["evaluate", "--suite", str(path), "-o", str(tmp_path / "out"),
                                       "--check"])
    assert result.exit_code != 0 and "hausdorff_max_px" in result.output, result.output


# --------------------------------------------------------------------------- per-frame hold
def test_the_hold_takes_only_what_the_visible_points_do_not_see():
    from bemtrack_cli.core.prior import FrameHold
    hold = FrameHold.__new__(FrameHold)
    hold.threshold, hold.weight = 0.25, 1.0
    # two parameters: the first moves points 0, 1 along their normals, the second points 2, 3
    J = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
    assert hold.factor(J, np.ones(4)).shape[1] == 0                 # all seen: nothing held
    F = hold.factor(J, np.array([1.0, 1.0, 0.0, 0.0]))             # points 2, 3 hidden
    assert F.shape[1] == 1
    # held like the two hidden points matched where they were: Σ_hidden (n·Δr)² = 2 Δz₂²
    for dz in ([0.0, 1.0], [1.0, 0.0], [0.3, -0.7]):
        assert float(np.sum((F.T @ dz) ** 2)) == pytest.approx(2.0 * dz[1] ** 2, abs=1e-12)
    # half the points seeing it is more than the threshold's quarter: free
    assert hold.factor(J, np.array([1.0, 1.0, 1.0, 0.0])).shape[1] == 0


def test_with_every_point_visible_enough_nothing_is_held_and_no_jacobian_is_made(loaded_model):
    """μ ≥ min visibility (O_vis ⪰ min v · O): the bound behind the hold's early exit, on random
    rows, and the exit itself (without the weak-direction term the Jacobian, the update's main
    cost, is not computed)."""
    from bemtrack_cli.core.geometry import Pose
    from bemtrack_cli.core.prior import FrameHold
    from bemtrack_cli.core.track import TrackSettings, make_problem
    hold = FrameHold.__new__(FrameHold)
    hold.threshold, hold.weight = 0.25, 1.0
    rng = np.random.default_rng(7)
    for _ in range(20):
        J = rng.normal(size=(60, 6)) * rng.uniform(0.1, 3.0, 6)
        visibility = rng.uniform(0.25, 1.0, 60)
        assert hold.factor(J, visibility).shape[1] == 0
    problem = make_problem(loaded_model, TrackSettings(hold=0.25))
    problem.frame_prior.weak_threshold = 0.0        # the weak-direction term needs the Jacobian
    pose = Pose(320.0, 240.0, 0.0, 1.0)
    z = problem.pack(pose, np.zeros(loaded_model.n_modes))

    def refuse(*args, **kwargs):
        raise AssertionError("the Jacobian was computed")
    problem.directional_jacobian = refuse
    problem.frame_prior.update(problem, _outline_edges(loaded_model, pose), z, start=z)
    assert problem.hold is None
    with pytest.raises(AssertionError, match="Jacobian"):     # a hidden face needs it
        problem.frame_prior.update(problem, _outline_edges(loaded_model, pose,
                                                           keep=lambda p: p[:, 0] > 270.0), z)


@pytest.fixture(scope="module")
def loaded_model():
    from bemtrack_cli.core import prior
    from bemtrack_cli.core.track import template_normals
    mesh = build_mesh(RECTANGLE, 40)
    mask = forces.traction_dof_mask(mesh, [(0, 1), (2, 3)])
    model = build_model(mesh, bem.Material(1e4, 0.3), load_mask=mask)
    return prior.unobserved_prior(model, template_normals(model))[0]


def _outline_edges(model, pose, keep=None):
    from bemtrack_cli.core.edges import NearestEdge
    from bemtrack_cli.core.geometry import rotation
    from bemtrack_cli.core.track import template_normals, template_xy
    points = template_xy(model, pose, np.zeros(model.n_modes))
    normals = template_normals(model) @ rotation(pose.theta).T
    keep = np.ones(len(points), bool) if keep is None else keep(points)
    return NearestEdge(points[keep], normals[keep])


def test_a_hidden_face_is_held_to_the_fit_start_and_a_seen_outline_is_not(loaded_model):
    from bemtrack_cli.core.geometry import Pose, rotation
    from bemtrack_cli.core.track import TrackSettings, make_problem, template_normals
    problem = make_problem(loaded_model, TrackSettings(hold=0.25))
    assert problem.frame_prior is not None
    assert make_problem(loaded_model, TrackSettings()).frame_prior is None      # off by default
    problem.frame_prior.weak_threshold = 0.0        # the hold alone (the weak term: test_fidelity_supports)
    pose = Pose(320.0, 240.0, 0.01, 1.0)
    z = problem.pack(pose, np.zeros(loaded_model.n_modes))
    problem.frame_prior.update(problem, _outline_edges(loaded_model, pose), z)
    assert problem.hold is None                       # every point on its edge: nothing held
    # the left face and 30 px of the faces next to it hidden (as by the block's occluder)
    hidden_edges = _outline_edges(loaded_model, pose, keep=lambda p: p[:, 0] > 270.0)
    start = z.copy()
    start[6:] += 0.5
    problem.frame_prior.update(problem, hidden_edges, z, start=start)
    assert problem.hold is not None
    (columns, F, centre), = problem.hold.terms
    # held to the start's deformation and scale, at the rigid pose that leaves the visible
    # points' normal motion from z least changed (least squares: its normal equations hold)
    np.testing.assert_array_equal(centre[[1]], start[[1]])
    np.testing.assert_array_equal(centre[4:], start[4:])
    _, frame, sq = problem.residuals(z, hidden_edges)
    root_v = np.sqrt(frame[3] / (1.0 + sq / 9.0))[:, None]        # the hold's visibility weights
    J_vis = root_v * problem.directional_jacobian(
        z, template_normals(loaded_model) @ rotation(pose.theta).T
        * np.sqrt(problem.point_weights)[:, None])[:, columns]
    residual = J_vis @ (centre - z)[columns]
    assert np.abs(J_vis[:, [0, 2, 3]].T @ residual).max() < 1e-9 * np.abs(J_vis.T @ J_vis).max()
    assert not np.allclose(centre[[0, 2, 3]], z[[0, 2, 3]])      # the modes' change is offset
    assert 0 < F.shape[1] < len(columns)
    # each held direction d is one the visible points barely see: their share of its normal
    # motion Σ_vis (j·d)² / Σ_all (j·d)² is below the threshold (d = O⁺ F_p, since F_p ∝ O d_p; O = JᵀJ)
    points = problem.transform(z)
    visible = (points[:, 0] > 270.0).astype(float)
    normals = template_normals(loaded_model) @ rotation(pose.theta).T
    J = problem.directional_jacobian(z, normals * np.sqrt(problem.point_weights)[:, None])[:, columns]
    seen_by_all = J.T @ J
    for d in (np.linalg.pinv(seen_by_all, rcond=1e-9, hermitian=True) @ F).T:
        motion = (J @ d) ** 2
        assert motion @ visible < 0.25 * motion.sum()


def test_a_body_moving_under_the_occluder_is_followed_not_held_back():
    """The hold's centre is the previous shape moved rigidly with the visible points: a body
    translated 4 px left and turned with its left face hidden is fitted to its new pose. Held at
    the previous frame's parameters themselves (the centre before), the hidden face stays
    behind: a translation has a component in the held directions."""
    from bemtrack_cli.core import prior
    from bemtrack_cli.core.geometry import Pose
    from bemtrack_cli.core.optimize import fit
    from bemtrack_cli.core.track import TrackSettings, make_problem, template_normals, template_xy
    mesh = build_mesh(RECTANGLE, 40)
    mask = forces.traction_dof_mask(mesh, [(0, 1), (2, 3)])
    clamped = forces.clamp_modes(build_model(mesh, bem.Material(1e4, 0.3), load_mask=mask), [(2, 3)])
    model = prior.unobserved_prior(clamped, template_normals(clamped))[0]
    problem = make_problem(model, TrackSettings(hold=0.25))
    previous = Pose(320.0, 240.0, 0.0, 1.0)
    moved = Pose(316.0, 241.0, np.radians(0.8), 1.0)
    edges = _outline_edges(model, moved, keep=lambda p: p[:, 0] > 270.0)
    result = fit(problem, edges, previous, np.zeros(model.n_modes))
    truth = template_xy(model, moved, np.zeros(model.n_modes))
    tracked = template_xy(model, result.pose, result.coeffs)
    hidden = truth[:, 0] <= 270.0
    assert np.abs(tracked - truth)[hidden].max() < 0.3
    assert np.abs(tracked - truth)[~hidden].max() < 0.3


def test_hold_gradient_and_normal_equations_match_finite_differences(loaded_model):
    from bemtrack_cli.core.geometry import Pose
    from bemtrack_cli.core.track import TrackSettings, make_problem
    problem = make_problem(loaded_model, TrackSettings(hold=0.25))
    problem.frame_prior.weak_threshold = 0.0        # one term: the hold's own
    pose = Pose(320.0, 240.0, 0.0, 1.0)
    z = problem.pack(pose, np.zeros(loaded_model.n_modes))
    edges = _outline_edges(loaded_model, pose, keep=lambda p: p[:, 0] > 270.0)
    problem.frame_prior.update(problem, edges, z)
    rng = np.random.default_rng(4)
    z1 = z + rng.normal(0, 0.2, len(z))
    H, g = problem.hold.normal_terms(z1, len(z))
    h = 1e-6
    for i in (0, 1, 2, 5, 9, problem.frame_prior.columns[-1]):
        step = np.zeros_like(z)
        step[i] = h
        numeric = (problem.hold.cost(z1 + step) - problem.hold.cost(z1 - step)) / (2 * h)
        assert numeric == pytest.approx(2.0 * g[i], rel=1e-6, abs=1e-8)
        # the cost's gradient carries the hold too
        full = (problem.cost(z1 + step, edges) - problem.cost(z1 - step, edges)) / (2 * h)
        assert full == pytest.approx(problem.cost_and_gradient(z1, edges)[1][i], rel=1e-5, abs=1e-6)
    # quadratic: H is the half Hessian, g = H Δz
    np.testing.assert_allclose(g, H @ (z1 - problem.hold.terms[0][2]), atol=1e-9 * np.abs(g).max())


def test_the_holds_kept_mode_rows_give_the_problems_jacobian(loaded_model):
    """FrameHold keeps the free-mode block n_iᵀ B_i once (it is S times that at any pose): J and
    O = JᵀJ from it equal the problem's own Jacobian at a turned, scaled, deformed z, and new
    corner weights are picked up."""
    from bemtrack_cli.core.geometry import Pose, rotation
    from bemtrack_cli.core.track import TrackSettings, make_problem, template_normals
    problem = make_problem(loaded_model, TrackSettings(hold=0.25))
    hold = problem.frame_prior
    rng = np.random.default_rng(7)
    pose = Pose(320.0, 240.0, 0.3, 1.2)
    z = problem.pack(pose, rng.normal(0, 0.5, loaded_model.n_modes))
    for weights in (problem.point_weights.copy(), rng.uniform(0.0, 1.0, len(problem.point_weights))):
        problem.point_weights = weights
        normals = template_normals(loaded_model) @ rotation(pose.theta).T * np.sqrt(weights)[:, None]
        expected = problem.directional_jacobian(z, normals)[:, hold.columns]
        J_pose, J_modes = hold.jacobian(problem, z)
        J = np.hstack([J_pose, J_modes])
        np.testing.assert_allclose(J, expected, rtol=0, atol=1e-12 * np.abs(expected).max())
        seen = hold.observability_gram(J_pose, J_modes, z[1] / problem.radius)
        np.testing.assert_allclose(seen, expected.T @ expected, rtol=0,
                                   atol=1e-12 * np.abs(expected.T @ expected).max())


def test_a_holds_normal_terms_are_its_terms_sum_and_kept_per_active_size():
    """Hold keeps Σ F Fᵀ per active size: the same as building it from the terms each time,
    also when only the first parameters are active; callers may add to what they get."""
    from bemtrack_cli.core.prior import Hold
    rng = np.random.default_rng(8)
    columns = np.array([0, 1, 2, 3, 5, 7])
    F, centre = rng.normal(size=(6, 3)), rng.normal(size=9)
    F2, centre2 = 0.5 * F[:, :2], np.zeros(9)
    hold = Hold([(columns, F, centre), (columns, F2, centre2)])
    for z in (rng.normal(size=9), rng.normal(size=9)):
        for n_active in (9, 6, 9):                                  # the second 9: kept
            H, g = hold.normal_terms(z, n_active)
            keep = columns < n_active
            idx = columns[keep]
            H_want, g_want = np.zeros((n_active, n_active)), np.zeros(n_active)
            for F_k, c_k in ((F, centre), (F2, centre2)):
                H_want[np.ix_(idx, idx)] += F_k[keep] @ F_k[keep].T
                g_want[idx] += F_k[keep] @ (F_k.T @ (z[columns] - c_k[columns]))
            np.testing.assert_allclose(H, H_want, rtol=1e-14, atol=0)
            np.testing.assert_allclose(g, g_want, rtol=1e-14, atol=1e-15)
            H[0, 0] += 1.0                                          # the caller may add to it
        want = sum(float(np.sum((F_k.T @ (z[columns] - c_k[columns])) ** 2))
                   for F_k, c_k in ((F, centre), (F2, centre2)))
        assert hold.cost(z) == pytest.approx(want, rel=1e-14)
    assert sorted(hold._hessians) == [6, 9]


def test_hold_is_a_config_key_used_with_the_unobserved_prior_only():
    from bemtrack_cli.build import settings_from_config
    assert settings_from_config(load_config(BLOCK)).hold == 0.25
    assert settings_from_config(load_config(BLOCK, ["optimizer.hold=0.5"])).hold == 0.5
    assert settings_from_config(load_config(BLOCK, ["optimizer.prior=energy"])).hold == 0.0
    with pytest.raises(ConfigError) as info:
        load_config(BLOCK, ["optimizer.hold=2"])
    assert any(p.startswith("optimizer.hold:") for p in info.value.problems), info.value.problems


@pytest.fixture(scope="module")
def block_occlusion_set(tmp_path_factory):
    return synthetic_set(tmp_path_factory, "block", "occlusion")


@pytest.mark.slow
def test_the_occluded_face_does_not_drift(block_occlusion_set, tmp_path, monkeypatch):
    """Fails when the occluded part's drift comes back: without the per-frame hold the hidden face
    runs to the occluder's edge (22.0 px mean fiducial error, measured), with it 0.951 px. The
    occluder covers part of the indented face, where loads may act, so the covered part is held
    with the scale (core/prior.py FrameHold): 1.349 px without the scale term; completed by the
    least strain energy instead it was 3.6 px. The hold follows the modes' last change
    (Tracker.trend, FrameHold.centre): 1.197 px when it is held to the last frame's shape."""
    held = _track(block_occlusion_set, tmp_path / "held")["summary"]
    free = _track(block_occlusion_set, tmp_path / "free", "optimizer.hold=0")["summary"]
    assert held["fiducial_mean_px"] <= 1.05
    assert held["hausdorff_max_px"] <= 5.0
    assert free["fiducial_mean_px"] > 10.0
    from bemtrack_cli.core import prior
    centre = prior.FrameHold.centre
    monkeypatch.setattr(prior.FrameHold, "centre",
                        lambda self, J, v, z, start, trend=None: centre(self, J, v, z, start))
    still = _track(block_occlusion_set, tmp_path / "still")["summary"]
    assert still["fiducial_mean_px"] > 1.1


@pytest.mark.slow
def test_a_resumed_occluded_run_follows_the_same_trend(block_occlusion_set, tmp_path):
    """state.json carries Tracker.trend: a block occlusion run stopped after 4 frames and resumed
    tracks as the uninterrupted one."""
    from bemtrack_cli import pipeline
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    _track(block_occlusion_set, straight)
    config = load_config(BLOCK)

    def stop(done, total, result):
        if done == 4:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_track(block_occlusion_set, config, stopped, progress=stop, overlays=False)
    result = CliRunner().invoke(main, ["track", str(block_occlusion_set), "--config", str(BLOCK),
                                       "-o", str(stopped), "--resume", "-q", "--no-overlays"])
    assert result.exit_code == 0, result.output

    def fiducials(run: Path) -> np.ndarray:
        return np.array([[float(r["x"]), float(r["y"])] for r in csv.DictReader(open(run / "fiducials.csv"))])
    assert len(fiducials(stopped)) == len(fiducials(straight))
    np.testing.assert_allclose(fiducials(stopped), fiducials(straight), atol=1e-9)


# body, with the covered-point test at most, without it (optimizer.occlusion=0) more than (px;
# None: not checked)
COVERED_CASES = {
    # the occluder covers the beam's clamped root, which carries no unknown load: left out of
    # the fit and completed by the least strain energy, 0.139 px (measured); without the test the
    # root is held to the previous frame and its error grows with the load, 0.758 px
    "beam": (0.3, 0.6),
    # the clamped side of the round cell: with the pose part of the weak directions (its turn)
    # held to the previous frame 0.565 px (0.678 without that hold; 0.265 with the full stage
    # restarted from that turn, core/prior.py weak_restart). Without the test 0.904 px
    # before the first-frame hold of the unseen turn (core/prior.py init_pose_factor), 0.586
    # with it: on this draw the test's gain went. On the other four (make_fidelity_data.py
    # --seed 1..4) without → with the test: 0.870 / 1.457 / 1.199 / 1.083 → 0.400 / 0.175 /
    # 0.583 / 0.350 px (measured), so no lower limit here
    "cell-push": (0.6, None),
}


@pytest.mark.slow
@pytest.mark.parametrize("body", sorted(COVERED_CASES))
def test_a_covered_part_without_loads_follows_the_visible_ones(body, tmp_path_factory, tmp_path):
    """core/occlusion.py with core/prior.py FrameHold on the occlusion sets (COVERED_CASES)."""
    found_max, plain_min = COVERED_CASES[body]
    folder = synthetic_set(tmp_path_factory, body, "occlusion")
    config = BLOCK.with_name(f"{body}.yaml")
    found = track_and_evaluate(folder, config, tmp_path / "found")["summary"]
    assert found["fiducial_mean_px"] <= found_max and found["fiducial_shape_px"] <= 0.1
    if plain_min is not None:
        plain = track_and_evaluate(folder, config, tmp_path / "plain", "optimizer.occlusion=0")["summary"]
        assert plain["fiducial_mean_px"] > plain_min


@pytest.fixture(scope="module")
def aspiration_set(tmp_path_factory):
    return synthetic_set(tmp_path_factory, "cell-aspiration", "control")


@pytest.mark.slow
def test_the_aspirated_cell_is_fitted_to_convergence(aspiration_set, tmp_path):
    """A round cell slides along its own outline almost freely, so where the fit stops matters:
    converged, the fiducials are 0.734 px off (measured before the clamped support; 0.593 with
    it); an LM stop on a predicted next step (tried for speed, issue 13) ended the stages early
    and gave 0.979 px, forces unchanged. The clamp puts the largest contour error at the clamp's
    ends (the BEM's stress singularity there): Hausdorff 0.41 → 0.52 px."""
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["track", str(aspiration_set), "--config",
                                       str(BLOCK.with_name("cell-aspiration.yaml")), "-o", str(out),
                                       "--no-overlays", "-q"])
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(main, ["evaluate", str(out), "--truth", str(aspiration_set), "--json"])
    summary = json.loads(result.stdout)["summary"]
    assert summary["fiducial_mean_px"] <= 0.8
    assert summary["hausdorff_max_px"] <= 0.6
    assert summary["force_error_contact_last"] <= 0.05
    assert summary["force_error_contact_loaded_max"] <= 0.10


@pytest.fixture(scope="module")
def beam_spurious_set(tmp_path_factory):
    return synthetic_set(tmp_path_factory, "beam", "spurious")


@pytest.mark.slow
def test_the_interior_gate_keeps_the_beam_off_the_clutter_along_it(beam_spurious_set, tmp_path):
    """configs/beam.yaml's interior gate (core/polarity.py): the clutter lying along the thin
    beam (fibres, wires under and beside it, same polarity and orientation as its faces) pulls
    the ungated fit onto it from frame 3 on (1.648 px mean, Hausdorff 13.7 px, measured); with
    the gate 0.256 px, Hausdorff 1.16 px."""
    beam = BLOCK.with_name("beam.yaml")
    gated = track_and_evaluate(beam_spurious_set, beam, tmp_path / "gated")["summary"]
    plain = track_and_evaluate(beam_spurious_set, beam, tmp_path / "plain",
                               "classifier.kind=none")["summary"]
    assert gated["fiducial_mean_px"] <= 0.6
    assert gated["hausdorff_max_px"] <= 2.0
    assert plain["fiducial_mean_px"] > 1.0 and plain["hausdorff_max_px"] > 5.0
