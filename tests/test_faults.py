"""Hostile and careless use (issue 16): no silent bad frames, no lost or mixed outputs, no
tracebacks, bounded resources. Each numbered case of the issue is a test here."""

from __future__ import annotations

import contextlib
import csv
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from bemtrack_cli import files, pipeline, rundir
from bemtrack_cli.cli import main
from bemtrack_cli.config import load_config

REPO = Path(__file__).resolve().parents[1]
GRIPPER_CFG = REPO / "configs" / "gripper.yaml"
CONTROL = REPO / "sample_data" / "gripper" / "control"


def run(*args, expect=0):
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert result.exit_code == expect, result.output
    assert "Traceback" not in result.output
    return result


def error_lines(result) -> list[str]:
    return [line for line in result.output.splitlines() if line.startswith("Error:")]


def rows(path):
    with open(path, newline="") as stream:
        return list(csv.DictReader(stream))


def xy(path) -> np.ndarray:
    return np.array([[float(r["x"]), float(r["y"])] for r in rows(path)])


def frames_of(run_dir) -> list[int]:
    return [int(r["frame"]) for r in rows(run_dir / "poses.csv")]


def bemtrack_process(*args, **popen) -> subprocess.Popen:
    """`bemtrack ARGS` as a child process running this worktree's code."""
    code = "import sys; from bemtrack_cli.cli import main; main(sys.argv[1:])"
    return subprocess.Popen([sys.executable, "-c", code, *map(str, args)],
                            env={**os.environ, "PYTHONPATH": str(REPO)}, **popen)


