"""Drawing: overlays of a tracked frame (contour, nodes, fiducials, traction arrows, edges) and
the mesh preview, and the palette the overlays are written in. Arrays in, BGR uint8 arrays (or
palette indices) out; writing them is :mod:`bemtrack_cli.files`.
"""

from __future__ import annotations

import functools
import logging

import cv2
import numpy as np

log = logging.getLogger(__name__)


# BGR colours picked to stay readable on grey images (bright, saturated, mutually distinct).
COLOURS = {
    "edge": (255, 160, 0),        # kept edge pixels: azure
    "rejected": (80, 80, 255),    # rejected edge pixels: light red
    "contour": (0, 255, 0),       # tracked contour: green
    "node": (0, 255, 255),        # mesh nodes: yellow (element end nodes drawn larger)
    "fiducial": (255, 0, 255),    # tracked fiducials: magenta crosses
    "truth": (255, 255, 0),       # ground truth points: cyan circles
    "arrow": (0, 165, 255),       # traction / displacement arrows: orange
    "label_box": (32, 32, 32),    # label background: near black, white text
    "lost": (0, 0, 255),          # LOST tag: white text on red
}


SHIFT = 4                         # cv2 fractional bits: drawing precision 1/16 px


_SUBPIXEL = 1 << SHIFT


def to_display(image: np.ndarray) -> np.ndarray:
    """Grey or BGR image of any dtype → BGR uint8.  uint8 is shown as is; other data are
    stretched between their 0.5th and 99.5th percentiles (robust to hot pixels)."""
    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        arr = _stretched(arr)
    if arr.ndim == 2:
        return cv2.cvtColor(arr, cv2.COLOR_GRAY2BGR)
    if arr.ndim == 3 and arr.shape[2] == 4:
        return np.ascontiguousarray(arr[:, :, :3])
    if arr.ndim == 3 and arr.shape[2] == 3:
        return arr.copy()
    raise ValueError(f"cannot display an image of shape {arr.shape}")


#: The non-uint8 dtypes OpenCV's arithmetic takes as they are (others go through float64).
_CV2_DTYPES = tuple(np.dtype(t) for t in (np.int8, np.uint16, np.int16, np.int32, np.float32,
                                          np.float64))


def _stretched(arr: np.ndarray) -> np.ndarray:
    """Non-uint8 data → uint8, [low, high] (:func:`_display_range`) mapped onto [0, 255].

    convertScaleAbs' saturate-and-round (half to even, like np.round) is the conversion: above
    ``high`` it saturates at 255 by itself; below ``low`` its |.| would fold a value back up, so
    those pixels (and NaN, shown as ``low``) are set to 0 after. No float copy of the frame is
    made: ~1 ms for a 640×480 float64 frame, percentiles included, against ~2 ms with clip +
    nan_to_num; the same bytes."""
    low, high = _display_range(arr)
    if arr.dtype not in _CV2_DTYPES:
        arr = arr.astype(np.float64)
    arr = np.ascontiguousarray(arr)
    shown = cv2.convertScaleAbs(arr, alpha=255.0 / (high - low), beta=-low * 255.0 / (high - low))
    below = cv2.compare(arr, low, cv2.CMP_LT)             # 255 where below low, else 0
    if arr.dtype.kind == "f":
        below |= cv2.compare(arr, arr, cv2.CMP_NE)        # NaN: the one value unequal to itself
    return cv2.subtract(shown, below)                     # saturates to 0 where marked


#: Pixels above which the display range comes from a regular subsample (every k-th row and
#: column): percentiles of 300 000 values cost ~5 ms an overlay, of ~20 000 a tenth of that, and
#: a stretch for display does not need the exact 0.5th percentile.
_RANGE_SAMPLES = 20_000


def _display_range(arr: np.ndarray) -> tuple[float, float]:
    """The 0.5th and 99.5th percentiles of the finite values (of a regular subsample of large
    frames); (low, low + 1) when they coincide, (0, 1) when nothing is finite."""
    step = max(1, int(np.sqrt(arr.size / _RANGE_SAMPLES))) if arr.ndim >= 2 else 1
    sample = arr[::step, ::step] if arr.ndim >= 2 else arr
    finite = (sample[np.isfinite(sample)] if np.issubdtype(sample.dtype, np.floating)
              else sample.ravel())
    if not finite.size:
        return 0.0, 1.0
    low, high = (float(v) for v in np.percentile(finite, [0.5, 99.5]))
    return low, (high if high > low else low + 1.0)


