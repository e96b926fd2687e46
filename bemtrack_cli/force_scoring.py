"""Forces of a run (forces.csv) against the truth loads of a synthetic set (truth.json ``loads``).

A truth region (``contact``, ``support``: vertex ranges) is matched with the run's region of the
same single range (run.json ``forces.regions``); every other run region is unloaded in the truth
(the rest of the boundary is traction-free). Per frame: the relative error of the resultant
force ``|F − F_true| / |F_true|`` for each matched region, and the largest unloaded resultant as a
fraction of the peak applied load. Forces are compared in units of E·px (run.json records the
factor to the units of forces.csv).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError
from .files import read_csv_columns, read_json

__all__ = ["truth_loads", "score_forces"]

PEAK_SHARE = 0.25   # frames with at least this share of the peak load count for the "loaded" max


def truth_loads(truth_path: Path) -> dict | None:
    """The ``loads`` entry of the truth.json next to a truth file or in a truth folder, or None."""
    folder = truth_path if truth_path.is_dir() else truth_path.parent
    path = folder / "truth.json"
    if not path.is_file():
        return None
    loads = read_json(path).get("loads")
    return loads if isinstance(loads, dict) and loads.get("frames") else None


def _run_forces(run_dir: Path) -> tuple[dict[tuple[int, str], np.ndarray], dict[str, list], float]:
    info = read_json(run_dir / "run.json") if (run_dir / "run.json").is_file() else {}
    described = info.get("forces")
    if not isinstance(described, dict) or not (run_dir / "forces.csv").is_file():
        raise InputError(f"{run_dir}: no forces.csv / run.json forces entry; re-run `bemtrack track`")
    table = read_csv_columns(run_dir / "forces.csv", ["frame", "region", "fx", "fy"])
    factor = float(described.get("force_per_E_px", 1.0))
    values = {(int(float(f)), str(r)): np.array([float(x), float(y)]) / factor
              for f, r, x, y in zip(table["frame"], table["region"], table["fx"], table["fy"])}
    return values, described["regions"], factor


def score_forces(run_dir: Path, loads: dict, selected,
                 rows: list[dict[str, Any]]) -> tuple[list[str], dict]:
    """Add per-frame force columns to ``rows``; return (new columns, summary entries)."""
    values, regions, _ = _run_forces(run_dir)
    by_range = {tuple(ranges[0]): name for name, ranges in regions.items() if len(ranges) == 1}
    truth_by_frame = {int(f["frame"]): f for f in loads["frames"]}
    matched = {name: by_range.get(tuple(pair)) for name, pair in loads["regions"].items()}
    unloaded = [name for name in regions if name not in matched.values()]
    peak = max(np.hypot(f["contact"]["fx"], f["contact"]["fy"]) for f in loads["frames"])
    columns = [f"force_error_{name}" for name, run_name in matched.items() if run_name]
    columns.append("force_unloaded_frac")
    for row in rows:
        truth = truth_by_frame.get(row["frame"])
        if truth is None:
            continue
        for name, run_name in matched.items():
            if run_name and (row["frame"], run_name) in values:
                true = np.array([truth[name]["fx"], truth[name]["fy"]])
                size = np.linalg.norm(true)
                error = np.linalg.norm(values[row["frame"], run_name] - true)
                row[f"force_error_{name}"] = float(error / size) if size > 0 else float("nan")
        free = [np.linalg.norm(values[row["frame"], r]) for r in unloaded if (row["frame"], r) in values]
        row["force_unloaded_frac"] = float(max(free) / peak) if free and peak > 0 else float("nan")
    summary: dict[str, Any] = {}
    last = rows[-1] if rows else {}
    loaded_frames = [row for row in rows if row["frame"] in truth_by_frame and np.hypot(
        truth_by_frame[row["frame"]]["contact"]["fx"], truth_by_frame[row["frame"]]["contact"]["fy"])
        >= PEAK_SHARE * peak]
    for name, run_name in matched.items():
        key = f"force_error_{name}"
        if run_name is None:
            continue
        summary[f"{key}_last"] = last.get(key, float("nan"))
        errors = [row.get(key, float("nan")) for row in loaded_frames]
        summary[f"{key}_loaded_max"] = float(np.max(errors)) if errors else float("nan")
    fracs = [row["force_unloaded_frac"] for row in rows if "force_unloaded_frac" in row]
    summary["force_unloaded_max_frac"] = float(np.nanmax(fracs)) if fracs and not np.all(np.isnan(fracs)) \
        else float("nan")
    summary["force_regions_matched"] = {name: run_name for name, run_name in matched.items()}
    return columns, summary
