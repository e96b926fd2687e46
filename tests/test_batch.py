"""`bemtrack batch`: manifest validation, outputs equal to `track`, failure isolation, --resume,
local worker processes and a real Dask LocalCluster (2 worker processes)."""

import csv
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

try:
    from distributed.diagnostics.plugin import WorkerPlugin
except ImportError:                      # the cluster tests skip without distributed
    WorkerPlugin = object

from bemtrack_cli import batch as batch_mod
from bemtrack_cli.cli import main
from bemtrack_cli.pipeline import FRAME_CSVS

REPO = Path(__file__).resolve().parents[1]
GRIPPER_CFG = REPO / "configs" / "gripper.yaml"
GRIPPER = REPO / "sample_data" / "gripper"
SETS = ("control", "occlusion", "spurious")
TIMING_COLUMNS = {"poses.csv": {"seconds"}, "summary.csv": {"median_ms", "wall_s"}}
NUMBERS_CLOSE = 1e-12          # relative to max(1, |value|): tractions are ~1e6 Pa


def run(*args, expect=0):
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert result.exit_code == expect, result.output
    assert "Traceback" not in result.output
    return result


def write_manifest(path, rows, header=("name", "sequence", "config", "frames", "set")):
    with open(path, "w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(header)
        writer.writerows(rows)
    return path


def six_rows(frames="0-2"):
    """control/occlusion/spurious x (the config's Cauchy, the intensity classifier)."""
    return [[f"{s}-{v}", str(GRIPPER / s), str(GRIPPER_CFG), frames, sets]
            for s in SETS for v, sets in (("ce", ""), ("int", "classifier.kind=intensity"))]


def read_table(path):
    with open(path, newline="") as stream:
        return list(csv.DictReader(stream))


def assert_tables_equal(a, b, ignore=()):
    rows_a, rows_b = read_table(a), read_table(b)
    assert len(rows_a) == len(rows_b), (a, b)
    for row_a, row_b in zip(rows_a, rows_b):
        assert row_a.keys() == row_b.keys()
        for key in row_a:
            if key in ignore:
                continue
            try:
                x, y = float(row_a[key]), float(row_b[key])
                assert abs(x - y) <= NUMBERS_CLOSE * max(1.0, abs(x), abs(y)), (a, key, x, y)
            except ValueError:
                assert row_a[key] == row_b[key], (a, key)


def assert_batches_equal(out_a, out_b, names, summary=True):
    """Every row's RUN_DIR CSVs equal (bytes; poses.csv up to its timing column) and the
    summaries equal up to their timing columns."""
    for name in names:
        for csv_name in FRAME_CSVS:
            a, b = out_a / name / csv_name, out_b / name / csv_name
            if csv_name in TIMING_COLUMNS:
                assert_tables_equal(a, b, TIMING_COLUMNS[csv_name])
            else:
                assert a.read_bytes() == b.read_bytes(), (name, csv_name)
    if summary:
        assert_tables_equal(out_a / "summary.csv", out_b / "summary.csv",
                            TIMING_COLUMNS["summary.csv"])


@pytest.fixture(scope="module")
def manifest6(tmp_path_factory):
    return write_manifest(tmp_path_factory.mktemp("study") / "six.csv", six_rows())


@pytest.fixture(scope="module")
def reference(manifest6, tmp_path_factory):
    """The six rows through --jobs 1 (in this process)."""
    out = tmp_path_factory.mktemp("reference") / "out"
    run("batch", manifest6, "-o", out, "-q")
    return out


def names_of(manifest):
    return [row["name"] for row in read_table(manifest)]


# ----------------------------------------------------------------------------- outputs

@pytest.mark.slow
def test_batch_row_is_the_track_run_dir(reference, tmp_path):
    track_dir = tmp_path / "track"
    with batch_mod.one_blas_thread():     # as batch runs rows (the last bits depend on it)
        run("track", GRIPPER / "occlusion", "--config", GRIPPER_CFG, "--set",
            "classifier.kind=intensity", "--frames", "0-2", "-o", track_dir, "-q")
    batch_dir = reference / "occlusion-int"
    assert sorted(p.name for p in batch_dir.iterdir()) == sorted(p.name for p in track_dir.iterdir())
    for name in FRAME_CSVS:
        if name in TIMING_COLUMNS:
            assert_tables_equal(track_dir / name, batch_dir / name, TIMING_COLUMNS[name])
        else:
            assert (track_dir / name).read_bytes() == (batch_dir / name).read_bytes(), name
    summary = read_table(reference / "summary.csv")
    assert [r["name"] for r in summary] == [r[0] for r in six_rows()]
    assert {r["status"] for r in summary} == {"ok"} and {r["frames"] for r in summary} == {"3"}
    info = batch_mod.files.read_json(reference / "batch.json")
    assert info["status"] == "complete" and info["executor"]["kind"] == "in-process"
    assert info["counts"] == {"ok": 6, "skipped": 0, "failed": 0, "pending": 0}
    assert len(info["manifest_sha256"]) == 64 and "numpy" in info["versions"]
    for row in info["rows"].values():    # CPU of the worker process while the row ran
        assert 0 < row["cpu_s"] < 60 and row["pid"] == os.getpid()


def test_relative_paths_and_yaml_manifest(reference, tmp_path):
    """A YAML manifest with paths relative to itself gives the CSV manifest's numbers
    (--no-overlays leaves overlays/ empty)."""
    manifest = tmp_path / "study" / "runs.yaml"
    manifest.parent.mkdir()
    def relative(path):
        return os.path.relpath(path, manifest.parent)
    manifest.write_text(f"- {{name: control-ce, sequence: {relative(GRIPPER / 'control')},\n"
                        f"   config: {relative(GRIPPER_CFG)}, frames: 0-2}}\n")
    run("batch", manifest, "-o", tmp_path / "out", "-q", "--no-overlays")
    assert not any((tmp_path / "out" / "control-ce" / "overlays").iterdir())
    assert (tmp_path / "out" / "control-ce" / "nodes.csv").read_bytes() == \
        (reference / "control-ce" / "nodes.csv").read_bytes()


def test_bundled_example_manifest_is_valid():
    manifest = batch_mod.load_manifest(REPO / "configs" / "gripper-batch.csv")
    assert len(manifest.rows) == 6 and manifest.rows[-1].frames == "7-0"
    assert manifest.rows[4].overrides == ("error.measure=lse", "error.distance=point")


@pytest.mark.slow
def test_jobs_2_equals_jobs_1(manifest6, reference, tmp_path):
    run("batch", manifest6, "-o", tmp_path / "out", "--jobs", "2", "-q")
    assert_batches_equal(reference, tmp_path / "out", names_of(manifest6))
    assert batch_mod.files.read_json(tmp_path / "out" / "batch.json")["executor"]["workers"] == 2


@pytest.mark.slow
def test_corrupt_frame_fails_alone(tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(GRIPPER / "control", broken)
    (broken / "001.png").write_bytes(b"\x89PNG garbage, not an image")
    manifest = write_manifest(tmp_path / "m.csv", [
        ["good", str(GRIPPER / "control"), str(GRIPPER_CFG), "0-1", ""],
        ["bad", str(broken), str(GRIPPER_CFG), "0-2", ""],
        ["good2", str(GRIPPER / "spurious"), str(GRIPPER_CFG), "0", ""]])
    result = run("batch", manifest, "-o", tmp_path / "out", expect=1)
    assert result.output.count("Error:") == 1 and "1 row(s) failed: bad" in result.output
    summary = {r["name"]: r for r in read_table(tmp_path / "out" / "summary.csv")}
    assert [summary[n]["status"] for n in ("good", "bad", "good2")] == ["ok", "failed", "ok"]
    assert "001.png" in summary["bad"]["message"] and summary["bad"]["frames"] == "1"


class KillOnceTask(batch_mod.RowTask):
    """A row whose worker process kills itself on the first attempt (marker file), or always."""

    def run(self):
        marker = Path(self.run_dir + ".attempted")
        if self.row.name.startswith("always-") or not marker.exists():
            marker.touch()
            os.kill(os.getpid(), signal.SIGKILL)
        return super().run()


@pytest.mark.slow
def test_process_pool_worker_killed_is_retried_or_failed(tmp_path):
    """A killed local worker: its row is retried alone; dying twice is recorded failed; the
    other rows finish."""
    rows = [batch_mod.BatchRow(name, str(GRIPPER / "control"), str(GRIPPER_CFG), frames="0")
            for name in ("once-a", "always-b", "plain-c", "plain-d")]
    tasks = [KillOnceTask(row, str(tmp_path / row.name)) if not row.name.startswith("plain")
             else batch_mod.RowTask(row, str(tmp_path / row.name)) for row in rows]
    results = {}
    # one worker: a dying worker breaks the whole pool, and with two a row that happened to run
    # beside the killed one would be charged an attempt it never made (it is retried, not lost)
    batch_mod.ProcessExecutor(1).run(tasks, lambda t, r, n: results.update({t.row.name: (r, n)}))
    assert sorted(results) == sorted(r.name for r in rows)
    assert results["once-a"][0]["status"] == "ok" and results["once-a"][1] == 2
    assert results["always-b"][0]["status"] == "failed"
    assert "worker process died" in results["always-b"][0]["message"]
    assert results["plain-c"][0]["status"] == results["plain-d"][0]["status"] == "ok"


class TermOnceTask(batch_mod.RowTask):
    """A row whose worker process gets SIGTERM on its first attempt (marker file)."""

    def run(self):
        marker = Path(self.run_dir + ".attempted")
        if not marker.exists():
            marker.touch()
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)                 # the signal ends the process before this does
        return super().run()


def test_workers_fork_unless_another_python_thread_runs(monkeypatch):
    """Fork (workers start warm, in milliseconds) only while no other Python thread could hold
    a lock the child inherits; then the forkserver."""
    if not sys.platform.startswith("linux"):
        pytest.skip("fork is the Linux start method")
    monkeypatch.delenv(batch_mod.START_METHOD_ENV, raising=False)
    import threading
    assert batch_mod.worker_start_method() == ("fork" if threading.active_count() == 1 else "forkserver")
    release = threading.Event()
    other = threading.Thread(target=release.wait)
    other.start()
    try:
        assert batch_mod.worker_start_method() == "forkserver"
        assert batch_mod.ProcessExecutor(2).describe()["start_method"] == "forkserver"
    finally:
        release.set()
        other.join()


def test_unknown_start_method_is_a_clear_error(manifest6, tmp_path, monkeypatch):
    monkeypatch.setenv(batch_mod.START_METHOD_ENV, "threads")
    result = run("batch", manifest6, "-o", tmp_path / "out", "--jobs", "2", expect=1)
    assert "Error: BEMTRACK_START_METHOD=threads: not a start method here" in result.output
    assert "forkserver" in result.output and not (tmp_path / "out" / "summary.csv").exists()


@pytest.mark.slow
def test_sigterm_kills_a_forked_worker_as_a_spawned_one(tmp_path, monkeypatch):
    """A worker forked from a process whose SIGTERM handler unwinds (the CLI's) must die on
    SIGTERM, as a spawned one would: its row is retried, not recorded as an interrupted run."""
    if sys.platform.startswith("linux"):       # forked even if another test left a thread behind
        monkeypatch.setenv(batch_mod.START_METHOD_ENV, "fork")
    row = batch_mod.BatchRow("term", str(GRIPPER / "control"), str(GRIPPER_CFG), frames="0")

    def unwind(signum, frame):
        raise KeyboardInterrupt
    previous = signal.signal(signal.SIGTERM, unwind)
    results = {}
    try:
        batch_mod.ProcessExecutor(1).run([TermOnceTask(row, str(tmp_path / "term"))],
                                         lambda t, r, n: results.update({t.row.name: (r, n)}))
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert results["term"][0]["status"] == "ok" and results["term"][1] == 2


# ----------------------------------------------------------------------------- --resume

@pytest.mark.slow
def test_resume_after_a_killed_batch_equals_an_uninterrupted_one(manifest6, reference, tmp_path):
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    process = subprocess.Popen([sys.executable, "-m", "bemtrack_cli.cli", "batch", str(manifest6),
                                "-o", str(out), "-q"], env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and process.poll() is None:
        summary = out / "summary.csv"
        if summary.exists() and len(summary.read_text().splitlines()) >= 3:   # 2 rows done
            break
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert len(read_table(out / "summary.csv")) < 6, "the batch finished before it was killed"
    # what --resume goes by (written after summary.csv: a kill between the two re-runs a row)
    finished = len(batch_mod.files.read_json(out / "batch.json")["rows"])
    run("batch", manifest6, "-o", out, expect=1)        # a non-empty OUT needs --resume/--force
    run("batch", manifest6, "-o", out, "--resume", "-q")
    assert_tables_equal(reference / "summary.csv", out / "summary.csv",
                        {"status", "message", "median_ms", "wall_s"})
    statuses = [r["status"] for r in read_table(out / "summary.csv")]
    assert statuses.count("skipped") == finished and statuses.count("ok") == 6 - finished
    assert_batches_equal(reference, out, names_of(manifest6), summary=False)


# ----------------------------------------------------------------------------- validation

def test_every_bad_row_in_one_error(tmp_path):
    manifest = write_manifest(tmp_path / "m.csv", [
        ["ok", str(GRIPPER / "control"), str(GRIPPER_CFG), "0-1", ""],
        ["nofile", "missing/seq", str(GRIPPER_CFG), "", ""],
        ["ok", str(GRIPPER / "occlusion"), str(GRIPPER_CFG), "", ""],
        ["badset", str(GRIPPER / "control"), str(GRIPPER_CFG), "", "error.measure=lsq"],
        ["noeq", str(GRIPPER / "control"), str(GRIPPER_CFG), "", "error.measure"],
        ["frames", str(GRIPPER / "control"), str(GRIPPER_CFG), "0-20", ""],
        ["bad/name", str(GRIPPER / "control"), str(GRIPPER_CFG), "", ""]])
    result = run("batch", manifest, "-o", tmp_path / "out", expect=1)
    text = result.output
    assert text.count("Error:") == 1 and "6 problems" in text
    assert "line 3 ('nofile'): sequence missing/seq: no such file or folder" in text
    assert "line 4 ('ok'): duplicate name 'ok' (also line 2)" in text
    assert "line 5 ('badset'): config " in text and "did you mean 'lse'?" in text
    assert "(from the set column)" in text
    assert "line 6 ('noeq'): set: 'error.measure': expected key=value" in text
    assert "line 7 ('frames'): frames: frame 8" in text
    assert "line 8 ('bad/name'): name 'bad/name': not usable as a folder name" in text
    assert not (tmp_path / "out").exists()              # nothing ran


def test_unknown_column_has_a_did_you_mean(tmp_path):
    manifest = write_manifest(tmp_path / "m.csv", [["a", "x", "y"]],
                              header=("name", "sequnce", "config"))
    result = run("batch", manifest, "-o", tmp_path / "out", expect=1)
    assert "unknown column 'sequnce' (did you mean 'sequence'?)" in result.output
    assert "missing column 'sequence'" in result.output


@pytest.mark.parametrize("name, text, message", [
    ("empty.csv", "", "the manifest has no rows"),
    ("header.csv", "name,sequence,config\n", "the manifest has no rows"),
    ("empty.yaml", "# nothing\n", "the manifest has no rows"),
    ("runs.txt", "name,sequence,config\na,b,c\n", "not a manifest (expected a .csv"),
    ("mapping.yaml", "name: a\nsequence: b\n", "a YAML manifest is a list of runs"),
    ("binary.csv", "\udcff", "not a UTF-8 text file"),
])
def test_bad_manifest_files(tmp_path, name, text, message):
    path = tmp_path / name
    path.write_bytes(text.encode("utf-8", "surrogateescape"))
    result = run("batch", path, "-o", tmp_path / "out", expect=1)
    assert result.output.startswith("Error: ") and message in result.output


@pytest.mark.slow
def test_unreachable_scheduler_is_a_clear_error_within_10_s(manifest6, tmp_path):
    pytest.importorskip("distributed")
    with socket.socket() as probe:           # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    started = time.monotonic()
    result = run("batch", manifest6, "-o", tmp_path / "out", "--scheduler",
                 f"tcp://127.0.0.1:{port}", expect=1)
    assert time.monotonic() - started < 10
    assert result.output.count("Error:") == 1 and "no Dask scheduler" in result.output


def test_jobs_and_scheduler_together_is_a_usage_error(manifest6, tmp_path):
    result = run("batch", manifest6, "-o", tmp_path / "out", "--jobs", "2", "--scheduler",
                 "tcp://127.0.0.1:1", expect=2)
    assert "not both" in result.output


# ----------------------------------------------------------------------------- a real Dask cluster

@pytest.fixture(scope="module")
def cluster():
    """A 2-process LocalCluster whose workers import this worktree's bemtrack_cli."""
    distributed = pytest.importorskip("distributed")
    saved = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(REPO), str(REPO / "tests")] + ([saved] if saved else []))
    try:
        with distributed.LocalCluster(processes=True, n_workers=2, threads_per_worker=1,
                                      dashboard_address=":0", silence_logs=logging.ERROR) as local, \
                distributed.Client(local, set_as_default=False) as client:   # as the CLI's
            imported = client.run(lambda: __import__("bemtrack_cli").__file__)
            assert all(Path(f).is_relative_to(REPO) for f in imported.values()), imported
            yield local.scheduler_address, client
    finally:
        if saved is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = saved