def _finite_points(points: np.ndarray | None) -> np.ndarray:
    if points is None:
        return np.empty((0, 2))
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return pts[np.all(np.isfinite(pts), axis=1)]


def fixed_point(points: np.ndarray, scale: float = 1) -> np.ndarray:
    """Pixel-centre coordinates → cv2 fixed-point coordinates at ``scale`` (nearest upscaling
    puts the centre of source pixel x at scale*x + (scale-1)/2)."""
    return np.round((points * scale + (scale - 1) / 2) * _SUBPIXEL).astype(np.int32)


def _paint_pixels(canvas: np.ndarray, points: np.ndarray | None, colour) -> None:
    pts = _finite_points(points)
    if not len(pts):
        return
    cols, rows = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
    inside = (rows >= 0) & (rows < canvas.shape[0]) & (cols >= 0) & (cols < canvas.shape[1])
    canvas[rows[inside], cols[inside]] = colour


def _draw_cross(canvas, centre, half: int, colour) -> None:
    x, y = int(centre[0]), int(centre[1])
    d = half * _SUBPIXEL
    cv2.line(canvas, (x - d, y), (x + d, y), colour, 1, cv2.LINE_AA, SHIFT)
    cv2.line(canvas, (x, y - d), (x, y + d), colour, 1, cv2.LINE_AA, SHIFT)


def _draw_tag(canvas, text: str, corner: str, box_colour, font_scale: float) -> None:
    font, thickness = cv2.FONT_HERSHEY_SIMPLEX, 1
    (w, h), baseline = cv2.getTextSize(text, font, font_scale, thickness)
    pad = 3
    if corner == "left":
        x0 = 0
    else:
        x0 = max(canvas.shape[1] - w - 2 * pad, 0)
    cv2.rectangle(canvas, (x0, 0), (x0 + w + 2 * pad, h + baseline + 2 * pad), box_colour, -1)
    cv2.putText(canvas, text, (x0 + pad, h + pad), font, font_scale, (255, 255, 255),
                thickness, cv2.LINE_AA)


