"""The command line through click's CliRunner: outputs, contracts and every user-error path."""

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from bemtrack_cli import pipeline
from bemtrack_cli.cli import main
from bemtrack_cli.config import load_config

REPO = Path(__file__).resolve().parents[1]
GRIPPER_CFG = REPO / "configs" / "gripper.yaml"
CONTROL = REPO / "sample_data" / "gripper" / "control"

CONTRACT_COLUMNS = {
    "poses.csv": ["frame", "file", "x", "y", "rotation_deg", "scale", "cost", "iterations",
                  "converged", "seconds"],
    "nodes.csv": ["frame", "node", "x", "y"],
    "tractions.csv": ["frame", "element", "local", "x", "y", "tx", "ty"],
    "fiducials.csv": ["frame", "id", "x", "y"],
    "contour.csv": ["frame", "point", "x", "y"],
}


def run(*args, expect=0):
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert result.exit_code == expect, result.output
    assert "Traceback" not in result.output
    return result


def rows(path):
    with open(path, newline="") as stream:
        return list(csv.DictReader(stream))


def header(path):
    with open(path, newline="") as stream:
        return next(csv.reader(stream))


@pytest.fixture(scope="module")
def control_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "control"
    run("track", CONTROL, "--config", GRIPPER_CFG, "-o", out, "-q")
    return out


def test_mesh_command_writes_json_and_preview(tmp_path):
    result = run("mesh", "--config", GRIPPER_CFG, "-o", tmp_path / "mesh.json")
    assert "45 elements, 90 nodes, 6 corners" in result.output
    mesh = json.loads((tmp_path / "mesh.json").read_text())
    assert len(mesh["nodes"]) == 90 and len(mesh["elements"]) == 45
    assert (tmp_path / "mesh.png").stat().st_size > 1000


@pytest.mark.slow
def test_precompute_writes_the_contract_arrays(tmp_path):
    run("precompute", "--config", GRIPPER_CFG, "-o", tmp_path / "model.npz")
    with np.load(tmp_path / "model.npz", allow_pickle=False) as data:
        n = 45
        assert data["nodes"].shape == (2 * n, 2) and data["elements"].shape == (n, 3)
        assert data["A"].shape == (4 * n, 6 * n)
        assert data["P"].shape == (6 * n, 3) and data["Z"].shape == (6 * n, 6 * n - 3)
        assert "__meta__" in data.files


