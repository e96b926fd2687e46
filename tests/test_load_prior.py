"""The contact-traction prior (core/prior.py load_prior, optimizer.load_prior; issue 11)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from fidelity_helpers import synthetic_set, track_and_evaluate
from scipy.linalg import eigh

from bemtrack_cli import build
from bemtrack_cli.config import load_config
from bemtrack_cli.core import bem, forces, prior
from bemtrack_cli.core.mesh import build_mesh, element_geometry, shape_functions
from bemtrack_cli.core.model import build_model
from bemtrack_cli.core.quadrature import gauss_legendre
from bemtrack_cli.core.track import template_normals
from bemtrack_cli.errors import ConfigError

BEAM_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "beam.yaml"
BEAM = np.array([[-150, -10], [150, -10], [150, 10], [-150, 10]], float)


@pytest.fixture(scope="module")
def beam_model():
    mesh = build_mesh(BEAM, 64)
    mask = forces.traction_dof_mask(mesh, [(1, 2), (3, 0)])
    model = build_model(mesh, bem.Material(1e6, 0.3), load_mask=mask)
    model = forces.clamp_modes(model, [(3, 0)])
    model = prior.unobserved_prior(model, template_normals(model))[0]
    contact = np.flatnonzero(forces.element_coverage(mesh, [(1, 2)]) > 0.5)
    return model, contact


def test_the_gram_is_the_contact_tractions_squared_integral(beam_model):
    """cᵀ G c against |t|² summed over Gauss points of the contact elements, t interpolated from
    the mode tractions with the elements' own shape functions."""
    model, contact = beam_model
    G = prior.contact_traction_gram(model, contact)
    c = np.random.default_rng(0).normal(size=G.shape[0])
    t = (model.mode_tractions @ c).reshape(model.mesh.n_elements, 3, 2)[contact]   # nodal
    g, w = gauss_legendre(12)
    nodes = model.mesh.nodes[model.mesh.elements[contact]]
    _, jac, _ = element_geometry(nodes[:, None], np.broadcast_to(g, (len(contact), len(g))))
    at_points = np.einsum("qb,ebk->eqk", shape_functions(g), t)
    direct = float(np.sum(jac * w * np.sum(at_points**2, axis=2)))
    assert c @ G @ c == pytest.approx(direct, rel=1e-10)
    assert np.all(np.linalg.eigvalsh(G) >= -1e-9 * np.abs(G).max())
    assert not prior.contact_traction_gram(model, []).any()


def test_the_softest_contact_load_gets_kappa_times_what_the_edges_see(beam_model):
    """The defining scale: on the generalized eigenvector v of (G, O) with the least eigenvalue
    the prior's cost is κ · vᵀ O v (O regularised as in load_prior), and on a load r/r₀ times
    stiffer κ r/r₀ times what the edges see."""
    model, contact = beam_model
    kappa = 1e-4
    term = prior.load_prior(model, template_normals(model), contact, kappa)
    G = prior.contact_traction_gram(model, contact)
    seen = prior.observability(model.template_map, template_normals(model))
    seen = 0.5 * (seen + seen.T) + 1e-6 * np.abs(seen).max() * np.eye(len(seen))
    r, V = eigh(G, seen)
    z = lambda v: np.concatenate([np.zeros(4), v])          # noqa: E731
    soft, stiff = V[:, 0], V[:, -1]
    assert term.cost(z(soft)) == pytest.approx(kappa * soft @ seen @ soft, rel=1e-6)
    assert term.cost(z(stiff)) == pytest.approx(kappa * r[-1] / r[0] * stiff @ seen @ stiff, rel=1e-6)
    assert r[-1] / r[0] > 1e4          # the beam's axial loads: far stiffer than its bending
    assert term.cost(np.concatenate([[0.3, 50.0, 320.0, 240.0], np.zeros(len(G))])) == 0.0


def test_off_without_strength_or_declared_contact(beam_model):
    model, contact = beam_model
    normals = template_normals(model)
    assert prior.load_prior(model, normals, contact, 0.0) is None
    assert prior.load_prior(model, normals, None, 1e-4) is None
    assert prior.load_prior(model, normals, [], 1e-4) is None


@pytest.fixture(scope="module")
def beam_set(tmp_path_factory):
    return synthetic_set(tmp_path_factory, "beam", "control")


@pytest.mark.slow
def test_the_beams_tip_force_with_and_without_the_load_prior(beam_set, tmp_path):
    """beam control (seed 0): the tip force at the last frame is 0.014 of the truth off with
    configs/beam.yaml's optimizer.load_prior (at most 0.040 on the loaded frames), 0.619 without
    (measured); the outline is the same, 0.129 / 0.127 px mean fiducial error. The issue's
    targets: 0.05 at the last frame, 0.10 on every frame with a quarter of the peak load."""
    on = track_and_evaluate(beam_set, BEAM_CONFIG, tmp_path / "on")["summary"]
    off = track_and_evaluate(beam_set, BEAM_CONFIG, tmp_path / "off", "optimizer.load_prior=0")["summary"]
    assert on["force_error_contact_last"] <= 0.05 and on["force_error_contact_loaded_max"] <= 0.10
    assert off["force_error_contact_last"] > 0.3
    assert on["fiducial_mean_px"] <= 0.15 and off["fiducial_mean_px"] <= 0.15
    # the body's own rotation is the clamped support's (rotation_deg + ω): within 0.04° of the
    # truth's pose on every frame (measured), while the pose's own turns 5.4° at the last
    truth = [p["rotation_deg"] for p in json.loads((beam_set / "truth.json").read_text())["poses"]]
    with open(tmp_path / "on" / "poses.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    body = np.array([float(r["body_rotation_deg"]) for r in rows])
    np.testing.assert_allclose(body, truth, atol=0.1)
    assert float(rows[-1]["rotation_deg"]) - truth[-1] > 3.0


def test_the_key_needs_declared_contact_and_names_it():
    with pytest.raises(ConfigError) as error:
        load_config(BEAM_CONFIG, ["loads.contact=null", "optimizer.load_prior=1e-4"])
    assert "optimizer.load_prior" in str(error.value) and "loads.contact" in str(error.value)
    with pytest.raises(ConfigError, match="optimizer.load_prior"):
        load_config(BEAM_CONFIG, ["optimizer.load_prior=2"])


def test_the_settings_carry_the_tip_face_elements_with_either_prior():
    """configs/beam.yaml: the tip face is elements 30 and 31 of 64 (two 10 px elements); the
    contact elements reach the tracker with the energy prior too (the hold's do not)."""
    for overrides in ([], ["optimizer.prior=energy"]):
        settings = build.settings_from_config(load_config(BEAM_CONFIG, overrides))
        assert settings.load_prior == 1e-4 and settings.load_elements == (30, 31)
    assert build.settings_from_config(load_config(BEAM_CONFIG, ["optimizer.load_prior=0"])).load_elements is None
