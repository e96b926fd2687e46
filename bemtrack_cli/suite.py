"""Evaluation: one tracking run against truth, and a suite of sets × variants (the paper's Table 1).

Public names:

* :func:`evaluate_run` → :class:`EvalResult`; :func:`write_errors` (errors.csv) and
  :func:`format_table` (short text table); ``EvalResult.to_json()`` for ``--json``.
* :func:`load_suite` → :class:`Suite` (validated like configs: every problem at once, as
  ``suite.dotted.key: message``, unknown keys with a did-you-mean).
* :func:`run_suite` → :class:`SuiteResult` (writes ``table.md``, ``table.csv``, ``table.png``,
  ``suite.json`` and one run folder per variant × set); :func:`format_suite_table`;
  :func:`check_thresholds`.

The metrics themselves are in :mod:`bemtrack_cli.core.evaluate`; this module reads run folders
and truth files (through :mod:`bemtrack_cli.io`) and lays out the results.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import shutil
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .config import _did_you_mean, _read_yaml, _resolve, _Section, _show, load_config
from .core.evaluate import contour_metrics, fiducial_errors, self_crossing
from .errors import BemtrackError, ConfigError, InputError
from .io import (
    CsvWriter,
    parse_frame_spec,
    read_csv_columns,
    read_json,
    write_json,
    write_png,
)

log = logging.getLogger(__name__)

__all__ = [
    "EvalResult", "evaluate_run", "write_errors", "format_table",
    "Suite", "SuiteSet", "SuiteTraining", "SuiteVariant", "load_suite",
    "SuiteEntry", "SuiteResult", "run_suite", "format_suite_table", "check_thresholds",
    "TrackFn", "TrainFn", "ProgressFn",
]

FIDUCIALS_FILE = "fiducials.csv"
CONTOUR_FILE = "contour.csv"
CLASSIFIER_FILE = "classifier.npz"
RUN_RECORD_FILE = "suite_run.json"   # what a suite run was made from (decides reuse)

# Long frame lists in messages are cut after this many labels.
_MAX_LISTED_FRAMES = 10


# =============================================================================================
# Single run against truth
# =============================================================================================

@dataclass
class EvalResult:
    """Per-frame metrics of one run (``rows``, in ``columns`` order) and their ``summary``.

    Row keys: ``frame``, ``lost``; with fiducial truth ``fiducial_mean_px``,
    ``fiducial_max_px`` (and ``_mm``); with contour truth ``contour_mean_px``,
    ``hausdorff_px``, ``dice``, ``area_px2``, ``truth_area_px2`` (and ``_mm``/``_mm2``).
    ``summary["fiducial_mean_px"]`` is the mean over every fiducial of every frame (the
    paper's Table 1 entry).  Missing values are NaN (e.g. a lost frame with no contour).
    """

    run_dir: Path
    truth_files: dict[str, Path]            # 'fiducials' / 'contour' -> file used
    pixel_size: float | None                # mm per px, None when unknown
    columns: list[str]
    rows: list[dict[str, Any]]
    summary: dict[str, Any]

    @property
    def frames(self) -> list[int]:
        return [row["frame"] for row in self.rows]

    def to_dict(self) -> dict[str, Any]:
        return _json_safe({
            "run_dir": str(self.run_dir),
            "truth": {kind: str(path) for kind, path in self.truth_files.items()},
            "pixel_size_mm": self.pixel_size,
            "summary": self.summary,
            "frames": self.rows,
        })

    def to_json(self) -> str:
        """Strict JSON text (NaN written as null) for ``--json``."""
        return json.dumps(self.to_dict(), indent=2, allow_nan=False)


@dataclass(frozen=True)
class _Truth:
    fiducials: Path | None
    contour: Path | None


def evaluate_run(run_dir: str | Path, truth_path: str | Path, *,
                 frames: str | Iterable[int] | None = None,
                 pixel_size: float | None = None) -> EvalResult:
    """Score a RUN_DIR against a truth ``fiducials.csv``, ``contour.csv`` or a folder of them.

    ``frames``: frame labels (or a ``--frames`` spec such as ``'0-3,7'``); default every frame
    in the run's poses.csv.  ``pixel_size`` (mm/px) adds mm columns; by default it is read from
    the run's run.json (``config.material.pixel_size``) when recorded there.  Lost frames are
    scored like the others and flagged in the ``lost`` column.  Raises InputError (one line)
    for a missing truth file, run frames without truth, mismatched fiducial ids, missing
    columns or a run with no rows.
    """
    run_dir = Path(run_dir)
    truth = _find_truth(Path(truth_path))
    run_frames, lost = _read_poses(run_dir)
    selected = _select_frames(run_dir, run_frames, frames)
    lost_of = dict(zip(run_frames.tolist(), lost.tolist()))
    if pixel_size is None:
        pixel_size = _recorded_pixel_size(run_dir)

    columns = ["frame", "lost"]
    rows = [{"frame": frame, "lost": bool(lost_of[frame])} for frame in selected]
    summary: dict[str, Any] = {"frames": len(rows),
                               "lost_frames": sum(row["lost"] for row in rows)}
    truth_files: dict[str, Path] = {}
    if truth.fiducials is not None:
        truth_files["fiducials"] = truth.fiducials
        all_errors = _score_fiducials(run_dir, truth.fiducials, selected, rows, pixel_size)
        columns += _fiducial_columns(pixel_size)
        summary.update(_fiducial_summary(all_errors, pixel_size))
    if truth.contour is not None:
        truth_files["contour"] = truth.contour
        _score_contours(run_dir, truth.contour, selected, rows, pixel_size)
        columns += _contour_columns(pixel_size)
        summary.update(_contour_summary(rows, pixel_size))
    return EvalResult(run_dir=run_dir, truth_files=truth_files, pixel_size=pixel_size,
                      columns=columns, rows=rows, summary=summary)


# ----------------------------------------------------------------------------- reading

def _find_truth(path: Path) -> _Truth:
    """Which truth files a path names: a folder (either or both files) or one CSV."""
    if path.is_dir():
        fiducials, contour = path / FIDUCIALS_FILE, path / CONTOUR_FILE
        found = _Truth(fiducials if fiducials.is_file() else None,
                       contour if contour.is_file() else None)
        if found.fiducials is None and found.contour is None:
            raise InputError(f"{path}: no truth here (expected {FIDUCIALS_FILE} and/or "
                             f"{CONTOUR_FILE})")
        return found
    if not path.is_file():
        raise InputError(f"{path}: truth file not found (give a {FIDUCIALS_FILE}, a "
                         f"{CONTOUR_FILE} or a folder holding them)")
    # The columns, not the name, say what the file holds: fiducials have ids, contours points.
    header = read_csv_columns(path, ["frame", "x", "y"])
    if "id" in header:
        return _Truth(path, None)
    if "point" in header:
        return _Truth(None, path)
    raise InputError(f"{path}: not a truth file (needs columns frame,id,x,y for fiducials or "
                     f"frame,point,x,y for a contour)")


def _numeric(table: Mapping[str, np.ndarray], column: str, path: Path,
             dtype=np.float64) -> np.ndarray:
    try:
        return table[column].astype(dtype)
    except ValueError:
        raise InputError(f"{path}: column {column} holds non-numeric values") from None


def _read_poses(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """Frame labels and lost flags of a run, in poses.csv order."""
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: run folder not found")
    path = run_dir / "poses.csv"
    if not path.is_file():
        raise InputError(f"{path}: not found (is {run_dir} a tracking run folder?)")
    table = read_csv_columns(path, ["frame"])
    frames = _numeric(table, "frame", path, np.int64)
    if len(frames) == 0:
        raise InputError(f"{path}: no rows (the run tracked no frames)")
    if len(np.unique(frames)) != len(frames):
        raise InputError(f"{path}: a frame appears more than once")
    lost = table.get("lost")
    if lost is None:
        lost = np.zeros(len(frames), dtype=bool)
    elif lost.dtype.kind in "iuf":
        lost = np.nan_to_num(lost.astype(np.float64)) != 0
    elif lost.dtype != bool:
        lost = np.isin(np.char.lower(lost.astype(str)), ("true", "1", "yes"))
    return frames, lost


def _select_frames(run_dir: Path, run_frames: np.ndarray,
                   frames: str | Iterable[int] | None) -> list[int]:
    labels = run_frames.tolist()
    if frames is None:
        return labels
    if isinstance(frames, str):
        return [labels[pos] for pos in parse_frame_spec(frames, labels)]
    wanted = [int(f) for f in frames]
    known = set(labels)
    missing = [f for f in wanted if f not in known]
    if missing:
        raise InputError(f"{_frame_list(missing)} not in {run_dir / 'poses.csv'} (the run has "
                         f"{_frame_list(labels, prefix=False)})")
    if not wanted:
        raise InputError(f"{run_dir}: no frames selected")
    return list(dict.fromkeys(wanted))


def _frame_list(frames: Sequence[int], prefix: bool = True) -> str:
    """'frames 8, 9' / 'frame 3' (long lists cut), or 'frames 0-7' for a contiguous run."""
    frames = list(frames)
    word = ("frame " if len(frames) == 1 else "frames ") if prefix else ""
    if len(frames) > 2 and frames == list(range(frames[0], frames[0] + len(frames))):
        return f"{word}{frames[0]}-{frames[-1]}"
    shown = ", ".join(map(str, frames[:_MAX_LISTED_FRAMES]))
    if len(frames) > _MAX_LISTED_FRAMES:
        shown += f", ... ({len(frames)} in all)"
    return word + shown


def _points_by_frame(path: Path, key: str, truth: bool = False) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """frame -> (keys sorted, (n, 2) points) from a frame,<key>,x,y CSV (truth: all finite)."""
    table = read_csv_columns(path, ["frame", key, "x", "y"])
    frame = _numeric(table, "frame", path, np.int64)
    keys = _numeric(table, key, path, np.int64)
    xy = np.column_stack([_numeric(table, "x", path), _numeric(table, "y", path)])
    if truth and not np.isfinite(xy).all():
        i = int(np.argmax(~np.isfinite(xy).all(axis=1)))
        raise InputError(f"{path}: frame {frame[i]} {key} {keys[i]} has a non-finite x or y; "
                         "truth must be numbers")
    order = np.lexsort((keys, frame))
    frame, keys, xy = frame[order], keys[order], xy[order]
    repeated = (np.diff(frame) == 0) & (np.diff(keys) == 0)
    if repeated.any():
        i = int(np.argmax(repeated))
        raise InputError(f"{path}: frame {frame[i]} lists {key} {keys[i]} twice")
    labels, starts = np.unique(frame, return_index=True)
    ends = np.append(starts[1:], len(frame))
    return {int(f): (keys[a:b], xy[a:b]) for f, a, b in zip(labels, starts, ends)}


def _require_frames(selected: Sequence[int], available: Mapping[int, Any], message) -> None:
    missing = [f for f in selected if f not in available]
    if missing:
        raise InputError(message(missing))


def _recorded_pixel_size(run_dir: Path) -> float | None:
    """material.pixel_size from the run's run.json, when it records one."""
    path = run_dir / "run.json"
    if not path.is_file():
        return None
    try:
        info = read_json(path)
    except InputError:
        return None
    config = info.get("config") if isinstance(info, dict) else None
    material = config.get("material") if isinstance(config, dict) else None
    value = material.get("pixel_size") if isinstance(material, dict) else None
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0:
        return float(value)
    return None


# ----------------------------------------------------------------------------- fiducials

def _fiducial_columns(pixel_size: float | None) -> list[str]:
    columns = ["fiducial_mean_px", "fiducial_max_px"]
    return columns + (["fiducial_mean_mm", "fiducial_max_mm"] if pixel_size else [])


def _score_fiducials(run_dir: Path, truth_path: Path, selected: Sequence[int],
                     rows: list[dict], pixel_size: float | None) -> np.ndarray:
    """Fill the fiducial columns of ``rows``; returns every fiducial error (for the mean)."""
    run_path = run_dir / FIDUCIALS_FILE
    if not run_path.is_file():
        raise InputError(f"{run_path}: not found (the run has no fiducials to compare with "
                         f"{truth_path})")
    predicted, truth = _points_by_frame(run_path, "id"), _points_by_frame(truth_path, "id", truth=True)
    _require_frames(selected, truth,
                    lambda m: f"{_frame_list(m)} of {run_dir} have no truth in {truth_path}")
    _require_frames(selected, predicted,
                    lambda m: f"{run_path}: no fiducials for {_frame_list(m)}")
    collected = []
    for row in rows:
        frame = row["frame"]
        run_ids, run_xy = predicted[frame]
        truth_ids, truth_xy = truth[frame]
        if not np.array_equal(run_ids, truth_ids):
            raise InputError(f"frame {frame}: fiducial ids {_id_list(run_ids)} in {run_path} "
                             f"differ from {_id_list(truth_ids)} in {truth_path}")
        errors = fiducial_errors(run_xy, truth_xy)
        collected.append(errors)
        row["fiducial_mean_px"] = _nanmean(errors)
        row["fiducial_max_px"] = _nanmax(errors)
        if pixel_size:
            row["fiducial_mean_mm"] = row["fiducial_mean_px"] * pixel_size
            row["fiducial_max_mm"] = row["fiducial_max_px"] * pixel_size
    return np.concatenate(collected) if collected else np.empty(0)


def _id_list(ids: np.ndarray) -> str:
    return _frame_list(ids.tolist(), prefix=False) or "(none)"


def _fiducial_summary(errors: np.ndarray, pixel_size: float | None) -> dict[str, Any]:
    summary = {"fiducial_mean_px": _nanmean(errors), "fiducial_max_px": _nanmax(errors),
               "fiducials_scored": int(np.isfinite(errors).sum()),
               "fiducials_unscored": int((~np.isfinite(errors)).sum())}
    if pixel_size:
        summary["fiducial_mean_mm"] = summary["fiducial_mean_px"] * pixel_size
        summary["fiducial_max_mm"] = summary["fiducial_max_px"] * pixel_size
    return summary


# ----------------------------------------------------------------------------- contours

_CONTOUR_KEYS = {  # row column -> contour_metrics key
    "contour_mean_px": "mean_distance", "hausdorff_px": "hausdorff", "dice": "dice",
    "area_px2": "area_pred", "truth_area_px2": "area_truth"}
_CONTOUR_MM_KEYS = {
    "contour_mean_mm": "mean_distance_mm", "hausdorff_mm": "hausdorff_mm",
    "area_mm2": "area_pred_mm2", "truth_area_mm2": "area_truth_mm2"}


def _contour_columns(pixel_size: float | None) -> list[str]:
    return list(_CONTOUR_KEYS) + (list(_CONTOUR_MM_KEYS) if pixel_size else [])


def _score_contours(run_dir: Path, truth_path: Path, selected: Sequence[int],
                    rows: list[dict], pixel_size: float | None) -> None:
    run_path = run_dir / CONTOUR_FILE
    if not run_path.is_file():
        raise InputError(f"{run_path}: not found (the run has no contour to compare with "
                         f"{truth_path})")
    predicted, truth = (_points_by_frame(run_path, "point"),
                        _points_by_frame(truth_path, "point", truth=True))
    _require_frames(selected, truth,
                    lambda m: f"{_frame_list(m)} of {run_dir} have no truth in {truth_path}")
    _require_frames(selected, predicted,
                    lambda m: f"{run_path}: no contour for {_frame_list(m)}")
    _require_simple_truth(truth_path, truth, selected)
    keys = {**_CONTOUR_KEYS, **(_CONTOUR_MM_KEYS if pixel_size else {})}
    for row in rows:
        frame = row["frame"]
        try:
            metrics = contour_metrics(predicted[frame][1], truth[frame][1], pixel_size)
        except ValueError as exc:
            # A lost frame may carry NaN points: no score, but not an error for the whole run.
            log.warning("frame %s: contour not scored (%s)", frame, exc)
            metrics = {}
        for column, key in keys.items():
            row[column] = float(metrics.get(key, math.nan))


def _require_simple_truth(truth_path: Path, truth: dict, selected: Sequence[int]) -> None:
    for frame in selected:
        point_ids, points = truth[frame]
        try:
            problem = self_crossing(points, labels=point_ids)
        except ValueError as exc:
            raise InputError(f"{truth_path}: frame {frame}: truth contour unusable ({exc})") from None
        if problem:
            raise InputError(f"{truth_path}: frame {frame}: truth contour intersects itself: "
                             f"{problem}, by point id; fix the contour (points in order around a "
                             "simple outline)")


def _contour_summary(rows: list[dict], pixel_size: float | None) -> dict[str, Any]:
    column = lambda name: np.array([row[name] for row in rows], dtype=np.float64)
    summary = {"contour_mean_px": _nanmean(column("contour_mean_px")),
               "hausdorff_max_px": _nanmax(column("hausdorff_px")),
               "dice_mean": _nanmean(column("dice"))}
    if pixel_size:
        summary["contour_mean_mm"] = summary["contour_mean_px"] * pixel_size
        summary["hausdorff_max_mm"] = summary["hausdorff_max_px"] * pixel_size
    return summary


def _nanmean(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else math.nan


def _nanmax(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite.max()) if finite.size else math.nan


# ----------------------------------------------------------------------------- output

def write_errors(result: EvalResult, out_path: str | Path) -> Path:
    """Write the per-frame rows as errors.csv (``frame``, ``lost``, metric columns)."""
    out_path = Path(out_path)
    with CsvWriter(out_path, result.columns) as writer:
        writer.write_rows(result.rows)
    return out_path


_TABLE_COLUMNS = [  # (row key, header, number format)
    ("fiducial_mean_px", "fid px", "{:.3f}"), ("fiducial_max_px", "fid max", "{:.3f}"),
    ("contour_mean_px", "contour px", "{:.3f}"), ("hausdorff_px", "hausdorff", "{:.3f}"),
    ("dice", "dice", "{:.4f}")]
_SUMMARY_OF = {"fiducial_mean_px": "fiducial_mean_px", "fiducial_max_px": "fiducial_max_px",
               "contour_mean_px": "contour_mean_px", "hausdorff_px": "hausdorff_max_px",
               "dice": "dice_mean"}


def format_table(result: EvalResult) -> str:
    """A short fixed-width table: one line per frame, then the summary line."""
    shown = [c for c in _TABLE_COLUMNS if c[0] in result.columns]
    header = ["frame".rjust(6), "lost".rjust(4)] + [name.rjust(10) for _, name, _ in shown]
    lines = [f"run {result.run_dir} vs "
             + ", ".join(str(p) for p in result.truth_files.values()), "  ".join(header)]
    for row in result.rows:
        cells = [str(row["frame"]).rjust(6), ("yes" if row["lost"] else "").rjust(4)]
        cells += [_cell(row.get(key), form) for key, _, form in shown]
        lines.append("  ".join(cells))
    summary = result.summary
    cells = ["all".rjust(6), str(summary["lost_frames"] or "").rjust(4)]
    cells += [_cell(summary.get(_SUMMARY_OF[key]), form) for key, _, form in shown]
    lines.append("  ".join(cells))
    if "fiducial_mean_mm" in summary:
        lines.append(f"mean fiducial error {summary['fiducial_mean_px']:.3f} px = "
                     f"{_physical_length(summary['fiducial_mean_mm'])}")
    if "contour_mean_mm" in summary:
        lines.append(f"mean contour distance {summary['contour_mean_px']:.3f} px = "
                     f"{_physical_length(summary['contour_mean_mm'])}")
    return "\n".join(lines)


def _physical_length(mm: float) -> str:
    """A length in the unit that reads best: micro-robotics errors are µm, MRI errors mm."""
    if mm is None or not math.isfinite(mm):
        return "- mm"
    return f"{mm * 1e3:.3g} µm" if abs(mm) < 0.1 else f"{mm:.3g} mm"


def _cell(value: Any, form: str, width: int = 10) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-".rjust(width)
    return form.format(value).rjust(width)


def _json_safe(obj: Any) -> Any:
    """Plain JSON data: NaN/inf → None, numpy scalars → Python, Paths → str."""
    if isinstance(obj, Mapping):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


# =============================================================================================
# Suite file
# =============================================================================================

@dataclass(frozen=True)
class SuiteSet:
    """One column: an image sequence and the truth its runs are scored against."""

    name: str
    path: Path          # SEQ given to track_fn
    truth: Path         # folder holding fiducials.csv, or the file itself (default: path)

    @property
    def fiducials(self) -> Path:
        return self.truth / FIDUCIALS_FILE if self.truth.is_dir() else self.truth


@dataclass(frozen=True)
class SuiteTraining:
    """Images and solutions the nn classifier is trained on."""

    path: Path
    solutions: Path     # the training set's truth contour.csv (default: path/contour.csv)
    frames: str | None  # a --frames spec, None = all


@dataclass(frozen=True)
class SuiteVariant:
    """One row: config overrides (``dotted.key=value`` strings, as for ``--set``)."""

    name: str
    label: str
    overrides: tuple[str, ...]
    needs_classifier: bool


@dataclass(frozen=True, eq=False)
class Suite:
    source: str
    base_dir: Path
    config: Path
    sets: tuple[SuiteSet, ...]
    variants: tuple[SuiteVariant, ...]
    training: SuiteTraining | None
    paper: dict[str, dict[str, float | None]]        # variant -> set -> px
    thresholds: dict[str, dict[str, float]]          # variant -> set -> max mean error, px

    @property
    def set_names(self) -> list[str]:
        return [s.name for s in self.sets]

    @property
    def variant_names(self) -> list[str]:
        return [v.name for v in self.variants]


_SUITE_KEYS = ("config", "sets", "training", "variants", "paper", "thresholds")
_SET_KEYS = ("name", "path", "truth")
_TRAINING_KEYS = ("path", "solutions", "frames")
_VARIANT_KEYS = ("name", "label", "set", "needs_classifier")


def load_suite(path: str | Path) -> Suite:
    """Read and validate a suite file; relative paths resolve against its folder.

    Every problem is collected and raised at once as ConfigError with ``suite.key: message``
    lines.  Each variant's overrides are also checked against the base config, so a typo in
    ``error.measure`` is found before any tracking starts.
    """
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise ConfigError(source, ["suite file not found" if not path.exists()
                                   else "is not a file"])
    data = _read_yaml(path, source)
    if not isinstance(data, Mapping):
        raise ConfigError(source, ["expected a mapping with keys " + ", ".join(_SUITE_KEYS)
                                   + f", got {_show(data)}"])
    base_dir = path.resolve().parent
    problems: list[str] = []
    root = _Section(problems, "suite", data, _SUITE_KEYS)
    config = _existing_path(root, "config", base_dir, required="base tracker config, YAML",
                            kind="file")
    sets = _parse_sets(root, base_dir)
    indexed_variants = _parse_variants(root)
    variants = [variant for _, variant in indexed_variants]
    training = _parse_training(root, base_dir, variants)
    set_names = [s.name for s in sets]
    variant_names = [v.name for v in variants]
    paper = _parse_paper(root, set_names, variant_names)
    thresholds = _parse_thresholds(root, set_names, variant_names)
    if isinstance(config, Path):
        _check_overrides(problems, config, indexed_variants)
    if problems:
        raise ConfigError(source, problems)
    return Suite(source=source, base_dir=base_dir, config=config, sets=tuple(sets),
                 variants=tuple(variants), training=training, paper=paper,
                 thresholds=thresholds)


# ----------------------------------------------------------------------------- helpers

def _existing_path(section: _Section, key: str, base_dir: Path, *, required: str | None,
                   kind: str = "any") -> Path | None:
    """A path that must exist (``kind`` 'file', 'dir' or 'any'); None when absent/invalid."""
    raw = section.raw.get(key)
    if raw is None:
        if required:
            section.problem(key, f"required ({required})")
        return None
    if not isinstance(raw, str) or not raw.strip():
        section.problem(key, f"expected a path, got {_show(raw)}")
        return None
    resolved = Path(_resolve(base_dir, raw))
    if not resolved.exists():
        section.problem(key, f"{resolved}: not found")
        return None
    if kind == "file" and not resolved.is_file():
        section.problem(key, f"{resolved}: is a folder, expected a file")
        return None
    if kind == "dir" and not resolved.is_dir():
        section.problem(key, f"{resolved}: expected a folder")
        return None
    return resolved


def _name(section: _Section, taken: set[str], what: str) -> str | None:
    raw = section.raw.get("name")
    if raw is None:
        section.problem("name", f"required ({what} name)")
        return None
    if not isinstance(raw, str) or not raw.strip():
        section.problem("name", f"expected a non-empty string, got {_show(raw)}")
        return None
    # Names become folder names under runs/.
    if any(ch in raw for ch in "/\\") or raw in (".", ".."):
        section.problem("name", f"must be usable as a folder name (no / or \\), got {_show(raw)}")
        return None
    if raw in taken:
        section.problem("name", f"{raw!r} is used twice")
        return None
    taken.add(raw)
    return raw


def _items(root: _Section, key: str, what: str) -> list[Any]:
    raw = root.raw.get(key)
    if raw is None:
        root.problem(key, f"required (a list of {what})")
        return []
    if not isinstance(raw, list) or not raw:
        root.problem(key, f"expected a non-empty list of {what}, got {_show(raw)}")
        return []
    return raw


# ----------------------------------------------------------------------------- sections

def _parse_sets(root: _Section, base_dir: Path) -> list[SuiteSet]:
    sets, taken = [], set()
    for index, raw in enumerate(_items(root, "sets", "{name, path} image sets")):
        section = _Section(root.problems, f"suite.sets[{index}]", raw, _SET_KEYS)
        name = _name(section, taken, "set")
        seq = _existing_path(section, "path", base_dir, required="image sequence folder or file")
        truth = (_existing_path(section, "truth", base_dir, required=None)
                 if section.raw.get("truth") is not None else seq)
        if truth is not None and truth.is_dir() and not (truth / FIDUCIALS_FILE).is_file():
            key = "truth" if section.raw.get("truth") is not None else "path"
            section.problem(key, f"{truth}: no {FIDUCIALS_FILE} (the truth its runs are scored "
                                 f"against; give sets[{index}].truth)")
            truth = None
        if name and seq and truth:
            sets.append(SuiteSet(name=name, path=seq, truth=truth))
    return sets


def _parse_variants(root: _Section) -> list[tuple[int, SuiteVariant]]:
    """The valid variants with their index in the file (for messages)."""
    variants, taken = [], set()
    for index, raw in enumerate(_items(root, "variants", "{name, set} variants")):
        section = _Section(root.problems, f"suite.variants[{index}]", raw, _VARIANT_KEYS)
        name = _name(section, taken, "variant")
        label = section.raw.get("label", name)
        if not isinstance(label, str):
            section.problem("label", f"expected a string, got {_show(label)}")
        overrides = _overrides(section)
        explicit = section.raw.get("needs_classifier")
        needs = section.boolean("needs_classifier", False)
        if explicit is None and overrides is not None:
            # Default: an nn classifier needs the trained model.
            needs = any(o == 'classifier.kind="nn"' for o in overrides)
        if name and isinstance(label, str) and overrides is not None and isinstance(needs, bool):
            variants.append((index, SuiteVariant(name=name, label=label, overrides=overrides,
                                                 needs_classifier=needs)))
    return variants


def _overrides(section: _Section) -> tuple[str, ...] | None:
    """The ``set`` mapping as ``--set`` strings (values JSON-encoded, which YAML reads back)."""
    raw = section.raw.get("set")
    if raw is None:
        return ()
    if not isinstance(raw, Mapping):
        section.problem("set", f"expected a mapping of dotted.key: value, got {_show(raw)}")
        return None
    out, valid = [], True
    for key, value in raw.items():
        parts = str(key).split(".")
        if not isinstance(key, str) or not all(p.strip() for p in parts):
            section.problem("set", f"{_show(key)}: expected a dotted config key, e.g. "
                                   f"error.measure")
            valid = False
            continue
        try:
            out.append(f"{key}={json.dumps(value, allow_nan=False)}")
        except (TypeError, ValueError):
            section.problem(f"set.{key}", f"cannot use {_show(value)} as a config value")
            valid = False
    return tuple(out) if valid else None


def _parse_training(root: _Section, base_dir: Path,
                    variants: list[SuiteVariant]) -> SuiteTraining | None:
    raw = root.raw.get("training")
    needing = [v.name for v in variants if v.needs_classifier]
    if raw is None:
        if needing:
            root.problem("training", f"required because variant {needing[0]!r} needs a "
                                     f"classifier ({{path: IMAGES, solutions: contour.csv}})")
        return None
    section = root.sub("training", _TRAINING_KEYS)
    images = _existing_path(section, "path", base_dir, required="training image sequence")
    if section.raw.get("solutions") is not None:
        solutions = _existing_path(section, "solutions", base_dir, required=None)
    elif images is not None:
        solutions = images / CONTOUR_FILE if images.is_dir() else None
        if solutions is None or not solutions.is_file():
            section.problem("path", f"{images}: no {CONTOUR_FILE} (the training solutions); "
                                    f"give training.solutions")
            solutions = None
    else:
        solutions = None
    frames = _training_frames(section)
    if images is None or solutions is None or frames is False:
        return None
    return SuiteTraining(path=images, solutions=solutions, frames=frames)


def _training_frames(section: _Section) -> str | None | bool:
    """A --frames spec string, None for all, False when invalid (problem recorded)."""
    raw = section.raw.get("frames")
    if raw is None:
        return None
    if isinstance(raw, str) and raw.strip():
        return raw.strip()
    if isinstance(raw, list) and raw and all(
            isinstance(f, int) and not isinstance(f, bool) and f >= 0 for f in raw):
        return ",".join(map(str, raw))
    section.problem("frames", f"expected null, a spec like '0-7' or a list of frame numbers, "
                              f"got {_show(raw)}")
    return False


def _number_or_null(value: Any) -> bool:
    if value is None:
        return True
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value) and value >= 0)


