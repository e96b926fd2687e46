"""Pictures of a run: ``summary.png`` (:func:`write_run_summary`) and ``forces.png``
(:func:`write_force_plot`), and for ``bemtrack evaluate`` ``compare/NNN.png``
(:func:`write_compare_frames`) and ``errors.png`` (:func:`write_error_plot`).

Everything is drawn from the run's own files (poses.csv, forces.csv, fiducials.csv, contour.csv,
run.json), so a resumed run draws the whole run. The two pictures every run draws are
:mod:`bemtrack_cli.chart` line charts (OpenCV, a few ms a run, no optional dependency); the
compare frames are :func:`bemtrack_cli.draw.render_overlay` images. Only evaluate's
``errors.png`` needs matplotlib (the ``plot`` extra, Agg backend); without it it is skipped
with one info line.
"""

from __future__ import annotations

import itertools
import logging
import math
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import chart, draw, files, readers
from .errors import BemtrackError
from .runs import read_run_table

log = logging.getLogger(__name__)

__all__ = ["SUMMARY_PNG", "ERRORS_PNG", "COMPARE_DIR", "write_run_summary", "write_error_plot",
           "write_compare_frames", "run_frame_reader", "write_force_plot"]

SUMMARY_PNG = "summary.png"
ERRORS_PNG = "errors.png"
COMPARE_DIR = "compare"
#: (width, height) px of summary.png and forces.png
SUMMARY_SIZE, FORCES_SIZE = (1280, 720), (1050, 300)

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


def _save(figure: chart.Chart, path: Path) -> Path:
    """Render a chart and write it as PNG, atomically (files.write_png)."""
    files.write_png(path, figure.render())
    return path


def _save_matplotlib(fig, path: Path) -> Path:
    """Write a matplotlib figure atomically (temporary file + os.replace, files.atomic_file)."""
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


def frame_points(path: Path, key: str, frame: int) -> np.ndarray:
    """(n, 2) xy of one frame of a ``frame,<key>,...,x,y`` table (contour.csv), in ``key``
    order; empty when the file or the frame is missing.

    Only that frame's lines are parsed: contour.csv holds ~1 point per pixel of outline for
    every frame (~800 lines a frame for the gripper), so reading it whole would cost more
    than drawing the picture on a long run.
    """
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except OSError:
        return np.empty((0, 2))
    header = text.split("\n", 1)[0].strip().split(",")
    if header[:1] != ["frame"] or not {key, "x", "y"} <= set(header):
        return np.empty((0, 2))
    columns = [header.index(c) for c in (key, "x", "y")]
    start = re.search(rf"^{int(frame)},", text, flags=re.MULTILINE)
    lines = []
    if start is not None:           # a frame's rows are written together: read its block
        prefix = f"{int(frame)},"
        lines = list(itertools.takewhile(lambda line: line.startswith(prefix),
                                         text[start.start():].splitlines()))
    values = np.array([_cells(line.split(","), columns) for line in lines], dtype=np.float64)
    if not len(values):
        return np.empty((0, 2))
    return values[np.argsort(values[:, 0], kind="stable"), 1:]


def _cells(cells: list[str], columns: list[int]) -> list[float]:
    """The numbers in ``columns`` of one CSV line (NaN where a cell is empty or missing)."""
    out = []
    for index in columns:
        try:
            out.append(float(cells[index]))
        except (IndexError, ValueError):
            out.append(math.nan)
    return out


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
    poses = read_run_table(run_dir, "poses")
    frame = _column(poses, "frame")
    tracked = np.isfinite(_column(poses, "x"))
    if not tracked.any():
        log.info("%s skipped: the run has no tracked frame", out_path)
        return None
    forces = read_run_table(run_dir, "forces")
    fiducials = read_run_table(run_dir, "fiducials")
    first = int(frame[tracked].min())
    outline = frame_points(run_dir / "contour.csv", "point", first)
    if read_frame is None:
        read_frame = run_frame_reader(run_dir)
    image = _first_image(read_frame, first)

    lost = _flag(poses, "lost")
    skipped = int((~tracked).sum())
    figure = chart.Chart(SUMMARY_SIZE[0], SUMMARY_SIZE[1], rows=3, columns=5, title=(
        f"{run_dir.name}: {len(frame)} frames, {int(lost.sum())} lost"
        + (f", {skipped} skipped (unreadable)" if skipped else "")))
    series = [("quality", "fit quality", 0, 0), ("cost", "cost", 0, 1),
              ("iterations", "iterations", 0, 2), ("x", "x (px)", 1, 0),
              ("y", "y (px)", 1, 1), ("rotation_deg", "rotation (deg)", 1, 2),
              ("scale", "scale", 2, 0)]
    for column, title, row, col in series:
        figure.add(_frame_panel(frame, _column(poses, column), lost, title), row, col)
    figure.add(_force_panel(forces, _force_unit(run_dir)), 2, slice(1, 3))
    figure.add(_trajectory_panel(image, first, fiducials, outline), slice(None), slice(3, 5))
    return _save(figure, out_path)


