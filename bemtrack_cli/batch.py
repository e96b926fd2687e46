"""`bemtrack batch`: many `bemtrack track` runs from a manifest, on local cores or a Dask cluster.

A manifest (CSV or a YAML list) names one run per row: ``name, sequence, config`` and optional
``frames, slice, slice_location, model, classifier, set`` (config overrides ``key=value;key=value``),
paths relative to the manifest. Every row is validated before anything runs. Each row becomes
``OUT/<name>/``, exactly the RUN_DIR that `bemtrack track` writes; ``OUT/summary.csv`` and
``OUT/batch.json`` are rewritten atomically as rows finish.

Executors (:func:`make_executor`): in-process (``jobs=1``), local worker processes
(``jobs=N``, ``0`` = all cores) or an existing Dask distributed cluster (``scheduler=ADDRESS``,
files on a filesystem every worker shares). A failing row is recorded ``failed`` with its
message and the others finish; a row whose worker process dies is retried once (Dask:
rescheduled by the scheduler) and recorded ``failed`` if it dies again, never lost.

No click here: the command in :mod:`bemtrack_cli.cli` passes a progress callback.
"""

from __future__ import annotations

import collections
import contextlib
import csv
import ctypes
import dataclasses
import datetime as _dt
import functools
import hashlib
import io as _stdio
import json
import logging
import math
import multiprocessing
import os
import re
import signal
import socket
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from . import build, files, pipeline, readers
from .config import load_config
from .errors import BemtrackError, ConfigError
from .threads import one_blas_thread
from .validate import did_you_mean

log = logging.getLogger(__name__)

REQUIRED_COLUMNS = ("name", "sequence", "config")
OPTIONAL_COLUMNS = ("frames", "slice", "slice_location", "model", "classifier", "set")
COLUMNS = REQUIRED_COLUMNS + OPTIONAL_COLUMNS
SUMMARY_COLUMNS = ["name", "status", "frames", "lost", "median_ms", "wall_s", "message"]
SUMMARY_FILE, BATCH_FILE = "summary.csv", "batch.json"
#: a row's resume checkpoints (fsync of its CSVs, then state.json; pipeline.run_track) at most
#: once a second, and at its end: a killed row redoes up to a second of tracking on --resume.
#: A checkpoint every frame, as `bemtrack track` makes, is ~7 fsyncs and 5 short-lived threads
#: a frame; the 8 rows x 8 frames of benchmarks/bench_batch.py on 2 workers took 1.46 s that
#: way and 1.19 s this way (best of 5 interleaved runs, 2026-12-15; 2.41 and 2.20 s in-process)
ROW_CHECKPOINT_S = 1.0
MANIFEST_SUFFIXES = {".csv": "csv", ".yaml": "yaml", ".yml": "yaml"}
#: statuses in summary.csv: ok, failed, or skipped (finished in an earlier batch, --resume)
FINISHED_STATUSES = ("ok", "skipped")
#: a row whose worker process dies is run this many times in all before it is recorded failed
MAX_ATTEMPTS = 2
CONNECT_TIMEOUT_S = 5.0
#: summary.csv and batch.json are rewritten at most this often while rows finish (and at the end)
WRITE_INTERVAL_S = 0.25
_NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")
_FRAMES_PATTERN = re.compile(r"^\s*\d+(\s*-\s*\d+)?(\s*,\s*\d+(\s*-\s*\d+)?)*\s*$")


# =============================================================================================
# Manifest
# =============================================================================================

@dataclass(frozen=True)
class BatchRow:
    """One validated manifest row; paths are absolute (workers see the same shared paths)."""

    name: str
    sequence: str
    config: str
    frames: str | None = None
    slice_index: int | None = None
    slice_location: float | None = None
    model: str | None = None
    classifier: str | None = None
    overrides: tuple[str, ...] = ()

    def digest(self) -> str:
        """sha256 of the row and its config file's bytes: a changed row is not 'finished'."""
        text = json.dumps(dataclasses.asdict(self), sort_keys=True)
        config_bytes = Path(self.config).read_bytes() if Path(self.config).is_file() else b""
        return hashlib.sha256(text.encode("utf-8") + config_bytes).hexdigest()


@dataclass(frozen=True)
class Manifest:
    """The validated rows of a manifest file and the sha256 of its bytes."""

    source: str
    rows: tuple[BatchRow, ...]
    sha256: str


def load_manifest(path: str | os.PathLike) -> Manifest:
    """Read and validate a batch manifest (CSV with a header row, or a YAML list of mappings).

    Parameters
    ----------
    path : str or path-like
        ``.csv``, ``.yaml`` or ``.yml`` file; relative paths inside resolve against its folder.

    Returns
    -------
    Manifest
        Every row validated (files exist, names unique and usable as folder names, configs and
        their overrides valid, frame specs well formed).

    Raises
    ------
    ConfigError
        One error listing every bad row (and an unknown column, with a did-you-mean).
    BemtrackError
        The file is missing, empty, or neither CSV nor YAML.
    """
    path = Path(path)
    raw_rows, labels = _read_manifest_rows(path)
    if not raw_rows:
        raise BemtrackError(f"{path}: the manifest has no rows (expected a header "
                            f"'{','.join(REQUIRED_COLUMNS)}' and one row per run)")
    problems: list[str] = []
    rows: list[BatchRow] = []
    seen_names: dict[str, str] = {}
    checked: dict[tuple, Any] = {}      # sequences opened and configs loaded, by arguments
    for label, raw in zip(labels, raw_rows):
        row, row_problems = _validate_row(raw, path.parent.resolve(), checked)
        if row is not None and row.name in seen_names:
            row_problems.append(f"duplicate name {row.name!r} (also {seen_names[row.name]}); "
                                "names become folder names and must be unique")
        elif row is not None:
            seen_names[row.name] = label
        shown = f"{label} ({raw.get('name')!r})" if raw.get("name") else label
        problems.extend(f"{shown}: {problem}" for problem in row_problems)
        if row is not None:
            rows.append(row)
    if problems:
        raise ConfigError(str(path), problems)
    return Manifest(str(path), tuple(rows), hashlib.sha256(path.read_bytes()).hexdigest())


