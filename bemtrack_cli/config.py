"""Configuration: YAML → frozen, validated dataclasses.

Every problem in a configuration is collected and reported at once as ``dotted.key: message``
through :class:`~bemtrack_cli.errors.ConfigError`; a user error never surfaces as a traceback.

Public names: :func:`load_config`, :func:`parse_config`, :func:`config_digest`, :data:`SECTIONS`,
:class:`Config` and its section dataclasses.

Geometric checks of the contour (self-intersection, degenerate edges) are the mesher's job, not
this module's: here a contour is only "a list of at least three finite (x, y) pairs".
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .core.outline import mask_objects, simplify_outline
from .core.prior import HOLD_THRESHOLD
from .core.track import TrackSettings
from .errors import ConfigError, InputError
from .files import is_napari_shapes_csv, read_imagej_roi, read_napari_shapes, read_points_file
from .readers import read_mask
from .validate import (
    INVALID,
    MISSING,
    Loader,
    Section,
    at_least,
    closed_interval,
    did_you_mean,
    greater,
    integer_pair,
    integer_range,
    number_pair,
    open_closed,
    open_interval,
    read_yaml,
    show,
    type_name,
)

__all__ = [
    "SECTIONS", "Config", "TemplateConfig", "MeshConfig", "MaterialConfig", "InitConfig",
    "EdgesConfig", "ErrorConfig", "ClassifierConfig", "OptimizerConfig", "TrackConfig",
    "OverlayConfig", "LoadsConfig", "ForcesConfig", "load_config", "parse_config", "config_digest",
]

#: Top-level sections, in the order they are validated and written by ``Config.to_dict``.
SECTIONS = ("template", "mesh", "material", "init", "edges", "error", "classifier", "optimizer",
            "track", "overlay", "fiducials", "loads", "forces")

# Keys holding file paths: left out of digests so that moving a project folder (which changes
# the resolved absolute paths) does not make its artifacts stale. The contour itself is digested
# by value, so editing the contour file still does.
_PATH_KEYS = {"template": ("contour_file", "mask", "roi"), "classifier": ("model",)}

# A list of thousands of bad points would bury the other problems; list the first few only.
_MAX_ITEM_PROBLEMS = 10


# --------------------------------------------------------------------------------------------
# Dataclasses
# --------------------------------------------------------------------------------------------

# The tracking defaults have one home, core.track.TrackSettings; the sections below read them.
_TRACK = TrackSettings()


@dataclass(frozen=True, eq=False)
class TemplateConfig:
    contour: np.ndarray                         # (n, 2) float64, reference px, as given
    contour_file: str | None = None             # resolved path the contour was read from
    match: tuple[tuple[int, int], ...] | None = None   # inclusive vertex ranges; None = all
    corner_angle_deg: float = 30.0
    spacing: float = 1.0
    mask: str | None = None                     # resolved mask / label image path
    label: int | None = None                    # the label of template.mask to outline
    roi: str | None = None                      # resolved ImageJ .roi / RoiSet.zip path
    roi_index: int | str | None = None          # ROI (or napari shape) by 0-based index or name
    simplify: bool | str = "auto"               # outline simplification of traced outlines
    smoothing: float = 1.5                      # px, Gaussian smoothing of a traced outline
    coordinates: str = "reference"              # 'image' for mask / ROI / napari templates


@dataclass(frozen=True)
class MeshConfig:
    nodes: int


@dataclass(frozen=True)
class MaterialConfig:
    E: float
    nu: float
    plane: str = "stress"
    thickness: float | None = None
    pixel_size: float | None = None
    equilibrium: str = "full"


@dataclass(frozen=True)
class InitConfig:
    x: float = 0.0
    y: float = 0.0
    rotation_deg: float = 0.0
    scale: float = 1.0


@dataclass(frozen=True)
class EdgesConfig:
    low: float = _TRACK.edge_low
    high: float = _TRACK.edge_high
    sigma: float = _TRACK.edge_sigma
    subpixel: bool = _TRACK.subpixel
    nearest: str = _TRACK.nearest  # 'grid' (distance-transform labels) | 'kdtree' (exact)
    corner_clearance: float = _TRACK.corner_clearance  # px: template points this close to a corner are not fitted
    offset: float | str = 0.0      # px the boundary lies outside the detected edge, 'auto', 'auto-points'


@dataclass(frozen=True)
class ErrorConfig:
    measure: str = _TRACK.measure.kind
    scale: float = _TRACK.measure.scale
    distance: str = _TRACK.distance  # 'line' (edge tangent, beyond the paper) | 'point' (Eq. 2)
    gate: float = _TRACK.gate        # px along the edge beyond which a point counts as unmatched
    max_angle_deg: float | None = _TRACK.max_angle_deg   # orientation gate; None = off (the paper)
    flow_weight: float = _TRACK.flow_weight  # optical-flow motion targets, weight per point; 0 = off
    flow_window: int = _TRACK.flow_window    # px, Farneback averaging window of that flow


@dataclass(frozen=True)
class ClassifierConfig:
    kind: str = "none"
    samples: int = 5
    intensity: float | None = None
    threshold: float | None = None
    model: str | None = None
    hidden: int = 10


@dataclass(frozen=True)
class OptimizerConfig:
    method: str = _TRACK.method
    max_iter: int = _TRACK.max_iter
    tol: float = _TRACK.tol
    regularization: float = _TRACK.regularization   # per template point
    modes: int | None = 40
    # 'energy': α Σ λ_j c_j² on every mode (the strain energy); 'unobserved': the same energy on
    # the directions the edges cannot see only (core/prior.py); 'auto': unobserved when
    # loads.contact/support are declared, energy otherwise
    prior: str = "auto"
    prior_threshold: float = 1e-2
    # with the 'unobserved' prior: per frame, free directions that the frame's matched points see
    # less than this share of are held to the previous frame's deformation (core/prior.py
    # FrameHold); 0 = off
    hold: float = HOLD_THRESHOLD
    # with the hold: a template point whose inner band departs from the first frame's interior
    # by more than this share of its contrast is covered (core/occlusion.py): out of the fit, and
    # the hold decides how its part is predicted (core/prior.py FrameHold); 0 = off
    occlusion: float = _TRACK.occlusion
    # with declared loads.contact: the contact-traction prior's strength κ (core/prior.py
    # load_prior), the smallest load that explains the outline; the softest way of loading the
    # contact gets κ times what the edges see of it. 0 = off (chosen on the beam; README "Forces")
    load_prior: float = _TRACK.load_prior
    # the fit's per-point pass compiled with Numba (core/fastfit.py): 'auto' when the run is long
    # enough to pay for loading it (frames × template points ≥ fastfit.BREAK_EVEN_POINT_FRAMES),
    # 'always', or 'never' (the numpy code); the results agree to ~1e-6 px on a well-posed fit
    compiled: str = "auto"


@dataclass(frozen=True)
class TrackConfig:
    quality_radius: float = _TRACK.quality_radius
    min_quality: float = _TRACK.min_quality
    min_fit: float = 0.9           # below this share of points on edges a frame is a poor fit
    on_bad_frame: str = "error"     # an unreadable frame: 'error' (stop) | 'skip' (record, go on)
    on_lost: str = "continue"       # a lost frame: 'continue' (record, go on) | 'error' (stop)


@dataclass(frozen=True)
class OverlayConfig:
    traction_scale: float | None = None
    show_edges: bool = True
    legend: bool = True          # colour legend box, bottom-right corner of each overlay


@dataclass(frozen=True)
class LoadsConfig:
    """Where loads may act (inclusive vertex ranges of template.contour); None = anywhere."""
    contact: tuple[tuple[int, int], ...] | None = None
    support: tuple[tuple[int, int], ...] | None = None
    # the support holds the body: its nodes move only rigidly (core/forces.py clamp_modes);
    # false: it only carries reaction tractions and may deform
    clamp: bool = True

    @property
    def declared(self) -> bool:
        return self.contact is not None or self.support is not None

    @property
    def clamped(self) -> bool:
        """A support is declared and clamped: it moves only rigidly, and loads are reported in
        its axes (core/forces.py clamp_modes, support_rotation)."""
        return bool(self.support) and self.clamp

    @property
    def ranges(self) -> tuple[tuple[int, int], ...]:
        return (self.contact or ()) + (self.support or ())


@dataclass(frozen=True)
class ForcesConfig:
    """Named boundary regions for forces.csv; None = one region per edge between corners."""
    regions: tuple[tuple[str, tuple[int, int]], ...] | None = None


@dataclass(frozen=True, eq=False)
class Config:
    template: TemplateConfig
    mesh: MeshConfig
    material: MaterialConfig
    init: InitConfig
    edges: EdgesConfig
    error: ErrorConfig
    classifier: ClassifierConfig
    optimizer: OptimizerConfig
    track: TrackConfig
    overlay: OverlayConfig
    fiducials: np.ndarray                       # (k, 2) float64, reference px
    loads: LoadsConfig = LoadsConfig()
    forces: ForcesConfig = ForcesConfig()
    source: str = "<config>"
    base_dir: Path = Path(".")

    def to_dict(self) -> dict[str, Any]:
        """The effective configuration as plain JSON-able data (defaults filled in)."""
        return {name: _plain(getattr(self, name)) for name in SECTIONS}


def _plain(value: Any) -> Any:
    if is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (tuple, list)):
        return [_plain(item) for item in value]
    if isinstance(value, Path):
        return str(value)
    return value


# --------------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------------

def load_config(path: str | os.PathLike | Mapping, overrides: Sequence[str] = ()) -> Config:
    """Read, override and validate a YAML config file (or its content as a dict).

    ``overrides`` are ``--set`` strings ``dotted.key=value``; each value is parsed as YAML and
    applied to the raw data (creating missing sections) before validation. Relative paths in a
    dict resolve against the current folder, in a file against the file's folder.
    """
    parsed_overrides = _parse_overrides(overrides)
    if isinstance(path, Mapping):
        source, data, base_dir = "<dict>", copy.deepcopy(dict(path)), Path.cwd()
    else:
        source = str(path)
        data = read_yaml(Path(path), source)
        base_dir = Path(os.path.abspath(path)).parent
    if data is None:
        raise ConfigError(source, ["file is empty (expected a mapping with the sections "
                                   + ", ".join(SECTIONS[:3]) + ", ...)"])
    if isinstance(data, Mapping):
        data = _apply_overrides(data, parsed_overrides)
    try:
        return parse_config(data, source=source, base_dir=base_dir)
    except ConfigError as exc:
        raise _credit_overrides(exc, parsed_overrides) from None


def _credit_overrides(error: ConfigError, parsed_overrides) -> ConfigError:
    """Mark the problems whose key came from --set, so nobody searches the file for them."""
    overridden = {".".join(parts) for _, parts, _ in parsed_overrides}
    if not overridden:
        return error

    def credited(problem: str) -> str:
        key = problem.split(":", 1)[0]
        from_set = any(key == k or key.startswith(k + ".") or key.startswith(k + "[")
                       for k in overridden)
        return f"{problem} (from --set)" if from_set else problem
    return ConfigError(error.source, [credited(p) for p in error.problems])


def parse_config(data: Mapping, source: str = "<config>",
                 base_dir: Path | None = None) -> Config:
    """Validate already-loaded config data; relative paths resolve against ``base_dir``."""
    if not isinstance(data, Mapping):
        raise ConfigError(source, [
            f"top level must be a mapping of sections ({', '.join(SECTIONS[:3])}, ...), "
            f"got {type_name(data)}"])
    base_dir = Path(os.path.abspath(base_dir if base_dir is not None else Path.cwd()))
    problems: list[str] = []
    root = Section(problems, "", data, SECTIONS)
    template = _parse_template(root, base_dir)
    contour_count = len(template.contour) if isinstance(template.contour, np.ndarray) else None
    config = Config(
        template=template,
        mesh=_parse_mesh(root),
        material=_parse_material(root),
        init=_parse_init(root),
        edges=_parse_edges(root),
        error=_parse_error(root),
        classifier=_parse_classifier(root, base_dir),
        optimizer=_parse_optimizer(root),
        track=_parse_track(root),
        overlay=_parse_overlay(root),
        fiducials=_parse_fiducials(root),
        loads=_parse_loads(root, contour_count),
        forces=_parse_forces(root, contour_count),
        source=source,
        base_dir=base_dir,
    )
    if problems:
        raise ConfigError(source, problems)
    return config


def config_digest(config: Config, sections: Iterable[str]) -> str:
    """sha256 hex of the canonical JSON of the named sections of the effective config.

    Ties an artifact to the config parts that made it. File paths are left out (see
    ``_PATH_KEYS``); the contour is included by value.
    """
    names = [sections] if isinstance(sections, str) else list(sections)
    unknown = [name for name in names if name not in SECTIONS]
    if unknown:
        raise ValueError(f"unknown config section(s) {unknown}; expected some of {list(SECTIONS)}")
    effective = config.to_dict()
    view = {name: _without_paths(name, effective[name]) for name in names}
    # json.dumps writes floats with repr(), which round-trips exactly.
    text = json.dumps(view, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _without_paths(section: str, value: Any) -> Any:
    if section not in _PATH_KEYS:
        return value
    return {key: item for key, item in value.items() if key not in _PATH_KEYS[section]}


# --------------------------------------------------------------------------------------------
# YAML reading and --set overrides
# --------------------------------------------------------------------------------------------







def _parse_overrides(overrides: Sequence[str]) -> list[tuple[str, list[str], Any]]:
    """Split ``dotted.key=value`` strings into (text, key parts, YAML value)."""
    problems, parsed = [], []
    for text in overrides:
        key, sep, raw_value = str(text).partition("=")
        parts = [part.strip() for part in key.split(".")]
        if not sep or not all(parts):
            problems.append(f"{text!r}: expected dotted.key=value, e.g. material.E=1e6")
            continue
        try:
            value = yaml.load(raw_value, Loader=Loader)
        except yaml.YAMLError as exc:
            reason = getattr(exc, "problem", None) or exc
            problems.append(f"{text!r}: value is not valid YAML ({reason})")
            continue
        parsed.append((str(text), parts, value))
    if problems:
        raise ConfigError("--set", problems)
    return parsed


# Keys of which a config gives exactly one: --set of one replaces the other from the file, so
# e.g. `--set template.contour_file=...` works on a config with an inline template.contour.
_EXCLUSIVE_KEYS = {("template", "contour"): "contour_file", ("template", "contour_file"): "contour"}


def _apply_overrides(data: Mapping, overrides: list[tuple[str, list[str], Any]]) -> dict:
    data = copy.deepcopy(dict(data))
    problems = []
    overridden = {tuple(parts) for _, parts, _ in overrides}
    for text, parts, value in overrides:
        other = _EXCLUSIVE_KEYS.get(tuple(parts))
        # only the file's key gives way: both given with --set is still reported as a conflict
        if other is not None and (parts[0], other) not in overridden \
                and isinstance(data.get(parts[0]), dict):
            data[parts[0]].pop(other, None)
        node = data
        for depth, part in enumerate(parts[:-1]):
            child = node.get(part)
            if child is None:               # missing or empty section: create it
                child = node[part] = {}
            elif not isinstance(child, dict):
                problems.append(f"{text!r}: cannot set {'.'.join(parts)} because "
                                f"{'.'.join(parts[:depth + 1])} is not a mapping")
                break
            node = child
        else:
            node[parts[-1]] = value
    if problems:
        raise ConfigError("--set", problems)
    return data


# --------------------------------------------------------------------------------------------
# Validator helpers
# --------------------------------------------------------------------------------------------
























def _young_modulus(value: float) -> str | None:
    # the fitted shape does not depend on E, but 1e-308 or 1e308 Pa overflow the BEM matrices
    return None if 1e-12 <= value <= 1e15 else "must be in [1e-12, 1e15] Pa"








MAX_MESH_NODES = 1024   # 512 elements: ~15 s of precompute here; far more runs out of memory


def _even_nodes(value: int) -> str | None:
    if 6 <= value <= MAX_MESH_NODES and value % 2 == 0:
        return None
    return f"must be an even integer in 6..{MAX_MESH_NODES} (2 nodes per quadratic element)"






def _read_only(array: np.ndarray) -> np.ndarray:
    # The dataclasses are frozen; make the arrays they hold immutable too.
    array.setflags(write=False)
    return array


def _point_list(section: Section, key: str, raw: Any) -> Any:
    """A list of [x, y] numbers as a read-only (n, 2) float64 array, or INVALID."""
    if not isinstance(raw, (list, tuple)):
        section.problem(key, f"expected a list of [x, y] points, got {show(raw)}")
        return INVALID
    rows, bad = [], 0
    for index, item in enumerate(raw):
        pair = number_pair(item)
        if pair is not None:
            rows.append(pair)
            continue
        bad += 1
        if bad <= _MAX_ITEM_PROBLEMS:
            section.problem(f"{key}[{index}]", f"expected [x, y] numbers, got {show(item)}")
    if bad > _MAX_ITEM_PROBLEMS:
        section.problem(key, f"{bad - _MAX_ITEM_PROBLEMS} more bad points not listed")
    if bad:
        return INVALID
    return _read_only(np.asarray(rows, dtype=np.float64).reshape(-1, 2))


# --------------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------------

_TEMPLATE_KEYS = ("contour", "contour_file", "mask", "label", "roi", "roi_index", "simplify",
                  "smoothing", "coordinates", "match", "corner_angle_deg", "spacing")
_TEMPLATE_SOURCES = ("contour", "contour_file", "mask", "roi")


def _parse_template(root: Section, base_dir: Path) -> TemplateConfig:
    section = root.sub("template", _TEMPLATE_KEYS)
    corner_angle = section.number("corner_angle_deg", TemplateConfig.corner_angle_deg, check=closed_interval(0, 180))
    smoothing = section.number("smoothing", 1.5, check=closed_interval(0, 20))
    label = section.integer("label", None, check=at_least(1), nullable=True)
    roi_index = _parse_roi_index(section)
    simplify = _parse_simplify(section)
    outline = _TracingOptions(
        corner_angle_deg=corner_angle if isinstance(corner_angle, float) else 30.0,
        smoothing=smoothing if isinstance(smoothing, float) else 1.5,
        label=label if isinstance(label, int) else None,
        roi_index=roi_index if roi_index is not INVALID else None, simplify=simplify)
    contour, paths, coordinates = _parse_contour(section, base_dir, outline)
    coordinates = _parse_coordinates(section, coordinates)
    count = len(contour) if isinstance(contour, np.ndarray) else None
    return TemplateConfig(
        contour=contour,
        contour_file=paths.get("contour_file"),
        match=_parse_match(section, count),
        corner_angle_deg=corner_angle,
        spacing=section.number("spacing", TemplateConfig.spacing, check=closed_interval(0.05, 100)),
        mask=paths.get("mask"),
        label=label,
        roi=paths.get("roi"),
        roi_index=roi_index,
        simplify=simplify,
        smoothing=smoothing,
        coordinates=coordinates,
    )


@dataclass(frozen=True)
class _TracingOptions:
    corner_angle_deg: float
    smoothing: float
    label: int | None
    roi_index: int | str | None
    simplify: Any


def _parse_coordinates(section: Section, found: str) -> Any:
    """template.coordinates: 'image' for a contour traced on the first frame (init then defaults
    to the identity), 'reference' for one drawn around its own origin; masks, ROIs and napari
    shapes are always 'image'."""
    given = section.choice("coordinates", found, ("reference", "image"))
    if given == "reference" and found == "image":
        section.problem("coordinates", "masks, ImageJ ROIs and napari shapes are in image "
                                       "coordinates; leave template.coordinates out")
        return INVALID
    return given


def _parse_roi_index(section: Section) -> Any:
    raw = section.present("roi_index")
    if raw is MISSING:
        return None
    if isinstance(raw, str) and raw.strip():
        return raw
    return section.integer("roi_index", None, check=at_least(0))


def _parse_simplify(section: Section) -> Any:
    raw = section.raw.get("simplify", "auto")
    if raw == "auto" or isinstance(raw, bool):
        return raw
    section.problem("simplify", f"must be true, false or 'auto', got {show(raw)}")
    return INVALID


def _parse_contour(section: Section, base_dir: Path,
                   outline: _TracingOptions) -> tuple[Any, dict, str]:
    """The contour array, the resolved file paths it came from, and its coordinate frame
    ('reference': moved by init; 'image': traced on the first frame, init defaults to identity)."""
    if section.broken:
        return INVALID, {}, "reference"
    given = [key for key in _TEMPLATE_SOURCES if section.present(key) is not MISSING]
    if not given:
        section.section_problem("give one of template.contour, contour_file, mask or roi")
        return INVALID, {}, "reference"
    if len(given) > 1:
        section.section_problem(f"give only one of contour, contour_file, mask and roi "
                                f"(got {', '.join(given)})")
        return INVALID, {}, "reference"
    key = given[0]
    if outline.label is not None and key != "mask":
        section.problem("label", "applies only to template.mask (a label image)")
    if outline.roi_index is not None and key not in ("roi", "contour_file"):
        section.problem("roi_index", "applies only to template.roi or a napari Shapes CSV")
    if key == "contour":
        points = _point_list(section, "contour", section.present("contour"))
        return _simplified(section, key, points, outline, traced=False), {}, "reference"
    path = section.path(key, base_dir)
    if path is INVALID:
        return INVALID, {key: INVALID}, "reference"
    try:
        points, traced, coordinates = _read_template_file(key, path, outline)
    except (InputError, ValueError) as exc:
        section.problem(key, str(exc))
        return INVALID, {key: path}, "reference"
    if not np.isfinite(points).all():
        section.problem(key, f"{path}: contains non-finite coordinates")
        return INVALID, {key: path}, coordinates
    return _simplified(section, key, points, outline, traced), {key: path}, coordinates


def _read_template_file(key: str, path: str, outline: _TracingOptions):
    """(points, traced, coordinates) from a contour file, mask or ImageJ ROI; a mask's outline
    is already simplified (it needs the pixel count)."""
    if key == "mask":
        return _outline_of_mask_file(path, outline), False, "image"
    if key == "roi":
        points, kind = read_imagej_roi(path, outline.roi_index)
        return points, kind != "polygon", "image"
    if is_napari_shapes_csv(path):
        index = outline.roi_index if not isinstance(outline.roi_index, str) else None
        return read_napari_shapes(path, index), False, "image"
    if outline.roi_index is not None:
        raise InputError(f"{path}: template.roi_index applies only to a napari Shapes CSV "
                         f"(this is a plain x,y point list)")
    return read_points_file(path), False, "reference"


def _outline_of_mask_file(path: str, outline: _TracingOptions) -> np.ndarray:
    """The simplified outline of the object (or of label ``outline.label``) in a mask image."""
    values = read_mask(path)
    labels = np.unique(values[values != 0])
    if not labels.size:
        raise InputError(f"{path}: the mask is empty (no non-zero pixels); paint the object "
                         f"non-zero on a zero background")
    if outline.label is None and labels.size > 1:
        shown = ", ".join(str(v) for v in labels[:10]) + (", ..." if labels.size > 10 else "")
        raise InputError(f"{path}: a label image with {labels.size} labels ({shown}); set "
                         f"template.label to the one to track")
    if outline.label is not None and outline.label not in labels:
        shown = ", ".join(str(v) for v in labels[:10]) + (", ..." if labels.size > 10 else "")
        raise InputError(f"{path}: no pixel has label {outline.label} (labels present: {shown})")
    chosen = values == (outline.label if outline.label is not None else labels[0])
    objects = mask_objects(chosen)
    if objects.count > 1:
        what = f"label {outline.label}" if outline.label is not None else "the mask"
        areas = ", ".join(str(int(a)) for a in objects.areas[:5])
        raise InputError(f"{path}: {what} holds {objects.count} separate objects (areas {areas} "
                         f"px); keep one object, or give each its own label and set "
                         f"template.label")
    if objects.areas[0] < 9:
        raise InputError(f"{path}: the object has only {objects.areas[0]} pixels; a template "
                         f"needs an outline of at least a few pixels across")
    if outline.simplify is False:
        return objects.outlines[0]
    polygon, _ = simplify_outline(objects.outlines[0], corner_angle_deg=outline.corner_angle_deg,
                                  smoothing=outline.smoothing, pixel_centres=True,
                                  area=float(objects.areas[0]))
    return polygon


def _simplified(section: Section, key: str, points: Any, outline: _TracingOptions,
                traced: bool) -> Any:
    """Simplify traced outlines (simplify: auto) or any outline (simplify: true)."""
    points = _enough_points(section, key, points)
    if not isinstance(points, np.ndarray) or key == "mask":
        return _read_only(points) if isinstance(points, np.ndarray) else points
    wanted = outline.simplify is True or (outline.simplify == "auto" and traced)
    if wanted:
        points, _ = simplify_outline(points, corner_angle_deg=outline.corner_angle_deg,
                                     smoothing=outline.smoothing)
    return _read_only(np.ascontiguousarray(points, dtype=np.float64))


#: Most contour vertices accepted: a traced outline of a 1000x1000 px object has ~4000; the
#: mesh resamples any contour to mesh.nodes (<= 1024) nodes anyway.
MAX_CONTOUR_VERTICES = 100_000


def _enough_points(section: Section, key: str, contour: Any) -> Any:
    if isinstance(contour, np.ndarray) and len(contour) < 3:
        section.problem(key, f"needs at least 3 points, got {len(contour)}")
        return INVALID
    if isinstance(contour, np.ndarray) and len(contour) > MAX_CONTOUR_VERTICES:
        section.problem(key, f"has {len(contour):,} points, more than {MAX_CONTOUR_VERTICES:,}; "
                             "simplify the outline (e.g. one vertex per pixel of boundary)")
        return INVALID
    return contour


def _parse_match(section: Section, count: int | None) -> Any:
    """Inclusive (first, last) vertex ranges; first > last wraps past the last vertex."""
    raw = section.present("match")
    if raw is MISSING:
        return None
    if not isinstance(raw, (list, tuple)):
        section.problem("match", f"expected a list of [first, last] vertex-index ranges, "
                                 f"got {show(raw)}")
        return INVALID
    if not raw:
        section.problem("match", "needs at least one [first, last] range "
                                 "(leave it out to use the whole contour)")
        return INVALID
    ranges, valid = [], True
    for index, item in enumerate(raw):
        pair = integer_pair(item)
        if pair is None:
            section.problem(f"match[{index}]",
                            f"expected [first, last] vertex indices, got {show(item)}")
            valid = False
            continue
        for vertex in pair:
            if count is not None and not 0 <= vertex < count:
                section.problem(f"match[{index}]",
                                f"index {vertex} out of range 0..{count - 1}")
                valid = False
        ranges.append(pair)
    return tuple(ranges) if valid else INVALID


def _parse_mesh(root: Section) -> MeshConfig:
    section = root.sub("mesh", ("nodes",))
    return MeshConfig(nodes=section.integer(
        "nodes", required="even number of boundary nodes, 2 per quadratic element",
        check=_even_nodes))


def _parse_material(root: Section) -> MaterialConfig:
    section = root.sub("material", ("E", "nu", "plane", "thickness", "pixel_size",
                                    "equilibrium"))
    return MaterialConfig(
        E=section.number("E", required="Young's modulus in Pa, > 0", check=_young_modulus),
        nu=section.number("nu", required="Poisson's ratio, in (-1, 0.5)",
                          check=open_interval(-1, 0.5)),
        plane=section.choice("plane", MaterialConfig.plane, ("stress", "strain")),
        thickness=section.number("thickness", None, check=greater(0), nullable=True),
        pixel_size=section.number("pixel_size", None, check=greater(0), nullable=True),
        equilibrium=section.choice("equilibrium", MaterialConfig.equilibrium, ("full", "force")),
    )


def _parse_init(root: Section) -> InitConfig:
    section = root.sub("init", ("x", "y", "rotation_deg", "scale"))
    return InitConfig(
        x=section.number("x", InitConfig.x, check=closed_interval(-1e6, 1e6)),
        y=section.number("y", InitConfig.y, check=closed_interval(-1e6, 1e6)),
        rotation_deg=section.number("rotation_deg", InitConfig.rotation_deg, check=closed_interval(-3600, 3600)),
        scale=section.number("scale", InitConfig.scale, check=open_closed(0, 100)),
    )


def _parse_edges(root: Section) -> EdgesConfig:
    section = root.sub("edges", ("low", "high", "sigma", "subpixel", "nearest", "corner_clearance",
                                 "offset"))
    low = section.number("low", EdgesConfig.low, check=at_least(0))
    high = section.number("high", EdgesConfig.high)
    if isinstance(low, float) and isinstance(high, float) and not high > low:
        section.problem("high", f"must be greater than edges.low ({show(low)}), got {show(high)}")
        high = INVALID
    return EdgesConfig(
        low=low,
        high=high,
        sigma=section.number("sigma", EdgesConfig.sigma, check=closed_interval(0, 20)),
        subpixel=section.boolean("subpixel", EdgesConfig.subpixel),
        nearest=section.choice("nearest", EdgesConfig.nearest, ("grid", "kdtree")),
        corner_clearance=section.number("corner_clearance", EdgesConfig.corner_clearance, check=at_least(0)),
        offset=_parse_offset(section),
    )


def _parse_offset(section: Section) -> Any:
    raw = section.raw.get("offset", 0.0)
    if raw in ("auto", "auto-points"):
        return raw
    if isinstance(raw, str):
        section.problem("offset", f"must be a number of px, 'auto' or 'auto-points', got {show(raw)}"
                        + did_you_mean(raw, ("auto", "auto-points")))
        return INVALID
    return section.number("offset", 0.0)


def _parse_error(root: Section) -> ErrorConfig:
    section = root.sub("error", ("measure", "scale", "distance", "gate", "max_angle_deg",
                                 "flow_weight", "flow_window"))
    return ErrorConfig(
        measure=section.choice("measure", ErrorConfig.measure, ("lse", "cauchy")),
        scale=section.number("scale", ErrorConfig.scale, check=open_closed(0, 1000)),
        distance=section.choice("distance", ErrorConfig.distance, ("line", "point")),
        gate=section.number("gate", ErrorConfig.gate, check=open_closed(0, 1000)),
        max_angle_deg=section.number("max_angle_deg", ErrorConfig.max_angle_deg, check=closed_interval(0, 90),
                                     nullable=True),
        flow_weight=section.number("flow_weight", ErrorConfig.flow_weight, check=closed_interval(0, 1e6)),
        flow_window=section.integer("flow_window", ErrorConfig.flow_window, check=integer_range(3, 255)),
    )


def _parse_classifier(root: Section, base_dir: Path) -> ClassifierConfig:
    section = root.sub("classifier", ("kind", "samples", "intensity", "threshold", "model",
                                      "hidden"))
    kind = section.choice("kind", ClassifierConfig.kind, ("none", "intensity", "nn", "polarity", "profile",
                                                          "interior"))
    intensity = section.number("intensity", None, nullable=True)
    threshold = section.number("threshold", None, check=greater(0), nullable=True)
    if kind == "intensity":
        for key, value in (("intensity", intensity), ("threshold", threshold)):
            if value is None:
                section.problem(key, "required when classifier.kind is 'intensity'")
    if kind in ("profile", "interior") and threshold is None:
        section.problem("threshold", f"required when classifier.kind is {kind!r} (the largest RMS "
                        "profile difference kept, in units of the first frame's contrast, e.g. "
                        f"{0.5 if kind == 'profile' else 0.1})")
    return ClassifierConfig(
        kind=kind,
        samples=section.integer("samples", ClassifierConfig.samples, check=integer_range(1, 50)),
        intensity=intensity,
        threshold=threshold,
        model=section.path("model", base_dir),
        hidden=section.integer("hidden", ClassifierConfig.hidden, check=integer_range(1, 1000)),
    )


def _parse_optimizer(root: Section) -> OptimizerConfig:
    section = root.sub("optimizer", ("method", "max_iter", "tol", "regularization", "modes", "prior",
                                     "prior_threshold", "hold", "occlusion", "load_prior", "compiled"))
    loads = root.raw.get("loads") if isinstance(root.raw, Mapping) else None
    declared = isinstance(loads, Mapping) and any(loads.get(k) is not None for k in ("contact", "support"))
    load_prior = section.number("load_prior", OptimizerConfig.load_prior, check=closed_interval(0, 1))
    if load_prior and not (isinstance(loads, Mapping) and loads.get("contact") is not None):
        section.problem("load_prior", "acts on the contact traction: declare where loads act "
                                      "(loads.contact) or set it to 0")
    # with declared loads the modes are few (the loaded elements' tractions): keep them all
    default_modes = None if declared else OptimizerConfig.modes
    return OptimizerConfig(
        method=section.choice("method", OptimizerConfig.method, ("gn", "bfgs")),
        max_iter=section.integer("max_iter", OptimizerConfig.max_iter, check=at_least(1)),
        tol=section.number("tol", OptimizerConfig.tol, check=greater(0)),
        regularization=section.number("regularization", OptimizerConfig.regularization, check=at_least(0)),
        modes=section.integer("modes", default_modes, check=at_least(1), nullable=True),
        prior=section.choice("prior", OptimizerConfig.prior, ("auto", "energy", "unobserved")),
        prior_threshold=section.number("prior_threshold", OptimizerConfig.prior_threshold, check=open_interval(0, 1)),
        hold=section.number("hold", OptimizerConfig.hold, check=closed_interval(0, 1)),
        occlusion=section.number("occlusion", OptimizerConfig.occlusion, check=closed_interval(0, 1)),
        load_prior=load_prior,
        compiled=section.choice("compiled", OptimizerConfig.compiled, ("auto", "always", "never")),
    )


def _parse_track(root: Section) -> TrackConfig:
    section = root.sub("track", ("quality_radius", "min_quality", "min_fit", "on_bad_frame", "on_lost"))
    return TrackConfig(
        quality_radius=section.number("quality_radius", TrackConfig.quality_radius, check=greater(0)),
        min_quality=section.number("min_quality", TrackConfig.min_quality, check=closed_interval(0, 1)),
        min_fit=section.number("min_fit", TrackConfig.min_fit, check=closed_interval(0, 1)),
        on_bad_frame=section.choice("on_bad_frame", TrackConfig.on_bad_frame, ("error", "skip")),
        on_lost=section.choice("on_lost", TrackConfig.on_lost, ("continue", "error")),
    )


def _parse_overlay(root: Section) -> OverlayConfig:
    section = root.sub("overlay", ("traction_scale", "show_edges", "legend"))
    return OverlayConfig(
        traction_scale=section.number("traction_scale", None, check=greater(0), nullable=True),
        show_edges=section.boolean("show_edges", OverlayConfig.show_edges),
        legend=section.boolean("legend", OverlayConfig.legend),
    )


def _parse_fiducials(root: Section) -> Any:
    raw = root.present("fiducials")
    if raw is MISSING:
        return _read_only(np.zeros((0, 2), dtype=np.float64))
    return _point_list(root, "fiducials", raw)


# --------------------------------------------------------------------------------------------
# Loads and forces: vertex-index ranges of the template contour
# --------------------------------------------------------------------------------------------

def _range_edges(pair: tuple[int, int], count: int) -> set[int]:
    """Contour edges (i → i+1) an inclusive vertex range covers; first > last wraps past 0."""
    first, last = pair
    return {(first + k) % count for k in range((last - first) % count)}


def _vertex_ranges(section: Section, key: str, raw: Any, count: int | None) -> Any:
    """A list of [first, last] vertex ranges (each covering at least one edge), or INVALID."""
    if not isinstance(raw, (list, tuple)) or not raw:
        section.problem(key, f"expected a list of [first, last] vertex-index ranges, got {show(raw)}")
        return INVALID
    if integer_pair(raw) is not None:         # a single range written without the outer list
        raw = [raw]
    ranges = [_one_range(section, f"{key}[{index}]", item, count) for index, item in enumerate(raw)]
    return INVALID if any(r is INVALID for r in ranges) else tuple(ranges)


def _one_range(section: Section, key: str, item: Any, count: int | None) -> Any:
    pair = integer_pair(item)
    if pair is None:
        section.problem(key, f"expected [first, last] vertex indices, got {show(item)}")
        return INVALID
    if count is not None:
        outside = [v for v in pair if not 0 <= v < count]
        if outside:
            section.problem(key, f"index {outside[0]} outside the contour (vertices 0..{count - 1})")
            return INVALID
    if pair[0] == pair[1]:
        section.problem(key, f"[{pair[0]}, {pair[1]}] covers no edge; give [first, last] with "
                             "first != last (first > last wraps past vertex 0)")
        return INVALID
    return pair


def _check_overlaps(section: Section, named: list[tuple[str, tuple[int, int]]], count: int | None) -> bool:
    """One problem per pair of ranges sharing an edge (touching at a vertex is fine)."""
    if count is None:
        return True
    ok = True
    covered = [(name, _range_edges(pair, count)) for name, pair in named]
    for i in range(len(covered)):
        for j in range(i + 1, len(covered)):
            if covered[i][1] & covered[j][1]:
                section.problem(covered[j][0], f"overlaps {section.key_path(covered[i][0])} "
                                               f"(both cover edge {min(covered[i][1] & covered[j][1])})")
                ok = False
    return ok


def _parse_loads(root: Section, count: int | None) -> LoadsConfig:
    section = root.sub("loads", ("contact", "support", "clamp"))
    values = {}
    for key in ("contact", "support"):
        raw = section.present(key)
        values[key] = None if raw is MISSING else _vertex_ranges(section, key, raw, count)
    named = [(f"{key}[{i}]", pair) for key in ("contact", "support")
             if isinstance(values[key], tuple) for i, pair in enumerate(values[key])]
    _check_overlaps(section, named, count)
    return LoadsConfig(**values, clamp=section.boolean("clamp", LoadsConfig.clamp))


def _parse_forces(root: Section, count: int | None) -> ForcesConfig:
    section = root.sub("forces", ("regions",))
    raw = section.present("regions")
    if raw is MISSING:
        return ForcesConfig()
    material = root.raw.get("material") if isinstance(root.raw, Mapping) else None
    if not isinstance(material, Mapping) or material.get("E") is None:
        section.problem("regions", "forces need material.E (tractions, and so forces, scale with "
                                   "Young's modulus); set material.E or remove forces.regions")
    if isinstance(raw, Mapping):
        names = [str(name) for name in raw]
        items = list(raw.values())
        keys = [f"regions.{name}" for name in names]
    else:
        if not isinstance(raw, (list, tuple)) or not raw:
            section.problem("regions", "expected a list of [first, last] vertex-index ranges or a "
                                       f"mapping name -> [first, last], got {show(raw)}")
            return ForcesConfig(regions=INVALID)
        if integer_pair(raw) is not None:
            raw = [raw]
        items = list(raw)
        names = [f"region{i}" for i in range(len(items))]
        keys = [f"regions[{i}]" for i in range(len(items))]
    named, valid = [], True
    for name, key, item in zip(names, keys, items):
        pair = _one_range(section, key, item, count)
        if pair is INVALID:
            valid = False
            continue
        named.append((name, key, pair))
    if not _check_overlaps(section, [(key, pair) for _, key, pair in named], count):
        valid = False
    return ForcesConfig(regions=tuple((name, pair) for name, _, pair in named) if valid else INVALID)
