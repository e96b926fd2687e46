#!/usr/bin/env python
"""`bemtrack batch` throughput: in-process vs 2 local worker processes vs a 2-worker Dask cluster.

    PYTHONPATH=$PWD python benchmarks/bench_batch.py [--repeat 3] [--rows 8]

Eight rows (the bundled gripper sets control, occlusion, spurious, training, each with the
config's Cauchy measure and with the intensity classifier; all 8 frames) run through
``--jobs 1``, ``--jobs 2`` and a ``distributed.LocalCluster(n_workers=2, threads_per_worker=1)``;
best wall time of --repeat runs each, executor start included for ``--jobs 2`` (a fresh process
pool per batch, as the CLI does; the start alone is reported too) and excluded for Dask (an
existing cluster, warmed up once).
Then the per-task overhead of the Dask path: a 1-frame row submitted alone and waited for,
minus the same row run in this process (median of --tasks). Targets on a 2-core machine:
speed-up ≥ 1.7× (--jobs 2), ≥ 1.6× (Dask), overhead ≤ 100 ms per task.

The batch folders go to TMPDIR; each frame fsyncs ~7 files (so --resume continues exactly):
``TMPDIR=/dev/shm`` (tmpfs) takes the disk out of the measurement. On shared cores, measure when
the load average is below 1: a busy machine has no second core to give.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))

from bemtrack_cli import batch  # noqa: E402 - after PYTHONPATH is set for the spawned workers

CONFIG = REPO / "configs" / "gripper.yaml"
SETS = ("control", "occlusion", "spurious", "training")
VARIANTS = {"ce": (), "int": ("classifier.kind=intensity",)}


def bench_rows(n_rows: int) -> list[batch.BatchRow]:
    """``n_rows`` rows cycling through the 4 sets x 2 variants (8 distinct rows)."""
    kinds = [(s, v, overrides) for v, overrides in VARIANTS.items() for s in SETS]
    return [batch.BatchRow(f"{s}-{v}-{i}", str(REPO / "sample_data" / "gripper" / s), str(CONFIG),
                           overrides=overrides)
            for i, (s, v, overrides) in ((i, kinds[i % len(kinds)]) for i in range(n_rows))]


def best_wall(rows, make_executor, repeat: int, overlays: bool = True) -> tuple[float, list[dict]]:
    """Best wall time (s) of ``repeat`` batches into fresh folders; the results of the last."""
    manifest = batch.Manifest("<bench>", tuple(rows), "0" * 64)
    walls = []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as out:
            executor = make_executor()
            started = time.perf_counter()
            outcome = batch.run_batch(manifest, Path(out) / "batch", executor, overlays=overlays)
            walls.append(time.perf_counter() - started)
            executor.close()
            assert not outcome.failed, outcome.line()
            results = list(outcome.results.values())
    return min(walls), results


class _Existing:
    """A DaskExecutor-like wrapper that leaves the shared client open between batches."""

    def __init__(self, executor):
        self.executor = executor

    def describe(self):
        return self.executor.describe()

    def run(self, tasks, on_result):
        self.executor.run(tasks, on_result)

    def close(self):
        pass


def _import_bemtrack(_) -> str:
    return importlib.import_module("bemtrack_cli.batch").__name__


def pool_start_s(workers: int = 2) -> float:
    """Wall time to start ``workers`` processes that import bemtrack, with the start method
    --jobs N uses (what it pays once per batch before its first row)."""
    context = batch.ProcessExecutor(workers).context
    started = time.perf_counter()
    with ProcessPoolExecutor(workers, mp_context=context) as pool:
        list(pool.map(_import_bemtrack, range(workers)))
    return time.perf_counter() - started


def task_overhead_ms(client, row: batch.BatchRow, n_tasks: int) -> tuple[float, float, float]:
    """(median local ms, median Dask ms, overhead ms) of a 1-frame row run alone."""
    local, remote = [], []
    with tempfile.TemporaryDirectory() as out:
        for i in range(n_tasks + 1):                     # the first of each is a warm-up
            task = batch.RowTask(row, str(Path(out) / f"local{i}"), fresh=True)
            started = time.perf_counter()
            batch.execute_task(task)
            local.append(time.perf_counter() - started)
            task = batch.RowTask(row, str(Path(out) / f"dask{i}"), fresh=True)
            started = time.perf_counter()
            client.submit(batch.execute_task, task, pure=False).result()
            remote.append(time.perf_counter() - started)
    local_ms, remote_ms = statistics.median(local[1:]) * 1e3, statistics.median(remote[1:]) * 1e3
    return local_ms, remote_ms, remote_ms - local_ms


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--rows", type=int, default=8)
    parser.add_argument("--tasks", type=int, default=10, help="1-frame tasks for the overhead")
    args = parser.parse_args()
    import distributed

    rows = bench_rows(args.rows)
    print(f"{time.strftime('%Y-%m-%d %H:%M')}: {len(rows)} rows x 8 frames, {os.cpu_count()} "
          f"cores, out in {tempfile.gettempdir()}, load average {os.getloadavg()[0]:.2f} at start")
    one, results = best_wall(rows, lambda: batch.make_executor(1), args.repeat)
    frame_ms = statistics.median(r["median_ms"] for r in results)
    print(f"--jobs 1          {one:6.2f} s   (median {frame_ms:.1f} ms/frame, "
          f"{statistics.median(r['wall_s'] for r in results):.2f} s/row)")
    bare, _ = best_wall(rows, lambda: batch.make_executor(1), args.repeat, overlays=False)
    print(f"  --no-overlays   {bare:6.2f} s   (overlay PNGs: {(one - bare) / len(rows) / 8 * 1e3:.0f} "
          "ms/frame)")
    two, _ = best_wall(rows, lambda: batch.make_executor(2), args.repeat)
    start = min(pool_start_s() for _ in range(args.repeat))
    print(f"--jobs 2          {two:6.2f} s   speed-up {one / two:.2f}x (target >= 1.7x); "
          f"{start:.2f} s of it starting 2 workers, {one / (two - start):.2f}x without")
    with distributed.LocalCluster(processes=True, n_workers=2, threads_per_worker=1,
                                  dashboard_address=":0", silence_logs=logging.ERROR) as cluster:
        dask_executor = batch.DaskExecutor(cluster.scheduler_address)
        best_wall(rows[:2], lambda: _Existing(dask_executor), 1)          # warm the workers
        on_dask, _ = best_wall(rows, lambda: _Existing(dask_executor), args.repeat)
        print(f"--scheduler (2 w) {on_dask:6.2f} s   speed-up {one / on_dask:.2f}x (target >= 1.6x)")
        frame_row = batch.BatchRow("one-frame", rows[0].sequence, rows[0].config, frames="0")
        local_ms, remote_ms, overhead = task_overhead_ms(dask_executor.client, frame_row, args.tasks)
        print(f"1-frame row: {local_ms:.0f} ms in this process, {remote_ms:.0f} ms through Dask: "
              f"overhead {overhead:.0f} ms/task (target <= 100 ms)")
        dask_executor.close()
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