def _variant_key(section: _Section, key: Any, variant_names: list[str]) -> bool:
    if key in variant_names:
        return True
    section.problem(key, "not a variant" + _did_you_mean(key, variant_names)
                    + (f" (variants: {', '.join(variant_names)})" if variant_names else ""))
    return False


def _parse_paper(root: _Section, set_names: list[str], variant_names: list[str]
                 ) -> dict[str, dict[str, float | None]]:
    raw = root.raw.get("paper")
    if raw is None:
        return {}
    section = root.sub("paper", list(raw) if isinstance(raw, Mapping) else ())
    paper = {}
    for key, values in section.raw.items():
        if not _variant_key(section, key, variant_names):
            continue
        if isinstance(values, list):
            if len(values) != len(set_names):
                section.problem(key, f"expected {len(set_names)} values, one per set "
                                     f"({', '.join(set_names)}), got {len(values)}")
                continue
            values = dict(zip(set_names, values))
        if not isinstance(values, Mapping):
            section.problem(key, f"expected a list of numbers (one per set) or a mapping "
                                 f"set: number, got {_show(values)}")
            continue
        entry = {}
        for set_name, value in values.items():
            if set_name not in set_names:
                section.problem(f"{key}.{set_name}", "not a set" + _did_you_mean(set_name, set_names))
            elif not _number_or_null(value):
                section.problem(f"{key}.{set_name}", f"expected a number >= 0 or null, got "
                                                     f"{_show(value)}")
            else:
                entry[set_name] = None if value is None else float(value)
        paper[key] = entry
    return paper


