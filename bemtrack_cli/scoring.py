"""Scoring one tracking run against truth: per-frame fiducial errors, contour distance, Hausdorff
and Dice (:func:`evaluate_run` → :class:`EvalResult`), ``errors.csv`` (:func:`write_errors`) and a
short text table (:func:`format_table`).

The metrics themselves are in :mod:`bemtrack_cli.core.evaluate`; this module reads run folders
and truth files (through :mod:`bemtrack_cli.files`) and lays out the results.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import force_scoring
from .core.evaluate import contour_metrics, fiducial_errors, placement_error, self_crossing, shape_errors
from .errors import InputError
from .files import CsvWriter, read_csv_columns, read_json
from .readers import parse_frame_spec

log = logging.getLogger(__name__)

__all__ = ["EvalResult", "evaluate_run", "write_errors", "format_table"]

FIDUCIALS_FILE = "fiducials.csv"
CONTOUR_FILE = "contour.csv"

# Long frame lists in messages are cut after this many labels.
_MAX_LISTED_FRAMES = 10


@dataclass
class EvalResult:
    """Per-frame metrics of one run (``rows``, in ``columns`` order) and their ``summary``.

    Row keys: ``frame``, ``lost``; with fiducial truth ``fiducial_mean_px``,
    ``fiducial_max_px``, ``fiducial_shape_px`` (the mean after the best similarity per frame:
    the shape's error apart from where the body is placed; core/evaluate.py ``shape_errors``)
    (and ``_mm``), and where the body is placed, ``placement_turn_deg``, ``placement_scale``
    (scale − 1) and ``placement_shift_px`` (core/evaluate.py ``placement_error``; their largest
    absolute values in the summary as ``placement_turn_max_deg``, ``placement_scale_max``,
    ``placement_shift_max_px``); with contour truth ``contour_mean_px``,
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
        return json_safe({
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
        all_errors, all_shape = _score_fiducials(run_dir, truth.fiducials, selected, rows,
                                                 pixel_size)
        columns += _fiducial_columns(pixel_size)
        summary.update(_fiducial_summary(all_errors, all_shape, pixel_size))
        summary.update(_placement_summary(rows))
    if truth.contour is not None:
        truth_files["contour"] = truth.contour
        _score_contours(run_dir, truth.contour, selected, rows, pixel_size)
        columns += _contour_columns(pixel_size)
        summary.update(_contour_summary(rows, pixel_size))
    loads = force_scoring.truth_loads(Path(truth_path))
    if loads is not None and (run_dir / "forces.csv").is_file():
        force_columns, force_summary = force_scoring.score_forces(run_dir, loads, selected, rows)
        columns += force_columns
        summary.update(force_summary)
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
    columns = ["fiducial_mean_px", "fiducial_max_px", "fiducial_shape_px"]
    columns += ["fiducial_mean_mm", "fiducial_max_mm", "fiducial_shape_mm"] if pixel_size else []
    return columns + list(PLACEMENT_COLUMNS)


#: per-frame columns of where the whole body sits against the truth (core/evaluate.py
#: ``placement_error``): the turn (deg, predicted minus true), the scale − 1 and the shift (px)
PLACEMENT_COLUMNS = ("placement_turn_deg", "placement_scale", "placement_shift_px")


def _score_fiducials(run_dir: Path, truth_path: Path, selected: Sequence[int],
                     rows: list[dict], pixel_size: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Fill the fiducial columns of ``rows``; returns every fiducial error and every shape error
    (for the means)."""
    run_path = run_dir / FIDUCIALS_FILE
    if not run_path.is_file():
        raise InputError(f"{run_path}: not found (the run has no fiducials to compare with "
                         f"{truth_path})")
    predicted, truth = _points_by_frame(run_path, "id"), _points_by_frame(truth_path, "id", truth=True)
    _require_frames(selected, truth,
                    lambda m: f"{_frame_list(m)} of {run_dir} have no truth in {truth_path}")
    _require_frames(selected, predicted,
                    lambda m: f"{run_path}: no fiducials for {_frame_list(m)}")
    collected, collected_shape = [], []
    for row in rows:
        frame = row["frame"]
        run_ids, run_xy = predicted[frame]
        truth_ids, truth_xy = truth[frame]
        if not np.array_equal(run_ids, truth_ids):
            raise InputError(f"frame {frame}: fiducial ids {_id_list(run_ids)} in {run_path} "
                             f"differ from {_id_list(truth_ids)} in {truth_path}")
        errors, shape = fiducial_errors(run_xy, truth_xy), shape_errors(run_xy, truth_xy)
        collected.append(errors)
        collected_shape.append(shape)
        row["fiducial_mean_px"] = _nanmean(errors)
        row["fiducial_max_px"] = _nanmax(errors)
        row["fiducial_shape_px"] = _nanmean(shape)
        row.update(zip(PLACEMENT_COLUMNS, placement_error(run_xy, truth_xy)))
        if pixel_size:
            for unit in ("mean", "max", "shape"):
                row[f"fiducial_{unit}_mm"] = row[f"fiducial_{unit}_px"] * pixel_size
    if not collected:
        return np.empty(0), np.empty(0)
    return np.concatenate(collected), np.concatenate(collected_shape)


def _id_list(ids: np.ndarray) -> str:
    return _frame_list(ids.tolist(), prefix=False) or "(none)"


def _fiducial_summary(errors: np.ndarray, shape: np.ndarray, pixel_size: float | None
                      ) -> dict[str, Any]:
    summary = {"fiducial_mean_px": _nanmean(errors), "fiducial_max_px": _nanmax(errors),
               "fiducial_shape_px": _nanmean(shape),
               "fiducials_scored": int(np.isfinite(errors).sum()),
               "fiducials_unscored": int((~np.isfinite(errors)).sum())}
    if pixel_size:
        for unit in ("mean", "max", "shape"):
            summary[f"fiducial_{unit}_mm"] = summary[f"fiducial_{unit}_px"] * pixel_size
    return summary


def _placement_summary(rows: list[dict]) -> dict[str, float]:
    """The largest turn, scale and shift of the whole body against the truth over the frames
    (absolute values; NaN frames left out)."""
    turn, scale, shift = (np.abs(np.array([row[key] for row in rows], dtype=np.float64))
                          for key in PLACEMENT_COLUMNS)
    return {"placement_turn_max_deg": _nanmax(turn), "placement_scale_max": _nanmax(scale),
            "placement_shift_max_px": _nanmax(shift)}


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
        _require_area(truth_path, frame, np.asarray(points, dtype=np.float64))


def _require_area(truth_path: Path, frame: int, points: np.ndarray) -> None:
    """A truth contour must enclose an area: Dice and the inside/outside distances of collinear
    or repeated points are meaningless numbers, not a score."""
    if len(points) >= 3:
        x, y = points[:, 0], points[:, 1]
        area = 0.5 * abs(float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)))
        extent = float(np.ptp(points, axis=0).max())
        if area > 1e-9 * max(extent, 1.0) ** 2:
            return
    raise InputError(f"{truth_path}: frame {frame}: truth contour encloses no area ({len(points)} "
                     "points, all on one line or repeated); give at least 3 points around the outline")


def _contour_summary(rows: list[dict], pixel_size: float | None) -> dict[str, Any]:
    column = lambda name: np.array([row[name] for row in rows], dtype=np.float64)  # noqa: E731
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
    ("fiducial_shape_px", "shape px", "{:.3f}"), ("placement_turn_deg", "turn deg", "{:+.3f}"),
    ("contour_mean_px", "contour px", "{:.3f}"), ("hausdorff_px", "hausdorff", "{:.3f}"),
    ("dice", "dice", "{:.4f}")]
_SUMMARY_OF = {"fiducial_mean_px": "fiducial_mean_px", "fiducial_max_px": "fiducial_max_px",
               "fiducial_shape_px": "fiducial_shape_px", "placement_turn_deg": "placement_turn_max_deg",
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


def json_safe(obj: Any) -> Any:
    """Plain JSON data: NaN/inf → None, numpy scalars → Python, Paths → str."""
    if isinstance(obj, Mapping):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj
