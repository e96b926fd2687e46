"""Clamped supports and the conditional strain-energy prior (issue 11): a declared support moves
only rigidly, and the prior on the poorly observed directions is centred on the minimum-energy
completion of what the edges see."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fidelity_helpers import synthetic_set, track_and_evaluate

from bemtrack_cli import build
from bemtrack_cli.config import load_config
from bemtrack_cli.core import bem, forces, prior
from bemtrack_cli.core.mesh import build_mesh
from bemtrack_cli.core.model import build_model
from bemtrack_cli.core.track import template_normals
from bemtrack_cli.errors import ConfigError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
RECTANGLE = np.array([[-80, -55], [80, -55], [80, 55], [-80, 55]], float)


def _non_rigid_part(model, nodes):
    """‖(I − Q Qᵀ) D_s‖ / ‖D_s‖ of the modes' rows on ``nodes``: 0 when they move rigidly."""
    rigid = bem.rigid_modes(model.mesh.nodes[nodes])
    rows = np.stack([2 * nodes, 2 * nodes + 1], axis=1).ravel()
    motion = model.modes[rows]
    return np.linalg.norm(motion - rigid @ (rigid.T @ motion)) / np.linalg.norm(motion)


@pytest.fixture(scope="module")
def block_loaded():
    mesh = build_mesh(RECTANGLE, 40)
    mask = forces.traction_dof_mask(mesh, [(0, 1), (2, 3)])
    return build_model(mesh, bem.Material(1e4, 0.3), load_mask=mask)


def test_clamped_modes_move_the_support_only_rigidly(block_loaded):
    support = [(2, 3)]
    nodes = forces.region_nodes(block_loaded.mesh, support)
    assert _non_rigid_part(block_loaded, nodes) > 0.1          # unclamped: the support deforms
    clamped = forces.clamp_modes(block_loaded, support)
    assert _non_rigid_part(clamped, nodes) < 1e-9
    assert 0 < clamped.n_modes < block_loaded.n_modes
    np.testing.assert_allclose(clamped.modes.T @ clamped.modes, np.eye(clamped.n_modes), atol=1e-9)
    assert np.all(np.diff(clamped.mode_energy) >= 0) and clamped.mode_energy[0] > 0
    # displacements, tractions and the template map change together
    np.testing.assert_allclose(clamped.template_map,
                               block_loaded.template_map @ (block_loaded.modes.T @ clamped.modes),
                               atol=1e-9)
    # each kept mode is a combination of the loaded-traction modes: no traction off the ranges
    mask = forces.traction_dof_mask(block_loaded.mesh, [(0, 1), (2, 3)])
    assert np.abs(clamped.mode_tractions[~mask]).max() == 0.0


def test_region_nodes_are_the_exact_arc_not_whole_elements():
    """The cell's support [43, 53] ends inside elements (vertex i at 3.75 i deg, 48 elements):
    its nodes are those from 161.25 to 198.75 deg, where the FEM truth is clamped, not the
    157.5–202.5 deg of the elements the tractions live on (which put the contour 1.1 px off at
    the clamp's ends on cell-aspiration control, measured)."""
    config = load_config(CONFIGS / "cell-push.yaml")
    mesh = build.mesh_from_config(config)
    nodes = forces.region_nodes(mesh, config.loads.support)
    angles = np.sort(np.degrees(np.arctan2(mesh.nodes[nodes, 1], mesh.nodes[nodes, 0])) % 360)
    np.testing.assert_allclose(angles, 161.25 + 3.75 * np.arange(11), atol=1e-6)
    # a range that wraps past vertex 0 (the block's contact is [0, 1]; try [3, 0] on the block)
    square = build_mesh(RECTANGLE, 40)
    left = square.nodes[forces.region_nodes(square, [(3, 0)])]
    assert np.allclose(left[:, 0], -80.0) and len(left) == 9


def test_clamp_is_a_config_key_on_by_default():
    assert load_config(CONFIGS / "block.yaml").loads.clamp is True
    assert load_config(CONFIGS / "block.yaml", ["loads.clamp=false"]).loads.clamp is False
    with pytest.raises(ConfigError) as info:
        load_config(CONFIGS / "block.yaml", ["loads.clamp=3"])
    assert any(p.startswith("loads.clamp:") for p in info.value.problems), info.value.problems