def _parse_thresholds(root: _Section, set_names: list[str], variant_names: list[str]
                      ) -> dict[str, dict[str, float]]:
    raw = root.raw.get("thresholds")
    if raw is None:
        return {}
    section = root.sub("thresholds", list(raw) if isinstance(raw, Mapping) else ())
    thresholds = {}
    for key, limits in section.raw.items():
        if not _variant_key(section, key, variant_names):
            continue
        if not isinstance(limits, Mapping):
            section.problem(key, f"expected a mapping set: max mean error px, got {_show(limits)}")
            continue
        entry = {}
        for set_name, limit in limits.items():
            if set_name not in set_names:
                section.problem(f"{key}.{set_name}", "not a set" + _did_you_mean(set_name, set_names))
            elif limit is None or not _number_or_null(limit) or limit <= 0:
                section.problem(f"{key}.{set_name}", f"expected a number > 0 (px), got "
                                                     f"{_show(limit)}")
            else:
                entry[set_name] = float(limit)
        thresholds[key] = entry
    return thresholds


def _check_overrides(problems: list[str], config: Path,
                     variants: list[tuple[int, SuiteVariant]]) -> None:
    """Validate the base config once, then each variant's overrides on top of it."""
    try:
        load_config(config)
    except ConfigError as exc:
        problems.append(f"suite.config: {config}: " + "; ".join(exc.problems))
        return
    for index, variant in variants:
        try:
            load_config(config, variant.overrides)
        except ConfigError as exc:
            problems.extend(f"suite.variants[{index}].set: {p}" for p in exc.problems)


