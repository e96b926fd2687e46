"""scripts/fidelity_draws.py: the fidelity suite on several draws of its sets."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import yaml

from bemtrack_cli.suite import load_suite

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("fidelity_draws", ROOT / "scripts" / "fidelity_draws.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_draw_is_within_the_limits_only_when_mean_and_worst_are(script):
    results = {0: {"beam-control": (0.29, 0.9), "beam-spurious": (0.61, 5.0)},
               1: {"beam-control": (0.29, 1.1), "beam-spurious": (0.59, 5.0)},
               2: {"beam-control": (0.31, 0.5), "beam-spurious": (0.20, 9.0)}}
    header, control, spurious = (line.split() for line in script.table(results))
    assert header[1:7] == ["seed", "0", "seed", "1", "seed", "2"]
    # seed 1's worst fiducial is over 1.0 px, seed 2's mean over 0.3 px
    assert control[10:] == ["0.297", "1/3", "≤", "0.3", "/", "1"]
    # off the controls only the mean counts
    assert spurious[10:] == ["0.467", "2/3", "≤", "0.6"]


def test_the_suite_of_a_draw_points_at_its_own_folders(script, tmp_path):
    base = yaml.safe_load(script.SUITE.read_text())
    suite = script.seed_suite(base, tmp_path / "seed3", ["optimizer.hold=0"])
    assert all(entry["path"].startswith(str((tmp_path / "seed3").resolve())) for entry in suite["sets"])
    assert "thresholds" not in suite and suite["variants"][0]["set"] == {"optimizer.hold": 0}
    for entry in suite["sets"]:                  # stand-ins for the drawn sets
        Path(entry["path"]).mkdir(parents=True)
        (Path(entry["path"]) / "fiducials.csv").write_text("frame,id,x,y\n")
    file = tmp_path / "suite.yaml"
    file.write_text(yaml.safe_dump(suite))
    loaded = load_suite(file)                     # a valid suite file: sets and configs found
    assert [s.name for s in loaded.sets] == [entry["name"] for entry in base["sets"]]


@pytest.mark.slow
def test_two_draws_of_one_set_are_tracked_and_tabled(script, tmp_path, capsys):
    data, out = tmp_path / "data", tmp_path / "out"
    assert script.main(["--seeds", "0", "1", "--sets", "beam-control", "--data", str(data),
                        "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    row = lines[1].split()
    assert len(lines) == 2 and row[0] == "beam-control"
    for seed in (0, 1):
        truth = json.loads((data / f"seed{seed}" / "beam" / "control" / "truth.json").read_text())
        assert truth["seed"] == seed
        assert (out / f"seed{seed}" / "suite.json").is_file()
    # the two draws differ, and the tracked beam meets the control limits on both
    means = [float(row[k]) for k in (1, 4)]
    assert means[0] != means[1] and max(means) <= 0.3 and row[8] == "2/2"
    # the same folder asked for with another noise level is refused, not silently reused
    with pytest.raises(SystemExit, match="Error: .*was drawn with .*noise_sigma_grey.*remove it"):
        script.main(["--seeds", "0", "--sets", "beam-control", "--data", str(data), "--out", str(out),
                     "--noise", "0"])
