"""The one place that opens files: frames, artifacts, CSV, overlays, point lists."""

from __future__ import annotations

import csv
import logging
from pathlib import Path

import numpy as np

from .errors import InputError

log = logging.getLogger(__name__)


def read_points_file(path: str | Path) -> np.ndarray:
    """Read a point list as an ``(n, 2)`` float array of ``(x, y)``.

    Accepts CSV with an optional ``x,y`` header (extra columns ignored when a header names
    ``x`` and ``y``) and whitespace-separated ``x y`` lines (the Sunnybrook expert contours).
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"{path}: cannot read point file ({exc.strerror or exc})") from None
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise InputError(f"{path}: no points in file (expected lines of 'x,y' or 'x y')")
    if "," in lines[0]:
        rows = list(csv.reader(lines))
        header = [c.strip().lower() for c in rows[0]]
        if "x" in header and "y" in header:
            ix, iy = header.index("x"), header.index("y")
            rows = rows[1:]
        else:
            ix, iy = 0, 1
        fields = [(r[ix], r[iy]) if len(r) > max(ix, iy) else None for r in rows]
    else:
        fields = [tuple(ln.split()[:2]) if len(ln.split()) >= 2 else None for ln in lines]
    points = []
    for lineno, pair in enumerate(fields, start=1):
        try:
            if pair is None:
                raise ValueError
            points.append((float(pair[0]), float(pair[1])))
        except ValueError:
            raise InputError(f"{path}: point {lineno} is not two numbers "
                             f"(expected 'x,y' or 'x y')") from None
    return np.asarray(points, dtype=np.float64).reshape(-1, 2)