# =============================================================================================
# Running a suite
# =============================================================================================

#: track_fn(seq_path, config_path, overrides, out_dir, classifier) writes a RUN_DIR at out_dir.
TrackFn = Callable[[Path, Path, list, Path, "Path | None"], Any]
#: train_fn(images, solutions, config_path, out_path) writes a classifier .npz at out_path
#: (called with frames=SPEC as well when the suite's training.frames is set).
TrainFn = Callable[..., Any]
#: progress(done, total, text): before each variant × set (done = runs finished so far).
ProgressFn = Callable[[int, int, str], Any]


@dataclass
class SuiteEntry:
    variant: str
    set: str
    run_dir: Path
    result: EvalResult
    reused: bool

    @property
    def ours(self) -> float:
        return float(self.result.summary.get("fiducial_mean_px", math.nan))

    @property
    def lost_frames(self) -> int:
        return int(self.result.summary["lost_frames"])


@dataclass
class SuiteResult:
    suite: Suite
    out_dir: Path
    entries: list[SuiteEntry]
    classifier: Path | None = None
    files: dict[str, Path] = field(default_factory=dict)   # 'table.md' -> path, ...

    def entry(self, variant: str, set_name: str) -> SuiteEntry | None:
        return next((e for e in self.entries if e.variant == variant and e.set == set_name),
                    None)

    def ours(self, variant: str, set_name: str) -> float:
        found = self.entry(variant, set_name)
        return found.ours if found else math.nan

    def paper(self, variant: str, set_name: str) -> float | None:
        return self.suite.paper.get(variant, {}).get(set_name)

    def to_dict(self) -> dict[str, Any]:
        return _json_safe({
            "suite": self.suite.source,
            "out_dir": self.out_dir,
            "classifier": self.classifier,
            "sets": self.suite.set_names,
            "variants": self.suite.variant_names,
            "entries": [{"variant": e.variant, "set": e.set, "run_dir": e.run_dir,
                         "reused": e.reused, "ours_px": e.ours,
                         "paper_px": self.paper(e.variant, e.set),
                         "lost_frames": e.lost_frames, "summary": e.result.summary}
                        for e in self.entries],
            "files": self.files,
        })

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, allow_nan=False)


