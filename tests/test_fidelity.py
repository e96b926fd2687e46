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


# --------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def block_set(tmp_path_factory):
    from bemtrack_cli.synth_cmd import write_synthetic_set
    folder = tmp_path_factory.mktemp("fidelity") / "block" / "control"
    write_synthetic_set("block", "control", folder)
    return folder


def _track(folder: Path, out: Path, *overrides: str) -> dict:
    args = ["track", str(folder), "--config", str(BLOCK), "-o", str(out), "--no-overlays", "-q"]
    for override in overrides:
        args += ["--set", override]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(main, ["evaluate", str(out), "--truth", str(folder), "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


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
