#!/usr/bin/env python
"""`bemtrack batch` throughput: in-process vs 2 local worker processes vs a 2-worker Dask cluster.

    PYTHONPATH=$PWD python benchmarks/bench_batch.py [--repeat 5] [--rows 8]

Eight rows (the bundled gripper sets control, occlusion, spurious, training, each with the
config's Cauchy measure and with the intensity classifier; all 8 frames) run through
``--jobs 1``, ``--jobs 2`` and a ``distributed.LocalCluster(n_workers=2, threads_per_worker=1)``,
in --repeat rounds of one batch per executor in turn (a slow spell of shared cores then hits
each alike): the best wall time of each, and speed-ups best/best and per round (median,
range). Executor start included for ``--jobs 2`` (a fresh process pool per batch, as the CLI
does; the start alone is reported too) and excluded for Dask (an existing cluster, warmed up
once; its rounds alternate with --jobs 1 rounds of their own, after the local ones). The
--jobs 1 and 2 batches are also timed as ``bemtrack batch`` commands, each in a fresh process:
start-up and imports included, what a user waits for.
Then the per-task overhead of the Dask path: a 1-frame row submitted alone and waited for,
minus the same row run in this process (median of --tasks), split into the time the row itself
took longer on the worker and the submit/schedule/return round trip. Targets on a 2-core
machine: speed-up ≥ 1.7× (--jobs 2), ≥ 1.6× (Dask), overhead ≤ 100 ms per task. Both
speed-ups are also measured with ``--no-overlays``. A batch row is single-threaded: it draws
its overlays inline (`bemtrack track` alone draws them on a background thread), so the cores a
row keeps busy, printed with the ceiling they set for 2 workers, should be ~1.0.
First, the cost of one overlay (median over a row's frames, wall and CPU): drawing it
(display stretch + marks, draw.render_overlay) and writing it (palette quantisation + PNG
encoding + the atomic write with its fsync, pipeline.write_overlay).

Figures that other users of shared cores do not distort as much as wall times: the pictures'
cost per run (summary.png + forces.png, wall and CPU), and the CPU seconds per row on each
executor (the worker process's CPU while the row ran, Dask's own threads included) and of this
process during the batch (for the LocalCluster: its scheduler, the workers' nannies and the
client).

The batch folders go to TMPDIR; each frame fsyncs ~7 files (so --resume continues exactly):
``TMPDIR=/dev/shm`` (tmpfs) takes the disk out of the measurement. On shared cores, measure when
the load average is below 1: a busy machine has no second core to give.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import logging
import os
import statistics
import subprocess
import sys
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
    """Best wall time (s) of ``repeat`` batches into fresh folders; the results of that batch,
    with ``here_cpu_s`` (CPU s of this process during it: for a LocalCluster, its scheduler,
    the nannies and the client) added to each."""
    manifest = batch.Manifest("<bench>", tuple(rows), "0" * 64)
    best, results = float("inf"), []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as out:
            executor = make_executor()
            started, cpu_started = time.perf_counter(), time.process_time()
            outcome = batch.run_batch(manifest, Path(out) / "batch", executor, overlays=overlays)
            wall, here_cpu = time.perf_counter() - started, time.process_time() - cpu_started
            executor.close()
            assert not outcome.failed, outcome.line()
            if wall < best:
                best = wall
                results = [{**r, "here_cpu_s": here_cpu} for r in outcome.results.values()]
    return best, results


def cpu_per_row(results: list[dict]) -> str:
    """'CPU x.xx s/row' (median over rows of the worker process's CPU while the row ran)."""
    return f"CPU {statistics.median(r['cpu_s'] for r in results):.2f} s/row"


def picture_ms(row: batch.BatchRow, repeat: int = 7) -> tuple[float, float, float, float]:
    """(wall ms, CPU ms) of summary.png and of forces.png for one tracked row (medians)."""
    from bemtrack_cli import forces_out, plots
    with tempfile.TemporaryDirectory() as out:
        run_dir = Path(out) / "run"
        batch.execute_task(batch.RowTask(row, str(run_dir), fresh=True))
        frame = plots.run_frame_reader(run_dir)
        timings = {"summary": [], "forces": []}
        for _ in range(repeat):
            for name, draw in (("summary", lambda: plots.write_run_summary(run_dir, read_frame=frame)),
                               ("forces", lambda: plots.write_force_plot(
                                   run_dir / forces_out.FORCES_CSV, run_dir / forces_out.FORCES_PNG,
                                   "N"))):
                started, cpu_started = time.perf_counter(), time.process_time()
                draw()
                timings[name].append((time.perf_counter() - started, time.process_time() - cpu_started))
    return tuple(statistics.median(t[k] for t in timings[name]) * 1e3
                 for name in ("summary", "forces") for k in (0, 1))


def overlay_ms(row: batch.BatchRow) -> dict[str, float]:
    """Medians (ms) over one row's frames, run in this process: ``draw``/``draw_cpu``
    (RunWriter.overlay) and ``write``/``write_cpu`` (pipeline.write_overlay)."""
    from bemtrack_cli import pipeline
    timings: dict[str, list[float]] = {"draw": [], "draw_cpu": [], "write": [], "write_cpu": []}

    def timed(name, function):
        def run(*args):
            started, cpu_started = time.perf_counter(), time.process_time()
            try:
                return function(*args)
            finally:
                timings[name].append(time.perf_counter() - started)
                timings[f"{name}_cpu"].append(time.process_time() - cpu_started)
        return run

    draw, write = pipeline.RunWriter.overlay, pipeline.write_overlay
    pipeline.RunWriter.overlay = timed("draw", draw)
    pipeline.write_overlay = timed("write", write)
    try:
        with tempfile.TemporaryDirectory() as out:
            for _ in range(3):
                batch.execute_task(batch.RowTask(row, str(Path(out) / "run"), fresh=True))
    finally:
        pipeline.RunWriter.overlay, pipeline.write_overlay = draw, write
    return {name: statistics.median(values) * 1e3 for name, values in timings.items()}


class _OnThread(batch.InProcessExecutor):
    """--jobs 1 with each row's overlays on a background thread, as `bemtrack track` draws them
    (what a batch row did before rows were single-threaded): the figure to compare with."""

    def run(self, tasks, on_result):
        super().run([dataclasses.replace(t, overlay_thread=True) for t in tasks], on_result)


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


def cli_wall(rows, jobs: int, repeat: int) -> tuple[float, str | None]:
    """Best wall time (s) of ``bemtrack batch MANIFEST --jobs N`` in a fresh process (what a
    user waits for, the interpreter's start and imports and the workers' start included), and
    the start method of its workers (batch.json)."""
    with tempfile.TemporaryDirectory() as out:
        manifest = Path(out) / "rows.csv"
        manifest.write_text("name,sequence,config,set\n" + "".join(
            f"{r.name},{r.sequence},{r.config},{';'.join(r.overrides)}\n" for r in rows))
        best = float("inf")
        for k in range(repeat):
            started = time.perf_counter()
            subprocess.run([sys.executable, "-m", "bemtrack_cli.cli", "batch", str(manifest), "-o",
                            str(Path(out) / f"out{k}"), "--jobs", str(jobs), "--quiet"], check=True)
            best = min(best, time.perf_counter() - started)
        executor = batch.files.read_json(Path(out) / "out0" / batch.BATCH_FILE)["executor"]
    return best, executor.get("start_method")


def task_overhead_ms(client, row: batch.BatchRow, n_tasks: int) -> dict[str, float]:
    """Medians (ms) for a 1-frame row run alone, in this process and through Dask: ``local``,
    ``remote`` (submit to result), ``inside`` (the row's own wall time on the worker),
    ``local_cpu``/``inside_cpu`` (CPU of the process while the row ran), ``overhead``."""
    local, remote, inside, local_cpu, inside_cpu = [], [], [], [], []
    with tempfile.TemporaryDirectory() as out:
        for i in range(n_tasks + 1):                     # the first of each is a warm-up
            task = batch.RowTask(row, str(Path(out) / f"local{i}"), fresh=True)
            started = time.perf_counter()
            local_cpu.append(batch.execute_task(task)["cpu_s"])
            local.append(time.perf_counter() - started)
            task = batch.RowTask(row, str(Path(out) / f"dask{i}"), fresh=True)
            started = time.perf_counter()
            result = client.submit(batch.execute_dask_task, task, pure=False).result()
            remote.append(time.perf_counter() - started)
            inside.append(result["wall_s"])
            inside_cpu.append(result["cpu_s"])
    ms = {name: statistics.median(values[1:]) * 1e3 for name, values in (
        ("local", local), ("remote", remote), ("inside", inside), ("local_cpu", local_cpu),
        ("inside_cpu", inside_cpu))}
    return {**ms, "overhead": ms["remote"] - ms["local"]}


def interleaved(rows, executors: dict, repeat: int) -> dict[str, tuple[list[float], list[dict]]]:
    """``repeat`` rounds of one batch per executor (``name: (make_executor, overlays)``), in
    turn: ``name: (wall s of each round, the results of its best round)``."""
    walls: dict[str, list[float]] = {name: [] for name in executors}
    best: dict[str, tuple[float, list[dict]]] = {}
    for _ in range(repeat):
        for name, (make, overlays) in executors.items():
            wall, results = best_wall(rows, make, 1, overlays=overlays)
            walls[name].append(wall)
            if wall < best.get(name, (float("inf"),))[0]:
                best[name] = (wall, results)
    return {name: (walls[name], best[name][1]) for name in executors}


def speedups(walls: dict, base: str, other: str) -> str:
    """'best/best B.BBx, per round median M.MMx (L.LL-H.HHx)'."""
    per_round = [a / b for a, b in zip(walls[base][0], walls[other][0])]
    return (f"{min(walls[base][0]) / min(walls[other][0]):.2f}x best/best, per round median "
            f"{statistics.median(per_round):.2f}x ({min(per_round):.2f}-{max(per_round):.2f}x)")


def report_local(walls: dict, rows, repeat: int) -> None:
    """The in-process and --jobs 2 lines: best wall of the rounds, speed-ups, CPU per row."""
    one, results = min(walls["1"][0]), walls["1"][1]
    row_cpu = statistics.median(r["cpu_s"] for r in results)
    frame_ms = statistics.median(r["median_ms"] for r in results)
    row_s = statistics.median(r["wall_s"] for r in results)
    frames = statistics.median(r["frames"] for r in results)
    print(f"best of {repeat} interleaved rounds each:")
    print(f"--jobs 1          {one:6.2f} s   (median {frame_ms:.1f} ms/frame, {row_s:.2f} s/row, "
          f"{cpu_per_row(results)}; fixed cost {row_s - frames * frame_ms / 1e3:.2f} s/row)")
    threaded, threaded_results = min(walls["thread"][0]), walls["thread"][1]
    print(f"  overlays on a thread {threaded:6.2f} s (as `bemtrack track`; {cpu_per_row(threaded_results)}, "
          f"{statistics.median(r['cpu_s'] / r['wall_s'] for r in threaded_results):.2f} cores busy)")
    bare, bare_results = min(walls["1 bare"][0]), walls["1 bare"][1]
    print(f"  --no-overlays   {bare:6.2f} s   (overlay and picture PNGs: "
          f"{(one - bare) / len(rows) * 1e3:.0f} ms/row; {cpu_per_row(bare_results)})")
    # No executor on 2 cores can beat 2 / (cores one row keeps busy): the ceiling printed below
    # (~2: a batch row draws its overlays inline; on a background thread, as `bemtrack track`
    # does, a row kept 1.33 cores busy and capped 2 workers at ~1.5x).
    busy = row_cpu / row_s
    print(f"  a --jobs 1 row keeps {busy:.2f} cores busy (CPU / wall): 2 workers can give at most "
          f"{2 / busy:.2f}x")
    two, results = min(walls["2"][0]), walls["2"][1]
    start = min(pool_start_s() for _ in range(repeat))
    print(f"--jobs 2          {two:6.2f} s   speed-up {speedups(walls, '1', '2')} (target >= 1.7x); "
          f"{start:.2f} s of it starting 2 workers; {cpu_per_row(results)}, this process "
          f"{results[0]['here_cpu_s']:.2f} s CPU")
    print(f"  --no-overlays   {min(walls['2 bare'][0]):6.2f} s   speed-up "
          f"{speedups(walls, '1 bare', '2 bare')} over --jobs 1 --no-overlays")
    (cli_one, _), (cli_two, method) = (cli_wall(rows, jobs, repeat) for jobs in (1, 2))
    print(f"  as commands      {cli_one:6.2f} s (--jobs 1) and {cli_two:.2f} s (--jobs 2, workers by "
          f"{method}): {cli_one / cli_two:.2f}x, Python's start and imports included")


def report_dask(walls: dict) -> None:
    """The Dask lines, against the --jobs 1 rounds run between them."""
    on_dask, results = min(walls["dask"][0]), walls["dask"][1]
    print(f"--scheduler (2 w) {on_dask:6.2f} s   speed-up {speedups(walls, '1', 'dask')} over "
          f"--jobs 1 in {min(walls['1'][0]):.2f} s (target >= 1.6x); {cpu_per_row(results)}, "
          f"scheduler + nannies + client (this process) {results[0]['here_cpu_s']:.2f} s CPU")
    print(f"  --no-overlays   {min(walls['dask bare'][0]):6.2f} s   speed-up "
          f"{speedups(walls, '1 bare', 'dask bare')} over --jobs 1 --no-overlays")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="interleaved rounds")
    parser.add_argument("--rows", type=int, default=8)
    parser.add_argument("--tasks", type=int, default=10, help="1-frame tasks for the overhead")
    args = parser.parse_args()
    import distributed

    rows = bench_rows(args.rows)
    print(f"{time.strftime('%Y-%m-%d %H:%M')}: {len(rows)} rows x 8 frames, {os.cpu_count()} "
          f"cores, out in {tempfile.gettempdir()}, load average {os.getloadavg()[0]:.2f} at start")
    summary_ms, summary_cpu, forces_ms, forces_cpu = picture_ms(rows[0])
    print(f"pictures of a run: summary.png {summary_ms:.0f} ms (CPU {summary_cpu:.0f}), forces.png "
          f"{forces_ms:.0f} ms (CPU {forces_cpu:.0f}); target: together well under 100 ms")
    ms = overlay_ms(rows[0])
    print(f"one overlay: drawn {ms['draw']:.1f} ms (CPU {ms['draw_cpu']:.1f}), palette + PNG + "
          f"atomic write {ms['write']:.1f} ms (CPU {ms['write_cpu']:.1f}): "
          f"{ms['draw'] + ms['write']:.1f} ms a frame, inline in a batch row")
    # rounds of every executor in turn, so that a slow spell of the shared machine hits each
    # about equally; a speed-up is given per round (same round's --jobs 1) and best/best. The
    # local executors first, without a Dask client's threads in this process (with them,
    # --jobs 2 would start its workers from a forkserver instead of forking them, as the
    # command does).
    walls = interleaved(rows, {
        "1": (lambda: batch.make_executor(1), True), "thread": (_OnThread, True),
        "2": (lambda: batch.make_executor(2), True),
        "1 bare": (lambda: batch.make_executor(1), False),
        "2 bare": (lambda: batch.make_executor(2), False)}, args.repeat)
    report_local(walls, rows, args.repeat)
    with distributed.LocalCluster(processes=True, n_workers=2, threads_per_worker=1,
                                  dashboard_address=":0", silence_logs=logging.ERROR) as cluster:
        dask_executor = batch.DaskExecutor(cluster.scheduler_address)
        best_wall(rows[:2], lambda: _Existing(dask_executor), 1)          # warm the workers
        on_dask = interleaved(rows, {
            "1": (lambda: batch.make_executor(1), True), "dask": (lambda: _Existing(dask_executor), True),
            "1 bare": (lambda: batch.make_executor(1), False),
            "dask bare": (lambda: _Existing(dask_executor), False)}, args.repeat)
        report_dask(on_dask)
        frame_row = batch.BatchRow("one-frame", rows[0].sequence, rows[0].config, frames="0")
        ms = task_overhead_ms(dask_executor.client, frame_row, args.tasks)
        print(f"1-frame row: {ms['local']:.0f} ms in this process, {ms['remote']:.0f} ms through "
              f"Dask: overhead {ms['overhead']:.0f} ms/task (target <= 100 ms)")
        print(f"  of which inside the worker {ms['inside'] - ms['local']:+.0f} ms (CPU "
              f"{ms['inside_cpu']:.0f} ms there, {ms['local_cpu']:.0f} here), submit/schedule/"
              f"return {ms['remote'] - ms['inside']:.0f} ms")
        dask_executor.close()
    row_cpu = statistics.median(r["cpu_s"] for r in walls["1"][1])
    frames = statistics.median(r["frames"] for r in walls["1"][1])
    # CPU of a row = fixed + frames x per-frame, from the 1-frame and the 8-frame rows
    per_frame = (row_cpu - ms["local_cpu"] / 1e3) / (frames - 1)
    print(f"CPU model (this process, every picture): {ms['local_cpu'] / 1e3 - per_frame:.2f} s a "
          f"row + {per_frame * 1e3:.0f} ms a frame; 10 000 rows x 100 frames = "
          f"{1e4 * (ms['local_cpu'] / 1e3 + 99 * per_frame) / 3600:.1f} core-hours")
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