def track(seq, out, *extra, expect=0):
    return run("track", seq, "--config", GRIPPER_CFG, "-o", out, "-q", *extra, expect=expect)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run of frames 0-3 of the control set."""
    out = tmp_path_factory.mktemp("ref") / "run"
    track(CONTROL, out, "--frames", "0-3")
    return out


def same_track(ours, reference, frames=(0, 1, 2, 3)):
    assert sorted(frames_of(ours)) == list(frames)
    for name in ("nodes.csv", "fiducials.csv", "contour.csv", "tractions.csv"):
        a, b = xy(ours / name), xy(reference / name)
        assert a.shape == b.shape and np.allclose(a, b, atol=1e-9), name


# --- 2. RUN_DIR ownership: one run at a time ---------------------------------------------------

def test_a_second_run_into_a_held_folder_is_refused_and_the_folder_is_left_alone(reference, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    with rundir.RunLock(out):
        result = track(CONTROL, out, "--frames", "0", "--force", expect=1)
    lines = error_lines(result)
    assert len(lines) == 1 and "in use by another bemtrack run" in lines[0]
    assert f"pid {os.getpid()}" in lines[0] and str(out) in lines[0]
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    assert not (out / rundir.LOCK_NAME).exists()        # released by its holder


@pytest.mark.slow
def test_two_concurrent_processes_the_second_is_refused_the_first_completes(reference, tmp_path):
    """Issue case 2 with real processes: bfgs is slow enough to still run when gn starts."""
    out = tmp_path / "run"
    first = bemtrack_process("track", CONTROL, "--config", GRIPPER_CFG, "-o", out, "--frames", "0-3", "-q",
                             "--set", "optimizer.method=bfgs", stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT)
    try:
        deadline = time.time() + 60
        while not (out / "state.json").exists() and time.time() < deadline and first.poll() is None:
            time.sleep(0.05)
        assert first.poll() is None, first.stdout.read().decode()
        result = track(CONTROL, out, "--frames", "0-3", "--force", expect=1)
        assert "in use by another bemtrack run" in error_lines(result)[0]
    finally:
        output = first.communicate(timeout=120)[0].decode()
    assert first.returncode == 0, output
    info = json.loads((out / "run.json").read_text())
    assert info["config"]["optimizer"]["method"] == "bfgs" and info["status"] == "complete"
    assert frames_of(out) == [0, 1, 2, 3] and len(info["frames"]) == 4
    assert sorted(p.name for p in (out / "overlays").iterdir()) == [f"{k:03d}.png" for k in range(4)]
    assert not (out / rundir.LOCK_NAME).exists()


def test_a_stale_lock_of_a_dead_process_is_replaced(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    (out / rundir.LOCK_NAME).write_text(json.dumps({"pid": int(dead.stdout), "host": os.uname().nodename,
                                                    "started": "earlier"}))
    os.utime(out / rundir.LOCK_NAME, (time.time() - 60, time.time() - 60))
    track(CONTROL, out, "--frames", "0", "--no-overlays")
    assert frames_of(out) == [0] and not (out / rundir.LOCK_NAME).exists()


def test_another_hosts_lock_is_never_broken(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / rundir.LOCK_NAME).write_text(json.dumps({"pid": 1, "host": "elsewhere.example",
                                                    "started": "earlier"}))
    result = track(CONTROL, out, "--frames", "0", expect=1)
    assert "pid 1 on elsewhere.example" in result.output and rundir.LOCK_NAME in result.output


# --- 3. the input sequence is never an output ----------------------------------------------------

@pytest.fixture
def sequence(tmp_path):
    seq = tmp_path / "seq"
    shutil.copytree(CONTROL, seq)
    return seq


def test_output_into_the_sequence_is_refused_even_with_force(sequence, tmp_path):
    truth = {name: (sequence / name).read_bytes() for name in ("contour.csv", "fiducials.csv", "poses.csv")}
    (tmp_path / "link").symlink_to(sequence)
    for out in (sequence, sequence / "runs" / "a", tmp_path / "link"):
        result = track(sequence, out, "--force", expect=1)
        assert len(error_lines(result)) == 1 and "input sequence" in result.output, out
    assert {name: (sequence / name).read_bytes() for name in truth} == truth
    assert not (sequence / "runs").exists()


def test_output_beside_a_video_with_its_truth_is_refused(tmp_path):
    folder = tmp_path / "movie"
    folder.mkdir()
    frames = [cv2.imread(str(CONTROL / f"{k:03d}.png")) for k in range(2)]
    files.write_video(folder / "clip.avi", frames)
    shutil.copy(CONTROL / "contour.csv", folder / "contour.csv")
    result = track(folder / "clip.avi", folder, "--force", expect=1)
    assert "holds its truth (contour.csv)" in result.output


def test_force_deletes_only_what_bemtrack_wrote(reference, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    (out / "notes.txt").write_text("mine")
    (out / "overlays" / "scale-bar.png").write_bytes(b"mine too")
    track(CONTROL, out, "--frames", "0", "--force")
    assert (out / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in (out / "overlays").iterdir()) == ["000.png", "scale-bar.png"]
    assert frames_of(out) == [0]
    assert "overlays/000.png" in rundir.read_manifest(out)


def test_force_refuses_files_with_our_names_that_we_did_not_write(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "poses.csv").write_text("frame,x\n0,1\n")
    result = track(CONTROL, out, "--frames", "0", "--force", expect=1)
    assert "bemtrack did not write" in result.output
    assert (out / "poses.csv").read_text() == "frame,x\n0,1\n"


def test_an_overlays_symlink_is_an_error_not_a_traceback(tmp_path):
    out, elsewhere = tmp_path / "run", tmp_path / "elsewhere"
    out.mkdir()
    elsewhere.mkdir()
    (elsewhere / "keep.png").write_bytes(b"keep")
    (out / "overlays").symlink_to(elsewhere)
    result = track(CONTROL, out, "--frames", "0", "--force", expect=1)
    assert len(error_lines(result)) == 1 and "symbolic link" in result.output
    assert (elsewhere / "keep.png").read_bytes() == b"keep"


def test_a_dangling_output_symlink_is_named(tmp_path):
    (tmp_path / "out").symlink_to(tmp_path / "missing")
    result = track(CONTROL, tmp_path / "out", "--frames", "0", expect=1)
    assert "symbolic link to" in result.output and "does not exist" in result.output


# --- 4. full disk, read-only output: one Error line, and --resume continues ----------------------

class _FailAfter:
    """Wrap an os function so that it raises OSError(code) from its ``calls``-th call on."""

    def __init__(self, function, calls: int, code: int):
        self.function, self.calls, self.code, self.count = function, calls, code, 0

    def __call__(self, *args, **kwargs):
        self.count += 1
        if self.count >= self.calls:
            raise OSError(self.code, os.strerror(self.code))
        return self.function(*args, **kwargs)


@pytest.mark.parametrize("target, code, meaning", [
    ("fsync", errno.ENOSPC, "the disk is full"),
    ("replace", errno.EROFS, "the file system is read-only"),
    ("replace", errno.ENOSPC, "the disk is full"),
])
@pytest.mark.slow
def test_a_failing_disk_is_one_error_line_and_the_run_resumes(reference, tmp_path, monkeypatch,
                                                              target, code, meaning):
    out = tmp_path / "run"
    # the lock, the manifest and frame 0 get through; frame 1 or 2 fails somewhere in its writes
    failing = _FailAfter(getattr(os, target), {"fsync": 16, "replace": 5}[target], code)
    monkeypatch.setattr(os, target, failing)
    result = track(CONTROL, out, "--frames", "0-3", expect=1)
    monkeypatch.undo()
    lines = error_lines(result)
    assert len(lines) == 1 and meaning in lines[0] and str(out) in lines[0], result.output
    assert "--resume" in lines[0]
    assert not list(out.rglob("*.tmp"))                   # no half-written file left behind
    for png in (out / "overlays").glob("*.png"):
        assert cv2.imread(str(png)) is not None, png
    track(CONTROL, out, "--frames", "0-3", "--resume")
    same_track(out, reference)
    assert len(json.loads((out / "run.json").read_text())["frames"]) == 4


@pytest.fixture
def small_tmpfs(tmp_path):
    """A real 700 kB tmpfs (root only; skipped where it cannot be mounted)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=700k", "tmpfs", str(mount)],
                          capture_output=True)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {made.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


@pytest.mark.slow
def test_a_really_full_disk_then_a_read_only_one_then_resume(reference, small_tmpfs):
    out = small_tmpfs / "run"
    result = track(CONTROL, out, "--frames", "0-3", expect=1)       # overlays fill 700 kB
    lines = error_lines(result)
    assert len(lines) == 1 and "the disk is full" in lines[0], result.output
    for png in (out / "overlays").glob("*.png"):
        assert cv2.imread(str(png)) is not None, png
    subprocess.run(["mount", "-o", "remount,ro", str(small_tmpfs)], check=True)
    result = track(CONTROL, out, "--frames", "0-3", "--resume", expect=1)
    assert len(error_lines(result)) == 1 and "read-only" in result.output, result.output
    subprocess.run(["mount", "-o", "remount,rw,size=20m", str(small_tmpfs)], check=True)
    track(CONTROL, out, "--frames", "0-3", "--resume")
    same_track(out, reference)


# --- 6. resume keeps everything, and re-tracks what was damaged --------------------------------

def _kill_during_run(out: Path, frames_done: int, *extra: str) -> None:
    """Start `bemtrack track` in a subprocess and SIGKILL it once ``frames_done`` frames are in
    state.json (nothing of Python's clean-up runs: as kill -9 or a power cut)."""
    child = bemtrack_process("track", CONTROL, "--config", GRIPPER_CFG, "-o", out, "-q", "--frames", "0-3",
                             *extra)
    try:
        deadline = time.time() + 60
        while time.time() < deadline and child.poll() is None:
            with contextlib.suppress(OSError, ValueError):
                if len(json.loads((out / "state.json").read_text())["done"]) >= frames_done:
                    break
            time.sleep(0.01)
        assert child.poll() is None, "the run ended before it could be killed"
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()


@pytest.mark.slow
def test_resume_after_a_kill_keeps_every_frames_run_json_record(reference, tmp_path):
    out = tmp_path / "run"
    _kill_during_run(out, 2, "--set", "optimizer.method=bfgs")
    assert (out / rundir.LOCK_NAME).exists()              # a kill -9 leaves the lock behind
    track(CONTROL, out, "--frames", "0-3", "--set", "optimizer.method=bfgs", "--resume")
    info = json.loads((out / "run.json").read_text())
    assert [f["frame"] for f in info["frames"]] == [0, 1, 2, 3]
    assert info["status"] == "complete" and not (out / rundir.LOCK_NAME).exists()


def test_resume_rebuilds_the_records_of_frames_run_json_never_saw(reference, tmp_path):
    """A SIGKILL leaves run.json as written at the start (no frame records)."""
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    info = json.loads((out / "run.json").read_text())
    (out / "run.json").write_text(json.dumps({**info, "frames": [], "status": "running"}))
    state = json.loads((out / "state.json").read_text())
    poses = rows(out / "poses.csv")
    track(CONTROL, out, "--frames", "0-3", "--resume")
    records = json.loads((out / "run.json").read_text())["frames"]
    assert [r["frame"] for r in records] == state["done"] == [0, 1, 2, 3]
    assert [r["quality"] for r in records] == [float(p["quality"]) for p in poses]
    assert all(r["restored"] == "poses.csv" for r in records)


def test_a_row_damaged_after_its_frame_was_recorded_is_tracked_again(reference, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    poses = (out / "poses.csv").read_text().splitlines(keepends=True)
    (out / "poses.csv").write_text("".join(poses[:-1]) + poses[-1][: len(poses[-1]) // 2])
    contour = (out / "contour.csv").read_text()
    (out / "contour.csv").write_text(contour[:-7])        # a torn contour.csv tail too
    track(CONTROL, out, "--frames", "0-3", "--resume")
    assert sorted(frames_of(out)) == [0, 1, 2, 3]
    assert len(rows(out / "contour.csv")) == len(rows(reference / "contour.csv"))
    # frame 3 is tracked again from the saved solution (frame 3's own): within a hair of it
    assert np.allclose(xy(out / "fiducials.csv"), xy(reference / "fiducials.csv"), atol=1e-3)


# --- 7. lost frames: a policy of their own, and an all-lost run is a failure --------------------

@pytest.fixture
def sequence_with_a_blank_frame(tmp_path):
    seq = tmp_path / "blank1"
    seq.mkdir()
    for k in range(3):
        shutil.copy(CONTROL / f"{k:03d}.png", seq / f"{k:03d}.png")
    cv2.imwrite(str(seq / "001.png"), np.full((480, 640), 200, np.uint8))
    return seq


@pytest.mark.slow
def test_on_lost_error_stops_at_the_first_lost_frame_and_resume_continues(sequence_with_a_blank_frame,
                                                                          tmp_path):
    out = tmp_path / "run"
    result = track(sequence_with_a_blank_frame, out, "--set", "track.on_lost=error", expect=1)
    lines = error_lines(result)
    assert len(lines) == 1 and "frame 1 (001.png) is lost" in lines[0]
    assert frames_of(out) == [0, 1]
    track(sequence_with_a_blank_frame, out, "--resume")       # on_lost is not part of the identity
    assert frames_of(out) == [0, 1, 2]


def test_a_run_where_every_frame_is_lost_exits_1(tmp_path):
    seq = tmp_path / "blank"
    seq.mkdir()
    for k in range(2):
        cv2.imwrite(str(seq / f"{k:03d}.png"), np.full((480, 640), 90, np.uint8))
    result = track(seq, tmp_path / "run", expect=1)
    assert len(error_lines(result)) == 1 and "no frame was tracked (2 lost of 2)" in result.output
    assert frames_of(tmp_path / "run") == [0, 1]             # the rows say why


def test_the_docs_say_what_on_bad_frame_and_on_lost_are_about():
    example = (REPO / "configs" / "example.yaml").read_text()
    assert "unreadable frame" in example and "on_lost: continue" in example
    help_text = run("track", "--help").output
    assert "Unreadable frame" in help_text and "track.on_lost" in help_text


# --- 9. signals mean something -------------------------------------------------------------------

def test_sigint_exits_130_after_saving_the_state(reference, tmp_path, monkeypatch):
    from bemtrack_cli import cli

    def interrupt(self, done, total, result):
        if done == 2:
            raise KeyboardInterrupt
    monkeypatch.setattr(cli._Progress, "__call__", interrupt)
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["track", str(CONTROL), "--config", str(GRIPPER_CFG), "-o", str(out),
                                       "--frames", "0-3"])
    assert result.exit_code == 130 and "Traceback" not in result.output
    assert json.loads((out / "state.json").read_text())["done"] == [0, 1]
    assert json.loads((out / "run.json").read_text())["status"] == "interrupted"
    monkeypatch.undo()
    track(CONTROL, out, "--frames", "0-3", "--resume")
    same_track(out, reference)


@pytest.mark.slow
def test_sigterm_exits_143_and_releases_the_folder(tmp_path):
    out = tmp_path / "run"
    child = bemtrack_process("track", CONTROL, "--config", GRIPPER_CFG, "-o", out, "-q",
                             "--set", "optimizer.method=bfgs", stderr=subprocess.PIPE)
    deadline = time.time() + 60
    while not (out / "state.json").exists() and time.time() < deadline and child.poll() is None:
        time.sleep(0.02)
    child.send_signal(signal.SIGTERM)
    stderr = child.communicate(timeout=60)[1].decode()
    assert child.returncode == 143, stderr
    assert "Interrupted by SIGTERM" in stderr and "Traceback" not in stderr
    assert not (out / rundir.LOCK_NAME).exists()
    assert json.loads((out / "run.json").read_text())["status"] == "interrupted"


def test_an_interrupted_python_run_releases_the_lock(tmp_path):
    config = load_config(GRIPPER_CFG)

    def stop(done, total, result):
        raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_track(CONTROL, config, tmp_path / "run", progress=stop, overlays=False, frames="0-1")
    assert not (tmp_path / "run" / rundir.LOCK_NAME).exists()