def test_the_built_model_is_clamped_unless_told_not_to():
    for overrides, clamped in (((), True), (("loads.clamp=false",), False)):
        config = load_config(CONFIGS / "block.yaml", ["mesh.nodes=40", *overrides])
        model = build.build_model_from_config(config)
        nodes = forces.region_nodes(model.mesh, config.loads.support)
        assert (_non_rigid_part(model, nodes) < 1e-9) == clamped


def test_support_rotation_is_the_supports_rigid_rotation(block_loaded):
    """ω is exact for any rigid motion of the support nodes, about any pivot."""
    nodes = block_loaded.mesh.nodes[forces.region_nodes(block_loaded.mesh, [(2, 3)])]
    omega, shift, pivot = 0.03, np.array([1.5, -2.0]), np.array([7.0, 40.0])
    arm = nodes - pivot
    u = shift + omega * np.stack([-arm[:, 1], arm[:, 0]], axis=1)
    assert forces.support_rotation(nodes, u) == pytest.approx(omega, rel=1e-12)
    assert forces.support_rotation(nodes, np.broadcast_to(shift, u.shape)) == pytest.approx(0, abs=1e-15)


def test_loads_are_reported_in_the_clamped_supports_axes(tmp_path):
    """A clamped fit carries its support's rotation ω in u (the modes are orthogonal to the whole
    boundary's rigid motions), so its pose turns by ω less than the body. The tractions and
    forces are turned by θ + ω: the same fit reports the same image-axes loads whichever way
    the turn is split between pose and modes (without it the beam's tip force came out turned
    by 6°, 0.116 of the truth off; README "Forces")."""
    from bemtrack_cli.core.geometry import Pose, rotation
    from bemtrack_cli.core.track import frame_geometry
    from bemtrack_cli.forces_out import ForceWriter

    config = load_config(CONFIGS / "block.yaml", ["mesh.nodes=40", "forces.regions=[[0, 1]]"])
    model = build.build_model_from_config(config)
    settings = build.settings_from_config(config)
    assert settings.support_nodes == tuple(forces.region_nodes(model.mesh, config.loads.support))
    coeffs = np.zeros(model.n_modes)
    coeffs[:3] = [4.0, -2.0, 1.0]
    pose = Pose(0.0, 0.0, 0.2, 1.0)
    *_, tractions, omega = frame_geometry(model, pose, coeffs, settings.support_nodes)
    *_, tractions_pose, zero = frame_geometry(model, pose, coeffs)
    assert abs(omega) > 1e-3 and zero == 0.0                    # the case this is about
    np.testing.assert_allclose(tractions, tractions_pose @ rotation(omega).T, atol=1e-12)
    writer = ForceWriter(tmp_path, model, config, append=False)
    row = writer.frame_rows(0, Pose(0.0, 0.0, 0.2 - omega, 1.0), coeffs, omega)[0]
    writer.close(plot=False)
    assert "body_rotation_deg" in writer.describe()["body_axes"]        # run.json says which
    unclamped = load_config(CONFIGS / "block.yaml", ["mesh.nodes=40", "loads.clamp=false"])
    assert build.settings_from_config(unclamped).support_nodes is None
    other = ForceWriter(tmp_path / "unclamped", model, unclamped, append=False)
    other.close(plot=False)
    assert "pose's" in other.describe()["body_axes"]
    resultant = forces.resultants(writer.operators, model.mode_tractions @ coeffs)[0]
    np.testing.assert_allclose(row[2:4], rotation(0.2) @ resultant[:2], rtol=1e-12)


