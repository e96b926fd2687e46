"""The public Python API: the same numbers as the CLI, configs from dicts, the documented examples."""

import doctest
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

import bemtrack_cli as bt
from bemtrack_cli import api
from bemtrack_cli.cli import main
from bemtrack_cli.config import config_digest
from bemtrack_cli.validate import Loader

REPO = Path(__file__).resolve().parents[1]
GRIPPER_CFG = REPO / "configs" / "gripper.yaml"
CONTROL = REPO / "sample_data" / "gripper" / "control"
SAME_PX = 1e-9     # the API and the CLI run the same code: equal to the last printed digits


def _table(path: Path, id_column: str) -> dict:
    data = np.genfromtxt(path, delimiter=",", names=True)
    return {(int(r["frame"]), int(r[id_column])): (r["x"], r["y"]) for r in data}


@pytest.mark.slow
def test_api_and_cli_give_the_same_contour_and_fiducials(tmp_path):
    out = tmp_path / "cli"
    result = CliRunner().invoke(main, ["track", str(CONTROL), "--config", str(GRIPPER_CFG),
                                       "-o", str(out), "--frames", "0-3", "--no-overlays", "-q"])
    assert result.exit_code == 0, result.output
    results = bt.track(bt.open_sequence(CONTROL, frames="0-3"), bt.load_config(GRIPPER_CFG))
    contour, fiducials = _table(out / "contour.csv", "point"), _table(out / "fiducials.csv", "id")
    assert len(contour) == sum(len(r.contour) for r in results)
    for r in results:
        for i, (x, y) in enumerate(r.contour):
            assert np.hypot(x - contour[r.frame, i][0], y - contour[r.frame, i][1]) <= SAME_PX
        for i, (x, y) in enumerate(r.fiducials):
            assert np.hypot(x - fiducials[r.frame, i][0], y - fiducials[r.frame, i][1]) <= SAME_PX


@pytest.mark.slow
def test_track_iter_takes_arrays_and_reports_the_public_fields():
    from imageio.v3 import imread
    images = [imread(CONTROL / f"{k:03d}.png").astype(float) for k in range(2)]
    config = bt.load_config(GRIPPER_CFG)
    first, second = bt.track_iter(images, config)
    assert (first.frame, second.frame) == (0, 1)
    assert first.contour.shape[1] == 2 and first.nodes.shape == (90, 2)
    assert first.fiducials.shape == (6, 2) and first.tractions.shape == (45, 3, 2)
    assert not first.lost and first.quality > 0.9
    assert second.pose.rotation_deg == pytest.approx(np.degrees(second.pose.theta))
    from_path = bt.track(bt.open_sequence(CONTROL, frames="0-1"), config)
    assert np.array_equal(from_path[1].contour, second.contour)


def test_a_config_dict_equals_the_same_yaml():
    data = yaml.load(GRIPPER_CFG.read_text(), Loader=Loader)
    from_yaml = bt.load_config(GRIPPER_CFG, ["optimizer.max_iter=30"])
    from_dict = bt.load_config(data, ["optimizer.max_iter=30"])
    assert from_dict.to_dict() == from_yaml.to_dict()
    sections = [s for s in from_yaml.to_dict() if s != "fiducials"]
    assert config_digest(from_dict, sections) == config_digest(from_yaml, sections)
    assert from_dict.optimizer.max_iter == 30


def test_a_bad_config_dict_gets_the_cli_messages():
    with pytest.raises(bt.ConfigError, match=r"material.nu: must be in \(-1, 0.5\)"):
        bt.load_config({"template": {"contour": [[0, 0], [40, 0], [40, 30], [0, 30]]},
                        "mesh": {"nodes": 16}, "material": {"E": 1e4, "nu": 0.7}})
    with pytest.raises(bt.ConfigError, match=r"\(from --set\)"):
        bt.load_config(yaml.load(GRIPPER_CFG.read_text(), Loader=Loader), ["mesh.nodes=7"])


def test_python_defaults_are_the_cli_defaults():
    """One home for the defaults: a TrackSettings() built in Python tracks like the config."""
    from bemtrack_cli.build import settings_from_config
    from bemtrack_cli.core.track import TrackSettings
    minimal = bt.load_config({"template": {"contour": [[0, 0], [40, 0], [40, 30], [0, 30]]},
                              "mesh": {"nodes": 16}, "material": {"E": 1e4, "nu": 0.3}})
    assert settings_from_config(minimal) == TrackSettings()


@pytest.mark.slow
def test_a_model_from_build_model_or_a_file_tracks_the_same(tmp_path):
    config = bt.load_config(GRIPPER_CFG)
    result = CliRunner().invoke(main, ["precompute", "--config", str(GRIPPER_CFG),
                                       "-o", str(tmp_path / "model.npz")])
    assert result.exit_code == 0, result.output
    frames = bt.open_sequence(CONTROL, frames="0-1")
    built = bt.track(frames, config, bt.build_model(config))
    loaded = bt.track(frames, config, bt.load_model(tmp_path / "model.npz", config))
    assert np.allclose(built[-1].contour, loaded[-1].contour, atol=1e-9)


@pytest.mark.slow
def test_the_docstring_examples_run(monkeypatch):
    monkeypatch.chdir(REPO)
    failures, tried = doctest.testmod(api, optionflags=doctest.ELLIPSIS)
    assert tried >= 3 and failures == 0


@pytest.mark.slow
def test_the_gripper_example_script(capsys):
    spec = importlib.util.spec_from_file_location("track_gripper", REPO / "examples" / "track_gripper.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    mean_error = example.main()
    assert mean_error == pytest.approx(0.052, abs=0.002)     # the Table 1 CE-C control entry
    assert "mean fiducial error over 8 frames" in capsys.readouterr().out


def test_track_iter_holds_blas_at_one_thread_and_gives_it_back():
    """Frames are tracked with one BLAS thread (bemtrack_cli/threads.py); the caller's limit
    is restored when the iteration ends, also when it is abandoned part way."""
    threadpoolctl = pytest.importorskip("threadpoolctl")
    controller = threadpoolctl.ThreadpoolController()
    if not controller.select(user_api="blas").lib_controllers:
        pytest.skip("no BLAS that threadpoolctl can see")

    def blas_threads():
        return {lib.num_threads for lib in controller.select(user_api="blas").lib_controllers}

    config = bt.load_config(GRIPPER_CFG)
    with threadpoolctl.threadpool_limits(limits=2, user_api="blas"):
        seen = [blas_threads() for _ in bt.track_iter(bt.open_sequence(CONTROL, frames="0-1"), config)]
        assert seen == [{1}, {1}]
        assert blas_threads() == {2}
        frames = bt.track_iter(bt.open_sequence(CONTROL, frames="0-3"), config)
        next(frames)
        assert blas_threads() == {1}
        frames.close()
        assert blas_threads() == {2}