def manifest_csv(rows: Iterable[BatchRow]) -> str:
    """``rows`` as the text of a manifest CSV (every column; what :func:`load_manifest` reads
    back to the same rows), e.g. to run them again with ``bemtrack batch``."""
    buffer = _stdio.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(COLUMNS)
    for row in rows:
        writer.writerow([row.name, row.sequence, row.config, row.frames or "",
                         "" if row.slice_index is None else row.slice_index,
                         "" if row.slice_location is None else repr(row.slice_location),
                         row.model or "", row.classifier or "", ";".join(row.overrides)])
    return buffer.getvalue()


def _read_manifest_rows(path: Path) -> tuple[list[dict], list[str]]:
    """The raw rows (column -> value) and a label for each ('line 3', 'row 2') in messages."""
    kind = MANIFEST_SUFFIXES.get(path.suffix.lower())
    if kind is None:
        raise BemtrackError(f"{path}: not a manifest (expected a .csv file with a header row or "
                            "a .yaml/.yml list of runs)")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise BemtrackError(f"{path}: manifest not found") from None
    except IsADirectoryError:
        raise BemtrackError(f"{path}: is a folder, not a manifest file") from None
    except UnicodeDecodeError:
        raise BemtrackError(f"{path}: not a UTF-8 text file (expected a CSV or YAML manifest)") from None
    return _csv_rows(path, text) if kind == "csv" else _yaml_rows(path, text)


def _csv_rows(path: Path, text: str) -> tuple[list[dict], list[str]]:
    """Rows of a CSV manifest; blank lines and lines starting with '#' are ignored."""
    numbered = [(n, line) for n, line in enumerate(text.splitlines(), start=1)
                if line.strip() and not line.lstrip().startswith("#")]
    if not numbered:
        return [], []
    try:
        table = list(csv.reader([line for _, line in numbered], skipinitialspace=True))
    except csv.Error as exc:
        raise BemtrackError(f"{path}: not a readable CSV file ({exc})") from None
    header = [cell.strip() for cell in table[0]]
    _check_columns(path, header)
    rows, labels = [], []
    for (line_no, _), cells in zip(numbered[1:], table[1:]):
        row = {key: cell.strip() for key, cell in zip(header, cells) if cell.strip() != ""}
        if len(cells) > len(header):
            row["__extra__"] = f"{len(cells)} cells, the header has {len(header)}"
        rows.append(row)
        labels.append(f"line {line_no}")
    return rows, labels


def _yaml_rows(path: Path, text: str) -> tuple[list[dict], list[str]]:
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise BemtrackError(f"{path}: not valid YAML ({getattr(exc, 'problem', None) or exc})") from None
    if data is None:
        return [], []
    if not isinstance(data, list) or not all(isinstance(item, Mapping) for item in data):
        raise BemtrackError(f"{path}: a YAML manifest is a list of runs, each a mapping with "
                            f"{', '.join(REQUIRED_COLUMNS)} (e.g. '- {{name: a, sequence: seq, "
                            "config: c.yaml}')")
    header = sorted({str(key) for item in data for key in item})
    _check_columns(path, header)
    rows = [{str(k): v for k, v in item.items() if v is not None} for item in data]
    return rows, [f"row {i}" for i in range(1, len(rows) + 1)]


def _check_columns(path: Path, header: Sequence[str]) -> None:
    """Unknown or missing columns are a manifest-wide error (did-you-mean for typos)."""
    problems = [f"unknown column {column!r}{did_you_mean(column, COLUMNS)}; columns are "
                f"{', '.join(COLUMNS)}" for column in header if column not in COLUMNS]
    duplicated = sorted({column for column in header if list(header).count(column) > 1})
    problems += [f"column {column!r} appears twice" for column in duplicated]
    problems += [f"missing column {column!r}" for column in REQUIRED_COLUMNS if column not in header]
    if problems:
        raise ConfigError(str(path), problems)