def test_the_prior_is_the_energy_conditional_on_the_observed_part(block_loaded):
    """In the rotated basis the strain energy splits exactly into observed (prior weight 0) and
    unobserved columns, with no cross term: each observed mode carries its minimum-energy
    completion, so the prior does not pull the unobserved part of a real deformation to zero."""
    rotated, n_unobserved = prior.unobserved_prior(block_loaded, template_normals(block_loaded))
    assert 0 < n_unobserved < rotated.n_modes
    R = block_loaded.modes.T @ rotated.modes                      # c_old = R c_new
    K = R.T @ (block_loaded.mode_energy[:, None] * R)              # the energy in the new basis
    observed = rotated.mode_energy == 0
    assert observed.sum() == rotated.n_modes - n_unobserved
    scale = np.abs(K).max()
    assert np.abs(K[np.ix_(observed, ~observed)]).max() < 1e-9 * scale
    np.testing.assert_allclose(K[np.ix_(~observed, ~observed)], np.diag(rotated.mode_energy[~observed]),
                               atol=1e-9 * scale)
    # same displacements as before: the basis spans the same space
    assert np.linalg.svd(R, compute_uv=False).min() > 1e-6
    # the prior vanishes on the minimum-energy completion of an observed displacement
    a = np.zeros(rotated.n_modes)
    a[np.flatnonzero(observed)[:3]] = [1.0, -2.0, 0.5]
    c_old = R @ a
    unobs_dirs = R[:, ~observed]                                   # vary the unobserved part
    energy = lambda c: c @ (block_loaded.mode_energy * c)          # noqa: E731
    grad = 2 * unobs_dirs.T @ (block_loaded.mode_energy * c_old)
    assert np.abs(grad).max() < 1e-9 * energy(c_old)


def _run(folder: Path, config: Path, out: Path, *overrides: str) -> dict:
    return track_and_evaluate(folder, config, out, *overrides)["summary"]


@pytest.fixture(scope="module")
def block_spurious_set(tmp_path_factory):
    return synthetic_set(tmp_path_factory, "block", "spurious")


@pytest.mark.slow
def test_a_clamped_support_keeps_clutter_from_sliding_the_block(block_spurious_set, tmp_path):
    """Clutter under the block's faces slides them along themselves when the support may deform:
    without the interior edge gate (classifier.kind=none) 2.92 px mean fiducial error with
    loads.clamp=false, 0.34 px clamped (measured). The gate of configs/block.yaml
    (core/polarity.py) drops most of that clutter: 0.29 px unclamped, 0.22 px clamped."""
    config = CONFIGS / "block.yaml"
    clamped = _run(block_spurious_set, config, tmp_path / "clamped", "classifier.kind=none")
    free = _run(block_spurious_set, config, tmp_path / "free", "classifier.kind=none",
                "loads.clamp=false")
    assert clamped["fiducial_mean_px"] <= 0.6
    assert free["fiducial_mean_px"] > 1.5
    gated_free = _run(block_spurious_set, config, tmp_path / "gated", "loads.clamp=false")
    assert gated_free["fiducial_mean_px"] <= 0.6


# --------------------------------------------------------------------------- weak directions
def _weak_hold(energy, threshold=1e-3):
    hold = prior.FrameHold.__new__(prior.FrameHold)
    hold.columns = np.arange(4 + len(energy))
    hold.weak_threshold = threshold
    hold.free_energy = np.diag(np.asarray(energy, float))
    return hold


