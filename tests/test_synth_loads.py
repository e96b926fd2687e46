"""Truth loads of the synthetic bodies: the FEM's applied loads, support reactions and profiles.

The applied resultant is checked against an independent quadrature of the traction profile, the
reactions against equilibrium (applied = −reaction), and the solution against mesh refinement.
"""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from bemtrack_cli.cli import main
from bemtrack_cli.files import read_json
from bemtrack_cli.synth import sequences as synthetic

NEW_BODIES = ("block", "cell-push", "cell-aspiration", "beam")
EQUILIBRIUM_RTOL = 1e-8      # reactions balance the consistent loads to solver round-off
QUADRATURE_RTOL = 1e-6       # FEM consistent loads vs an independent Gauss–Legendre integral
COARSE_H = {"block": 6.0, "cell-push": 6.0, "cell-aspiration": 6.0, "beam": 4.0}


def profile_resultant(body: synthetic.Body, traction_max: float, n_gauss: int = 400) -> np.ndarray:
    """∫ t ds and ∫ (x t_y − y t_x) ds over the loaded edges, Gauss–Legendre on each edge."""
    xi, w = np.polynomial.legendre.leggauss(n_gauss)
    total = np.zeros(3)
    for i in body.loaded_edges:
        a, b = body.edge(i)
        length = np.linalg.norm(b - a)
        xy = 0.5 * (a + b) + 0.5 * xi[:, None] * (b - a)
        along = (b - a) / length
        normal = np.repeat(np.array([[along[1]], [-along[0]]]), n_gauss, axis=1)
        t = traction_max * body.traction(xy.T, normal).T
        weights = 0.5 * length * w
        total += [weights @ t[:, 0], weights @ t[:, 1], weights @ (xy[:, 0] * t[:, 1] - xy[:, 1] * t[:, 0])]
    return total


def scale_of(vector: np.ndarray) -> float:
    return float(np.linalg.norm(vector[:2]))


@pytest.mark.parametrize("name", NEW_BODIES)
def test_applied_load_is_balanced_by_the_supports(name):
    model = synthetic.body_model(name, COARSE_H[name])
    applied, reaction = model.unit_field.applied_resultant(), model.unit_field.reaction_resultant()
    size = scale_of(applied)
    assert size > 0
    np.testing.assert_allclose(applied[:2], -reaction[:2], atol=EQUILIBRIUM_RTOL * size)
    extent = float(np.ptp(model.body.contour, axis=0).max())
    assert abs(applied[2] + reaction[2]) <= EQUILIBRIUM_RTOL * size * extent


@pytest.mark.parametrize("name", NEW_BODIES)
def test_applied_load_matches_an_independent_integral_of_the_profile(name):
    model = synthetic.body_model(name, COARSE_H[name])
    expected = profile_resultant(model.body, model.traction_max)
    extent = float(np.ptp(model.body.contour, axis=0).max())
    got = model.unit_field.applied_resultant()
    size = scale_of(expected)
    np.testing.assert_allclose(got[:2], expected[:2], atol=QUADRATURE_RTOL * size)
    assert abs(got[2] - expected[2]) <= QUADRATURE_RTOL * size * extent


@pytest.mark.slow
def test_block_dent_and_reaction_converge_on_refinement():
    """Peak dent per unit traction and the support reaction: successive differences shrink."""
    dents, reactions = [], []
    for h in (8.0, 4.0, 2.0):
        body = synthetic.get_body("block")
        field = synthetic._solve_unit_traction(body, h)
        dents.append(float(field.displacement(np.array([[0.0, -55.0]]))[0, 1]))
        reactions.append(field.reaction_resultant()[1])
    d1, d2 = abs(dents[1] - dents[0]), abs(dents[2] - dents[1])
    assert d2 < 0.5 * d1, dents
    assert d2 < 0.01 * abs(dents[2]), dents
    # the reaction equals the applied load on every mesh (equilibrium is exact, not asymptotic)
    np.testing.assert_allclose(reactions, reactions[0], rtol=1e-6)