@pytest.mark.slow
def test_scheduler_equals_jobs_1(cluster, manifest6, reference, tmp_path):
    address, _ = cluster
    run("batch", manifest6, "-o", tmp_path / "out", "--scheduler", address, "-q")
    assert_batches_equal(reference, tmp_path / "out", names_of(manifest6))
    executor = batch_mod.files.read_json(tmp_path / "out" / "batch.json")["executor"]
    assert executor["kind"] == "dask" and executor["workers"] == 2


@pytest.mark.slow
def test_scheduler_corrupt_frame_fails_alone(cluster, tmp_path):
    address, _ = cluster
    broken = tmp_path / "broken"
    shutil.copytree(GRIPPER / "occlusion", broken)
    (broken / "000.png").write_bytes(os.urandom(500))
    manifest = write_manifest(tmp_path / "m.csv", [
        [f"row{i}", str(broken if i == 1 else GRIPPER / "control"), str(GRIPPER_CFG), "0", ""]
        for i in range(3)])
    result = run("batch", manifest, "-o", tmp_path / "out", "--scheduler", address, expect=1)
    assert "1 row(s) failed: row1" in result.output
    statuses = [r["status"] for r in read_table(tmp_path / "out" / "summary.csv")]
    assert statuses == ["ok", "failed", "ok"]