def test_weak_directions_get_the_least_energy_and_their_pose_part_stays_free():
    """A direction of pose + free modes that the outline barely sees (eigenvalue 1e-6 of the
    largest) is penalised by the modes' energy beyond its minimum given the rest:
    α (hᵀ E c)² / (hᵀ E h) for its mode part h; nothing when no direction is that weak."""
    hold = _weak_hold([1.0, 4.0])
    d = np.array([0.6, 0.0, 0.0, 0.0, 0.48, 0.64])             # rotation + two modes, unit length
    others = np.linalg.svd(np.eye(6) - np.outer(d, d))[0][:, :5]
    V = np.column_stack([d, others])
    mu = np.array([1e-6, 1.0, 2.0, 3.0, 4.0, 5.0])
    F = hold.weak_factor((mu, V), alpha=2.0)
    assert F.shape == (6, 1) and np.all(F[:4] == 0.0)           # the pose part is not penalised
    E, h = np.diag([1.0, 4.0]), d[4:]
    rng = np.random.default_rng(3)
    for _ in range(5):
        z = rng.normal(size=6)
        expected = 2.0 * (h @ E @ z[4:]) ** 2 / (h @ E @ h)
        assert float(np.sum((F.T @ z) ** 2)) == pytest.approx(expected, rel=1e-12)
    # a mode combination E-orthogonal to h (the least-energy explanation) costs nothing
    c = np.array([4.0 * h[1], -h[0]])                           # (E h) ⟂ c
    assert float(np.sum((F.T @ np.concatenate([np.zeros(4), c])) ** 2)) < 1e-20
    assert hold.weak_factor((np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]), V), 2.0).shape[1] == 0
    # the hold's terms add up: several terms cost and weigh the sum of their parts
    centre = rng.normal(size=6)
    terms = [(hold.columns, F, np.zeros(6)), (hold.columns, 0.5 * V[:, 1:3], centre)]
    z = rng.normal(size=6)
    both, parts = prior.Hold(terms), [prior.Hold([t]) for t in terms]
    assert both.cost(z) == pytest.approx(sum(p.cost(z) for p in parts))
    H, g = both.normal_terms(z, 6)
    (H0, g0), (H1, g1) = (p.normal_terms(z, 6) for p in parts)
    np.testing.assert_allclose(H, H0 + H1)
    np.testing.assert_allclose(g, g0 + g1)


def test_a_frame_is_declared_free_of_weak_directions_only_when_it_is():
    """FrameHold skips the eigen-decomposition of O when one Cholesky of O − τ b I (b ≥ the
    largest eigenvalue, Gershgorin) proves every eigenvalue above τ × the largest: never when a
    weak direction exists, and on a well-conditioned O it does skip."""
    hold = _weak_hold([1.0, 4.0], threshold=3e-4)
    rng = np.random.default_rng(11)
    skipped = 0
    for smallest in np.logspace(-6, -1, 40):
        Q = np.linalg.qr(rng.normal(size=(6, 6)))[0]
        mu = np.concatenate([[smallest], rng.uniform(0.2, 1.0, 5)])
        seen = (Q * mu) @ Q.T
        no_weak = hold._surely_no_weak(seen.copy())
        eigenvalues = np.linalg.eigvalsh(seen)
        weak_exists = eigenvalues[0] < 3e-4 * eigenvalues[-1]
        assert not (no_weak and weak_exists), smallest
        if eigenvalues[0] > 1.01 * 3e-4 * np.abs(seen).sum(axis=1).max():
            assert no_weak, smallest         # above τ b: proven, and the eigh skipped
        skipped += no_weak
    assert skipped >= 15
    assert not hold._surely_no_weak(np.diag([1e-5, 1.0, 1.0, 1.0, 1.0, 1.0]))
    hold.weak_threshold = 0.0
    assert hold._surely_no_weak(np.diag([1e-5, 1.0, 1.0, 1.0, 1.0, 1.0]))     # no weak term at all


def test_free_energy_is_the_conditional_energy_of_the_free_modes():
    config = load_config(CONFIGS / "cell-push.yaml")
    model = build.model_for_tracking(config, None)
    hold = prior.FrameHold(model, template_normals(model))
    free = model.mode_energy == 0.0
    assert hold.free_energy.shape == (free.sum(), free.sum())
    # in the prior's basis the free modes' energies are diagonal and positive (Schur complement)
    off = hold.free_energy - np.diag(np.diag(hold.free_energy))
    assert np.abs(off).max() < 1e-6 * np.abs(hold.free_energy).max()
    assert np.all(np.diag(hold.free_energy) > 0)


@pytest.fixture(scope="module")
def cell_push_set(tmp_path_factory):
    return synthetic_set(tmp_path_factory, "cell-push", "control")


