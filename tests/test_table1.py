"""The paper's Table 1 as a regression suite on the bundled sample sets (CI runs this).

Runs `bemtrack evaluate --suite configs/table1.yaml` end to end (train the NN classifier on the
training set, track 5 variants × 3 sets of 8 frames) and checks the paper's findings with our
thresholds: least squares fails under occlusion and clutter, every Cauchy row stays below 1 px on
control and occlusion, and the NN classifier keeps Cauchy on the object among spurious edges.
"""

import csv
import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from bemtrack_cli.cli import main

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    out = tmp_path_factory.mktemp("table1")
    result = CliRunner().invoke(main, ["evaluate", "--suite", str(REPO / "configs" / "table1.yaml"),
                                       "-o", str(out), "--check", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output.strip().splitlines()[-1])["failures"] == []
    with open(out / "table.csv", newline="") as stream:
        rows = list(csv.DictReader(stream))
    assert (out / "table.md").exists() and (out / "table.png").exists()
    return {(r["variant"], r["set"]): float(r["ours"]) for r in rows}


def test_least_squares_fails_under_occlusion_and_clutter(table):
    for set_name in ("occlusion", "spurious"):
        assert table["LSE-C", set_name] >= 5 * table["CE-C+NNC", set_name], set_name
    assert table["LSE-C", "occlusion"] >= 5 * table["CE-C", "occlusion"]


@pytest.mark.parametrize("variant", ["CE-C", "CE-C+IntC", "CE-C+NNC"])
def test_cauchy_rows_stay_below_one_pixel(table, variant):
    assert table[variant, "control"] <= 1.0
    assert table[variant, "occlusion"] <= 1.0


def test_nn_classifier_keeps_cauchy_on_the_object_among_spurious_edges(table):
    """The paper's Fig. 18: with Eq. 2 distances Cauchy alone is pulled off by the clutter and the
    NN classifier keeps it on the object; bemtrack's default distance holds either way."""
    assert table["CE-C+NNC", "spurious"] <= 1.0
    assert table["CE-C-Eq2", "spurious"] >= 3.0
    assert table["CE-C+NNC-Eq2", "spurious"] <= 0.2 * table["CE-C-Eq2", "spurious"]
