"""Pictures of a run: ``summary.png`` (:func:`write_run_summary`), and for ``bemtrack evaluate``
``compare/NNN.png`` (:func:`write_compare_frames`) and ``errors.png`` (:func:`write_error_plot`).

Everything is drawn from the run's own files (poses.csv, forces.csv, fiducials.csv, contour.csv,
run.json), so a resumed run draws the whole run. Plots need matplotlib (the ``plot`` extra,
Agg backend); without it they are skipped with one info line. The compare frames are
:func:`bemtrack_cli.draw.render_overlay` images and need only OpenCV.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import draw, files, readers
from .errors import BemtrackError
from .runs import read_run_table

log = logging.getLogger(__name__)

__all__ = ["SUMMARY_PNG", "ERRORS_PNG", "COMPARE_DIR", "write_run_summary", "write_error_plot",
           "write_compare_frames", "run_frame_reader", "write_force_plot"]

SUMMARY_PNG = "summary.png"
ERRORS_PNG = "errors.png"
COMPARE_DIR = "compare"

FrameReader = Callable[[int], np.ndarray]


def _pyplot():
    """matplotlib.pyplot on the Agg backend, or None (logged once per plot) when not installed."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def _save(fig, path: Path) -> Path:
    """Write a figure atomically (temporary file + os.replace, files.atomic_file)."""
    with files.atomic_file(path) as fh:
        fig.savefig(fh, format="png", dpi=100)
    return path


def _column(table: dict[str, np.ndarray] | None, name: str) -> np.ndarray:
    """A numeric column (NaN where a cell is empty or not a number, e.g. a skipped frame)."""
    if table is None or name not in table:
        return np.empty(0)
    values = table[name]
    if values.dtype.kind in "iufb":
        return values.astype(np.float64)
    out = np.full(len(values), np.nan)
    for i, value in enumerate(values):
        try:
            out[i] = float(value)
        except (TypeError, ValueError):
            pass
    return out


def _flag(table: dict[str, np.ndarray], name: str) -> np.ndarray:
    """A true/false column as booleans (False when absent)."""
    if name not in table:
        return np.zeros(len(table["frame"]), bool)
    values = table[name]
    if values.dtype == bool:
        return values
    return np.isin(np.char.lower(values.astype(str)), ("true", "1", "yes"))


def run_frame_reader(run_dir: Path) -> FrameReader | None:
    """Frame label → image of the sequence recorded in RUN_DIR/run.json, or None (logged at
    info level) when run.json names no sequence or the sequence cannot be opened from here."""
    info_path = Path(run_dir) / "run.json"
    try:
        info = files.read_json(info_path)
        sequence = info["sequence"]
        source_info = info.get("source") or {}
        source = readers.open_sequence(sequence, slice_index=source_info.get("slice_index"),
                                       channel=source_info.get("channel"))
    except (BemtrackError, KeyError, TypeError, OSError) as exc:
        log.info("%s: the run's frames cannot be read (%s); pictures over frames skipped",
                 run_dir, str(exc) or type(exc).__name__)
        return None
    return source_reader(source)


def source_reader(source: readers.FrameSource) -> FrameReader:
    """Frame label → image of an open sequence (InputError for a label it does not have)."""
    position = {label: i for i, label in enumerate(source.labels)}

    def read(label: int) -> np.ndarray:
        if label not in position:
            raise BemtrackError(f"{source.path}: no frame {label}")
        return source.read(position[label])

    return read


