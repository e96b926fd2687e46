"""``bemtrack export``: a RUN_DIR for the tools people already use.

* ``napari``: a folder with ``tracks.csv`` (napari Tracks layer data: ``track_id, t, y, x``, one
  track per fiducial, or per mesh node when the run has no fiducials) and ``shapes.csv`` (napari
  Shapes layer CSV: ``index, shape-type, vertex-index, axis-0, axis-1, axis-2`` = (t, y, x), one
  polygon per frame: the deformed template points). Load them with
  ``viewer.add_tracks(np.loadtxt('tracks.csv', delimiter=',', skiprows=1))`` and
  ``viewer.open('shapes.csv', layer_type='shapes')``.
* ``imagej``: a ``RoiSet.zip`` with one polygon ROI per frame (position = frame + 1, ImageJ's
  pixel-corner coordinates), for Fiji's ROI Manager.
* ``csv``: one wide row per frame: pose, fit, every fiducial's x and y, and the forces when the
  run has ``forces.csv``.

napari and bemtrack both put pixel centres at integers; ImageJ puts them at +0.5.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from . import files
from .errors import BemtrackError, InputError
from .runs import read_run_table

__all__ = ["FORMATS", "export_run", "napari_tracks", "napari_shapes", "wide_table"]

FORMATS = ("napari", "imagej", "csv")


def _by_frame(table: dict[str, np.ndarray], order_column: str) -> list[tuple[int, np.ndarray]]:
    """(frame, (n, 2) x, y ordered by ``order_column``) for every frame, in frame order."""
    frames = table["frame"].astype(np.int64)
    out = []
    for frame in np.unique(frames):
        rows = np.flatnonzero(frames == frame)
        rows = rows[np.argsort(table[order_column][rows], kind="stable")]
        out.append((int(frame), np.column_stack([table["x"][rows], table["y"][rows]]).astype(float)))
    return out


def napari_tracks(run_dir: Path) -> tuple[np.ndarray, str]:
    """napari Tracks data ``(n, 4)`` = track_id, t, y, x, and what the tracks follow."""
    fiducials = read_run_table(run_dir, "fiducials")
    if fiducials is not None and len(fiducials["frame"]):
        table, id_column, what = fiducials, "id", "fiducials"
    else:
        table, id_column, what = read_run_table(run_dir, "nodes"), "node", "mesh nodes"
    data = np.column_stack([table[id_column], table["frame"], table["y"], table["x"]]).astype(float)
    # napari wants each track's points in time order, tracks one after the other
    order = np.lexsort((data[:, 1], data[:, 0]))
    return data[order], what


def napari_shapes(run_dir: Path) -> list[tuple[int, np.ndarray]]:
    """Per frame, the deformed template points as a (t, y, x) polygon."""
    return [(frame, np.column_stack([np.full(len(xy), frame), xy[:, 1], xy[:, 0]]))
            for frame, xy in _by_frame(read_run_table(run_dir, "contour"), "point")]


def _write_csv(path: Path, header: list[str], rows) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows([[files.fmt(v) for v in row] for row in rows])
    files.write_text(path, buffer.getvalue())


def _export_napari(run_dir: Path, out: Path) -> dict:
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: --to napari writes a folder (tracks.csv, shapes.csv); "
                         f"choose a folder for -o")
    tracks, what = napari_tracks(run_dir)
    _write_csv(out / "tracks.csv", ["track_id", "t", "y", "x"],
               [[int(r[0]), int(r[1]), r[2], r[3]] for r in tracks])
    shapes = napari_shapes(run_dir)
    rows = [[index, "polygon", vertex, int(t), y, x]
            for index, (_, polygon) in enumerate(shapes)
            for vertex, (t, y, x) in enumerate(polygon)]
    _write_csv(out / "shapes.csv", ["index", "shape-type", "vertex-index", "axis-0", "axis-1",
                                    "axis-2"], rows)
    return {"format": "napari", "files": [str(out / "tracks.csv"), str(out / "shapes.csv")],
            "tracks": int(len(np.unique(tracks[:, 0]))), "tracks_of": what, "shapes": len(shapes)}


def _export_imagej(run_dir: Path, out: Path) -> dict:
    try:
        import roifile
    except ImportError:
        raise BemtrackError("--to imagej needs roifile: pip install roifile") from None
    if out.suffix.lower() != ".zip":
        raise InputError(f"{out}: --to imagej writes a RoiSet .zip; use e.g. -o RoiSet.zip")
    rois = []
    for frame, xy in _by_frame(read_run_table(run_dir, "contour"), "point"):
        roi = roifile.ImagejRoi.frompoints(xy + files.IMAGEJ_PIXEL_OFFSET, name=f"frame {frame:04d}",
                                           position=frame, t=frame)
        roi.roitype = roifile.ROI_TYPE.POLYGON
        rois.append(roi)
    if not rois:
        raise InputError(f"{run_dir}: contour.csv has no frames to export")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.unlink(missing_ok=True)
    roifile.roiwrite(str(tmp), rois)
    tmp.replace(out)
    return {"format": "imagej", "files": [str(out)], "rois": len(rois)}


def wide_table(run_dir: Path) -> tuple[list[str], list[list]]:
    """One row per frame of poses.csv, with fiducial x/y and force columns appended."""
    poses = read_run_table(run_dir, "poses")
    pose_columns = [c for c in ("frame", "x", "y", "rotation_deg", "scale", "cost", "iterations",
                                "converged", "lost", "quality", "body_rotation_deg") if c in poses]
    header = list(pose_columns)
    extra: dict[int, dict[str, float]] = {}
    fiducials = read_run_table(run_dir, "fiducials")
    if fiducials is not None:
        ids = np.unique(fiducials["id"]).astype(int)
        header += [f"fiducial{i}_{axis}" for i in ids for axis in ("x", "y")]
        for frame, fid, x, y in zip(fiducials["frame"], fiducials["id"], fiducials["x"], fiducials["y"]):
            extra.setdefault(int(frame), {}).update({f"fiducial{int(fid)}_x": x, f"fiducial{int(fid)}_y": y})
    forces = read_run_table(run_dir, "forces")
    if forces is not None:
        regions = list(dict.fromkeys(str(r) for r in forces["region"]))
        header += [f"{r}_{q}" for r in regions for q in ("fx", "fy", "moment")]
        for k, frame in enumerate(forces["frame"]):
            region = str(forces["region"][k])
            extra.setdefault(int(frame), {}).update(
                {f"{region}_{q}": forces[q][k] for q in ("fx", "fy", "moment")})
    rows = []
    for k, frame in enumerate(poses["frame"]):
        cells = extra.get(int(frame), {})
        rows.append([poses[c][k] for c in pose_columns] + [cells.get(c) for c in header[len(pose_columns):]])
    return header, rows


def export_run(run_dir: str | Path, to: str, out: str | Path) -> dict:
    """Write RUN_DIR in format ``to`` (``napari`` | ``imagej`` | ``csv``) at ``out``; ``out`` of
    ``'-'`` writes the csv format to stdout (the text is returned in ``'text'``)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: no such run folder")
    if to not in FORMATS:
        raise BemtrackError(f"--to {to}: unknown format; choose one of {', '.join(FORMATS)}")
    if str(out) == "-":
        if to != "csv":
            raise BemtrackError(f"-o -: --to {to} writes files, not text; give a "
                                f"{'folder' if to == 'napari' else 'RoiSet.zip path'} for -o")
        header, rows = wide_table(run_dir)
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(header)
        writer.writerows([[files.fmt(v) for v in row] for row in rows])
        return {"format": "csv", "files": [], "rows": len(rows), "text": buffer.getvalue()}
    out = Path(out)
    if to == "napari":
        return _export_napari(run_dir, out)
    if to == "imagej":
        return _export_imagej(run_dir, out)
    if out.is_dir():
        raise InputError(f"{out}: is a folder; --to csv writes one file, e.g. -o {out / 'run.csv'}")
    header, rows = wide_table(run_dir)
    _write_csv(out, header, rows)
    return {"format": "csv", "files": [str(out)], "rows": len(rows), "columns": len(header)}