def run_suite(suite: Suite, out_dir: str | Path, *, track_fn: TrackFn, train_fn: TrainFn,
              force: bool = False, progress: ProgressFn | None = None,
              executor: Any = None) -> SuiteResult:
    """Track every variant × set into ``out_dir/runs/<variant>/<set>/``, score and tabulate.

    A finished run (run.json present, made from the same overrides, config file and
    classifier) is reused unless ``force``.  The classifier is trained once, into
    ``out_dir/classifier.npz``, before the first variant that needs it (reused unless
    ``force``).  Writes table.md, table.csv, table.png (when matplotlib is installed) and
    suite.json in ``out_dir``, and errors.csv in each run folder.

    ``executor`` (from :func:`bemtrack_cli.batch.make_executor`, for ``--jobs N`` or
    ``--scheduler ADDRESS``): the runs to do go through it, as batch rows, instead of one
    after another through ``track_fn``; a failed run is an error once all have finished.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise BemtrackError(f"{out_dir}: exists and is not a folder; give the suite's output "
                            "folder with -o")
    jobs = [(variant, seq) for variant in suite.variants for seq in suite.sets]
    classifier: Path | None = None
    planned, deferred = [], []
    for done, (variant, seq) in enumerate(jobs):
        if progress is not None and executor is None:
            progress(done, len(jobs), f"{variant.name} / {seq.name}")
        if variant.needs_classifier and classifier is None:
            classifier = _ensure_classifier(suite, out_dir, train_fn, force)
        run_dir = out_dir / "runs" / variant.name / seq.name
        used_classifier = classifier if variant.needs_classifier else None
        record = _run_record(suite, variant, seq, used_classifier)
        reused = not force and _is_finished(run_dir, record)
        if reused:
            log.info("%s / %s: reusing the finished run in %s", variant.name, seq.name, run_dir)
        else:
            _clear_run(run_dir)
            if executor is None:
                track_fn(seq.path, suite.config, list(variant.overrides), run_dir, used_classifier)
                write_json(run_dir / RUN_RECORD_FILE, record)
            else:
                deferred.append((variant, seq, run_dir, used_classifier, record))
        planned.append((variant, seq, run_dir, reused))
    if deferred:
        _run_deferred(suite, deferred, executor, progress, len(jobs) - len(deferred), len(jobs))
    entries = []
    for variant, seq, run_dir, reused in planned:
        result = evaluate_run(run_dir, seq.fiducials)
        write_errors(result, run_dir / "errors.csv")
        entries.append(SuiteEntry(variant.name, seq.name, run_dir, result, reused))
    if progress is not None:
        progress(len(jobs), len(jobs), "done")
    outcome = SuiteResult(suite=suite, out_dir=out_dir, entries=entries, classifier=classifier)
    _write_tables(outcome)
    return outcome


def _run_deferred(suite: Suite, deferred: list, executor: Any, progress: ProgressFn | None,
                  done: int, total: int) -> None:
    """Run the suite's variant × set runs through a batch executor, as batch rows."""
    from .batch import BatchRow, RowTask
    tasks, records = [], {}
    for variant, seq, run_dir, classifier, record in deferred:
        row = BatchRow(name=f"{variant.name} / {seq.name}", sequence=str(Path(seq.path).resolve()),
                       config=str(Path(suite.config).resolve()), overrides=tuple(variant.overrides),
                       classifier=str(Path(classifier).resolve()) if classifier else None)
        tasks.append(RowTask(row, str(Path(run_dir).resolve()), fresh=True))
        records[row.name] = (run_dir, record)
    failures = []

    def on_result(task, result, attempts) -> None:
        nonlocal done
        done += 1
        run_dir, record = records[task.row.name]
        if result["status"] == "ok":
            write_json(run_dir / RUN_RECORD_FILE, record)
        else:
            failures.append(f"{task.row.name}: {result['message']}")
        if progress is not None:
            progress(done, total, f"{task.row.name} {result['status']}")

    executor.run(tasks, on_result)
    if failures:
        raise BemtrackError(f"{len(failures)} suite run(s) failed:\n  " + "\n  ".join(failures))


