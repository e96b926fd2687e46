"""scripts/hidden_observability.py: the pose's deviation per px of edge noise, whole and hidden."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from bemtrack_cli import build
from bemtrack_cli.config import load_config
from bemtrack_cli.core.track import make_problem

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("hidden_observability",
                                                  ROOT / "scripts" / "hidden_observability.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def block_problem():
    config = load_config(ROOT / "configs" / "block.yaml")
    return make_problem(build.model_for_tracking(config, None), build.settings_from_config(config))


def test_the_rows_are_each_points_normal_motion(script, block_problem):
    """A pure shift by (1, 0) moves each point along its normal by n_x; a unit scale step by
    n · (r − r̄); checked against the template's own transform by finite differences."""
    problem = block_problem
    rows = script.normal_rows(problem)
    z = problem.pack(build.init_pose(load_config(ROOT / "configs" / "block.yaml")),
                     np.zeros(problem.n_modes))
    base = problem.transform(z).copy()
    for column in (0, 1, 2, 3, 4, 9):
        step = np.zeros(len(z))
        step[column] = 1e-6
        moved = (problem.transform(z + step) - base) / 1e-6
        # z's pose entries are θ·ρ and S·ρ (core/optimize.py): per unit θ / S divide by ρ
        per_unit = moved * (problem.radius if column < 2 else 1.0)
        normal_motion = np.einsum("ij,ij->i", per_unit, problem.ref_normals)
        np.testing.assert_allclose(normal_motion, rows[:, column], atol=1e-4)


def test_hiding_the_blocks_left_side_leaves_its_scale_unpinned(script, block_problem):
    visible = np.ones(len(block_problem.ref), bool)
    whole = script.pose_deviations(block_problem, visible)
    assert np.all(np.isfinite(whole)) and whole[1] < 0.01
    hidden = script.pose_deviations(block_problem, block_problem.ref[:, 0] >= -40.0)
    assert (whole[1] / hidden[1]) ** 2 < 1e-3          # under 0.1 % of the scale's information
    assert np.all(hidden > whole)


def test_the_script_prints_a_row_per_cut(script, capsys):
    assert script.main([str(ROOT / "configs" / "block.yaml"), "--hide-below", "-40"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4 and lines[3].split()[:3] == ["x", "<", "-40"]