@pytest.mark.slow
def test_block_is_dented_at_least_ten_percent_of_its_height():
    model = synthetic.body_model("block")
    dent = model.displacement(np.array([[0.0, -55.0]]), 1.0)[0]
    assert dent[1] >= 0.10 * 110.0
    assert abs(dent[0]) < 1e-6 * dent[1]  # symmetric


def test_cell_push_exceeds_fifteen_percent_of_the_radius():
    model = synthetic.body_model("cell-push", COARSE_H["cell-push"])
    tip = model.displacement(np.array([[70.0, 0.0]]), 1.0)[0]
    assert -tip[0] >= 0.15 * 70.0


def test_aspiration_pulls_the_cell_into_the_pipette():
    model = synthetic.body_model("cell-aspiration", COARSE_H["cell-aspiration"])
    tip = model.displacement(np.array([[70.0, 0.0]]), 1.0)[0]
    assert tip[0] >= 0.15 * 70.0  # outwards, along +x into the pipette


def test_beam_tip_deflection_is_large():
    model = synthetic.body_model("beam", COARSE_H["beam"])
    tip = model.displacement(np.array([[150.0, 0.0]]), 1.0)[0]
    assert tip[1] >= 1.5 * 20.0 - 1.0  # at least ~1.5 beam thicknesses


def test_truth_loads_follow_load_factor_and_pose():
    frames = synthetic.make_sequence("beam", "control", mesh_size=COARSE_H["beam"])
    model = synthetic.body_model("beam", COARSE_H["beam"])
    loads = synthetic.truth_loads(model, frames)
    assert loads["regions"] == {"contact": [1, 2], "support": [3, 0]}
    unit = model.unit_field.applied_resultant()
    for frame, row in zip(frames, loads["frames"]):
        c, s = np.cos(np.deg2rad(frame.pose.rotation_deg)), np.sin(np.deg2rad(frame.pose.rotation_deg))
        force = frame.load * frame.pose.scale * np.array([c * unit[0] - s * unit[1],
                                                          s * unit[0] + c * unit[1]])
        got = [row["contact"]["fx"], row["contact"]["fy"]]
        np.testing.assert_allclose(got, force, atol=1e-9 * scale_of(unit))
        moment = unit[2] * frame.load * frame.pose.scale ** 2
        assert row["contact"]["moment"] == pytest.approx(moment, rel=1e-12, abs=1e-9)
        np.testing.assert_allclose(row["support"]["fy"], -row["contact"]["fy"], rtol=1e-6, atol=1e-9)
    assert loads["frames"][0]["contact"]["fy"] == 0.0
    profile = loads["traction_profile"]["contact"]
    assert len(profile["reference_xy"]) == len(profile["traction"]) >= 20


def test_region_ranges_of_the_cells_wrap_past_vertex_zero():
    assert synthetic.get_body("cell-push").regions["contact"] == (94, 2)
    assert synthetic.get_body("cell-push").regions["support"] == (43, 53)
    assert synthetic.get_body("block").regions == {"contact": (0, 1), "support": (2, 3)}


@pytest.mark.slow
def test_synth_cli_writes_truth_loads(tmp_path):
    out = tmp_path / "block"
    result = CliRunner().invoke(main, ["synth", "block", "control", "-o", str(out)])
    assert result.exit_code == 0, result.output
    truth = read_json(out / "truth.json")
    last = truth["loads"]["frames"][-1]
    assert set(last) == {"frame", "load", "contact", "support"}
    assert set(last["contact"]) == {"fx", "fy", "moment"}
    assert last["contact"]["fy"] > 0  # the indenter pushes into the top face (+y)
    assert truth["fem"]["traction_profile"].startswith("Gaussian")
    assert len(list(out.glob("*.png"))) == 8