def _ensure_classifier(suite: Suite, out_dir: Path, train_fn: TrainFn, force: bool) -> Path:
    path = out_dir / CLASSIFIER_FILE
    if path.is_file() and not force:
        log.info("reusing the classifier %s", path)
        return path
    training = suite.training
    if training is None:  # load_suite refuses this; a hand-built Suite might not
        raise BemtrackError(f"{suite.source}: a variant needs a classifier but the suite has no "
                            f"training section")
    out_dir.mkdir(parents=True, exist_ok=True)
    extra = {"frames": training.frames} if training.frames is not None else {}
    train_fn(training.path, training.solutions, suite.config, path, **extra)
    if not path.is_file():
        raise BemtrackError(f"{path}: classifier training finished but wrote no file")
    return path


def _file_digest(path: Path) -> str:
    # io.py has no file-bytes digest yet; reading bytes to hash them is the only file access.
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _run_record(suite: Suite, variant: SuiteVariant, seq: SuiteSet,
                classifier: Path | None) -> dict[str, Any]:
    """What a run is made from; a stored record equal to this one means 'reuse'."""
    return {"variant": variant.name, "set": seq.name, "seq": str(seq.path),
            "config": str(suite.config), "config_sha256": _file_digest(suite.config),
            "overrides": list(variant.overrides),
            "classifier_sha256": _file_digest(classifier) if classifier else None}