def _validate_row(raw: Mapping[str, Any], base_dir: Path,
                  checked: dict) -> tuple[BatchRow | None, list[str]]:
    """A BatchRow and the problems of one raw row (None when it cannot be built); ``checked``
    caches the config and sequence checks shared by many rows."""
    problems: list[str] = []
    if "__extra__" in raw:
        problems.append(f"too many cells ({raw['__extra__']})")
    for column in REQUIRED_COLUMNS:
        if column not in raw or str(raw[column]).strip() == "":
            problems.append(f"{column}: empty (required)")
    if problems:
        return None, problems
    name = str(raw["name"]).strip()
    if not _NAME_PATTERN.match(name) or name in (SUMMARY_FILE, BATCH_FILE):
        problems.append(f"name {name!r}: not usable as a folder name (letters, digits, '.', '_', "
                        "'+', '-'; starting with a letter or digit)")
    sequence = _existing(raw, "sequence", base_dir, problems)
    config = _existing(raw, "config", base_dir, problems, want_file=True)
    model = _existing(raw, "model", base_dir, problems, want_file=True)
    classifier = _existing(raw, "classifier", base_dir, problems, want_file=True)
    frames = _frames(raw, problems)
    slice_index = _typed(raw, "slice", int, "an integer slice index", problems)
    slice_location = _typed(raw, "slice_location", float, "a number (mm)", problems)
    overrides = _overrides(raw.get("set"), problems)
    if config is not None and overrides is not None:
        key = ("config", config, tuple(overrides))
        if key not in checked:
            checked[key] = _config_problems(config, overrides)
        problems.extend(f"config {raw['config']}: {problem}" for problem in checked[key])
    if sequence is not None:
        _check_sequence(sequence, frames, slice_index, slice_location, checked, problems)
    if problems:
        return None, problems
    return BatchRow(name, sequence, config, frames, slice_index, slice_location, model,
                    classifier, tuple(overrides)), []


def _config_problems(config: str, overrides: Sequence[str]) -> list[str]:
    """What :func:`load_config` finds wrong with a config file plus the row's overrides."""
    try:
        load_config(config, overrides)
    except ConfigError as exc:
        return [problem.replace("(from --set)", "(from the set column)") for problem in exc.problems]
    except BemtrackError as exc:
        return [str(exc)]
    return []


def _existing(raw: Mapping, column: str, base_dir: Path, problems: list[str], *,
              want_file: bool = False) -> str | None:
    """The absolute path of a path column that exists (None when absent or missing)."""
    value = raw.get(column)
    if value is None or str(value).strip() == "":
        return None
    path = Path(str(value).strip()).expanduser()
    path = path if path.is_absolute() else base_dir / path
    if not path.exists():
        problems.append(f"{column} {value}: no such file or folder ({path})")
        return None
    if want_file and not path.is_file():
        problems.append(f"{column} {value}: is a folder, expected a file")
        return None
    return os.path.abspath(path)


def _frames(raw: Mapping, problems: list[str]) -> str | None:
    value = raw.get("frames")
    if value is None or str(value).strip() == "":
        return None
    text = str(value).strip()
    if not _FRAMES_PATTERN.match(text):
        problems.append(f"frames {text!r}: expected a frame spec like 0-7 or 18,19,0-7")
        return None
    return text


def _typed(raw: Mapping, column: str, kind: type, what: str, problems: list[str]):
    value = raw.get(column)
    if value is None or str(value).strip() == "":
        return None
    try:
        number = kind(str(value).strip()) if isinstance(value, str) else kind(value)
        if isinstance(value, bool) or (kind is int and float(value) != number):
            raise ValueError
    except (TypeError, ValueError):
        problems.append(f"{column} {value!r}: expected {what}")
        return None
    if kind is float and not np.isfinite(number):
        problems.append(f"{column} {value!r}: expected a finite number")
        return None
    return number


def _overrides(value: Any, problems: list[str]) -> list[str] | None:
    """``set`` as a list of ``key=value`` strings: 'a=1;b=2', a YAML list, or a YAML mapping."""
    if value is None:
        return []
    if isinstance(value, Mapping):
        return [f"{key}={json.dumps(item)}" for key, item in value.items()]
    items = value if isinstance(value, list) else str(value).split(";")
    overrides = [str(item).strip() for item in items if str(item).strip()]
    bad = [item for item in overrides if "=" not in item]
    if bad:
        problems.append(f"set: {', '.join(repr(b) for b in bad)}: expected key=value "
                        "(several separated by ';', e.g. error.measure=lse;edges.sigma=1.5)")
        return None
    return overrides


def _check_sequence(sequence: str, frames: str | None, slice_index, slice_location,
                    opened: dict, problems: list[str]) -> None:
    """Open the sequence (not decoding frames; videos are left to the run) and check --frames."""
    if Path(sequence).suffix.lower() in readers.VIDEO_SUFFIXES:
        return
    key = (sequence, slice_index, slice_location)
    if key not in opened:
        try:
            opened[key] = readers.open_sequence(sequence, slice_index=slice_index,
                                           slice_location=slice_location).labels
        except BemtrackError as exc:
            opened[key] = str(exc)
    labels = opened[key]
    if isinstance(labels, str):
        problems.append(f"sequence: {labels}")
        return
    try:
        readers.parse_frame_spec(frames, labels)
    except BemtrackError as exc:
        problems.append(str(exc).replace("--frames", "frames", 1))


# =============================================================================================
# One row: the single call into the one-sequence job
# =============================================================================================