def _first_image(read_frame: FrameReader | None, label: int) -> np.ndarray | None:
    if read_frame is None:
        return None
    try:
        return read_frame(label)
    except BemtrackError as exc:
        log.info("summary.png: frame %s cannot be read (%s); trajectories drawn without it", label, exc)
        return None


def _frame_panel(frame: np.ndarray, values: np.ndarray, lost: np.ndarray, title: str) -> chart.Panel:
    """One quantity against frame; lost frames as red crosses."""
    panel = chart.Panel(title, "frame", integer_x=True)
    panel.add(frame, values)
    if lost.any():
        panel.add(frame[lost], values[lost], chart.RED, line=False, marker="x", label="lost")
        panel.legend = "best"
    return panel


def _force_unit(run_dir: Path) -> str:
    try:
        info = files.read_json(run_dir / "run.json")
        return str(info["forces"]["force_unit"])
    except (BemtrackError, KeyError, TypeError):
        return "E*px"


def _force_panel(forces: dict[str, np.ndarray] | None, unit: str) -> chart.Panel:
    """|F| per region against frame (or a note that the run has no forces.csv)."""
    panel = chart.Panel(f"resultant force |F| ({unit})", "frame", integer_x=True,
                        legend="best", legend_columns=2)
    if forces is None or not len(forces["frame"]):
        panel.note = "no forces.csv"
        return panel
    frame = _column(forces, "frame")
    magnitude = np.hypot(_column(forces, "fx"), _column(forces, "fy"))
    regions = forces["region"].astype(str)
    for k, name in enumerate(dict.fromkeys(regions)):
        rows = regions == name
        panel.add(frame[rows], magnitude[rows], _colour(k), label=name)
    return panel


def _colour(k: int) -> tuple[int, int, int]:
    return chart.PALETTE[k % len(chart.PALETTE)]


def _trajectory_panel(image: np.ndarray | None, first: int, fiducials,
                      outline: np.ndarray) -> chart.Panel:
    """Each fiducial's path (start dot, line through every frame) over the first frame and
    its contour ``outline`` ((n, 2) xy)."""
    panel = chart.Panel(f"fiducial paths (dot: first frame, square: last) over frame {first}",
                        equal_aspect=True, y_down=True)
    if len(outline):
        closed = np.vstack([outline, outline[:1]])
        panel.add(closed[:, 0], closed[:, 1], chart.GREEN, marker=None,
                  label=f"contour, frame {first}")
        panel.legend = "best"
    shown = [outline]
    if fiducials is not None and len(fiducials["frame"]):
        ids = fiducials["id"].astype(np.int64)
        order = np.lexsort((_column(fiducials, "frame"), ids))
        xs, ys = _column(fiducials, "x")[order], _column(fiducials, "y")[order]
        for k, fid in enumerate(np.unique(ids)):
            rows = ids[order] == fid
            colour = _colour(k)
            panel.add(xs[rows], ys[rows], colour, marker=None, width=2)
            panel.add(xs[rows][:1], ys[rows][:1], colour, line=False, marker="o", size=3)
            panel.add(xs[rows][-1:], ys[rows][-1:], colour, line=False, marker="s", size=3)
        shown.append(np.column_stack([xs, ys]))
    panel.xlim, panel.ylim = _view_of(np.vstack(shown), image)
    if image is not None:
        panel.image, panel.image_origin = _crop(image, panel.xlim, panel.ylim)
    return panel


def _crop(image: np.ndarray, xlim: tuple, ylim: tuple) -> tuple[np.ndarray, tuple[int, int]]:
    """The part of the frame in view, for display (BGR uint8), and the (x, y) of its first
    pixel: only what is shown is converted (the display stretch is that of the view)."""
    height, width = image.shape[:2]
    x0, y0 = max(int(math.floor(xlim[0])), 0), max(int(math.floor(ylim[0])), 0)
    x1, y1 = min(int(math.ceil(xlim[1])) + 1, width), min(int(math.ceil(ylim[1])) + 1, height)
    if x1 <= x0 or y1 <= y0:
        return draw.to_display(image), (0, 0)
    return draw.to_display(image[y0:y1, x0:x1]), (x0, y0)