def _is_finished(run_dir: Path, record: Mapping[str, Any]) -> bool:
    if not (run_dir / "run.json").is_file():
        return False
    try:
        if (run_dir / RUN_RECORD_FILE).is_file():
            return read_json(run_dir / RUN_RECORD_FILE) == dict(record)
        # A run made outside run_suite counts when its run.json records the same overrides.
        info = read_json(run_dir / "run.json")
    except InputError:
        return False
    return isinstance(info, dict) and info.get("overrides") == record["overrides"]


def _clear_run(run_dir: Path) -> None:
    """Remove a stale or partial run so no file of it outlives the re-run (ours: under runs/)."""
    if run_dir.is_dir():
        shutil.rmtree(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)


# ----------------------------------------------------------------------------- tables

def _fmt_px(value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value:.3f}"


def format_suite_table(result: SuiteResult) -> str:
    """Markdown: rows = variants, columns = sets, 'ours (paper)' mean fiducial error, px."""
    suite = result.suite
    header = "| Variant | " + " | ".join(suite.set_names) + " |"
    rule = "|---|" + "---:|" * len(suite.sets)
    lines = ["Mean fiducial error, px: ours (paper's Table 1 in parentheses).", "",
             header, rule]
    any_lost = False
    for variant in suite.variants:
        cells = []
        for seq in suite.sets:
            entry = result.entry(variant.name, seq.name)
            text = _fmt_px(entry.ours if entry else None)
            paper = result.paper(variant.name, seq.name)
            if paper is not None:
                text += f" ({paper:.3f})"
            if entry and entry.lost_frames:
                text += f" †{entry.lost_frames}"
                any_lost = True
            cells.append(text)
        lines.append(f"| {variant.label} | " + " | ".join(cells) + " |")
    if any_lost:
        lines += ["", "†n: n frames flagged lost (still scored)."]
    return "\n".join(lines) + "\n"