class KillOncePlugin(WorkerPlugin):
    """Kill the worker process when it starts executing the 'killme' row, once (marker file)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def setup(self, worker):
        pass

    def teardown(self, worker):
        pass

    def transition(self, key, start, finish, **kwargs):
        if finish == "executing" and "killme" in str(key) and not os.path.exists(self.marker):
            Path(self.marker).touch()
            os.kill(os.getpid(), signal.SIGKILL)


@pytest.mark.slow
def test_scheduler_worker_killed_mid_run_is_rescheduled(cluster, tmp_path):
    address, client = cluster
    client.register_plugin(KillOncePlugin(tmp_path / "killed"), name="kill-once")
    try:
        manifest = write_manifest(tmp_path / "m.csv", [
            [name, str(GRIPPER / "control"), str(GRIPPER_CFG), "0-1", ""]
            for name in ("first", "killme", "third")])
        run("batch", manifest, "-o", tmp_path / "out", "--scheduler", address, "-q")
    finally:
        client.unregister_worker_plugin("kill-once")
    assert (tmp_path / "killed").exists()               # the worker really died once
    summary = read_table(tmp_path / "out" / "summary.csv")
    assert [r["status"] for r in summary] == ["ok"] * 3 and summary[1]["frames"] == "2"
    client.wait_for_workers(2, timeout=20)               # the nanny restarted it


# ----------------------------------------------------------------------------- evaluate --suite

def _suite_with_its_own_set_config(tmp_path) -> Path:
    """A 2-set suite whose second set has its own config (another Cauchy scale)."""
    import yaml
    own = yaml.safe_load(GRIPPER_CFG.read_text())
    own.setdefault("error", {})["scale"] = 3.0             # another Cauchy scale: other numbers
    (tmp_path / "own.yaml").write_text(yaml.safe_dump(own))
    suite = tmp_path / "suite.yaml"
    suite.write_text(f"config: {GRIPPER_CFG}\n"
                     f"sets:\n  - {{name: control, path: {GRIPPER / 'control'}}}\n"
                     f"  - {{name: spurious, path: {GRIPPER / 'spurious'}, config: own.yaml}}\n"
                     "variants:\n  - {name: CE-C, set: {classifier.kind: none}}\n")
    return suite


@pytest.mark.slow
def test_suite_runs_through_the_executor(tmp_path):
    """`evaluate --suite --jobs 2` tabulates what the sequential suite does (to 1e-12), a set's
    own config included, each run scored in its worker."""
    suite = _suite_with_its_own_set_config(tmp_path)
    run("evaluate", "--suite", suite, "-o", tmp_path / "one")
    run("evaluate", "--suite", suite, "-o", tmp_path / "two", "--jobs", "2")
    assert_tables_equal(tmp_path / "one" / "table.csv", tmp_path / "two" / "table.csv")
    for name in ("control", "spurious"):
        assert_tables_equal(tmp_path / "one" / "runs" / "CE-C" / name / "errors.csv",
                            tmp_path / "two" / "runs" / "CE-C" / name / "errors.csv")


@pytest.mark.slow
def test_suite_runs_on_the_dask_cluster(cluster, tmp_path):
    address, _ = cluster
    suite = _suite_with_its_own_set_config(tmp_path)
    run("evaluate", "--suite", suite, "-o", tmp_path / "one")
    run("evaluate", "--suite", suite, "-o", tmp_path / "dask", "--scheduler", address)
    assert_tables_equal(tmp_path / "one" / "table.csv", tmp_path / "dask" / "table.csv")
