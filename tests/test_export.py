"""`bemtrack export` (napari, ImageJ RoiSet, wide CSV), `load_run`, and the CLI conventions:
--json on stdout, -o - refused, exit codes 0/1/2/3, help examples, config --example, info."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import roifile
from click.testing import CliRunner

from bemtrack_cli import files
from bemtrack_cli.cli import EXIT_REGRESSION, main
from bemtrack_cli.runs import load_run

REPO = Path(__file__).resolve().parents[1]
CONTROL = REPO / "sample_data" / "gripper" / "control"
GRIPPER = REPO / "configs" / "gripper.yaml"


def invoke(*args, expect=0):
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert result.exit_code == expect, result.output
    assert "Traceback" not in result.output
    return result


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "run"
    invoke("track", CONTROL, "-c", GRIPPER, "-o", out, "--frames", "0-2", "--no-overlays", "-q")
    return out


def table(path: Path) -> dict[str, np.ndarray]:
    return files.read_csv_columns(path, [])


@pytest.mark.slow
def test_napari_tracks_and_shapes_are_t_y_x(run_dir, tmp_path):
    result = invoke("export", run_dir, "--to", "napari", "-o", tmp_path / "napari", "--json")
    report = json.loads(result.stdout)
    assert report["tracks"] == 6 and report["shapes"] == 3 and report["tracks_of"] == "fiducials"
    tracks = np.loadtxt(tmp_path / "napari" / "tracks.csv", delimiter=",", skiprows=1)
    fiducials = table(run_dir / "fiducials.csv")
    assert (tmp_path / "napari" / "tracks.csv").read_text().splitlines()[0] == "track_id,t,y,x"
    for track_id, t, y, x in tracks:
        row = (fiducials["id"] == track_id) & (fiducials["frame"] == t)
        assert (fiducials["x"][row][0], fiducials["y"][row][0]) == (x, y)
    # napari wants tracks sorted by id then time
    assert np.array_equal(tracks[np.lexsort((tracks[:, 1], tracks[:, 0]))], tracks)
    shapes = table(tmp_path / "napari" / "shapes.csv")
    assert list(shapes) == ["index", "shape-type", "vertex-index", "axis-0", "axis-1", "axis-2"]
    contour = table(run_dir / "contour.csv")
    second = shapes["index"] == 1
    assert set(shapes["shape-type"]) == {"polygon"} and set(shapes["axis-0"][second]) == {1}
    np.testing.assert_array_equal(shapes["axis-1"][second], contour["y"][contour["frame"] == 1])
    np.testing.assert_array_equal(shapes["axis-2"][second], contour["x"][contour["frame"] == 1])


def test_imagej_roiset_reads_back_with_roifile(run_dir, tmp_path):
    invoke("export", run_dir, "--to", "imagej", "-o", tmp_path / "RoiSet.zip")
    rois = roifile.roiread(tmp_path / "RoiSet.zip")
    assert [roi.name for roi in rois] == ["frame 0000", "frame 0001", "frame 0002"]
    assert [roi.position for roi in rois] == [1, 2, 3]          # ImageJ stack positions, 1-based
    assert all(roi.roitype == roifile.ROI_TYPE.POLYGON for roi in rois)
    contour = table(run_dir / "contour.csv")
    frame2 = np.column_stack([contour["x"], contour["y"]])[contour["frame"] == 2]
    # ImageJ's pixel corners: bemtrack x + 0.5 (float32 sub-pixel coordinates)
    np.testing.assert_allclose(rois[2].coordinates(), frame2 + 0.5, atol=1e-4)
    # and bemtrack reads its own export back as a template
    points, kind = files.read_imagej_roi(tmp_path / "RoiSet.zip", 2)
    assert kind == "polygon"
    np.testing.assert_allclose(points, frame2, atol=1e-4)
    bad = invoke("export", run_dir, "--to", "imagej", "-o", tmp_path / "rois.txt", expect=1)
    assert "writes a RoiSet .zip" in bad.output


def test_wide_csv_has_one_row_per_frame(run_dir, tmp_path):
    invoke("export", run_dir, "--to", "csv", "-o", tmp_path / "wide.csv")
    with open(tmp_path / "wide.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["frame"] for r in rows] == ["0", "1", "2"]
    fiducials = table(run_dir / "fiducials.csv")
    pick = (fiducials["frame"] == 1) & (fiducials["id"] == 5)
    assert float(rows[1]["fiducial5_x"]) == fiducials["x"][pick][0]
    poses = table(run_dir / "poses.csv")
    assert float(rows[2]["rotation_deg"]) == poses["rotation_deg"][2]
    assert float(rows[2]["body_rotation_deg"]) == poses["body_rotation_deg"][2]
    to_stdout = invoke("export", run_dir, "--to", "csv", "-o", "-")
    assert to_stdout.stdout == (tmp_path / "wide.csv").read_text()


def test_stdout_is_refused_for_file_formats(run_dir):
    result = invoke("export", run_dir, "--to", "napari", "-o", "-", expect=2)
    assert "'-' (stdout) works only with --to csv" in result.output


def test_load_run_returns_tables(run_dir):
    run = load_run(run_dir, as_pandas=False)
    assert run["poses"]["frame"].tolist() == [0, 1, 2]
    assert run["fiducials"]["id"].dtype.kind == "i"
    assert set(run["forces"]) >= {"frame", "region", "fx", "fy", "moment"}
    assert run["run"]["status"] == "complete"
    try:
        import pandas  # noqa: F401
    except ImportError:
        assert isinstance(load_run(run_dir)["nodes"], dict)       # no pandas: dicts of arrays
    else:
        frame = load_run(run_dir)["nodes"]
        assert list(frame.columns) == ["frame", "node", "x", "y"]


# ---------------------------------------------------------------------------- CLI conventions

@pytest.mark.parametrize("command", ["mesh", "precompute", "track", "train-classifier", "evaluate",
                                     "synth", "export", "info", "config"])
def test_every_command_has_short_help_an_example_and_json(command):
    assert command in invoke("--help").output
    text = invoke(command, "--help").output
    assert "Example:" in text and f"bemtrack {command}" in text and "--json" in text


def test_json_goes_to_stdout_and_text_to_stderr(tmp_path):
    result = invoke("mesh", "-c", GRIPPER, "-o", tmp_path / "mesh.json", "--json")
    payload = json.loads(result.stdout)
    assert payload["command"] == "mesh" and payload["n_nodes"] == 90
    assert "45 elements" in result.stderr and "45 elements" not in result.stdout


def test_mesh_over_the_first_frame(tmp_path):
    result = invoke("mesh", "-c", GRIPPER, "-o", tmp_path / "mesh.json", "--image", CONTROL, "--json")
    assert str(tmp_path / "mesh-image.png") in json.loads(result.stdout)["outputs"]
    picture = files.read_colour(tmp_path / "mesh-image.png")
    assert picture.shape == (480, 640, 3)


@pytest.mark.parametrize("args", [["mesh", "-c", GRIPPER, "-o", "-"],
                                  ["precompute", "-c", GRIPPER, "-o", "-"],
                                  ["track", CONTROL, "-c", GRIPPER, "-o", "-"]])
def test_dash_output_is_a_usage_error(args):
    result = invoke(*args, expect=2)
    assert "'-' (stdout) is not supported here" in result.output


def test_bad_input_exits_1_and_usage_2(tmp_path):
    invoke("track", tmp_path / "none", "-c", GRIPPER, "-o", tmp_path / "r", expect=1)
    invoke("track", "--frames", expect=2)


def test_failed_check_exits_3(tmp_path, monkeypatch):
    from bemtrack_cli import suite
    monkeypatch.setattr(suite, "load_suite", lambda path: {"stub": path})
    monkeypatch.setattr(suite, "run_suite", lambda spec, out, **kw: {})
    monkeypatch.setattr(suite, "format_suite_table", lambda result: "table")
    monkeypatch.setattr(suite, "check_thresholds", lambda result, spec: ["CE-C control > 0.1"])
    result = invoke("evaluate", "--suite", GRIPPER, "-o", tmp_path / "t", "--check", expect=3)
    assert EXIT_REGRESSION == 3 and "1 threshold(s) failed: CE-C control > 0.1" in result.output
    invoke("evaluate", "--suite", GRIPPER, "-o", tmp_path / "t")          # no --check: 0


def test_config_example_is_shipped_and_matches_configs_example():
    text = invoke("config", "--example").stdout
    assert text == (REPO / "configs" / "example.yaml").read_text()
    assert "template:" in text and "mask:" in text


def test_info_describes_a_sequence(tmp_path):
    import tifffile
    data = np.zeros((3, 2, 20, 30), np.uint16)
    tifffile.imwrite(tmp_path / "h.tif", data, imagej=True, resolution=(2.0, 2.0),
                     metadata={"axes": "TCYX", "unit": "um"})
    payload = json.loads(invoke("info", tmp_path / "h.tif", "--channel", "1", "--json").stdout)
    assert payload["n_frames"] == 3 and payload["frame_size_rows_cols"] == [20, 30]
    assert payload["dtype"] == "uint16" and payload["channels"] == 2
    assert payload["pixel_spacing_mm"] == pytest.approx(0.5e-3)
    text = invoke("info", CONTROL).output
    assert "8 frames" in text and "640x480 px" in text and "uint8" in text


@pytest.mark.slow
def test_progress_shows_rate_and_eta_when_asked(tmp_path):
    result = invoke("track", CONTROL, "-c", GRIPPER, "-o", tmp_path / "r", "--frames", "0-1",
                    "--no-overlays", "--progress")
    assert "frames/s, ETA" in result.stderr
    quiet = invoke("track", CONTROL, "-c", GRIPPER, "-o", tmp_path / "q", "--frames", "0",
                   "--no-overlays")
    assert "frames/s" not in quiet.stderr                 # not a terminal, no --progress