def _write_tables(result: SuiteResult) -> None:
    out_dir = result.out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    md_path = out_dir / "table.md"
    _write_text(md_path, format_suite_table(result))
    csv_path = out_dir / "table.csv"
    with CsvWriter(csv_path, ["variant", "set", "ours", "paper", "lost_frames"]) as writer:
        writer.write_rows([[e.variant, e.set, e.ours, result.paper(e.variant, e.set),
                            e.lost_frames] for e in result.entries])
    result.files.update({"table.md": md_path, "table.csv": csv_path})
    png_path = out_dir / "table.png"
    image = _bar_chart(result)
    if image is not None:
        write_png(png_path, image)
        result.files["table.png"] = png_path
    json_path = out_dir / "suite.json"
    result.files["suite.json"] = json_path
    write_json(json_path, result.to_dict())


def _write_text(path: Path, text: str) -> None:
    # io.py has no plain-text writer; write_json's atomicity is not needed for a table.
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise BemtrackError(f"{path}: cannot write ({exc.strerror or exc})") from None


def _bar_chart(result: SuiteResult) -> np.ndarray | None:
    """Grouped bars (sets on x, one ours + one paper bar per variant), log y; BGR uint8.

    matplotlib is imported here (optional, slow to import); without it the plot is skipped.
    The figure is drawn with the Agg canvas directly so no pyplot backend state is touched.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import Patch
    except ImportError:
        log.warning("matplotlib is not installed: table.png skipped (pip install matplotlib)")
        return None
    suite = result.suite
    n_sets, n_variants = len(suite.sets), len(suite.variants)
    figure = Figure(figsize=(2.2 + 1.6 * n_sets, 4.2), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot(1, 1, 1)
    width = 0.8 / max(n_variants, 1)
    colours = [f"C{i % 10}" for i in range(n_variants)]
    plotted = []
    for v_index, variant in enumerate(suite.variants):
        x = np.arange(n_sets) + (v_index - (n_variants - 1) / 2) * width
        ours = np.array([result.ours(variant.name, s.name) for s in suite.sets], float)
        paper = np.array([_nan_if_none(result.paper(variant.name, s.name))
                          for s in suite.sets], float)
        # Non-positive or missing values cannot sit on a log axis: leave those bars out.
        for values, offset, style in ((ours, -width / 4, {}),
                                      (paper, width / 4, {"alpha": 0.45, "hatch": "//"})):
            ok = np.isfinite(values) & (values > 0)
            axes.bar(x[ok] + offset, values[ok], width / 2, color=colours[v_index],
                     edgecolor="black", linewidth=0.5, **style)
            plotted.append(values[ok])
    handles = [Patch(facecolor=colour, label=variant.label)
               for colour, variant in zip(colours, suite.variants)]
    handles += [Patch(facecolor="white", edgecolor="black", label="ours (solid)"),
                Patch(facecolor="white", edgecolor="black", hatch="//", label="paper (hatched)")]
    if any(len(p) for p in plotted):
        axes.set_yscale("log")
    axes.set_xticks(np.arange(n_sets), [s.name for s in suite.sets])
    axes.set_ylabel("mean fiducial error, px")
    axes.set_title("Fiducial error by image set (cf. the paper's Table 1)")
    axes.legend(handles=handles, fontsize=8, ncol=2)
    axes.grid(axis="y", which="both", alpha=0.3)
    figure.tight_layout()
    figure.canvas.draw()
    rgba = np.asarray(figure.canvas.buffer_rgba())
    return np.ascontiguousarray(rgba[:, :, 2::-1])   # RGBA -> BGR for write_png


def _nan_if_none(value: float | None) -> float:
    return math.nan if value is None else value


def check_thresholds(result: SuiteResult, suite: Suite | None = None) -> list[str]:
    """Failures of the suite's regression limits, e.g. 'CE-C on occlusion: 1.23 px > 1.00 px'."""
    suite = suite or result.suite
    failures = []
    for variant, limits in suite.thresholds.items():
        for set_name, limit in limits.items():
            ours = result.ours(variant, set_name)
            if result.entry(variant, set_name) is None:
                failures.append(f"{variant} on {set_name}: not run (limit {_fmt_px(limit)} px)")
            elif not math.isfinite(ours):
                failures.append(f"{variant} on {set_name}: no score (no finite fiducial error) "
                                f"> {_fmt_px(limit)} px")
            elif ours > limit:
                failures.append(f"{variant} on {set_name}: {_fmt_px(ours)} px > {_fmt_px(limit)} px")
    return failures