def render_overlay(image: np.ndarray, *, contour_xy=None, nodes_xy=None, element_ends=None,
                   fiducials_xy=None, truth_xy=None, arrows_from=None, arrows_vec=None,
                   edges_xy=None, rejected_xy=None, label: str = "", lost: bool = False,
                   scale: int = 1, truth_contour_xy=None, legend: bool = False) -> np.ndarray:
    """Draw a tracking result on a frame; returns a BGR uint8 image (shape × ``scale``).

    Colours (BGR, see ``COLOURS``): kept edges azure and rejected edges light red (single
    pixels, under everything else); contour green (closed, anti-aliased, 1/16 px precision);
    mesh nodes yellow, element end nodes (``element_ends`` mask) larger; fiducials magenta
    crosses; truth cyan circles; arrows (``arrows_from`` + ``arrows_vec``, in px) orange;
    ``label`` white on a dark box top-left; ``lost`` adds a white-on-red "LOST" tag top-right.
    ``scale`` > 1 enlarges small frames (nearest neighbour) so marks stay legible.
    ``truth_contour_xy`` is drawn as a closed cyan line (under the tracked contour).
    ``legend`` adds a box in the bottom-right corner naming the colour of each kind of mark
    that was given (:func:`draw_legend`); nothing outside that box changes.
    Points are ``(x, y)`` with (0, 0) at the centre of the top-left pixel; NaN points are
    skipped.
    """
    canvas = to_display(image)
    _paint_pixels(canvas, edges_xy, COLOURS["edge"])
    _paint_pixels(canvas, rejected_xy, COLOURS["rejected"])
    scale = max(int(scale), 1)
    if scale > 1:
        canvas = cv2.resize(canvas, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    mark = max(2, round(min(canvas.shape[:2]) / 200))  # marker size grows with the image

    truth_contour = _finite_points(truth_contour_xy)
    if len(truth_contour) >= 2:
        cv2.polylines(canvas, [fixed_point(truth_contour, scale)], True, COLOURS["truth"], 1,
                      cv2.LINE_AA, SHIFT)
    contour = _finite_points(contour_xy)
    if len(contour) >= 2:
        cv2.polylines(canvas, [fixed_point(contour, scale)], True, COLOURS["contour"], 1,
                      cv2.LINE_AA, SHIFT)
    if arrows_from is not None and arrows_vec is not None:
        starts = np.asarray(arrows_from, float).reshape(-1, 2)
        ends = starts + np.asarray(arrows_vec, float).reshape(-1, 2)
        start_px, start_ok = _fixed_and_finite(starts, scale)
        end_px, end_ok = _fixed_and_finite(ends, scale)
        drawn = start_ok & end_ok & (start_px != end_px).any(axis=1)
        for a, b in zip(start_px[drawn].tolist(), end_px[drawn].tolist()):
            cv2.arrowedLine(canvas, a, b, COLOURS["arrow"], 1, cv2.LINE_AA, SHIFT, 0.25)
    if nodes_xy is not None:
        nodes = np.asarray(nodes_xy, float).reshape(-1, 2)
        ends_mask = (np.zeros(len(nodes), bool) if element_ends is None
                     else np.asarray(element_ends, bool).reshape(-1))
        node_px, node_ok = _fixed_and_finite(nodes, scale)
        for point, is_end in zip(node_px[node_ok].tolist(), ends_mask[node_ok].tolist()):
            radius = (mark + 1 if is_end else mark - 1) * _SUBPIXEL
            cv2.circle(canvas, point, radius, COLOURS["node"], -1 if is_end else 1, cv2.LINE_AA,
                       SHIFT)
    for point in fixed_point(_finite_points(truth_xy), scale).tolist():
        cv2.circle(canvas, point, mark * _SUBPIXEL, COLOURS["truth"], 1, cv2.LINE_AA, SHIFT)
    for point in fixed_point(_finite_points(fiducials_xy), scale).tolist():
        _draw_cross(canvas, point, mark + 1, COLOURS["fiducial"])

    font_scale = max(0.35, min(canvas.shape[:2]) / 900)
    if label:
        _draw_tag(canvas, label, "left", COLOURS["label_box"], font_scale)
    if lost:
        _draw_tag(canvas, "LOST", "right", COLOURS["lost"], font_scale)
    if legend:
        given = {"edge": edges_xy, "rejected": rejected_xy, "contour": contour_xy,
                 "node": nodes_xy, "fiducial": fiducials_xy, "arrow": arrows_vec,
                 "truth": truth_xy if truth_xy is not None else truth_contour_xy}
        draw_legend(canvas, [kind for kind in LEGEND_NAMES if given[kind] is not None], font_scale)
    return canvas


#: The legend's wording for each kind of mark, in the order it lists them.
LEGEND_NAMES = {"contour": "contour", "node": "nodes", "fiducial": "fiducials",
                "arrow": "traction arrows", "edge": "kept edges", "rejected": "rejected edges",
                "truth": "truth"}


def draw_legend(canvas: np.ndarray, kinds, font_scale: float) -> None:
    """A dark box in the bottom-right corner of ``canvas`` (in place): one line per kind of
    mark (keys of ``LEGEND_NAMES``), a colour swatch and its name in white. The box is opaque,
    so it is drawn once per (kinds, font scale) and pasted (~1 ms of text layout a frame
    saved)."""
    kinds = tuple(kinds)
    if not kinds:
        return
    patch = _legend_patch(kinds, float(font_scale))
    height, width = canvas.shape[:2]
    x0, y0 = max(width - patch.shape[1], 0), max(height - patch.shape[0], 0)
    canvas[y0:, x0:] = patch[:height - y0, :width - x0]


@functools.lru_cache(maxsize=16)
def _legend_patch(kinds: tuple[str, ...], font_scale: float) -> np.ndarray:
    """The legend box of :func:`draw_legend` as a BGR array (read-only: it is shared)."""
    font, pad = cv2.FONT_HERSHEY_SIMPLEX, 3
    sizes = [cv2.getTextSize(LEGEND_NAMES[k], font, font_scale, 1)[0] for k in kinds]
    line = max(h for _, h in sizes) + 2 * pad
    swatch = line - 2 * pad
    width = swatch + 3 * pad + max(w for w, _ in sizes)
    height = line * len(kinds) + pad
    patch = np.empty((height, width, 3), np.uint8)
    patch[:] = COLOURS["label_box"]
    for row, kind in enumerate(kinds):
        top = pad + row * line
        cv2.rectangle(patch, (pad, top + pad), (pad + swatch - 1, top + pad + swatch - 1),
                      COLOURS[kind], -1)
        cv2.putText(patch, LEGEND_NAMES[kind], (2 * pad + swatch, top + pad + swatch),
                    font, font_scale, (255, 255, 255), 1, cv2.LINE_AA)
    patch.flags.writeable = False
    return patch


def _fixed_and_finite(points: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(fixed-point coordinates (N, 2), finite mask (N,)): rows that are not finite hold 0 and
    are False in the mask, so two point lists stay paired."""
    finite = np.all(np.isfinite(points), axis=1)
    return fixed_point(np.where(finite[:, None], points, 0.0), scale), finite


# --------------------------------------------------------------------------- indexed overlays
# An overlay is a grey frame with a few marks on it, so it fits a 256-entry palette: written as
# an indexed PNG (files.write_indexed_png) it deflates one byte a pixel instead of three, ~4×
# less work than a BGR PNG, and reads back as BGR with any PNG reader.

#: Levels per channel of the colour cube that anti-aliased edges of the marks snap to.
_CUBE_LEVELS = np.array([0, 85, 170, 255], np.uint8)


def _overlay_palette() -> tuple[np.ndarray, int]:
    """(palette, n_greys): ``palette`` (256, 3) BGR uint8 is ``n_greys`` greys, dark to light
    (index = grey rank, so smooth frames deflate well), then every non-grey cell of the
    4-level colour cube, then the mark colours of ``COLOURS`` that are not on the cube."""
    cube = np.stack(np.meshgrid(_CUBE_LEVELS, _CUBE_LEVELS, _CUBE_LEVELS, indexing="ij"),
                    axis=-1).reshape(-1, 3)
    cube = cube[~((cube[:, 0] == cube[:, 1]) & (cube[:, 1] == cube[:, 2]))]
    marks = [c for c in dict.fromkeys(COLOURS.values())
             if len(set(c)) > 1 and not (cube == c).all(axis=1).any()]
    colours = np.vstack([cube, np.array(marks, np.uint8).reshape(-1, 3)])
    n_greys = 256 - len(colours)
    greys = np.round(np.arange(n_greys) * 255.0 / (n_greys - 1)).astype(np.uint8)
    return np.vstack([np.repeat(greys[:, None], 3, axis=1), colours]), n_greys


#: The palette of every overlay PNG: 193 greys (a step of 1.33 grey levels, below what banding
#: needs to be seen), the 60 colours of the cube and the marks' own colours exactly.
OVERLAY_PALETTE, _N_GREYS = _overlay_palette()
#: grey level → index of the nearest palette grey
_GREY_INDEX = np.round(np.arange(256) * (_N_GREYS - 1) / 255.0).astype(np.uint8)


def palette_indices(canvas: np.ndarray) -> np.ndarray:
    """A BGR uint8 overlay → (H, W) uint8 indices into :data:`OVERLAY_PALETTE`.

    Grey pixels (B = G = R: the frame, the label box and its text) take the nearest palette
    grey (within 0.67 of a level). The few thousand others (marks and their anti-aliased
    borders) take the nearest palette entry in RGB distance: a mark's own colour exactly, a
    strong blend the nearest cube colour, a faint blend the grey it lies on. Deterministic, so
    the same canvas gives the same bytes on every executor."""
    canvas = np.ascontiguousarray(canvas)
    if canvas.ndim != 3 or canvas.shape[2] != 3 or canvas.dtype != np.uint8:
        raise ValueError(f"palette_indices needs a BGR uint8 image, got {canvas.dtype} "
                         f"{canvas.shape}")
    blue, green, red = (cv2.extractChannel(canvas, k) for k in range(3))
    indices = cv2.LUT(green, _GREY_INDEX)
    coloured = cv2.findNonZero(cv2.bitwise_or(cv2.absdiff(blue, green), cv2.absdiff(green, red)))
    if coloured is None:
        return indices
    cols, rows = coloured.reshape(-1, 2).T
    indices[rows, cols] = _nearest_entry(canvas[rows, cols])
    return indices


def _cube_entries() -> np.ndarray:
    """(64,) palette index of each cube cell, by code 16·b + 4·g + r of its levels (0..3); a
    grey cell (its value is a palette grey exactly: 0, 85, 170, 255) → that grey."""
    levels = np.arange(4)
    codes = np.stack(np.meshgrid(levels, levels, levels, indexing="ij"), axis=-1).reshape(-1, 3)
    matches = (OVERLAY_PALETTE[None, :, :] == _CUBE_LEVELS[codes][:, None, :]).all(axis=2)
    return np.argmax(matches, axis=1).astype(np.uint8)     # the first match: greys come first


_CUBE_ENTRY = _cube_entries()
#: palette indices of the mark colours beyond the cube
_EXTRA_INDEX = np.arange(_N_GREYS + len(_CUBE_LEVELS) ** 3 - len(_CUBE_LEVELS), 256, dtype=np.uint8)


#: the palette's channels as int32 rows (B, G, R), for distances
_PALETTE_CHANNELS = OVERLAY_PALETTE.T.astype(np.int32)


def _nearest_entry(pixels: np.ndarray) -> np.ndarray:
    """Index of the palette entry nearest to each (N, 3) BGR pixel in squared RGB distance.

    Exact, from a few candidates a pixel instead of all 256 entries: the nearest cube cell
    (each channel rounded to its level: the cube is separable), the two palette greys around
    the pixel's mean (the nearest grey is one of them) and the mark colours beyond the cube.
    O(N), ~0.3 ms for 10 000 pixels."""
    b, g, r = pixels.T.astype(np.int32)
    cube = _CUBE_ENTRY[((b * 3 + 127) // 255) * 16 + ((g * 3 + 127) // 255) * 4
                       + (r * 3 + 127) // 255]
    grey_below = ((b + g + r) * (_N_GREYS - 1)) // (3 * 255)
    grey_above = np.minimum(grey_below + 1, _N_GREYS - 1)
    options = np.vstack([cube, grey_below, grey_above,
                         np.repeat(_EXTRA_INDEX[:, None], len(b), axis=1)]).astype(np.uint8)
    distance = np.zeros(options.shape, np.int32)
    for channel, value in zip(_PALETTE_CHANNELS, (b, g, r)):
        step = channel[options] - value
        distance += step * step
    return options[np.argmin(distance, axis=0), np.arange(len(b))]


def mesh_preview(contour_xy, nodes_xy, element_ends=None, normals_from=None, normals_vec=None,
                 size: tuple[int, int] = (640, 480)) -> np.ndarray:
    """A white ``size = (W, H)`` BGR canvas showing a mesh fitted with a margin: template
    contour light grey, mesh boundary (nodes joined in order) dark blue, element end nodes
    black dots, mid nodes hollow, outward normals red arrows (longest = 8 % of the canvas).
    Image orientation is kept (y down), so the preview looks like the template on a frame."""
    width, height = int(size[0]), int(size[1])
    canvas = np.full((height, width, 3), 255, np.uint8)
    contour, nodes = _finite_points(contour_xy), _finite_points(nodes_xy)
    everything = np.vstack([contour, nodes])
    if not len(everything):
        return canvas
    arrow_len = 0.08 * min(width, height)
    margin = 0.06 * min(width, height) + (arrow_len if normals_vec is not None else 0)
    low, high = everything.min(axis=0), everything.max(axis=0)
    extent = np.maximum(high - low, 1e-9)
    zoom = min((width - 2 * margin) / extent[0], (height - 2 * margin) / extent[1])
    offset = np.array([width, height]) / 2 - zoom * (low + high) / 2

    def to_canvas(points):
        return np.round((np.asarray(points, float) * zoom + offset) * _SUBPIXEL).astype(np.int32)

    if len(contour) >= 2:
        cv2.polylines(canvas, [to_canvas(contour)], True, (190, 190, 190), 1, cv2.LINE_AA, SHIFT)
    if len(nodes) >= 2:
        cv2.polylines(canvas, [to_canvas(nodes)], True, (140, 60, 0), 1, cv2.LINE_AA, SHIFT)
    if normals_from is not None and normals_vec is not None:
        vec = np.asarray(normals_vec, float).reshape(-1, 2)
        longest = np.nanmax(np.linalg.norm(vec, axis=1)) if len(vec) else 0.0
        if longest > 0:
            tips = np.asarray(normals_from, float).reshape(-1, 2) + vec * (arrow_len / zoom / longest)
            for a, b in zip(to_canvas(np.asarray(normals_from, float).reshape(-1, 2)),
                            to_canvas(tips)):
                cv2.arrowedLine(canvas, tuple(map(int, a)), tuple(map(int, b)), (0, 0, 220), 1,
                                cv2.LINE_AA, SHIFT, 0.2)
    ends_mask = (np.zeros(len(nodes), bool) if element_ends is None
                 else np.asarray(element_ends, bool).reshape(-1))
    for point, is_end in zip(to_canvas(nodes), ends_mask):
        cv2.circle(canvas, tuple(map(int, point)), (4 if is_end else 3) * _SUBPIXEL, (0, 0, 0),
                   -1 if is_end else 1, cv2.LINE_AA, SHIFT)
    return canvas