def run_row(row: BatchRow, run_dir: str | os.PathLike, resume: bool, force: bool,
            overlays: bool = True, overlay_thread: bool = False) -> dict:
    """Track one manifest row into ``run_dir`` (the RUN_DIR of `bemtrack track`).

    The only place the batch calls :func:`bemtrack_cli.pipeline.run_track`. Runs in a worker
    process or on a Dask worker; never raises for a failed row. The row is single-threaded:
    its overlays are drawn inline, not on `bemtrack track`'s background thread, because the
    executor already gives each core a row (a second thread per row would only take CPU from
    the other workers' rows; see README, "What a row costs").

    Parameters
    ----------
    row : BatchRow
        The validated row.
    run_dir : path-like
        Its run folder, ``OUT/<name>/``.
    resume, force : bool
        Passed to ``run_track`` (continue an interrupted run / overwrite the folder).
    overlays : bool
        Write ``overlays/NNN.png`` (``--no-overlays``: off; they are ~75 % of a run's bytes).
    overlay_thread : bool
        Draw the overlays on a background thread, as `bemtrack track` does (default False:
        inline, one thread per row; the same files either way).

    Returns
    -------
    dict
        ``name, status ('ok' | 'failed'), frames, lost, median_ms, wall_s, message, cpu_s,
        host, pid`` (frame counts over the whole run folder, so a resumed run counts its
        earlier frames; ``cpu_s``: CPU seconds of the whole worker process while the row ran,
        its own threads and, on a Dask worker, Dask's).
    """
    run_dir = Path(run_dir)
    started, cpu_started = time.perf_counter(), time.process_time()
    status, message = "ok", ""
    try:
        config = load_config(row.config, row.overrides)
        pipeline.run_track(
            Path(row.sequence), config, run_dir,
            model_path=Path(row.model) if row.model else None,
            classifier_path=Path(row.classifier) if row.classifier else None,
            frames=row.frames, force=force, resume=resume, slice_index=row.slice_index,
            slice_location=row.slice_location, overlays=overlays, overrides=row.overrides,
            overlay_thread=overlay_thread, checkpoint_s=ROW_CHECKPOINT_S)
    except BemtrackError as exc:
        status, message = "failed", str(exc)
    except Exception as exc:     # a bug or an unforeseen library error: this row alone fails
        log.exception("row %s: unexpected error", row.name)
        status, message = "failed", f"unexpected {type(exc).__name__}: {exc}"
    return {"name": row.name, "status": status, **run_counts(run_dir),
            "wall_s": time.perf_counter() - started, "message": message,
            "cpu_s": time.process_time() - cpu_started,
            "host": socket.gethostname(), "pid": os.getpid()}


def run_counts(run_dir: Path) -> dict:
    """frames, lost and median ms/frame recorded in ``run_dir/run.json`` (None when absent)."""
    try:
        info = files.read_json(run_dir / "run.json")
        records = [f for f in info.get("frames", []) if "skipped" not in f]
    except (BemtrackError, AttributeError):
        return {"frames": None, "lost": None, "median_ms": None}
    totals = [f["timings_ms"]["total"] for f in records if "total" in f.get("timings_ms", {})]
    return {"frames": len(records), "lost": sum(bool(f.get("lost")) for f in records),
            "median_ms": float(np.median(totals)) if totals else None}


def run_is_complete(run_dir: Path) -> bool:
    """Whether ``run_dir/run.json`` says the run tracked every frame."""
    try:
        return files.read_json(run_dir / "run.json").get("status") == "complete"
    except (BemtrackError, AttributeError):
        return False


@dataclass(frozen=True)
class RowTask:
    """What an executor runs: one row into its run folder.

    ``fresh`` (``--force``): start the run folder again. Otherwise the mode is decided when the
    task runs, from what the folder holds then, so that a retried task (its worker died, or Dask
    recomputed a lost result) continues its own earlier attempt instead of failing on it.
    """

    row: BatchRow
    run_dir: str
    fresh: bool = False
    overlays: bool = True
    overlay_thread: bool = False      # inline: the executor gives each core a row (run_row)

    def run(self) -> dict:
        resume, force = (False, True) if self.fresh else continue_mode(Path(self.run_dir))
        with one_blas_thread(), roomy_malloc():
            return run_row(self.row, self.run_dir, resume, force, self.overlays,
                           self.overlay_thread)


#: glibc mallopt parameters (malloc.h) and the default mmap threshold, 128 KiB
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _GLIBC_MMAP_THRESHOLD = -1, -3, 128 * 1024
#: while a row runs: arrays up to this size come from the heap, not a fresh mmap each time
ROW_MMAP_THRESHOLD = 4 << 20


@contextlib.contextmanager
def roomy_malloc() -> Iterator[None]:
    """Let a row reuse freed memory when the process environment pinned glibc's malloc
    thresholds, and put them back when no row is running.

    A Dask nanny starts its worker with ``MALLOC_TRIM_THRESHOLD_=65536`` (so that freed memory
    goes back to the OS). Setting it also freezes glibc's mmap threshold at 128 KiB, so every
    array over 128 KiB that a frame allocates (images, edge maps, BEM blocks) is a fresh mmap,
    page-faulted in and unmapped again: ~30 000 page faults and ~35 ms of system time for a
    1-frame row, ~40 ms for an 8-frame one, on this machine; with this, as many as without
    the variable (~6 500). Without the variable (local workers, in-process) glibc adapts by
    itself and nothing is changed. The numbers are the same either way: only where memory
    comes from differs.
    """
    pinned = os.environ.get("MALLOC_TRIM_THRESHOLD_")
    libc = _glibc() if pinned is not None else None
    if libc is None:
        yield
        return
    with _MALLOC_LOCK:                 # a worker with several threads runs several rows
        _ROWS_RUNNING[0] += 1
        if _ROWS_RUNNING[0] == 1:
            libc.mallopt(_M_MMAP_THRESHOLD, ROW_MMAP_THRESHOLD)
            libc.mallopt(_M_TRIM_THRESHOLD, 2 * ROW_MMAP_THRESHOLD)
    try:
        yield
    finally:
        with _MALLOC_LOCK:
            _ROWS_RUNNING[0] -= 1
            if _ROWS_RUNNING[0] == 0:
                libc.mallopt(_M_MMAP_THRESHOLD, _GLIBC_MMAP_THRESHOLD)
                with contextlib.suppress(ValueError):
                    libc.mallopt(_M_TRIM_THRESHOLD, int(pinned))   # freed memory goes back again