def test_bad_config_is_one_error_and_exit_1(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(GRIPPER_CFG.read_text().replace("nu: 0.3", "nu: 0.5").replace("nodes: 90", "nodes: 91"))
    result = run("mesh", "--config", bad, expect=1)
    assert result.output.startswith("Error: ")
    assert "material.nu: must be in (-1, 0.5), got 0.5" in result.output
    assert "mesh.nodes: must be an even integer" in result.output


def test_self_intersecting_contour_names_the_edges(tmp_path):
    cfg = tmp_path / "bow.yaml"
    cfg.write_text("template: {contour: [[0, 0], [40, 40], [40, 0], [0, 40]]}\nmesh: {nodes: 16}\n"
                   "material: {E: 1000, nu: 0.3}\n")
    result = run("precompute", "--config", cfg, expect=1)
    assert "intersects itself: edge 0-1 crosses edge 2-3" in result.output


@pytest.mark.slow
def test_track_writes_every_contract_file(control_run):
    for name, columns in CONTRACT_COLUMNS.items():
        assert header(control_run / name)[:len(columns)] == columns
    poses = rows(control_run / "poses.csv")
    assert [int(r["frame"]) for r in poses] == list(range(8))
    assert all(r["converged"] == "true" and r["lost"] == "false" for r in poses)
    assert len(rows(control_run / "nodes.csv")) == 8 * 90
    assert len(rows(control_run / "tractions.csv")) == 8 * 45 * 3
    assert len(rows(control_run / "fiducials.csv")) == 8 * 6
    assert "qx" in header(control_run / "tractions.csv")     # thickness given: N/m columns too
    assert len(list((control_run / "overlays").glob("*.png"))) == 8
    info = json.loads((control_run / "run.json").read_text())
    assert info["status"] == "complete" and len(info["frames"]) == 8
    assert info["versions"]["bemtrack"] and info["config"]["mesh"]["nodes"] == 90


@pytest.mark.slow
def test_tracked_control_set_matches_the_fem_truth(control_run):
    result = run("evaluate", control_run, "--truth", CONTROL, "--json")
    summary = json.loads(result.stdout)["summary"]
    assert summary["fiducial_mean_px"] < 0.2          # deformed frames, fiducials inside the body
    assert summary["fiducial_max_px"] < 0.5


@pytest.mark.slow
def test_non_empty_run_dir_needs_force(control_run, tmp_path):
    out = tmp_path / "again"
    shutil.copytree(control_run, out)
    result = run("track", CONTROL, "--config", GRIPPER_CFG, "-o", out, "--frames", "0-1", expect=1)
    assert "not empty; pass --force" in result.output
    run("track", CONTROL, "--config", GRIPPER_CFG, "-o", out, "--frames", "0-1", "--force", "-q")
    assert len(rows(out / "poses.csv")) == 2


@pytest.mark.slow
def test_frames_spec_orders_frames_and_set_overrides_config(tmp_path):
    out = tmp_path / "back"
    run("track", CONTROL, "--config", GRIPPER_CFG, "-o", out, "--frames", "2-0",
        "--set", "optimizer.modes=12", "--set", "init.x=321", "-q")
    assert [r["frame"] for r in rows(out / "poses.csv")] == ["2", "1", "0"]
    info = json.loads((out / "run.json").read_text())
    assert info["config"]["optimizer"]["modes"] == 12 and info["n_modes"] == 12
    assert info["config"]["init"]["x"] == 321


@pytest.mark.slow
def test_stale_model_is_refused(tmp_path):
    run("precompute", "--config", GRIPPER_CFG, "-o", tmp_path / "model.npz")
    result = run("track", CONTROL, "--config", GRIPPER_CFG, "--set", "material.nu=0.25",
                 "--model", tmp_path / "model.npz", "-o", tmp_path / "run", expect=1)
    assert "stale" in result.output and "bemtrack precompute" in result.output


@pytest.mark.slow
def test_model_from_precompute_gives_the_same_track(control_run, tmp_path):
    run("precompute", "--config", GRIPPER_CFG, "-o", tmp_path / "model.npz")
    out = tmp_path / "with_model"
    run("track", CONTROL, "--config", GRIPPER_CFG, "--model", tmp_path / "model.npz", "-o", out,
        "--frames", "0-2", "-q")
    ours = [r["x"] for r in rows(out / "fiducials.csv")]
    reference = [r["x"] for r in rows(control_run / "fiducials.csv")][:len(ours)]
    assert np.allclose(np.array(ours, float), np.array(reference, float), atol=1e-9)


def _interrupted(out, frames_done=3, overrides=(), seq=CONTROL):
    """A run of SEQ into OUT stopped (KeyboardInterrupt) after ``frames_done`` frames."""
    config = load_config(GRIPPER_CFG, list(overrides))

    def stop(done, total, result):
        if done == frames_done:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_track(seq, config, out, progress=stop, overlays=False)


@pytest.mark.slow
def test_interrupted_run_keeps_finished_frames_and_resumes(control_run, tmp_path):
    out = tmp_path / "interrupted"
    _interrupted(out, frames_done=3)
    assert len(rows(out / "poses.csv")) == 3
    assert json.loads((out / "run.json").read_text())["status"] == "interrupted"
    run("track", CONTROL, "--config", GRIPPER_CFG, "-o", out, "--resume", "-q")
    assert [int(r["frame"]) for r in rows(out / "poses.csv")] == list(range(8))
    resumed = np.array([[r["x"], r["y"]] for r in rows(out / "fiducials.csv")], float)
    straight = np.array([[r["x"], r["y"]] for r in rows(control_run / "fiducials.csv")], float)
    assert np.allclose(resumed, straight, atol=1e-9)
    assert json.loads((out / "run.json").read_text())["status"] == "complete"


@pytest.fixture
def sequence_with_bad_frame(tmp_path):
    seq = tmp_path / "seq"
    seq.mkdir()
    for k in range(3):
        shutil.copy(CONTROL / f"{k:03d}.png", seq / f"{k:03d}.png")
    (seq / "001.png").write_bytes(b"not a png at all")
    return seq


@pytest.mark.slow
def test_unreadable_frame_names_the_file(sequence_with_bad_frame, tmp_path):
    result = run("track", sequence_with_bad_frame, "--config", GRIPPER_CFG, "-o", tmp_path / "r",
                 expect=1)
    assert "001.png" in result.output and "--on-bad-frame skip" in result.output
    assert len(rows(tmp_path / "r" / "poses.csv")) == 1      # frame 0 was kept


@pytest.mark.slow
def test_unreadable_frame_can_be_skipped_and_is_recorded(sequence_with_bad_frame, tmp_path):
    result = run("track", sequence_with_bad_frame, "--config", GRIPPER_CFG, "-o", tmp_path / "r",
                 "--on-bad-frame", "skip")
    assert "1 skipped" in result.output
    poses = rows(tmp_path / "r" / "poses.csv")
    assert [p["frame"] for p in poses] == ["0", "1", "2"]
    assert poses[1]["message"].startswith("skipped") and poses[1]["lost"] == "true"
    assert poses[1]["converged"] == "false" and poses[1]["x"] == ""


@pytest.mark.slow
def test_frame_with_no_edges_is_reported_lost(tmp_path):
    import cv2
    seq = tmp_path / "seq"
    seq.mkdir()
    shutil.copy(CONTROL / "000.png", seq / "000.png")
    cv2.imwrite(str(seq / "001.png"), np.full((480, 640), 200, np.uint8))
    shutil.copy(CONTROL / "002.png", seq / "002.png")
    result = run("track", seq, "--config", GRIPPER_CFG, "-o", tmp_path / "r")
    assert "1 lost" in result.output
    poses = rows(tmp_path / "r" / "poses.csv")
    assert poses[1]["lost"] == "true" and "no edges" in poses[1]["message"]
    assert poses[2]["lost"] == "false"           # picked up again from the last good solution


def test_missing_sequence_and_bad_frame_spec(tmp_path):
    result = run("track", tmp_path / "nowhere", "--config", GRIPPER_CFG, "-o", tmp_path / "r", expect=1)
    assert "nowhere" in result.output
    result = run("track", CONTROL, "--config", GRIPPER_CFG, "-o", tmp_path / "r2", "--frames", "0-12",
                 expect=1)
    assert "--frames" in result.output


@pytest.mark.slow
def test_nn_without_classifier_is_a_clear_error(tmp_path):
    result = run("track", CONTROL, "--config", GRIPPER_CFG, "--set", "classifier.kind=nn",
                 "-o", tmp_path / "r", expect=1)
    assert "--classifier" in result.output and "train-classifier" in result.output


@pytest.mark.slow
def test_track_without_fiducials(tmp_path):
    run("track", CONTROL, "--config", GRIPPER_CFG, "--set", "fiducials=[]", "-o", tmp_path / "r",
        "--frames", "0-1", "-q")
    assert rows(tmp_path / "r" / "fiducials.csv") == []
    assert len(rows(tmp_path / "r" / "poses.csv")) == 2


def test_bad_offset_value_is_a_config_error(tmp_path):
    result = run("track", CONTROL, "--config", GRIPPER_CFG, "--set", "edges.offset=autto",
                 "-o", tmp_path / "r", expect=1)
    assert ("edges.offset: must be a number of px, 'auto' or 'auto-points', got 'autto' "
            "(did you mean 'auto'?)") in result.output


@pytest.mark.parametrize("extra, stop_after", [([], 2), (["track.min_quality=0.998"], 6)],
                         ids=["all-tracked", "after-a-lost-frame"])
@pytest.mark.slow
def test_resume_with_flow_targets_tracks_as_the_uninterrupted_run(tmp_path, extra, stop_after):
    """With error.flow_weight the first resumed frame gets its flow from the frame the saved
    solution belongs to, or none after a lost frame (min_quality 0.998 loses frames 0, 5 and 7)."""
    overrides = ["error.flow_weight=1", *extra]
    flow = [arg for o in overrides for arg in ("--set", o)]
    straight_dir, out = tmp_path / "straight", tmp_path / "interrupted"
    run("track", CONTROL, "--config", GRIPPER_CFG, *flow, "-o", straight_dir, "-q", "--no-overlays")
    _interrupted(out, frames_done=stop_after, overrides=overrides)
    run("track", CONTROL, "--config", GRIPPER_CFG, *flow, "-o", out, "--resume", "-q", "--no-overlays")
    resumed = np.array([[r["x"], r["y"]] for r in rows(out / "fiducials.csv")], float)
    straight = np.array([[r["x"], r["y"]] for r in rows(straight_dir / "fiducials.csv")], float)
    assert np.allclose(resumed, straight, atol=1e-9)
    lost = [r["lost"] == "true" for r in rows(out / "poses.csv")]
    assert any(lost) == bool(extra)
    # the Farneback flow (~26 ms a frame here) ran exactly on the frames after a kept solution
    flow_ms = [f["timings_ms"]["flow"] for f in json.loads((out / "run.json").read_text())["frames"]]
    assert [ms > 1.0 for ms in flow_ms] == [False] + [not was_lost for was_lost in lost[:-1]]


@pytest.mark.slow
def test_resume_without_state_is_refused_and_keeps_the_files(control_run, tmp_path):
    out = tmp_path / "foreign"
    shutil.copytree(control_run, out)
    (out / "state.json").unlink()
    before = (out / "poses.csv").read_text()
    result = run("track", CONTROL, "--config", GRIPPER_CFG, "-o", out, "--resume", expect=1)
    assert "nothing to resume" in result.output
    assert (out / "poses.csv").read_text() == before


@pytest.mark.slow
def test_video_of_the_overlays(tmp_path):
    run("track", CONTROL, "--config", GRIPPER_CFG, "-o", tmp_path / "r", "--frames", "0-2",
        "--video", tmp_path / "overlay.gif", "-q")
    assert (tmp_path / "overlay.gif").stat().st_size > 10_000


@pytest.mark.slow
def test_cell_config_tracks_a_synthetic_cell_pushed_by_a_pipette(tmp_path):
    """configs/cell.yaml on `bemtrack synth cell control`: the outline is followed to a fraction
    of a pixel while the pipette indents it (measured 0.207 px mean contour distance)."""
    run("synth", "cell", "control", "-o", tmp_path / "cell")
    run("track", tmp_path / "cell", "--config", REPO / "configs" / "cell.yaml", "-o", tmp_path / "run", "-q")
    result = run("evaluate", tmp_path / "run", "--truth", tmp_path / "cell" / "contour.csv", "--json")
    scores = json.loads(result.stdout)
    assert scores["summary"]["contour_mean_px"] < 0.3 and scores["summary"]["dice_mean"] > 0.99


# --- --resume guards ----------------------------------------------------------------------------

@pytest.mark.slow
def test_resume_refuses_a_foreign_folder_and_leaves_it_alone(tmp_path):
    (tmp_path / "notes.txt").write_text("my notes")
    result = run("track", CONTROL, "--config", GRIPPER_CFG, "-o", tmp_path, "--resume", expect=1)
    assert "nothing to resume" in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


@pytest.mark.parametrize("change, what", [(["--set", "mesh.nodes=60"], "config"),
                                          (["--sequence"], "sequence")])
@pytest.mark.slow
def test_resume_refuses_another_config_or_sequence(tmp_path, change, what):
    out = tmp_path / "run"
    _interrupted(out)
    before = (out / "poses.csv").read_text()
    seq = REPO / "sample_data" / "gripper" / "occlusion" if change == ["--sequence"] else CONTROL
    extra = [] if change == ["--sequence"] else change
    result = run("track", seq, "--config", GRIPPER_CFG, *extra, "-o", out, "--resume", expect=1)
    assert f"tracked with another {what}" in result.output
    assert (out / "poses.csv").read_text() == before


@pytest.mark.slow
def test_resume_of_a_finished_run_changes_nothing(control_run, tmp_path):
    out = tmp_path / "done"
    shutil.copytree(control_run, out)
    (out / "state.json").write_text((control_run / "state.json").read_text())
    before = (out / "poses.csv").read_text()
    result = run("track", CONTROL, "--config", GRIPPER_CFG, "-o", out, "--resume")
    assert "nothing left to track" in result.output
    assert (out / "poses.csv").read_text() == before
    info = json.loads((out / "run.json").read_text())      # strict JSON: no NaN
    assert info["status"] == "complete" and len(info["frames"]) == 8


@pytest.mark.slow
def test_resume_drops_rows_the_state_does_not_record(control_run, tmp_path):
    """A kill between writing a frame's rows and its state, or in the middle of a line: the
    resumed run has every frame once, as the uninterrupted run."""
    out = tmp_path / "killed"
    _interrupted(out, frames_done=3)
    poses = (out / "poses.csv").read_text().splitlines(keepends=True)
    with open(out / "poses.csv", "a") as fh:
        fh.write(poses[-1].replace("2,", "3,", 1))        # frame 3's row, state says 0-2 done
    with open(out / "nodes.csv", "a") as fh:
        fh.write("3,0,12.5")                             # a torn last line
    run("track", CONTROL, "--config", GRIPPER_CFG, "-o", out, "--resume", "-q")
    assert [int(r["frame"]) for r in rows(out / "poses.csv")] == list(range(8))
    for name in ("nodes.csv", "fiducials.csv", "contour.csv", "tractions.csv"):
        ours = np.array([[float(r["x"]), float(r["y"])] for r in rows(out / name)])
        straight = np.array([[float(r["x"]), float(r["y"])] for r in rows(control_run / name)])
        assert ours.shape == straight.shape and np.allclose(ours, straight, atol=1e-9), name


@pytest.mark.slow
def test_resume_refuses_a_corrupt_state(tmp_path):
    out = tmp_path / "run"
    _interrupted(out)
    (out / "state.json").write_text('{"done": [0, 1, 2]}')
    result = run("track", CONTROL, "--config", GRIPPER_CFG, "-o", out, "--resume", expect=1)
    assert "not a bemtrack resume state" in result.output


# --- more bad input -----------------------------------------------------------------------------

def test_synth_refuses_a_non_empty_folder_without_force(control_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(control_run, out)
    before = (out / "poses.csv").read_text()
    result = run("synth", "cell", "control", "-o", out, expect=1)
    assert "not empty; pass --force" in result.output
    assert (out / "poses.csv").read_text() == before


@pytest.mark.parametrize("args", [["track"], ["track", CONTROL, "--config", REPO / "configs"],
                                  ["synth", "jaw", "control", "-o", "x"], ["nosuch"],
                                  ["synth", "cell", "control", "-o", "x", "--seed", "-1"]],
                         ids=["missing-seq", "config-is-a-folder", "bad-body", "bad-command", "seed"])
def test_bad_usage_exits_2(args, tmp_path):
    """Usage errors exit 2 (click's convention and the README's exit codes), bad input 1."""
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert result.exit_code == 2 and "Error" in result.output and "Traceback" not in result.output


def test_mesh_output_must_not_be_the_png_preview(tmp_path):
    result = run("mesh", "--config", GRIPPER_CFG, "-o", tmp_path / "mesh.png", expect=1)
    assert "names the mesh JSON" in result.output and not (tmp_path / "mesh.png").exists()


@pytest.mark.slow
def test_a_frame_of_another_size_is_a_bad_frame(tmp_path):
    import cv2
    seq = tmp_path / "seq"
    shutil.copytree(CONTROL, seq)
    small = cv2.resize(cv2.imread(str(seq / "002.png")), (320, 240))
    cv2.imwrite(str(seq / "002.png"), small)
    result = run("track", seq, "--config", GRIPPER_CFG, "-o", tmp_path / "r", "-q", expect=1)
    assert "frame 2 is 320x240 px, the sequence's frames are 640x480" in result.output
    run("track", seq, "--config", GRIPPER_CFG, "-o", tmp_path / "s", "-q", "--on-bad-frame", "skip")
    skipped = [r for r in rows(tmp_path / "s" / "poses.csv") if r["message"].startswith("skipped")]
    assert [r["frame"] for r in skipped] == ["2"]


def test_train_classifier_names_a_non_numeric_solution_file(tmp_path):
    bad = tmp_path / "contour.csv"
    bad.write_text("frame,point,x,y\n0,0,foo,1\n")
    result = run("train-classifier", "--config", GRIPPER_CFG, "--images", CONTROL, "--solutions", bad,
                 "--frames", "0", "-o", tmp_path / "clf.npz", expect=1)
    assert "must be numbers" in result.output


def test_suite_output_must_be_a_folder(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("keep me")
    result = run("evaluate", "--suite", REPO / "configs" / "table1.yaml", "-o", afile, expect=1)
    assert "is not a folder" in result.output and afile.read_text() == "keep me"


@pytest.mark.slow
def test_an_edited_or_inconsistent_model_file_is_refused(tmp_path):
    run("precompute", "--config", GRIPPER_CFG, "-o", tmp_path / "model.npz")
    arrays = dict(np.load(tmp_path / "model.npz", allow_pickle=False))
    full = arrays["template_map"]
    # finite but wrong numbers: only the content checksum can tell
    np.savez(tmp_path / "scaled.npz", **{**arrays, "template_map": full * 1.01})
    result = run("track", CONTROL, "--config", GRIPPER_CFG, "--model", tmp_path / "scaled.npz",
                 "-o", tmp_path / "r", expect=1)
    assert "arrays were changed after bemtrack wrote it (content checksum mismatch)" in result.output
    assert "re-run `bemtrack precompute" in result.output
    # an artifact of an older bemtrack has no checksum: the consistency checks still apply
    meta = json.loads(str(arrays["__meta__"]))
    del meta["content_sha256"]
    old = {**arrays, "__meta__": np.array(json.dumps(meta))}
    np.savez(tmp_path / "cut.npz", **{**old, "template_map": full[:-4]})
    np.savez(tmp_path / "nan.npz", **{**old, "template_map": np.full_like(full, np.nan)})
    result = run("track", CONTROL, "--config", GRIPPER_CFG, "--model", tmp_path / "cut.npz",
                 "-o", tmp_path / "r", expect=1)
    assert "inconsistent model (template_map has shape" in result.output
    result = run("track", CONTROL, "--config", GRIPPER_CFG, "--model", tmp_path / "nan.npz",
                 "-o", tmp_path / "r", expect=1)
    assert "template_map holds NaN" in result.output
    np.savez(tmp_path / "old.npz", **old)                 # unchanged old artifact: accepted
    run("track", CONTROL, "--config", GRIPPER_CFG, "--model", tmp_path / "old.npz",
        "-o", tmp_path / "r2", "--frames", "0")


def test_a_model_that_is_not_an_npz_gets_no_advice_to_overwrite_it(tmp_path):
    result = run("track", CONTROL, "--config", GRIPPER_CFG, "--model", CONTROL / "000.png",
                 "-o", tmp_path / "r", expect=1)
    assert "not an .npz archive" in result.output and "-o " not in result.output


def test_slice_location_must_be_finite(tmp_path):
    result = run("track", CONTROL, "--config", GRIPPER_CFG, "--slice-location", "nan",
                 "-o", tmp_path / "r", expect=2)      # a bad option value is a usage error
    assert "not a finite number" in result.output


@pytest.mark.slow
def test_resume_keeps_checking_the_frame_size(tmp_path):
    import cv2
    seq = tmp_path / "seq"
    shutil.copytree(CONTROL, seq)
    out = tmp_path / "run"
    _interrupted(out, frames_done=3, seq=seq)
    cv2.imwrite(str(seq / "005.png"), cv2.resize(cv2.imread(str(seq / "005.png")), (320, 240)))
    result = run("track", seq, "--config", GRIPPER_CFG, "-o", out, "--resume", "-q", expect=1)
    assert "frame 5 is 320x240 px, the sequence's frames are 640x480" in result.output


@pytest.mark.slow
def test_train_classifier_names_a_bad_frame_without_offering_skip(tmp_path):
    seq = tmp_path / "seq"
    shutil.copytree(REPO / "sample_data" / "gripper" / "training", seq)
    (seq / "001.png").write_bytes(b"not a png")
    result = run("train-classifier", "--config", GRIPPER_CFG, "--images", seq, "--solutions",
                 seq / "contour.csv", "-o", tmp_path / "clf.npz", expect=1)
    assert "001.png: cannot read frame 1" in result.output and "fix or remove it" in result.output
    assert "--on-bad-frame" not in result.output