def _view_of(points: np.ndarray, image: np.ndarray | None) -> tuple[tuple, tuple]:
    """Show the object, not the whole frame: its points' box plus a margin (within the
    image when there is one); (x range, y range) with y running down."""
    points = points[np.all(np.isfinite(points), axis=1)]
    if len(points):
        low, high = points.min(axis=0), points.max(axis=0)
        margin = 0.15 * max(float((high - low).max()), 10.0)
        low, high = low - margin, high + margin
        if image is not None:
            low = np.maximum(low, -0.5)
            high = np.minimum(high, np.array(image.shape[1::-1]) - 0.5)
    elif image is not None:
        low, high = np.array([-0.5, -0.5]), np.array(image.shape[1::-1]) - 0.5
    else:
        low, high = np.zeros(2), np.ones(2)
    return (float(low[0]), float(high[0])), (float(low[1]), float(high[1]))


# ----------------------------------------------------------------------------- evaluate

def write_error_plot(result, out_path: str | Path) -> Path | None:
    """``errors.png``: the per-frame errors of a :class:`bemtrack_cli.scoring.EvalResult`
    against frame (fiducial mean/max/shape, contour mean distance and Hausdorff in px; Dice,
    and with fiducial truth where the whole body sits, its turn in deg and scale − 1 in %, on
    their own axes); None when matplotlib is missing."""
    out_path = Path(out_path)
    plt = _pyplot()
    if plt is None:
        log.info("%s skipped: matplotlib is not installed (pip install 'bemtrack[plot]')", out_path.name)
        return None
    frame = np.array([row["frame"] for row in result.rows], float)
    lengths = [c for c in ("fiducial_mean_px", "fiducial_max_px", "fiducial_shape_px",
                           "contour_mean_px", "hausdorff_px") if c in result.columns]
    with_dice = "dice" in result.columns
    with_placement = "placement_turn_deg" in result.columns
    panels = 1 + with_dice + with_placement
    fig, axes = plt.subplots(1, panels, figsize=(2 + 4 * panels, 3.8), layout="constrained",
                             squeeze=False)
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
    if with_placement:
        _placement_panel(axes[0, -1], frame, result.rows)
    fig.suptitle(f"{Path(result.run_dir).name} vs truth")
    try:
        return _save_matplotlib(fig, out_path)
    finally:
        plt.close(fig)


def _placement_panel(ax, frame: np.ndarray, rows: Sequence[dict[str, Any]]) -> None:
    """The whole body's turn (deg, left axis) and scale − 1 (%, right axis) against the truth:
    what the fiducial error has beyond the shape error."""
    ax.plot(frame, _row_values(rows, "placement_turn_deg"), marker=".", color="tab:green", label="turn")
    ax.set_ylabel("turn, tracked − truth (deg)", color="tab:green")
    ax.axhline(0.0, color="0.5", lw=0.8)
    scale = ax.twinx()
    scale.plot(frame, 100 * _row_values(rows, "placement_scale"), marker=".", color="tab:orange")
    scale.set_ylabel("scale − 1 (%)", color="tab:orange")
    ax.set_title("placement of the whole body", fontsize="medium")
    ax.set_xlabel("frame")
    ax.grid(alpha=0.3)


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
    None when the table has no rows."""
    table = files.read_csv_columns(csv_path, ["frame", "region", "fx", "fy"])
    if not len(table["frame"]):
        return None
    frame = table["frame"].astype(float)
    fx, fy = table["fx"].astype(float), table["fy"].astype(float)
    figure = chart.Chart(*FORCES_SIZE, rows=1, columns=3)
    panels = [figure.add(chart.Panel(title, "frame", integer_x=True), 0, k)
              for k, title in enumerate((f"|F| ({unit})", f"fx ({unit})", f"fy ({unit})"))]
    for k, name in enumerate(dict.fromkeys(table["region"])):
        rows, colour = table["region"] == name, _colour(k)
        panels[0].add(frame[rows], np.hypot(fx[rows], fy[rows]), colour, marker="o", label=name)
        panels[1].add(frame[rows], fx[rows], colour)
        panels[2].add(frame[rows], fy[rows], colour)
    panels[0].legend = "best"
    return _save(figure, png_path)
