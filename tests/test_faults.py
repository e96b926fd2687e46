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

@pytest.mark.slow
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


def test_an_empty_unlocked_lock_is_stale_at_once(tmp_path):
    """A kill between creating the lock and writing its holder leaves an empty file that nobody
    flocks: --resume right after must take it, not wait (the batch resume test hit this)."""
    if rundir.fcntl is None:
        pytest.skip("needs flock")
    out = tmp_path / "run"
    out.mkdir()
    (out / rundir.LOCK_NAME).write_bytes(b"")           # brand new: mtime now
    track(CONTROL, out, "--frames", "0", "--no-overlays")
    assert frames_of(out) == [0] and not (out / rundir.LOCK_NAME).exists()


def test_a_lock_removed_before_its_creator_flocks_it_is_taken_again(tmp_path, monkeypatch):
    """The creator checks, after its flock, that its file is still the lock: a file broken as
    stale in that instant is not a lock, and the run takes a new one."""
    if rundir.fcntl is None:
        pytest.skip("needs flock")
    lock = rundir.RunLock(tmp_path / "run")
    real_flock, calls = rundir.fcntl.flock, []

    def flock_after_a_rival_broke_it(fd, op):
        if not calls:
            os.unlink(lock.path)                        # the rival's stale-lock removal
        calls.append(fd)
        return real_flock(fd, op)

    monkeypatch.setattr(rundir.fcntl, "flock", flock_after_a_rival_broke_it)
    with lock:
        assert len(calls) == 2 and json.loads(lock.path.read_text())["pid"] == os.getpid()
    assert not lock.path.exists()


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


@pytest.mark.slow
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


@pytest.mark.slow
def test_state_json_records_a_frame_only_once_its_rows_are_fsynced(tmp_path, monkeypatch):
    """The resume guarantee with one fsync per file per frame: whenever state.json is written,
    every per-frame CSV holds rows of each frame it records and was fsynced at its current size."""
    out = tmp_path / "run"
    synced: dict[tuple[int, int], int] = {}          # (device, inode) -> size when last fsynced
    real_fsync, real_write_state = os.fsync, pipeline._write_state
    checked = []

    def fsync(fd):
        real_fsync(fd)
        info = os.fstat(fd)
        synced[info.st_dev, info.st_ino] = info.st_size

    def write_state(run_dir, done, *args, **kwargs):
        for name in pipeline.FRAME_CSVS:
            info = os.stat(run_dir / name)
            assert synced.get((info.st_dev, info.st_ino)) == info.st_size, name
            assert set(done) <= {int(r["frame"]) for r in rows(run_dir / name)}, name
        checked.append(sorted(done))
        real_write_state(run_dir, done, *args, **kwargs)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(pipeline, "_write_state", write_state)
    track(CONTROL, out, "--frames", "0-2", "--no-overlays")
    assert checked == [[0], [0, 1], [0, 1, 2]]


def _track_in_process(out: Path, frames: str, checkpoint_s: float, **kwargs) -> None:
    pipeline.run_track(CONTROL, load_config(GRIPPER_CFG), out, frames=frames, overlays=False,
                       checkpoint_s=checkpoint_s, **kwargs)


@pytest.mark.slow
def test_checkpoints_every_checkpoint_s_write_the_state_at_the_end(reference, tmp_path, monkeypatch):
    """A batch row's checkpoint interval: one state.json (after every CSV is fsynced) for a run
    shorter than the interval, and the same files as a run that checkpoints every frame."""
    out = tmp_path / "run"
    recorded = []
    real_write_state = pipeline._write_state
    monkeypatch.setattr(pipeline, "_write_state",
                        lambda run_dir, done, *a, **k: (recorded.append(sorted(done)),
                                                        real_write_state(run_dir, done, *a, **k)))
    _track_in_process(out, "0-3", checkpoint_s=1e9)
    assert recorded == [[0, 1, 2, 3]]
    same_track(out, reference)