_MALLOC_LOCK = threading.Lock()
_ROWS_RUNNING = [0]


@functools.lru_cache(maxsize=1)
def _glibc():
    """The C library of this Linux process when it has mallopt (glibc), else None."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None)
        libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    except (OSError, AttributeError):
        return None
    return libc


def execute_task(task: RowTask) -> dict:
    """Module-level entry point for worker processes and Dask tasks (picklable by reference)."""
    return task.run()


def execute_dask_task(task: RowTask) -> dict:
    """Entry point of a Dask task: the row runs in a thread of its own, and the task's thread
    waits for it.

    A Dask worker's statistical profiler (``distributed.worker.profile``, on by default)
    samples the stack of every thread running a task each 10 ms and walks it in Python; over a
    row's deep stacks that cost ~12 % more CPU: 0.56-0.60 s per 8-frame row of
    benchmarks/bench_batch.py with the profiler, 0.50-0.51 s without, 0.52-0.53 s with the row
    in its own thread (2-worker LocalCluster, this machine). The dashboard's profile then shows
    the task waiting, not the tracker. Same result, same errors.
    """
    outcome: dict[str, Any] = {}

    def run() -> None:
        try:
            outcome["result"] = task.run()
        except BaseException as exc:  # noqa: BLE001 -- raised again in the task's thread
            outcome["error"] = exc

    thread = threading.Thread(target=run, name=f"bemtrack-row-{task.row.name}", daemon=True)
    thread.start()
    thread.join()
    if "error" in outcome:
        raise outcome["error"]
    return outcome["result"]


def continue_mode(run_dir: Path) -> tuple[bool, bool]:
    """(resume, force) for a row in a folder an earlier attempt may have left: resume when its
    state.json records tracked frames, else start again (removing only bemtrack's files)."""
    resumable = (run_dir / "state.json").is_file()
    return resumable, not resumable


def failed_result(row: BatchRow, message: str, run_dir: Path, wall_s: float = 0.0) -> dict:
    """The record of a row whose task produced no result (its worker died, ...)."""
    return {"name": row.name, "status": "failed", **run_counts(run_dir), "wall_s": wall_s,
            "message": message, "host": None, "pid": None}


# =============================================================================================
# Executors
# =============================================================================================

#: on_result(task, result, attempts) after each task; results arrive in completion order.
ResultFn = Callable[[RowTask, dict, int], None]


class InProcessExecutor:
    """Run the tasks one after another in this process (``--jobs 1``)."""

    kind = "in-process"

    def describe(self) -> dict:
        return {"kind": self.kind, "workers": 1}

    def run(self, tasks: Sequence[RowTask], on_result: ResultFn) -> None:
        for task in tasks:
            on_result(task, task.run(), 1)

    def close(self) -> None:
        pass


#: environment variable that overrides :func:`worker_start_method` (fork, forkserver or spawn)
START_METHOD_ENV = "BEMTRACK_START_METHOD"


def worker_start_method() -> str:
    """How ``--jobs N`` starts its workers: ``$BEMTRACK_START_METHOD`` when set; else ``fork``
    on Linux while this process runs no other Python thread, else ``forkserver`` (POSIX), else
    ``spawn``.

    A forked worker starts in milliseconds with everything this process has imported. A
    forkserver must first import the tracker itself, ~0.6 s of a core after this process's own
    import and before any row can start, and each of its workers warms up on its first row (~0.1 s
    more than on the next). Forking is unsafe where another thread may hold a lock the child
    inherits: Python threads are checked here. The native ones are safe for what a row does:
    OpenBLAS stops and restarts its idle threads around ``fork`` (pthread_atfork), and OpenCV runs
    single-threaded in the child of a process that had started its thread pool (what a row
    wants), but there ``cv2.setNumThreads`` would wait for the parent's threads forever: a row
    must not call it (docs/architecture.md, "Batch").
    """
    methods = multiprocessing.get_all_start_methods()
    chosen = os.environ.get(START_METHOD_ENV, "").strip()
    if chosen:
        if chosen not in methods:
            raise BemtrackError(f"{START_METHOD_ENV}={chosen}: not a start method here; expected "
                                f"one of {', '.join(methods)}")
        return chosen
    if sys.platform.startswith("linux") and "fork" in methods and threading.active_count() == 1:
        return "fork"
    return "forkserver" if "forkserver" in methods else "spawn"


def _worker_signals() -> None:
    """In a worker: SIGTERM kills it, as in a spawned one (a forked worker inherits the CLI's
    handler, which would unwind it like Ctrl-C instead)."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


@contextlib.contextmanager
def _quiet_fork_warning() -> Iterator[None]:
    """Python 3.12+ warns about ``fork`` in a process with native threads (BLAS's);
    :func:`worker_start_method` forks only without other Python threads (see there)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", r"This process .* is multi-threaded", DeprecationWarning)
        yield


class ProcessExecutor:
    """Run the tasks in ``jobs`` local worker processes (forked from this one on Linux, else
    from a forkserver, else spawned; :func:`worker_start_method`).

    At most ``jobs`` tasks are in flight, so when a worker dies (BrokenProcessPool) the rows
    that were running are known; each is retried alone in a fresh one-process pool, and recorded
    failed if its worker dies again. The other rows continue in a new pool.
    """

    kind = "processes"

    def __init__(self, jobs: int):
        self.jobs = max(1, jobs)
        self.start_method = worker_start_method()

    @property
    def context(self):
        """The multiprocessing context of the next pool (its start method decided now)."""
        self.start_method = worker_start_method()
        context = multiprocessing.get_context(self.start_method)
        if self.start_method == "forkserver":
            context.set_forkserver_preload(["bemtrack_cli.pipeline", "bemtrack_cli.batch"])
        return context

    def describe(self) -> dict:
        return {"kind": self.kind, "workers": self.jobs, "start_method": self.start_method}

    def run(self, tasks: Sequence[RowTask], on_result: ResultFn) -> None:
        pending = collections.deque(tasks)
        # forked workers inherit one BLAS thread, so they never start (and spin) BLAS threads
        with one_blas_thread():
            self._run_all(pending, on_result)

    def _run_all(self, pending: collections.deque, on_result: ResultFn) -> None:
        while pending:
            suspects = self._run_pool(pending, self.jobs, on_result)
            for task in suspects:
                log.warning("row %s: its worker process died; retrying it alone", task.row.name)
                if self._run_pool(collections.deque([task]), 1, on_result, attempts=MAX_ATTEMPTS):
                    on_result(task, failed_result(task.row, (
                        f"the worker process died while running this row ({MAX_ATTEMPTS} "
                        "attempts; killed, out of memory or a crash in a native library)"),
                        Path(task.run_dir)), MAX_ATTEMPTS)

    def _run_pool(self, pending: collections.deque, workers: int, on_result: ResultFn,
                  attempts: int = 1) -> list[RowTask]:
        """Run tasks from ``pending`` (consumed) until done or the pool breaks; return the
        tasks that were in flight when it broke (empty when all finished)."""
        in_flight: dict = {}
        with ProcessPoolExecutor(max_workers=workers, mp_context=self.context,
                                 initializer=_worker_signals) as pool, _quiet_fork_warning():
            try:
                while pending or in_flight:
                    while pending and len(in_flight) < workers:
                        task = pending.popleft()
                        in_flight[pool.submit(execute_task, task)] = task
                    finished, _ = wait(in_flight, return_when=FIRST_COMPLETED)
                    broken, done = False, []
                    for future in finished:
                        try:
                            result = future.result()
                        except BrokenProcessPool:
                            broken = True
                            continue
                        done.append((in_flight.pop(future), result))
                    # the idle worker starts its next row before this process records results
                    # (summary.csv, batch.json, the progress bar): no worker waits on them
                    while not broken and pending and len(in_flight) < workers:
                        task = pending.popleft()
                        in_flight[pool.submit(execute_task, task)] = task
                    for task, result in done:
                        on_result(task, result, attempts)
                    if broken:
                        return list(in_flight.values())
            except BaseException:
                pool.shutdown(wait=False, cancel_futures=True)
                raise
        return []

    def close(self) -> None:
        pass


class DaskExecutor:
    """Submit one task per row to an existing Dask distributed cluster.

    The scheduler reschedules a task whose worker died (``distributed.scheduler.allowed-failures``
    times, default 3) before it reports KilledWorker; the row is then recorded failed.
    """

    kind = "dask"

    def __init__(self, address: str, connect_timeout: float = CONNECT_TIMEOUT_S):
        self.address = address
        self.client = _connect(address, connect_timeout)

    def describe(self) -> dict:
        workers = self.client.scheduler_info().get("workers", {})
        import distributed
        return {"kind": self.kind, "scheduler": self.address, "workers": len(workers),
                "threads": sum(w.get("nthreads", 0) for w in workers.values()),
                "distributed": distributed.__version__}

    def check_workers_read(self, path: str) -> None:
        """Every worker must import bemtrack and see ``path`` (a shared filesystem)."""
        try:
            answers = self.client.run(worker_check, path)
        except (ImportError, AttributeError) as exc:
            raise BemtrackError(f"{self.address}: the Dask workers cannot run bemtrack ({exc}); "
                                "install bemtrack (same version) in every worker's environment") from None
        blind = [worker for worker, answer in answers.items() if not answer["readable"]]
        if blind:
            raise BemtrackError(
                f"{self.address}: {len(blind)} of {len(answers)} Dask worker(s) cannot read {path} "
                f"({', '.join(sorted(blind)[:3])}); the manifest's files must be on a filesystem "
                "every worker shares, at the same path")
        from . import __version__
        other = {a["bemtrack"] for a in answers.values()} - {__version__}
        if other:
            log.warning("Dask workers run bemtrack %s, this process %s", sorted(other), __version__)

    def run(self, tasks: Sequence[RowTask], on_result: ResultFn) -> None:
        from distributed import as_completed
        futures = {}
        for task in tasks:
            key = f"bemtrack-batch-{task.row.name}-{os.urandom(4).hex()}"
            futures[self.client.submit(execute_dask_task, task, key=key, pure=False)] = task
        try:
            for future in as_completed(futures, loop=self.client.loop):
                task = futures[future]
                try:
                    result = future.result()
                except Exception as exc:  # noqa: BLE001 -- KilledWorker, unpicklable task, ...
                    result = failed_result(task.row, _dask_failure(exc), Path(task.run_dir))
                on_result(task, result, 1)
                future.release()
        except BaseException:
            self.client.cancel(list(futures))
            raise

    def close(self) -> None:
        self.client.close()


def _connect(address: str, timeout: float):
    """A distributed.Client on ``address`` with at least one worker, or a clear error."""
    try:
        from distributed import Client
    except ImportError:
        raise BemtrackError("--scheduler needs Dask distributed: pip install 'bemtrack[dask]'") from None
    _probe_scheduler(address, timeout)
    try:
        client = Client(address, timeout=timeout, set_as_default=False)
    except Exception as exc:  # noqa: BLE001 -- whatever the connection raises, one clear error
        raise BemtrackError(f"{address}: cannot connect to the Dask scheduler "
                            f"({type(exc).__name__}: {exc})") from None
    try:
        client.wait_for_workers(1, timeout=timeout)
    except (OSError, TimeoutError) as exc:
        client.close()
        raise BemtrackError(f"{address}: the Dask scheduler has no workers ({exc}); start some "
                            f"with `dask worker {address}`") from None
    return client


def _probe_scheduler(address: str, timeout: float) -> None:
    """Fail fast, before a Client exists (whose clean-up would block on a dead address): the
    address must parse, accept a connection and complete Dask's handshake within ``timeout``."""
    import asyncio

    from distributed.comm import connect

    async def handshake() -> None:
        comm = await connect(address, timeout=timeout)
        await comm.close()

    hint = "start one with `dask scheduler` and pass its address, e.g. tcp://10.0.0.5:8786"
    try:
        asyncio.run(asyncio.wait_for(handshake(), timeout + 1.0))   # connect's own timeout first
    except (asyncio.TimeoutError, TimeoutError):
        raise BemtrackError(f"{address}: no Dask scheduler answered within {timeout:g} s; "
                            f"{hint}") from None
    except ValueError as exc:
        raise BemtrackError(f"{address}: not a scheduler address ({exc}); expected e.g. "
                            "tcp://10.0.0.5:8786") from None
    except OSError as exc:
        raise BemtrackError(f"{address}: no Dask scheduler answered ({exc}); {hint}") from None
    except Exception as exc:  # noqa: BLE001 -- something answered that does not speak Dask
        raise BemtrackError(f"{address}: something answered, but not a Dask scheduler "
                            f"({type(exc).__name__}); check the address and port") from None


def _dask_failure(exc: BaseException) -> str:
    if type(exc).__name__ == "KilledWorker":
        return ("the Dask worker running this row died each time it was tried (killed, out of "
                f"memory or a crash in a native library): {exc}")
    return f"the Dask task failed: {type(exc).__name__}: {exc}"


def worker_check(path: str) -> dict:
    """Run on each Dask worker at start: can it read ``path``, and which bemtrack is it."""
    from . import __version__
    return {"readable": os.access(path, os.R_OK), "bemtrack": __version__,
            "module": __file__}


def make_executor(jobs: int | None = 1, scheduler: str | None = None):
    """The executor for ``--jobs N`` (1 = in-process, 0 = all cores) or ``--scheduler ADDRESS``."""
    if scheduler:
        if jobs not in (None, 1):
            raise BemtrackError("give either --jobs or --scheduler, not both")
        return DaskExecutor(scheduler)
    jobs = 1 if jobs is None else jobs
    if jobs < 0:
        raise BemtrackError(f"--jobs {jobs}: expected 0 (all cores) or a positive number")
    jobs = jobs or os.cpu_count() or 1
    return InProcessExecutor() if jobs == 1 else ProcessExecutor(jobs)


# =============================================================================================
# The batch
# =============================================================================================

#: progress(done, failed, total): after each finished row (and once before the first).
ProgressFn = Callable[[int, int, int], None]


@dataclass
class BatchOutcome:
    out_dir: Path
    results: dict[str, dict]

    @property
    def failed(self) -> list[str]:
        return [name for name, r in self.results.items() if r["status"] == "failed"]

    def line(self) -> str:
        counts = {s: sum(r["status"] == s for r in self.results.values())
                  for s in ("ok", "skipped", "failed")}
        return (f"{len(self.results)} rows: {counts['ok']} ok, {counts['skipped']} skipped, "
                f"{counts['failed']} failed -> {self.out_dir / SUMMARY_FILE}")


def run_batch(manifest: Manifest, out_dir: str | os.PathLike, executor, *, resume: bool = False,
              force: bool = False, overlays: bool = True,
              progress: ProgressFn | None = None) -> BatchOutcome:
    """Run every row of ``manifest`` into ``out_dir/<name>/`` through ``executor``.

    Parameters
    ----------
    manifest : Manifest
        From :func:`load_manifest`.
    out_dir : path-like
        Batch folder: one RUN_DIR per row, ``summary.csv`` and ``batch.json``.
    executor
        From :func:`make_executor`.
    resume : bool
        Skip finished rows (recorded ok and their run.json complete, row unchanged) and
        continue interrupted ones from their state.json.
    force : bool
        Overwrite the run folders of an earlier batch.
    overlays : bool
        Write each run's ``overlays/`` (False: ``--no-overlays``).
    progress : callable, optional
        ``progress(done, failed, total)``.

    Returns
    -------
    BatchOutcome
        Every row's result (``status`` ok / failed / skipped).
    """
    out_dir = Path(out_dir)
    if resume and force:
        raise BemtrackError("give --resume (continue) or --force (start again), not both")
    _check_out_dir(out_dir, manifest, resume=resume, force=force)
    out_dir.mkdir(parents=True, exist_ok=True)
    previous = _previous_rows(out_dir) if resume else {}
    record = _BatchRecord(out_dir, manifest, executor.describe())
    tasks = []
    for row in manifest.rows:
        run_dir = out_dir / row.name
        earlier = previous.get(row.name, {})
        if resume and _is_finished(row, run_dir, earlier):
            record.add(row.name, {**earlier, **run_counts(run_dir), "status": "skipped",
                                  "message": "finished in an earlier batch run (--resume)"}, 0)
            continue
        tasks.append(RowTask(row, str(run_dir), fresh=force, overlays=overlays))
    record.write()
    total = len(manifest.rows)
    if progress:
        progress(len(record.results), len(record.failed), total)

    def on_result(task: RowTask, result: dict, attempts: int) -> None:
        record.add(task.row.name, result, attempts)
        record.write(throttled=True)
        if progress:
            progress(len(record.results), len(record.failed), total)

    try:
        executor.run(tasks, on_result)
    finally:
        record.finish()
    return BatchOutcome(out_dir, record.ordered())


def _check_out_dir(out_dir: Path, manifest: Manifest, *, resume: bool, force: bool) -> None:
    """Refuse to mix a new batch into the folder of an earlier one without --resume/--force."""
    if out_dir.exists() and not out_dir.is_dir():
        raise BemtrackError(f"{out_dir}: exists and is not a folder; choose another -o")
    if resume or force or not out_dir.is_dir():
        return
    used = [row.name for row in manifest.rows
            if (out_dir / row.name).is_dir() and any((out_dir / row.name).iterdir())]
    if used or (out_dir / BATCH_FILE).exists():
        what = f"run folders of rows {', '.join(used[:5])}" if used else "an earlier batch"
        raise BemtrackError(f"{out_dir}: holds {what}; pass --resume to continue it, --force to "
                            "start again, or choose another -o")


def _previous_rows(out_dir: Path) -> dict[str, dict]:
    try:
        return dict(files.read_json(out_dir / BATCH_FILE).get("rows", {}))
    except (BemtrackError, AttributeError):
        return {}


def _is_finished(row: BatchRow, run_dir: Path, earlier: Mapping) -> bool:
    return (earlier.get("status") in FINISHED_STATUSES and earlier.get("row_sha256") == row.digest()
            and run_is_complete(run_dir))


class _BatchRecord:
    """The results so far, written to summary.csv and batch.json (atomically) as rows finish."""

    def __init__(self, out_dir: Path, manifest: Manifest, executor: dict):
        self.out_dir = out_dir
        self.manifest = manifest
        self.digests = {row.name: row.digest() for row in manifest.rows}
        self.results: dict[str, dict] = {}
        self.started = time.time()
        self.written = -math.inf
        self.info = {"manifest": str(Path(manifest.source).resolve()),
                     "manifest_sha256": manifest.sha256, "rows_total": len(manifest.rows),
                     "versions": build.versions(), "executor": executor,
                     "started": _iso(self.started), "finished": None, "status": "running"}

    @property
    def failed(self) -> list[str]:
        return [name for name, r in self.results.items() if r["status"] == "failed"]

    def add(self, name: str, result: Mapping, attempts: int) -> None:
        self.results[name] = {**result, "name": name, "attempts": attempts,
                              "row_sha256": self.digests[name]}

    def ordered(self) -> dict[str, dict]:
        return {row.name: self.results[row.name] for row in self.manifest.rows
                if row.name in self.results}

    def write(self, throttled: bool = False) -> None:
        """Rewrite summary.csv and batch.json; ``throttled``: at most every WRITE_INTERVAL_S
        (both files hold every row: rewriting them per row would be quadratic in a large
        batch). A row finished but not yet recorded is found complete again by --resume."""
        now = time.monotonic()
        if throttled and now - self.written < WRITE_INTERVAL_S:
            return
        self.written = now
        files.write_text(self.out_dir / SUMMARY_FILE, summary_csv(self.ordered().values()))
        counts = {s: sum(r["status"] == s for r in self.results.values())
                  for s in ("ok", "skipped", "failed")}
        files.write_json(self.out_dir / BATCH_FILE, {
            **self.info, "counts": {**counts, "pending": len(self.manifest.rows) - len(self.results)},
            "wall_s": time.time() - self.started, "rows": self.ordered()})

    def finish(self) -> None:
        complete = len(self.results) == len(self.manifest.rows)
        self.info.update(status="complete" if complete else "interrupted",
                         finished=_iso(time.time()))
        self.write()


def summary_csv(results: Iterable[Mapping]) -> str:
    """summary.csv text: one row per finished row (numbers written with repr precision)."""
    buffer = _stdio.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(SUMMARY_COLUMNS)
    for result in results:
        writer.writerow([_cell(result.get(column)) for column in SUMMARY_COLUMNS])
    return buffer.getvalue()


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(round(value, 6))
    return " ".join(str(value).split()) if isinstance(value, str) else str(value)


def _iso(seconds: float) -> str:
    return _dt.datetime.fromtimestamp(seconds, _dt.timezone.utc).isoformat(timespec="seconds")
