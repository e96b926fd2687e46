"""Line charts as BGR arrays, drawn with OpenCV: the panels of ``summary.png`` and ``forces.png``.

Every run draws these two pictures, so their cost is paid per row of a batch. Through
matplotlib they took 0.6-1.0 s a run together (figures of ten and three axes: tick objects,
text layout, constrained layout) and ~0.5 s to import per worker process, several times the
tracking of an 8-frame run; drawn here they take ~35 ms of CPU, most of it PNG encoding
(benchmarks/bench_batch.py reports it), and need no optional dependency.

A :class:`Chart` is a title and panels placed on a grid; a :class:`Panel` holds its
:class:`Series` (lines and markers in data coordinates), optional background image and
legend, and draws its own frame, grid, nice ticks with labels, title and x label.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from .draw import SHIFT, fixed_point

__all__ = ["PALETTE", "Series", "Panel", "Chart", "nice_ticks", "tick_labels"]

#: matplotlib's "tab10" colours, BGR, so the pictures keep the colours users know
PALETTE = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148),
           (75, 86, 140), (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23)]
RED = PALETTE[3]
BLUE = PALETTE[0]
GREEN = PALETTE[2]

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_TICK_SCALE, _TITLE_SCALE, _SUPTITLE_SCALE = 0.4, 0.47, 0.6
_WHITE, _BLACK, _GRID, _LEGEND_EDGE = (255, 255, 255), (0, 0, 0), (225, 225, 225), (200, 200, 200)
_TICK_LENGTH = 4


@dataclass
class Series:
    """One line and/or set of markers in data coordinates (NaN breaks the line).

    ``marker``: None, ``"."`` (small dot), ``"o"`` (disc), ``"s"`` (open square) or ``"x"``.
    """

    x: np.ndarray
    y: np.ndarray
    colour: tuple[int, int, int] = BLUE
    line: bool = True
    marker: str | None = "."
    width: int = 1
    size: int = 3                    # marker radius (px)
    label: str | None = None

    def __post_init__(self):
        self.x = np.asarray(self.x, dtype=np.float64).ravel()
        self.y = np.asarray(self.y, dtype=np.float64).ravel()


@dataclass
class Panel:
    """One axes: series, an optional background image, limits, ticks, legend and labels.

    ``xlim``/``ylim`` default to the finite data plus 5 % on each side. ``image`` (BGR uint8,
    pixel centres at integer coordinates) is drawn under the series; with ``equal_aspect`` one
    data unit is as long on both axes, and ``y_down`` puts the y axis the way image rows go.
    ``note`` replaces the axes with a centred text (e.g. "no forces.csv").
    """

    title: str = ""
    xlabel: str = ""
    series: list[Series] = field(default_factory=list)
    image: np.ndarray | None = None
    image_origin: tuple[int, int] = (0, 0)   # data (x, y) of the image's first pixel
    xlim: tuple[float, float] | None = None
    ylim: tuple[float, float] | None = None
    integer_x: bool = False
    equal_aspect: bool = False
    y_down: bool = False
    legend: str | None = None        # "upper left", ..., "lower right", or "best"
    legend_columns: int = 1
    note: str | None = None

    def add(self, *args, **kwargs) -> Series:
        """Append a :class:`Series` (same arguments) and return it."""
        self.series.append(Series(*args, **kwargs))
        return self.series[-1]

    def limits(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """(x low, x high), (y low, y high) of the view."""
        return (self.xlim or _data_range([s.x for s in self.series]),
                self.ylim or _data_range([s.y for s in self.series]))

    def draw(self, canvas: np.ndarray, box: tuple[int, int, int, int]) -> None:
        """Draw into ``canvas`` inside ``box`` = (left, top, right, bottom) px, labels included."""
        left, top, right, bottom = box
        title_h = _text_height(_TITLE_SCALE) + 8
        if self.note is not None:
            _put_centred(canvas, self.title, (left + right) // 2, top + title_h - 6, _TITLE_SCALE)
            _put_centred(canvas, self.note, (left + right) // 2, (top + bottom) // 2, _TITLE_SCALE)
            return
        (x0, x1), (y0, y1) = self.limits()
        xticks, yticks = nice_ticks(x0, x1, integer=self.integer_x), nice_ticks(y0, y1)
        xtext, ytext = tick_labels(xticks), tick_labels(yticks)
        label_h = _text_height(_TICK_SCALE)
        margin_left = max((_text_width(t, _TICK_SCALE) for t in ytext), default=0) + 10
        margin_bottom = label_h + 10 + (label_h + 8 if self.xlabel else 0)
        area = (left + margin_left, top + title_h, right - 4, bottom - margin_bottom)
        if self.equal_aspect:
            area = _equal_aspect(area, (x1 - x0) / (y1 - y0))
        ax_left, ax_top, ax_right, ax_bottom = area
        width, height = ax_right - ax_left, ax_bottom - ax_top
        _put_centred(canvas, self.title, (ax_left + ax_right) // 2, ax_top - 7, _TITLE_SCALE)
        if width < 10 or height < 10:
            return
        to_px = _Mapping(x0, x1, y0, y1, width, height, self.y_down)
        plot = self._plot_area(to_px, width, height, xticks, yticks)
        canvas[ax_top:ax_bottom, ax_left:ax_right] = plot
        cv2.rectangle(canvas, (ax_left - 1, ax_top - 1), (ax_right, ax_bottom), _BLACK, 1)
        for value, text in zip(xticks, xtext):
            u = ax_left + int(round(to_px.u(value)))
            cv2.line(canvas, (u, ax_bottom), (u, ax_bottom + _TICK_LENGTH), _BLACK, 1)
            _put_centred(canvas, text, u, ax_bottom + _TICK_LENGTH + 3 + label_h, _TICK_SCALE)
        for value, text in zip(yticks, ytext):
            v = ax_top + int(round(to_px.v(value)))
            cv2.line(canvas, (ax_left - 1 - _TICK_LENGTH, v), (ax_left - 1, v), _BLACK, 1)
            _put(canvas, text, (ax_left - _TICK_LENGTH - 4 - _text_width(text, _TICK_SCALE),
                                v + label_h // 2), _TICK_SCALE)
        if self.xlabel:
            _put_centred(canvas, self.xlabel, (ax_left + ax_right) // 2, bottom - 4, _TICK_SCALE)

    def _plot_area(self, to_px: _Mapping, width: int, height: int, xticks, yticks) -> np.ndarray:
        """The inside of the axes: background or image, grid, series, legend."""
        if self.image is not None:
            plot = to_px.warp(self.image, self.image_origin)
        else:
            plot = np.full((height, width, 3), 255, np.uint8)
            for u in to_px.u(xticks):
                cv2.line(plot, (int(round(u)), 0), (int(round(u)), height), _GRID, 1)
            for v in to_px.v(yticks):
                cv2.line(plot, (0, int(round(v))), (width, int(round(v))), _GRID, 1)
        for series in self.series:
            _draw_series(plot, series, to_px)
        if self.legend:
            points = [_along(to_px.u(s.x), to_px.v(s.y), s.line) for s in self.series]
            _draw_legend(plot, [s for s in self.series if s.label], self.legend,
                         self.legend_columns, np.concatenate(points) if points else None)
        return plot


@dataclass
class Chart:
    """A figure: a title over panels placed on a ``rows`` x ``columns`` grid of cells."""

    width: int
    height: int
    rows: int
    columns: int
    title: str = ""
    cells: list[tuple[Panel, tuple[int, int, int, int]]] = field(default_factory=list)

    @property
    def panels(self) -> list[Panel]:
        """The panels in the order they were added."""
        return [panel for panel, _ in self.cells]

    def add(self, panel: Panel, row: int | slice, column: int | slice) -> Panel:
        """Place ``panel`` over the grid cells ``row`` x ``column`` (ints or slices)."""
        rows = range(self.rows)[row] if isinstance(row, slice) else range(row, row + 1)
        columns = (range(self.columns)[column] if isinstance(column, slice)
                   else range(column, column + 1))
        self.cells.append((panel, (rows.start, columns.start, rows.stop, columns.stop)))
        return panel

    def render(self) -> np.ndarray:
        """The picture, BGR uint8 (height, width, 3)."""
        canvas = np.full((self.height, self.width, 3), 255, np.uint8)
        top = 8
        if self.title:
            top += _text_height(_SUPTITLE_SCALE) + 12
            _put_centred(canvas, self.title, self.width // 2, top - 8, _SUPTITLE_SCALE)
        cell_w, cell_h = (self.width - 8) / self.columns, (self.height - top - 4) / self.rows
        for panel, (r0, c0, r1, c1) in self.cells:
            box = (int(4 + c0 * cell_w) + 6, int(top + r0 * cell_h),
                   int(4 + c1 * cell_w) - 10, int(top + r1 * cell_h) - 10)
            panel.draw(canvas, box)
        return canvas


# ----------------------------------------------------------------------------- ticks

def nice_ticks(low: float, high: float, target: int = 6, integer: bool = False) -> np.ndarray:
    """Round tick values inside [low, high]: the step of 1, 2, 2.5 or 5 times a power of ten
    whose number of ticks is nearest ``target`` (the larger step on a tie; whole numbers with
    ``integer``)."""
    span = high - low
    if not (math.isfinite(span) and span > 0):
        return np.array([low]) if math.isfinite(low) else np.empty(0)
    power = 10.0 ** math.floor(math.log10(span / max(target, 1)))
    steps = [m * p for p in (power / 10, power, power * 10) for m in (1.0, 2.0, 2.5, 5.0)]
    if integer:
        steps = sorted({max(1.0, round(step)) for step in steps})
    best = min(reversed(steps), key=lambda step: abs(len(_ticks(low, high, step)) - target))
    return _ticks(low, high, best)


def _ticks(low: float, high: float, step: float) -> np.ndarray:
    first = math.ceil(low / step - 1e-9)
    count = math.floor(high / step + 1e-9) - first + 1
    return (first + np.arange(max(count, 0))) * step


def tick_labels(ticks: Sequence[float]) -> list[str]:
    """Labels with as many decimals as the step needs (scientific notation for very large or
    small values), so neighbouring labels always differ."""
    ticks = np.asarray(ticks, dtype=np.float64) + 0.0       # + 0.0: no "-0" label
    if not len(ticks):
        return []
    step = float(np.min(np.diff(ticks))) if len(ticks) > 1 else abs(float(ticks[0])) or 1.0
    biggest = float(np.max(np.abs(ticks)))
    if biggest >= 1e5 or 0 < biggest < 1e-3:
        digits = max(0, math.floor(math.log10(biggest)) - math.floor(math.log10(step) + 1e-9) + 1)
        return [f"{value:.{digits}e}" for value in ticks]
    decimals = max(0, -math.floor(math.log10(step) + 1e-9))
    if decimals and not np.allclose(np.round(ticks, decimals), ticks, rtol=0, atol=step * 1e-6):
        decimals += 1                            # a 2.5 step: one more digit
    return [f"{value:.{decimals}f}" for value in ticks]


def _data_range(columns: Sequence[np.ndarray]) -> tuple[float, float]:
    """Finite min and max of the data with a 5 % margin each side (a unit span when flat)."""
    finite = [c[np.isfinite(c)] for c in columns]
    values = np.concatenate(finite) if finite else np.empty(0)
    if not values.size:
        return 0.0, 1.0
    low, high = float(values.min()), float(values.max())
    if high - low <= 1e-12 * max(1.0, abs(low)):
        pad = max(abs(low) * 0.05, 0.5) if low else 0.5
        return low - pad, high + pad
    pad = 0.05 * (high - low)
    return low - pad, high + pad


# ----------------------------------------------------------------------------- drawing

class _Mapping:
    """Data coordinates → pixel coordinates inside the axes (cv2's: pixel centres on integers)."""

    def __init__(self, x0, x1, y0, y1, width, height, y_down):
        self.width, self.height = width, height
        self.sx = width / (x1 - x0)
        # v = a + b y: y down (image rows) from y0 at the top, else y1 at the top
        self.b = height / (y1 - y0) * (1 if y_down else -1)
        self.a = -y0 * self.b if y_down else y1 * -self.b
        self.x0 = x0

    def u(self, x):
        return (np.asarray(x, dtype=np.float64) - self.x0) * self.sx - 0.5

    def v(self, y):
        return self.a + self.b * np.asarray(y, dtype=np.float64) - 0.5

    def warp(self, image: np.ndarray, origin: tuple[int, int] = (0, 0)) -> np.ndarray:
        """The view of an image (pixel (row i, column j) centred on data (origin x + j,
        origin y + i)), white where the view goes past it."""
        matrix = np.array([[self.sx, 0.0, float(self.u(origin[0]))],
                           [0.0, self.b, float(self.v(origin[1]))]])
        return cv2.warpAffine(np.ascontiguousarray(image), matrix, (self.width, self.height),
                              flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=_WHITE)


def _finite_runs(ok: np.ndarray) -> list[slice]:
    """Slices of consecutive True values (a line breaks at NaN, as in matplotlib)."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
    return [slice(a, b) for a, b in zip(edges[::2], edges[1::2])]


def _draw_series(plot: np.ndarray, series: Series, to_px: _Mapping) -> None:
    u, v = to_px.u(series.x), to_px.v(series.y)
    ok = np.isfinite(u) & np.isfinite(v) & (np.abs(u) < 1e5) & (np.abs(v) < 1e5)
    if series.line:
        runs = [fixed_point(np.column_stack([u[run], v[run]])) for run in _finite_runs(ok) if run.stop - run.start > 1]
        if runs:
            cv2.polylines(plot, runs, False, series.colour, series.width, cv2.LINE_AA, SHIFT)
    if series.marker:
        for point in fixed_point(np.column_stack([u[ok], v[ok]])):
            _draw_marker(plot, point, series.marker, series.size, series.colour)


def _draw_marker(plot: np.ndarray, point: np.ndarray, marker: str, size: int, colour) -> None:
    one = 1 << SHIFT
    centre = (int(point[0]), int(point[1]))
    if marker == ".":
        cv2.circle(plot, centre, max(size - 1, 1) * one, colour, -1, cv2.LINE_AA, SHIFT)
    elif marker == "o":
        cv2.circle(plot, centre, size * one, colour, -1, cv2.LINE_AA, SHIFT)
    elif marker == "s":
        corner = np.array([size * one, size * one])
        cv2.rectangle(plot, tuple(map(int, point - corner)), tuple(map(int, point + corner)),
                      colour, 1, cv2.LINE_AA, SHIFT)
    elif marker == "x":
        for dx, dy in ((1, 1), (1, -1)):
            offset = np.array([dx, dy]) * size * one
            cv2.line(plot, tuple(map(int, point - offset)), tuple(map(int, point + offset)),
                     colour, 2, cv2.LINE_AA, SHIFT)
    else:
        raise ValueError(f"unknown marker {marker!r}")


_CORNERS = ("upper right", "upper left", "lower left", "lower right")


def _draw_legend(plot: np.ndarray, entries: list[Series], where: str, columns: int,
                 points: np.ndarray | None = None) -> None:
    """A white box of (line sample, marker, label) entries in one corner of the axes; "best":
    the corner whose box covers the fewest of ``points`` (pixel coordinates of the data)."""
    if not entries:
        return
    if where == "best":
        where = min(_CORNERS, key=lambda corner: _covered(
            _legend_box(plot.shape, entries, corner, columns), points))
    x0, y0, box_w, box_h, rows, column_w, row_h = _legend_box(plot.shape, entries, where, columns)
    text_h, sample, pad = _text_height(_TICK_SCALE), 22, 6
    cv2.rectangle(plot, (x0, y0), (x0 + box_w, y0 + box_h), _WHITE, -1)
    cv2.rectangle(plot, (x0, y0), (x0 + box_w, y0 + box_h), _LEGEND_EDGE, 1)
    for k, entry in enumerate(entries):
        column, row = divmod(k, rows)            # fill down each column, as matplotlib does
        left, middle = x0 + pad + column * column_w, y0 + pad + row * row_h + row_h // 2 - 2
        if entry.line:
            cv2.line(plot, (left, middle), (left + sample, middle), entry.colour, entry.width,
                     cv2.LINE_AA)
        if entry.marker:
            _draw_marker(plot, np.array([left + sample // 2, middle]) * (1 << SHIFT),
                         entry.marker, entry.size, entry.colour)
        _put(plot, entry.label, (left + sample + 6, middle + text_h // 2), _TICK_SCALE)


def _along(u: np.ndarray, v: np.ndarray, line: bool, per_segment: int = 8) -> np.ndarray:
    """The points of a series, and of a line also ``per_segment`` points along each segment."""
    if not line or len(u) < 2:
        return np.column_stack([u, v])
    t = np.linspace(0, len(u) - 1, (len(u) - 1) * per_segment + 1)
    index = np.arange(len(u))
    return np.column_stack([np.interp(t, index, u), np.interp(t, index, v)])


def _covered(box: tuple, points: np.ndarray | None) -> int:
    """How many points fall inside the legend box (x0, y0, width, height, ...)."""
    if points is None or not len(points):
        return 0
    x0, y0, width, height = box[:4]
    u, v = points[:, 0], points[:, 1]
    return int(np.sum((u >= x0) & (u <= x0 + width) & (v >= y0) & (v <= y0 + height)))


def _legend_box(shape: tuple, entries: list[Series], where: str, columns: int) -> tuple:
    """(x0, y0, width, height, rows, column width, row height) of the legend box in ``where``."""
    columns = max(1, min(columns, len(entries)))
    rows = math.ceil(len(entries) / columns)
    text_h, sample, pad = _text_height(_TICK_SCALE), 22, 6
    column_w = sample + 6 + max(_text_width(s.label, _TICK_SCALE) for s in entries) + pad
    row_h = text_h + 8
    box_w, box_h = columns * column_w + pad, rows * row_h + pad
    height, width = shape[:2]
    x0 = pad if "left" in where else width - box_w - pad
    y0 = pad if "upper" in where else height - box_h - pad
    return x0, y0, box_w, box_h, rows, column_w, row_h


def _equal_aspect(area: tuple[int, int, int, int], ratio: float) -> tuple[int, int, int, int]:
    """The largest box of width/height ``ratio`` centred in ``area``."""
    left, top, right, bottom = area
    width, height = right - left, bottom - top
    if width / max(height, 1) > ratio:
        new_width = int(round(height * ratio))
        left += (width - new_width) // 2
        return left, top, left + new_width, bottom
    new_height = int(round(width / ratio))
    top += (height - new_height) // 2
    return left, top, right, top + new_height


def _text_width(text: str, scale: float) -> int:
    return cv2.getTextSize(text, _FONT, scale, 1)[0][0]


def _text_height(scale: float) -> int:
    return cv2.getTextSize("0", _FONT, scale, 1)[0][1]


def _put(canvas: np.ndarray, text: str, origin: tuple[int, int], scale: float) -> None:
    """Text with its baseline's left end at ``origin``."""
    cv2.putText(canvas, text, (int(origin[0]), int(origin[1])), _FONT, scale, _BLACK, 1,
                cv2.LINE_AA)


def _put_centred(canvas: np.ndarray, text: str, centre_x: int, baseline: int, scale: float) -> None:
    if text:
        _put(canvas, text, (centre_x - _text_width(text, scale) // 2, baseline), scale)