@pytest.mark.slow
def test_a_kill_between_checkpoints_resumes_from_the_last_one_to_the_same_numbers(reference, tmp_path):
    """Killed after frame 2's rows were written but before a checkpoint recorded it: state.json
    still says frames 0-1, --resume drops frame 2's rows and tracks 2-3 again, to the numbers
    of the uninterrupted run."""
    out = tmp_path / "run"
    _track_in_process(out, "0-1", checkpoint_s=0.0)

    child = f"""
import os
from pathlib import Path
from bemtrack_cli import pipeline
from bemtrack_cli.config import load_config

def die_after_frame_2(done, total, result):
    if result is not None and result.label == 2:
        os._exit(9)                        # no clean-up: as a kill -9

pipeline.run_track(Path({str(CONTROL)!r}), load_config({str(GRIPPER_CFG)!r}), Path({str(out)!r}),
                   frames="0-3", overlays=False, checkpoint_s=1e9, resume=True,
                   progress=die_after_frame_2)
"""
    done = subprocess.run([sys.executable, "-c", child], env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode == 9
    assert json.loads((out / "state.json").read_text())["done"] == [0, 1]
    assert 2 in frames_of(out)                # its rows were flushed before the kill
    track(CONTROL, out, "--frames", "0-3", "--resume")
    same_track(out, reference)


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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

@pytest.mark.slow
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


@pytest.mark.slow
def test_an_interrupted_python_run_releases_the_lock(tmp_path):
    config = load_config(GRIPPER_CFG)

    def stop(done, total, result):
        raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_track(CONTROL, config, tmp_path / "run", progress=stop, overlays=False, frames="0-1")
    assert not (tmp_path / "run" / rundir.LOCK_NAME).exists()


# --- 1. truncated videos and TIFFs are bad frames, never good ones -----------------------------

@pytest.fixture(scope="module")
def truncated_avi(tmp_path_factory):
    """The issue's case: an 8-frame MJPG AVI of the control set cut to 55 % of its bytes (frame
    4 then decodes half, rows >= 208 grey)."""
    folder = tmp_path_factory.mktemp("video")
    writer = cv2.VideoWriter(str(folder / "full.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (640, 480))
    for k in range(8):
        writer.write(cv2.imread(str(CONTROL / f"{k:03d}.png")))
    writer.release()
    data = (folder / "full.avi").read_bytes()
    (folder / "cut.avi").write_bytes(data[: int(len(data) * 0.55)])
    return folder


def test_a_truncated_video_flags_its_half_decoded_frame_and_the_missing_ones(truncated_avi):
    from bemtrack_cli import readers
    from bemtrack_cli.errors import BadFrameError
    full, cut = readers.open_sequence(truncated_avi / "full.avi"), readers.open_sequence(truncated_avi / "cut.avi")
    assert len(full) == len(cut) == 8
    for k in range(4):
        assert np.array_equal(cut.read(k), full.read(k))
    for k in range(4, 8):
        with pytest.raises(BadFrameError) as caught:
            cut.read(k)
        assert "frame" in caught.value.reason and ("truncated" in caught.value.reason
                                                   or "decoder reported" in caught.value.reason)


@pytest.mark.slow
def test_tracking_a_truncated_video_stops_or_skips_by_the_bad_frame_policy(truncated_avi, tmp_path):
    result = track(truncated_avi / "cut.avi", tmp_path / "stop", expect=1)
    assert len(error_lines(result)) == 1 and "frame 4" in result.output
    assert frames_of(tmp_path / "stop") == [0, 1, 2, 3]
    result = track(truncated_avi / "cut.avi", tmp_path / "skip", "--on-bad-frame", "skip")
    poses = rows(tmp_path / "skip" / "poses.csv")
    assert [p["message"].startswith("skipped") for p in poses] == [False] * 4 + [True] * 4


def test_a_truncated_tiff_flags_the_page_where_it_ends(tmp_path):
    from bemtrack_cli import readers
    from bemtrack_cli.errors import BadFrameError
    pages = [cv2.imread(str(CONTROL / f"{k:03d}.png"), cv2.IMREAD_GRAYSCALE) for k in range(4)]
    assert cv2.imwritemulti(str(tmp_path / "full.tif"), pages)
    data = (tmp_path / "full.tif").read_bytes()
    (tmp_path / "cut.tif").write_bytes(data[: int(len(data) * 0.6)])
    source = readers.open_sequence(tmp_path / "cut.tif")
    good = [k for k in range(len(source)) if not _raises(source.read, k, BadFrameError)]
    assert good == list(range(len(source) - 1)) and len(source) < 4   # the cut page is flagged
    with pytest.raises(BadFrameError, match="truncated"):
        source.read(len(source) - 1)
    assert len(readers.open_sequence(tmp_path / "full.tif")) == 4


def _raises(function, argument, kind) -> bool:
    try:
        function(argument)
    except kind:
        return True
    return False


def test_random_bytes_named_avi_are_not_a_video(tmp_path):
    (tmp_path / "noise.avi").write_bytes(np.random.default_rng(0).bytes(50_000))
    result = track(tmp_path / "noise.avi", tmp_path / "run", expect=1)
    assert "not a video" in result.output and "pip install" not in result.output


# --- 5. unbounded inputs are refused quickly, in bounded memory ---------------------------------

@contextlib.contextmanager
def budget(seconds: float, megabytes: float):
    """Assert the block takes less than ``seconds`` and allocates (tracemalloc peak, which numpy
    and zlib buffers report to) less than ``megabytes``."""
    import tracemalloc
    tracemalloc.start()
    started = time.perf_counter()
    try:
        yield
    finally:
        elapsed = time.perf_counter() - started
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
    assert elapsed < seconds, f"{elapsed:.2f} s"
    assert peak < megabytes, f"{peak:.0f} MB"


def contour_file_config(tmp_path, contour_file, nodes=40):
    path = tmp_path / "c.yaml"
    path.write_text(f"template:\n  contour_file: {contour_file}\nmesh: {{nodes: {nodes}}}\n"
                    "material: {E: 1.0e4, nu: 0.3}\n")
    return path


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="no /dev/zero")
def test_a_dev_zero_contour_file_is_refused_at_once(tmp_path):
    from bemtrack_cli.errors import ConfigError
    with budget(1.0, 100), pytest.raises(ConfigError, match="not a regular file"):
        load_config(contour_file_config(tmp_path, "/dev/zero"))


def test_huge_and_binary_contour_files_are_refused_with_a_message(tmp_path):
    from bemtrack_cli.errors import ConfigError
    (tmp_path / "noise.csv").write_bytes(np.random.default_rng(1).bytes(4000))
    with pytest.raises(ConfigError, match="not a text point file"):
        load_config(contour_file_config(tmp_path, tmp_path / "noise.csv"))
    with open(tmp_path / "big.csv", "wb") as fh:
        fh.truncate(files.MAX_POINT_FILE_BYTES + 10)           # sparse: no disk used
    with budget(1.0, 100), pytest.raises(ConfigError, match="larger than 50 MB"):
        load_config(contour_file_config(tmp_path, tmp_path / "big.csv"))


def _wavy_circle(n: int) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([100 * np.cos(t) + 3 * np.cos(37 * t), 100 * np.sin(t)])


def test_a_20000_vertex_contour_is_meshed_in_well_under_2_s(tmp_path):
    from bemtrack_cli import build
    np.savetxt(tmp_path / "c.csv", _wavy_circle(20_000), delimiter=",", header="x,y", comments="")
    started = time.perf_counter()
    mesh = build.mesh_from_config(load_config(contour_file_config(tmp_path, tmp_path / "c.csv", nodes=90)))
    assert time.perf_counter() - started < 2.0
    assert len(mesh.nodes) == 90


def test_a_self_crossing_20000_vertex_contour_is_refused_fast_naming_the_edges(tmp_path):
    contour = _wavy_circle(20_000)
    contour[[5000, 15000]] = contour[[15000, 5000]]
    np.savetxt(tmp_path / "c.csv", contour, delimiter=",", header="x,y", comments="")
    started = time.perf_counter()
    result = run("mesh", "--config", contour_file_config(tmp_path, tmp_path / "c.csv"), "-o",
                 tmp_path / "m.json", expect=1)
    assert time.perf_counter() - started < 2.0
    assert "edge 4999-5000 crosses edge 15000-15001" in result.output


def test_more_than_100000_vertices_are_refused(tmp_path):
    from bemtrack_cli.errors import ConfigError
    np.savetxt(tmp_path / "c.csv", _wavy_circle(100_001), delimiter=",", header="x,y", comments="")
    with pytest.raises(ConfigError, match="100,001 points, more than 100,000"):
        load_config(contour_file_config(tmp_path, tmp_path / "c.csv"))


def test_the_grid_crossing_test_agrees_with_testing_every_pair():
    from bemtrack_cli.core import geometry

    def every_pair(polygon):
        n = len(polygon)
        i, j = np.triu_indices(n, k=2)
        keep = ~((i == 0) & (j == n - 1))
        i, j = i[keep], j[keep]
        hits = geometry._segments_meet(polygon[i], np.roll(polygon, -1, axis=0)[i], polygon[j],
                                       np.roll(polygon, -1, axis=0)[j], max(float(np.ptp(polygon)), 1.0))
        return [(int(p), int(q)) for p, q in zip(i[hits], j[hits])]
    rng = np.random.default_rng(0)
    found = 0
    for trial in range(200):
        n = int(rng.integers(4, 50))
        # random points cross a lot; grid points touch and overlap collinearly
        polygon = (rng.uniform(0, 10, (n, 2)) if trial % 2 else rng.integers(0, 5, (n, 2)).astype(float))
        assert geometry.self_intersections(polygon) == every_pair(polygon), trial
        found += bool(every_pair(polygon))
    assert found > 150


def test_a_yaml_alias_bomb_is_refused_in_under_a_second(tmp_path):
    from bemtrack_cli.errors import ConfigError
    lines = ["anchors:", '  a: &a ["x", "x", "x", "x", "x", "x", "x", "x", "x"]']
    for previous, name in zip("abcdefgh", "bcdefghi"):
        lines.append(f"  {name}: &{name} [" + ", ".join([f"*{previous}"] * 9) + "]")
    lines += ["template:", "  contour: *i", "mesh: {nodes: 20}", "material: {E: 1.0e4, nu: 0.3}"]
    (tmp_path / "bomb.yaml").write_text("\n".join(lines) + "\n")
    with budget(1.0, 100), pytest.raises(ConfigError, match="expands to more than"):
        load_config(tmp_path / "bomb.yaml")


def test_a_config_error_on_a_huge_aliased_value_is_short_and_fast(tmp_path):
    from bemtrack_cli.errors import ConfigError
    lines = ['a: &a [[1, "x"], [2, "y"]]', "b: &b [" + ", ".join(["*a"] * 30) + "]",
             "c: &c [" + ", ".join(["*b"] * 30) + "]", "template:", "  contour: [*c, *c, *c]",
             "mesh: {nodes: 20}", "material: {E: 1.0e4, nu: 0.3}"]
    (tmp_path / "wide.yaml").write_text("\n".join(lines) + "\n")
    with budget(1.0, 100), pytest.raises(ConfigError) as caught:
        load_config(tmp_path / "wide.yaml")
    assert "template.contour[0]: expected [x, y] numbers, got [[[[1, 'x'], [2, 'y']], [[1," in str(caught.value)
    assert max(len(line) for line in str(caught.value).splitlines()) < 200


@pytest.mark.slow
def test_a_zip_bomb_artifact_is_refused_before_decompressing(tmp_path):
    import zipfile

    from bemtrack_cli.errors import ArtifactError
    path = tmp_path / "model.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as archive:
        with archive.open("A.npy", "w", force_zip64=True) as member:
            np.lib.format.write_array_header_1_0(member, {"descr": "<f8", "fortran_order": False,
                                                          "shape": (2**28,)})
            zeros = bytes(2**24)
            for _ in range(128):                            # 2 GB of zeros, ~2 MB on disk
                member.write(zeros)
    assert path.stat().st_size < 10 * 2**20
    with budget(1.0, 100), pytest.raises(ArtifactError, match="unpack to 2,048 MB"):
        files.load_artifact(path, "model", rerun="bemtrack precompute")


def test_an_npy_header_declaring_a_huge_array_is_refused(tmp_path):
    import zipfile

    from bemtrack_cli.errors import ArtifactError
    path = tmp_path / "model.npz"
    with zipfile.ZipFile(path, "w") as archive:
        with archive.open("A.npy", "w") as member:             # claims 8 GB, holds 8 bytes
            np.lib.format.write_array_header_1_0(member, {"descr": "<f8", "fortran_order": False,
                                                          "shape": (2**30,)})
            member.write(bytes(8))
    with budget(1.0, 100), pytest.raises(ArtifactError, match="declares a 8,192 MB array"):
        files.load_artifact(path, "model", rerun="bemtrack precompute")


@pytest.mark.slow
def test_frames_too_large_for_the_machine_are_refused_before_tracking(monkeypatch, tmp_path):
    from bemtrack_cli import readers
    from bemtrack_cli.errors import BadFrameError
    with pytest.raises(BadFrameError, match="larger than the 100 Mpx"):
        readers.check_frame_size((12_000, 9_000), "frame 0")
    monkeypatch.setattr(readers, "available_memory", lambda: 2**20)
    result = track(CONTROL, tmp_path / "run", "--frames", "0", expect=1)
    assert "needs about" in result.output and "of memory is available" in result.output


@pytest.mark.slow
def test_an_absurd_init_scale_is_refused_at_once(tmp_path):
    started = time.perf_counter()
    result = track(CONTROL, tmp_path / "run", "--frames", "0", "--set", "init.scale=100", expect=1)
    assert "check init.scale" in result.output and time.perf_counter() - started < 10


# --- 9. minor ones --------------------------------------------------------------------------------

@pytest.mark.slow
def test_16_bit_frames_at_8_bit_thresholds_get_a_warning_8_bit_ones_do_not(tmp_path, caplog):
    import bemtrack_cli as bt
    grey = cv2.imread(str(CONTROL / "000.png"), cv2.IMREAD_GRAYSCALE)
    config = load_config(GRIPPER_CFG)
    with caplog.at_level("WARNING", logger="bemtrack_cli.api"):
        list(bt.track_iter([grey.astype(np.float64)], config))
    assert "raw grey-level units" not in caplog.text
    with caplog.at_level("WARNING", logger="bemtrack_cli.api"):
        list(bt.track_iter([grey.astype(np.float64) * 257], config))
    assert "raw grey-level units" in caplog.text and "edges.low=10280" in caplog.text


def test_a_truth_contour_of_collinear_points_is_refused(reference, tmp_path):
    truth = tmp_path / "contour.csv"
    truth.write_text("frame,point,x,y\n" + "".join(f"{f},{k},{10 + k},{20 + 2 * k}\n"
                                                    for f in range(4) for k in range(3)))
    result = run("evaluate", reference, "--truth", truth, expect=1)
    assert "encloses no area" in result.output


@pytest.mark.slow
def test_temporary_files_of_a_killed_atomic_write_are_removed_on_resume(reference, tmp_path):
    """A SIGKILL between mkstemp and os.replace leaves .state.json.XXXX.tmp (found by the soak
    benchmark); the next run owning the folder removes such files, and only those."""
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    (out / ".state.json.k1ll3d.tmp").write_text("{")
    (out / "overlays" / ".003.png.k1ll3d.tmp").write_bytes(b"\x89PNG")
    (out / "overlays" / ".notes.tmp").write_text("mine")
    track(CONTROL, out, "--frames", "0-3", "--resume")
    assert sorted(p.name for p in out.rglob("*.tmp")) == [".notes.tmp"]