def _points_of(table: dict[str, np.ndarray] | None, key: str, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """(ids, (n, 2) xy) of one frame of a frame,<key>,x,y table, in id order."""
    if table is None or not len(table["frame"]):
        return np.empty(0, int), np.empty((0, 2))
    rows = table["frame"] == frame
    ids = table[key][rows].astype(np.int64)
    order = np.argsort(ids, kind="stable")
    xy = np.column_stack([_column(table, "x")[rows], _column(table, "y")[rows]])
    return ids[order], xy[order]


# ----------------------------------------------------------------------------- summary.png

def write_run_summary(run_dir: str | Path, *, read_frame: FrameReader | None = None,
                      out_path: str | Path | None = None) -> Path | None:
    """Draw ``summary.png`` of a run from its CSVs.

    Panels: fit quality, cost and iterations; pose x, y, rotation and scale against frame
    (lost frames marked); the resultant force per region against frame when forces.csv
    exists; the fiducial trajectories over the first tracked frame (its image when
    ``read_frame`` gives it, its contour always).

    Parameters
    ----------
    run_dir : path
        The run folder.
    read_frame : callable, optional
        Frame label → image; default :func:`run_frame_reader` of the run (no image when the
        sequence cannot be read).
    out_path : path, optional
        Default ``RUN_DIR/summary.png``.

    Returns
    -------
    Path or None
        The file written; None when matplotlib is missing or the run has no tracked frame.
    """
    run_dir = Path(run_dir)
    out_path = Path(out_path) if out_path is not None else run_dir / SUMMARY_PNG
    plt = _pyplot()
    if plt is None:
        log.info("%s skipped: matplotlib is not installed (pip install 'bemtrack[plot]')", out_path.name)
        return None
    poses = read_run_table(run_dir, "poses")
    frame = _column(poses, "frame")
    tracked = np.isfinite(_column(poses, "x"))
    if not tracked.any():
        log.info("%s skipped: the run has no tracked frame", out_path)
        return None
    forces = read_run_table(run_dir, "forces")
    fiducials = read_run_table(run_dir, "fiducials")
    contour = read_run_table(run_dir, "contour")
    first = int(frame[tracked].min())
    if read_frame is None:
        read_frame = run_frame_reader(run_dir)
    image = _first_image(read_frame, first)

    # fixed margins: constrained layout would double the drawing time (~1 s, paid by every run)
    fig = plt.figure(figsize=(15, 8.5))
    grid = fig.add_gridspec(3, 5, left=0.05, right=0.99, bottom=0.06, top=0.92, wspace=0.35,
                            hspace=0.45)
    lost = _flag(poses, "lost")
    series = [("quality", "fit quality", grid[0, 0]), ("cost", "cost", grid[0, 1]),
              ("iterations", "iterations", grid[0, 2]), ("x", "x (px)", grid[1, 0]),
              ("y", "y (px)", grid[1, 1]), ("rotation_deg", "rotation (deg)", grid[1, 2]),
              ("scale", "scale", grid[2, 0])]
    for column, title, cell in series:
        _frame_panel(fig.add_subplot(cell), frame, _column(poses, column), lost, title)
    force_ax = fig.add_subplot(grid[2, 1:3])
    _force_panel(force_ax, forces, _force_unit(run_dir))
    _trajectory_panel(fig.add_subplot(grid[:, 3:]), image, first, fiducials, contour)
    skipped = int((~tracked).sum())
    fig.suptitle(f"{run_dir.name}: {len(frame)} frames, {int(lost.sum())} lost"
                 + (f", {skipped} skipped (unreadable)" if skipped else ""))
    try:
        return _save(fig, out_path)
    finally:
        plt.close(fig)


def _first_image(read_frame: FrameReader | None, label: int) -> np.ndarray | None:
    if read_frame is None:
        return None
    try:
        return read_frame(label)
    except BemtrackError as exc:
        log.info("summary.png: frame %s cannot be read (%s); trajectories drawn without it", label, exc)
        return None


def _frame_panel(ax, frame: np.ndarray, values: np.ndarray, lost: np.ndarray, title: str) -> None:
    """One quantity against frame; lost frames as red crosses."""
    ax.plot(frame, values, marker=".", color="tab:blue")
    if lost.any():
        ax.plot(frame[lost], values[lost], "x", color="tab:red", label="lost")
        ax.legend(fontsize="small")
    ax.set_title(title, fontsize="medium")
    ax.set_xlabel("frame")
    ax.grid(alpha=0.3)


def _force_unit(run_dir: Path) -> str:
    try:
        info = files.read_json(run_dir / "run.json")
        return str(info["forces"]["force_unit"])
    except (BemtrackError, KeyError, TypeError):
        return "E*px"


def _force_panel(ax, forces: dict[str, np.ndarray] | None, unit: str) -> None:
    """|F| per region against frame (or a note that the run has no forces.csv)."""
    ax.set_title(f"resultant force |F| ({unit})", fontsize="medium")
    if forces is None or not len(forces["frame"]):
        ax.text(0.5, 0.5, "no forces.csv", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
        return
    frame = _column(forces, "frame")
    magnitude = np.hypot(_column(forces, "fx"), _column(forces, "fy"))
    regions = forces["region"].astype(str)
    for name in dict.fromkeys(regions):
        rows = regions == name
        ax.plot(frame[rows], magnitude[rows], marker=".", label=name)
    ax.set_xlabel("frame")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="x-small", ncol=2)


def _trajectory_panel(ax, image: np.ndarray | None, first: int, fiducials, contour) -> None:
    """Each fiducial's path (start dot, line through every frame) over the first frame."""
    if image is not None:
        ax.imshow(draw.to_display(image)[:, :, ::-1])
    _, outline = _points_of(contour, "point", first)
    if len(outline):
        closed = np.vstack([outline, outline[:1]])
        ax.plot(closed[:, 0], closed[:, 1], color="tab:green", lw=1, label=f"contour, frame {first}")
    shown = [outline]
    if fiducials is not None and len(fiducials["frame"]):
        ids = fiducials["id"].astype(np.int64)
        order = np.lexsort((_column(fiducials, "frame"), ids))
        xs, ys = _column(fiducials, "x")[order], _column(fiducials, "y")[order]
        for fid in np.unique(ids):
            rows = ids[order] == fid
            line, = ax.plot(xs[rows], ys[rows], lw=1.5)
            ax.plot(xs[rows][:1], ys[rows][:1], "o", ms=4, color=line.get_color())
            ax.plot(xs[rows][-1:], ys[rows][-1:], "s", ms=4, mfc="none", color=line.get_color())
        shown.append(np.column_stack([xs, ys]))
    ax.set_title(f"fiducial paths (dot: first frame, square: last) over frame {first}",
                 fontsize="medium")
    _zoom_to(ax, np.vstack(shown), image)
    if len(outline):
        ax.legend(fontsize="small", loc="lower right")


def _zoom_to(ax, points: np.ndarray, image: np.ndarray | None) -> None:
    """Show the object, not the whole frame: its points' box plus a margin, y down."""
    points = points[np.all(np.isfinite(points), axis=1)]
    if len(points):
        low, high = points.min(axis=0), points.max(axis=0)
        margin = 0.15 * max(float((high - low).max()), 10.0)
        low, high = low - margin, high + margin
        if image is not None:
            low = np.maximum(low, -0.5)
            high = np.minimum(high, np.array(image.shape[1::-1]) - 0.5)
        ax.set_xlim(low[0], high[0])
        ax.set_ylim(high[1], low[1])           # image axes: y down, as on the frames
    elif image is None:
        ax.invert_yaxis()
    ax.set_aspect("equal")


# ----------------------------------------------------------------------------- evaluate

def write_error_plot(result, out_path: str | Path) -> Path | None:
    """``errors.png``: the per-frame errors of a :class:`bemtrack_cli.scoring.EvalResult`
    against frame (fiducial mean/max, contour mean distance and Hausdorff in px, Dice on its
    own axis); None when matplotlib is missing."""
    out_path = Path(out_path)
    plt = _pyplot()
    if plt is None:
        log.info("%s skipped: matplotlib is not installed (pip install 'bemtrack[plot]')", out_path.name)
        return None
    frame = np.array([row["frame"] for row in result.rows], float)
    lengths = [c for c in ("fiducial_mean_px", "fiducial_max_px", "contour_mean_px", "hausdorff_px")
               if c in result.columns]
    with_dice = "dice" in result.columns
    fig, axes = plt.subplots(1, 2 if with_dice else 1, figsize=(10 if with_dice else 6, 3.8),
                             layout="constrained", squeeze=False)
    ax = axes[0, 0]
    for column in lengths:
        ax.plot(frame, _row_values(result.rows, column), marker=".", label=column.removesuffix("_px"))
    lost = np.array([bool(row["lost"]) for row in result.rows])
    for f in frame[lost]:
        ax.axvline(f, color="tab:red", alpha=0.3, lw=3)
    ax.set_title("error (px)" + ("; lost frames shaded red" if lost.any() else ""), fontsize="medium")
    ax.set_xlabel("frame")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    if lengths:
        ax.legend(fontsize="small")
    if with_dice:
        axes[0, 1].plot(frame, _row_values(result.rows, "dice"), marker=".", color="tab:purple")
        axes[0, 1].set_title("Dice", fontsize="medium")
        axes[0, 1].set_xlabel("frame")
        axes[0, 1].grid(alpha=0.3)
    fig.suptitle(f"{Path(result.run_dir).name} vs truth")
    try:
        return _save(fig, out_path)
    finally:
        plt.close(fig)


def _row_values(rows: Sequence[dict[str, Any]], column: str) -> np.ndarray:
    values = [row.get(column) for row in rows]
    return np.array([v if isinstance(v, (int, float)) and math.isfinite(v) else np.nan
                     for v in values], float)


def write_compare_frames(result, out_dir: str | Path, *, read_frame: FrameReader | None = None,
                         legend: bool = True) -> list[Path]:
    """``compare/NNN.png`` for every scored frame: the truth (cyan: fiducial circles, contour
    line) and the tracked result (green contour, magenta fiducial crosses) over the frame.

    Parameters
    ----------
    result : EvalResult
        The scores of the run (its ``run_dir``, ``truth_files`` and frames are drawn).
    out_dir : path
        The folder for the PNGs (created).
    read_frame : callable, optional
        Frame label → image; default the sequence recorded in run.json. When it cannot be
        read, nothing is written (info line).
    legend : bool
        Draw the colour legend.

    Returns
    -------
    list of Path
        The files written.
    """
    run_dir = Path(result.run_dir)
    if read_frame is None:
        read_frame = run_frame_reader(run_dir)
    if read_frame is None:
        return []
    tracked_fid = read_run_table(run_dir, "fiducials")
    tracked_contour = read_run_table(run_dir, "contour")
    truth_fid = _truth_table(result.truth_files.get("fiducials"), "id")
    truth_contour = _truth_table(result.truth_files.get("contour"), "point")
    out_dir = Path(out_dir)
    written = []
    for row in result.rows:
        label = int(row["frame"])
        try:
            image = read_frame(label)
        except BemtrackError as exc:
            log.info("compare/%03d.png skipped: %s", label, exc)
            continue
        canvas = draw.render_overlay(
            image, contour_xy=_points_of(tracked_contour, "point", label)[1],
            fiducials_xy=_points_of(tracked_fid, "id", label)[1],
            truth_xy=_points_of(truth_fid, "id", label)[1],
            truth_contour_xy=_points_of(truth_contour, "point", label)[1],
            label=_compare_label(row), lost=bool(row["lost"]), legend=legend)
        path = out_dir / f"{label:03d}.png"
        files.write_png(path, canvas)
        written.append(path)
    return written


def _truth_table(path: Path | None, key: str) -> dict[str, np.ndarray] | None:
    return None if path is None else files.read_csv_columns(path, ["frame", key, "x", "y"])


def _compare_label(row: dict[str, Any]) -> str:
    parts = [f"frame {row['frame']}"]
    for column, name in (("fiducial_mean_px", "fid"), ("contour_mean_px", "contour")):
        value = row.get(column)
        if isinstance(value, float) and math.isfinite(value):
            parts.append(f"{name} {value:.2f} px")
    return "  ".join(parts)


def write_evaluation_pictures(result, errors_csv: str | Path, *, compare: bool = True) -> list[Path]:
    """The pictures of ``bemtrack evaluate`` next to its errors.csv: ``errors.png`` (same stem)
    and, when ``compare`` and the run's sequence is readable, ``compare/NNN.png`` per frame
    (with the colour legend unless the run's config sets ``overlay.legend: false``)."""
    errors_csv = Path(errors_csv)
    written = [p for p in [write_error_plot(result, errors_csv.with_suffix(".png"))] if p]
    if compare:
        written += write_compare_frames(result, errors_csv.parent / COMPARE_DIR,
                                        legend=_run_legend(Path(result.run_dir)))
    return written


def _run_legend(run_dir: Path) -> bool:
    """overlay.legend as the run recorded it (default true)."""
    try:
        value = files.read_json(run_dir / "run.json")["config"]["overlay"]["legend"]
    except (BemtrackError, KeyError, TypeError):
        return True
    return value if isinstance(value, bool) else True


def write_force_plot(csv_path: Path, png_path: Path, unit: str) -> Path | None:
    """forces.png: |F| and its components against frame, one line per region, from forces.csv;
    None (logged) without matplotlib (the ``plot`` extra)."""
    plt = _pyplot()
    if plt is None:
        log.info("%s skipped: matplotlib is not installed (pip install 'bemtrack[plot]')", png_path.name)
        return None
    table = files.read_csv_columns(csv_path, ["frame", "region", "fx", "fy"])
    if not len(table["frame"]):
        return None
    frame = table["frame"].astype(float)
    fx, fy = table["fx"].astype(float), table["fy"].astype(float)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5), constrained_layout=True)
    for name in dict.fromkeys(table["region"]):
        rows = table["region"] == name
        axes[0].plot(frame[rows], np.hypot(fx[rows], fy[rows]), marker="o", label=name)
        axes[1].plot(frame[rows], fx[rows], marker=".")
        axes[2].plot(frame[rows], fy[rows], marker=".")
    for ax, title in zip(axes, (f"|F| ({unit})", f"fx ({unit})", f"fy ({unit})")):
        ax.set_xlabel("frame")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize="small")
    try:
        return _save(fig, png_path)
    finally:
        plt.close(fig)