@pytest.mark.slow
def test_a_round_cells_rotation_is_pinned_by_its_dent(cell_push_set, tmp_path, monkeypatch):
    """Measured: cell-push control 0.277 px mean fiducial error with the weak-direction energy,
    0.399 px without it (its error then a rotation of up to 1.4°); with the first-frame hold of
    the unseen turn (core/prior.py init_pose_factor) 0.115 and 0.395 px."""
    with_weak = _run(cell_push_set, CONFIGS / "cell-push.yaml", tmp_path / "weak")
    monkeypatch.setattr(prior.FrameHold, "weak_factor",
                        lambda self, eig, alpha: np.zeros((len(self.columns), 0)))
    without = _run(cell_push_set, CONFIGS / "cell-push.yaml", tmp_path / "none")
    assert with_weak["fiducial_mean_px"] <= 0.3
    assert without["fiducial_mean_px"] > 0.35
    assert with_weak["hausdorff_max_px"] <= 1.5


def test_the_first_frame_keeps_the_init_pose_where_the_outline_sees_nothing():
    """On the first frame the pose part of the directions O does not see at all (eigenvalue
    below NULL_THRESHOLD × the largest) is held to the start, INIT_HOLD μ_max (v_poseᵀ Δz)²;
    a merely weak direction (1e-5) is left to the weak-direction energy, and the modes stay free."""
    hold = _weak_hold([1.0, 4.0])
    d = np.array([0.6, 0.0, 0.0, 0.0, 0.48, 0.64])             # rotation + two modes, unit length
    others = np.linalg.svd(np.eye(6) - np.outer(d, d))[0][:, :5]
    V = np.column_stack([d, others])
    mu_max = 5.0
    F = hold.init_pose_factor((np.array([1e-9, 1.0, 2.0, 3.0, 4.0, mu_max]), V))
    assert F.shape == (6, 1) and np.all(F[4:] == 0.0)
    rng = np.random.default_rng(5)
    for _ in range(5):
        dz = rng.normal(size=6)
        expected = prior.INIT_HOLD * mu_max * (d[:4] @ dz[:4]) ** 2
        assert float(np.sum((F.T @ dz) ** 2)) == pytest.approx(expected, rel=1e-12)
    weak_only = np.array([1e-5 * mu_max, 1.0, 2.0, 3.0, 4.0, mu_max])
    assert hold.init_pose_factor((weak_only, V)).shape[1] == 0


def test_under_an_occluder_the_full_stage_restarts_from_the_last_turn():
    """weak_restart takes back the pose-only stage's move along the weak directions of O (and
    only that): their coordinates become the start's, every other one stays the stage's, and the
    outline's normal motion is unchanged up to what those directions move it."""
    hold = _weak_hold([1.0, 4.0], threshold=1e-3)
    hold.columns = np.array([0, 1, 2, 3, 5, 7])                 # pose + the free modes 1 and 3
    columns, others = hold.columns, np.array([4, 6, 8])         # the penalised modes 0, 2, 4
    rng = np.random.default_rng(9)
    V = np.linalg.qr(rng.normal(size=(6, 6)))[0]
    mu = np.array([1e-7, 2e-4, 0.3, 0.5, 0.8, 1.0])            # two weak directions
    start = rng.normal(size=9)
    z = start + rng.normal(size=9)                              # moved everywhere
    restarted = hold.weak_restart((mu, V), z, start)
    weak, seen = V[:, :2], V[:, 2:]
    np.testing.assert_allclose(weak.T @ restarted[columns], weak.T @ start[columns], atol=1e-12)
    np.testing.assert_allclose(seen.T @ restarted[columns], seen.T @ z[columns], atol=1e-12)
    np.testing.assert_array_equal(restarted[others], z[others])  # outside pose + free: z's
    assert not np.shares_memory(restarted, z)
    # J with JᵀJ = O: the normal motion changes by |J Δ|² = Σ_weak μ (v_wᵀ Δ)², here ≤ 2e-4 |Δ|²
    J = (V * np.sqrt(mu)) @ V.T
    change = J @ (restarted - z)[columns]
    assert change @ change <= 2e-4 * np.sum((restarted - z) ** 2) + 1e-15
    # without a weak direction nothing moves
    none_weak = np.array([0.2, 0.3, 0.4, 0.5, 0.8, 1.0])
    np.testing.assert_array_equal(hold.weak_restart((none_weak, V), z, start), z)


def test_the_restart_applies_only_under_an_occluder():
    """FrameHold.update returns the pose-only stage's z itself without covered points, and
    under an occluder the restarted point, which takes the turn back towards the fit's start."""
    from bemtrack_cli.core.edges import NearestEdge
    from bemtrack_cli.core.geometry import Pose
    from bemtrack_cli.core.track import make_problem, template_xy
    config = load_config(CONFIGS / "cell-push.yaml")
    model = build.model_for_tracking(config, None)
    problem = make_problem(model, build.settings_from_config(config))
    coeffs = np.zeros(model.n_modes)
    coeffs[np.flatnonzero(model.mode_energy == 0)[0]] = 6.0     # a deformed cell
    pose = Pose(320.0, 240.0, 0.0, 1.0)
    z = problem.pack(pose, coeffs)
    points = template_xy(model, pose, coeffs)
    edges = NearestEdge(points, template_normals(model))
    start = z.copy()
    start[0] -= 0.5                                             # the last frame's turn, 0.4° off
    assert problem.frame_prior.update(problem, edges, z, start=start) is z
    assert problem.frame_prior.had_weak                         # weak directions, no cover
    covered = points[:, 0] < 290.0                              # the clamped side
    problem.covered, problem.full_weights = covered, problem.point_weights
    problem.point_weights = problem.full_weights * ~covered
    restarted = problem.frame_prior.update(problem, edges, z, start=start)
    assert restarted is not z and np.abs(restarted - z).max() > 1e-3
    assert abs(restarted[0] - start[0]) < abs(z[0] - start[0])  # turned back towards the start
    np.testing.assert_array_equal(problem.frame_prior.update(problem, edges, z, start=z), z)


@pytest.fixture(scope="module")
def aspiration_occlusion_seed4(tmp_path_factory):
    from bemtrack_cli.synth_cmd import write_synthetic_set
    folder = tmp_path_factory.mktemp("fidelity") / "cell-aspiration-occlusion-4"
    write_synthetic_set("cell-aspiration", "occlusion", folder, seed=4)
    return folder


@pytest.mark.slow
def test_a_covered_cells_turn_does_not_drift(aspiration_occlusion_seed4, tmp_path, monkeypatch):
    """cell-aspiration occlusion, seed 4 (its clamped side covered): 0.277 px mean fiducial
    error with the full stage restarted from the last turn (core/prior.py weak_restart);
    1.510 px without, the turn drifting to 4.6° off by the last frame (measured)."""
    config = CONFIGS / "cell-aspiration.yaml"
    restarted = track_and_evaluate(aspiration_occlusion_seed4, config, tmp_path / "restart")["summary"]
    monkeypatch.setattr(prior.FrameHold, "weak_restart", lambda self, eig, z, start: z)
    drifting = track_and_evaluate(aspiration_occlusion_seed4, config, tmp_path / "drift")["summary"]
    assert restarted["fiducial_mean_px"] <= 0.4 and restarted["fiducial_shape_px"] <= 0.1
    assert drifting["fiducial_mean_px"] > 1.0


@pytest.mark.slow
def test_a_round_cells_first_frame_keeps_its_initial_turn(cell_push_set, tmp_path, monkeypatch):
    """cell-push control (seed 0): 0.115 px mean, 0.449 px max fiducial error with the
    first-frame hold of the unseen turn; 0.277 / 1.267 px without it (measured), when the edge
    noise turned the undented circle on frame 0 and later frames kept a turn of up to 1°."""
    held = _run(cell_push_set, CONFIGS / "cell-push.yaml", tmp_path / "held")
    monkeypatch.setattr(prior.FrameHold, "init_pose_factor",
                        lambda self, eig: np.zeros((len(self.columns), 0)))
    free = _run(cell_push_set, CONFIGS / "cell-push.yaml", tmp_path / "free")
    assert held["fiducial_mean_px"] <= 0.2 and held["fiducial_max_px"] <= 1.0
    assert free["fiducial_mean_px"] > 0.25 and free["fiducial_max_px"] > 1.0
