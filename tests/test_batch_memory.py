"""How rows run on a Dask worker: batch.roomy_malloc (under the nanny's MALLOC_TRIM_THRESHOLD_
a row reuses freed memory instead of page-faulting every large array in again; elsewhere
nothing changes) and batch.execute_dask_task (the row in a thread of its own)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from bemtrack_cli import batch

REPO = Path(__file__).resolve().parents[1]


class FakeLibc:
    def __init__(self):
        self.calls = []

    def mallopt(self, param, value):
        self.calls.append((param, value))
        return 1


@pytest.fixture
def libc(monkeypatch):
    fake = FakeLibc()
    monkeypatch.setattr(batch, "_glibc", lambda: fake)
    return fake


def test_nothing_changes_without_the_variable(libc, monkeypatch):
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    with batch.roomy_malloc():
        pass
    assert libc.calls == []


def test_thresholds_raised_for_the_rows_and_put_back_after_the_last(libc, monkeypatch):
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "65536")
    raised = [(batch._M_MMAP_THRESHOLD, batch.ROW_MMAP_THRESHOLD),
              (batch._M_TRIM_THRESHOLD, 2 * batch.ROW_MMAP_THRESHOLD)]
    restored = [(batch._M_MMAP_THRESHOLD, 128 * 1024), (batch._M_TRIM_THRESHOLD, 65536)]
    with batch.roomy_malloc():
        assert libc.calls == raised
        with batch.roomy_malloc():          # a second row on another thread of the worker
            pass
        assert libc.calls == raised         # still running one: not put back yet
    assert libc.calls == raised + restored
    with pytest.raises(RuntimeError), batch.roomy_malloc():
        raise RuntimeError("a row that raises still puts them back")
    assert libc.calls[-2:] == restored


_FAULTS = """
import resource, numpy as np
from bemtrack_cli import batch

def faults(inside):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(100):
        if inside:
            with batch.roomy_malloc():
                np.ones(1 << 17)            # 1 MiB, allocated, touched and freed
        else:
            np.ones(1 << 17)
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

faults(True), faults(False)
print(faults(False), faults(True))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux") or batch._glibc() is None,
                    reason="glibc only")
def test_a_row_reuses_freed_memory_under_a_pinned_trim_threshold():
    """Under MALLOC_TRIM_THRESHOLD_=65536 (a Dask worker) every 1 MiB array is a fresh mmap:
    256 page faults each. Inside roomy_malloc it is heap memory used again."""
    env = {**os.environ, "MALLOC_TRIM_THRESHOLD_": "65536", "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-c", _FAULTS], env=env, capture_output=True,
                         text=True, check=True, timeout=60)
    outside, inside = map(int, out.stdout.split())
    assert outside > 100 * 200              # ~256 faults per array
    assert inside < outside / 10


def test_a_dask_task_runs_its_row_in_a_thread_of_its_own(monkeypatch, tmp_path):
    """Out of reach of the Dask worker's stack sampler; the result and errors come back as
    they are."""
    import threading
    seen = []
    row = batch.BatchRow("r", str(tmp_path), str(tmp_path / "c.yaml"))

    def fake_run(task):
        seen.append(threading.current_thread())
        if task.row.name == "bad":
            raise KeyError("boom")
        return {"name": task.row.name}

    monkeypatch.setattr(batch.RowTask, "run", fake_run)
    assert batch.execute_dask_task(batch.RowTask(row, str(tmp_path / "r"))) == {"name": "r"}
    assert seen[0] is not threading.current_thread() and seen[0].name == "bemtrack-row-r"
    bad = batch.RowTask(batch.BatchRow("bad", str(tmp_path), str(tmp_path / "c.yaml")), "x")
    with pytest.raises(KeyError, match="boom"):
        batch.execute_dask_task(bad)
