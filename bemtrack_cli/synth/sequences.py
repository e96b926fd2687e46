"""Synthetic image sequences with ground truth from a plane-stress FEM (not from the tracker's BEM).

A body (reference contour, fiducials, material, clamped and loaded edges) is solved once per unit
load with ``core.fem`` (P2 triangles); frame k then shows the body deformed by ``load_k`` times that
field and moved by a similarity pose ``r′ = X + S·R(θ)·(r + u)``, rendered anti-aliased (polygons
filled at 4× supersampling, area-downsampled), blurred and noised. The sets follow Table 1 of
Greminger & Nelson (2008): ``control``, ``occlusion`` (a tube of another grey sliding over the base,
covering 30–40 % of the boundary), ``spurious`` (background clutter behind the body whose edges lie
next to its boundary: fibres, wires, touching bars and blobs, a shade patch; plus object-grey blobs
on differently lit patches away from it) and ``training`` (4 frames with other poses, loads and
clutter, for the edge classifier).

Everything is deterministic for a seed: the scene plan and the pixel noise draw from two streams
spawned from ``SeedSequence([seed, body, set])``. Coordinates: (x, y) = (col, row).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..core.geometry import Pose, apply_pose, turning_angles_deg, vertex_normals
from . import fem

__all__ = [
    "BODY_NAMES",
    "SET_NAMES",
    "Body",
    "Pose",
    "FrameTruth",
    "BodyModel",
    "gripper_body",
    "cell_body",
    "cell_push_body",
    "cell_aspiration_body",
    "block_body",
    "beam_body",
    "truth_loads",
    "get_body",
    "body_model",
    "apply_pose",
    "render",
    "covered_fraction",
    "make_sequence",
    "sequence_parameters",
]

SET_NAMES = ("control", "occlusion", "spurious", "training")
IMAGE_SHAPE = (480, 640)  # rows, cols: non-square on purpose
INIT_POSE_XY = (320.0, 240.0)
OBJECT_GREY = 60.0
BACKGROUND_GREY = 200.0
OCCLUDER_GREY = 130.0
PIPETTE_GREY = 40.0
PROBE_GREY = 150.0  # the bright glass probes of the newer bodies (indenter, pipettes): their
# contact edge with the body (grey 60) keeps a contrast of 90, so the loaded boundary stays visible
BLUR_SIGMA = 1.0
NOISE_SIGMA = 3.0
SUPERSAMPLE = 4
CONTOUR_SPACING = 1.0  # px between truth contour samples (reference length)
SEQUENCE_FRAMES = 8
TRAINING_FRAMES = 4
OCCLUDED_FRACTION_RANGE = (0.32, 0.38)  # slides within the required 30–40 %
MAX_ROTATION_DEG, MAX_SHIFT_PX, MAX_SCALE_CHANGE = 4.0, 15.0, 0.02
TOUCHING_GREY_RANGE = (95.0, 120.0)  # clutter next to or under the body: its outline stays 60 | bright
DARK_GREY_RANGE = (10.0, 30.0)  # dark clutter, only away from the body
N_FIBRES = 80
FIBRE_OFFSET = (-6.0, 14.0)
FIBRE_SPREAD_DEG = 30.0
CLUTTER_CORNER_DEG = 30.0  # polygon vertices turning more than this split the outline into runs


# --------------------------------------------------------------------------------------- bodies
@dataclass(frozen=True)
class Body:
    """A test body in reference px. Edge i runs from ``contour[i]`` to ``contour[i + 1]``."""

    name: str
    contour: np.ndarray  # (n, 2), counter-clockwise (positive shoelace area)
    fiducials: np.ndarray  # (f, 2), reference px
    E: float
    nu: float
    clamped_edges: tuple[int, ...]
    loaded_edges: tuple[int, ...]
    traction_direction: np.ndarray  # (2,) unit traction on the loaded edges (uniform)
    tip_deflection: float  # px: largest boundary displacement at load factor 1
    mesh_size: float  # px: FEM element size for the sample data
    # Optional traction profile t(x, n) on the loaded edges (points and outward normals shaped
    # (2, ...), returns (2, ...)), peak magnitude 1; None = the uniform ``traction_direction``.
    traction_profile: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    profile_description: str = "uniform"
    probe: str | None = None  # what is drawn at the load: 'pipette' (dark bar, the cell's),
    # 'push' (bright bar), 'indenter' (bright disc), 'aspiration' (bright pipette walls)

    def edge(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self.contour[i], self.contour[(i + 1) % len(self.contour)]

    def edge_range(self, edges: Sequence[int]) -> tuple[int, int]:
        """The inclusive vertex range [first, last] of a contiguous (possibly wrapping) edge set."""
        n = len(self.contour)
        chosen = set(int(e) % n for e in edges)
        first = next(e for e in sorted(chosen) if (e - 1) % n not in chosen)
        count = len(chosen)
        return first, (first + count) % n

    @property
    def regions(self) -> dict[str, tuple[int, int]]:
        """Named truth regions as vertex ranges: 'contact' (loaded edges), 'support' (clamped)."""
        return {"contact": self.edge_range(self.loaded_edges), "support": self.edge_range(self.clamped_edges)}

    def traction(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Traction at load factor 1 and unit peak, (2, ...) from points/normals (2, ...)."""
        if self.traction_profile is not None:
            return self.traction_profile(points, normals)
        return np.asarray(self.traction_direction, float).reshape((2,) + (1,) * (np.ndim(points) - 1)) \
            + 0.0 * points


def gripper_body() -> Body:
    """The compliant gripper jaw of configs/gripper.yaml: clamped at its base, pushed on its finger."""
    contour = np.array([[-160, -25], [110, -25], [150, -60], [175, -45], [135, 25], [-160, 25]], float)
    finger_start, finger_end = contour[2], contour[3]
    along = (finger_end - finger_start) / np.linalg.norm(finger_end - finger_start)
    outward = np.array([along[1], -along[0]])  # right-hand normal of a CCW edge points out
    return Body(
        name="gripper",
        contour=contour,
        fiducials=np.array([[-130, 0], [-60, 0], [0, 0], [60, 0], [110, 0], [150, -45]], float),
        E=2.0e11,
        nu=0.3,
        clamped_edges=(5,),  # x = −160, vertices 5 → 0
        loaded_edges=(2,),  # finger's outer edge, (150, −60) → (175, −45)
        traction_direction=-outward,  # a pressure: the gripped part pushes the finger back
        tip_deflection=12.0,
        mesh_size=5.0,
    )


def cell_body(radius: float = 60.0, sides: int = 96) -> Body:
    """A round cell held on its left (clamped arc ±20°) and indented from the right (±7.5° arc)."""
    angles = 2.0 * np.pi * np.arange(sides) / sides
    contour = radius * np.column_stack([np.cos(angles), np.sin(angles)])
    mid_angles = np.rad2deg(angles + np.pi / sides)
    wrapped = (mid_angles + 180.0) % 360.0 - 180.0  # in (−180, 180]
    clamped = tuple(int(i) for i in np.flatnonzero(np.abs(np.abs(wrapped) - 180.0) <= 20.0))
    loaded = tuple(int(i) for i in np.flatnonzero(np.abs(wrapped) <= 7.5))
    fiducials = np.array([[0, 0], [30, 0], [-30, 0], [0, 30], [0, -30], [45, 0]], float)
    return Body(
        name="cell",
        contour=contour,
        fiducials=fiducials,
        E=1.0e4,
        nu=0.45,
        clamped_edges=clamped,
        loaded_edges=loaded,
        traction_direction=np.array([-1.0, 0.0]),  # the pipette pushes towards −x
        tip_deflection=8.0,
        mesh_size=4.0,
        probe="pipette",
    )


def cell_push_body() -> Body:
    """A larger push: radius 70 px, clamped on its left, pushed 12 px (17 % of the radius)."""
    base = cell_body(radius=70.0)
    return Body(**{**vars(base), "name": "cell-push", "tip_deflection": 12.0, "mesh_size": 3.0,
                   "probe": "push",
                   "fiducials": np.array([[0, 0], [35, 0], [-35, 0], [0, 35], [0, -35], [55, 0],
                                          [70, 0]], float)})


ASPIRATION_HALF_ANGLE_DEG = 12.0
PIPETTE_WALL_PX = 6.0


def cell_aspiration_body() -> Body:
    """Micropipette aspiration: suction (traction along the outward normal) on the ±12° arc of a
    radius-70 cell held on its left draws that part 12 px into a pipette lying against it."""
    base = cell_body(radius=70.0)
    angles = np.rad2deg(2.0 * np.pi * (np.arange(96) + 0.5) / 96)
    wrapped = (angles + 180.0) % 360.0 - 180.0
    aspirated = tuple(int(i) for i in np.flatnonzero(np.abs(wrapped) <= ASPIRATION_HALF_ANGLE_DEG))
    return Body(**{**vars(base), "name": "cell-aspiration", "loaded_edges": aspirated,
                   "traction_direction": np.array([1.0, 0.0]), "tip_deflection": 12.0,
                   "mesh_size": 3.0, "probe": "aspiration",
                   "traction_profile": lambda x, n: n + 0.0 * x,  # suction: pulls along the normal
                   "profile_description": "uniform suction along the outward normal",
                   "fiducials": np.array([[0, 0], [35, 0], [-35, 0], [0, 35], [0, -35], [55, 0],
                                          [70, 0]], float)})


INDENTER_SIGMA_PX = 12.5  # Gaussian pressure p(x) = exp(−x²/2σ²): 2σ = 25 px wide


def _gaussian_pressure(x: np.ndarray, n: np.ndarray) -> np.ndarray:
    """A round indenter at x = 0 pressing along −n with peak pressure 1 and width 2σ = 25 px."""
    pressure = np.exp(-0.5 * (x[0] / INDENTER_SIGMA_PX) ** 2)
    return -pressure * n


def block_body() -> Body:
    """A soft 160×110 px block clamped on its bottom face, indented 16 px (15 % of its height) in
    the middle of its top face by a round indenter (Gaussian pressure, 2σ = 25 px)."""
    contour = np.array([[-80, -55], [80, -55], [80, 55], [-80, 55]], float)
    return Body(
        name="block",
        contour=contour,
        fiducials=np.array([[0, -55], [0, -40], [0, 0], [-50, 0], [50, 0], [0, 40], [-40, -40],
                            [40, -40], [-80, 0], [80, 0]], float),
        E=1.0e4,
        nu=0.3,
        clamped_edges=(2,),  # y = +55 (bottom in the image)
        loaded_edges=(0,),  # y = −55, the top face
        traction_direction=np.array([0.0, 1.0]),
        tip_deflection=16.0,
        mesh_size=2.5,
        traction_profile=_gaussian_pressure,
        profile_description=f"Gaussian pressure exp(-x^2/2s^2), s = {INDENTER_SIGMA_PX} px, along -n",
        probe="indenter",
    )


def beam_body() -> Body:
    """A long thin beam (300×20 px) clamped at its left end and bent by a uniform shear on its tip
    face until the tip deflects 30 px (1.5 thicknesses, 10 % of the length)."""
    contour = np.array([[-150, -10], [150, -10], [150, 10], [-150, 10]], float)
    return Body(
        name="beam",
        contour=contour,
        fiducials=np.array([[-100, 0], [-50, 0], [0, 0], [50, 0], [100, 0], [145, 0], [150, 0]], float),
        E=1.0e6,
        nu=0.3,
        clamped_edges=(3,),  # x = −150
        loaded_edges=(1,),  # the tip face x = +150
        traction_direction=np.array([0.0, 1.0]),
        tip_deflection=30.0,
        mesh_size=2.0,
    )


_BODIES: dict[str, Callable[[], Body]] = {"gripper": gripper_body, "cell": cell_body,
                                          "block": block_body, "cell-push": cell_push_body,
                                          "cell-aspiration": cell_aspiration_body,
                                          "beam": beam_body}
BODY_NAMES = tuple(_BODIES)


def get_body(name: str) -> Body:
    if name not in _BODIES:
        raise ValueError(f"unknown body {name!r}; allowed: {', '.join(BODY_NAMES)}")
    return _BODIES[name]()


# --------------------------------------------------------------------------------------- FEM truth
@dataclass(frozen=True)
class BodyModel:
    """A body's FEM field per unit load factor and its truth contour samples (reference px)."""

    body: Body
    unit_field: fem.FemField  # field of traction ``traction_max`` on the loaded edges (load = 1)
    traction_max: float  # Pa (per unit thickness): traction magnitude at load factor 1
    reference_contour: np.ndarray  # (m, 2) FEM boundary polygon, CCW from vertex 0, ~1 px spacing

    def displacement(self, reference_xy: np.ndarray, load: float) -> np.ndarray:
        return self.unit_field.displacement(reference_xy) * float(load)


def _dense_boundary(field_: fem.FemField, spacing: float) -> np.ndarray:
    """The FEM boundary polygon: every boundary facet cut into an even number of pieces ≤ spacing.

    Even so that the P2 mid-side nodes, like the vertices, are samples of the truth contour.
    """
    loop = field_.points[fem.boundary_loop(field_.points, field_.triangles)]
    ends = np.roll(loop, -1, axis=0)
    pieces = 2 * np.maximum(1, np.ceil(np.linalg.norm(ends - loop, axis=1) / (2 * spacing)).astype(int))
    return np.vstack([a + np.arange(k)[:, None] / k * (b - a) for a, b, k in zip(loop, ends, pieces)])


def _solve_unit_traction(body: Body, mesh_size: float) -> fem.FemField:
    points, triangles = fem.mesh_polygon(body.contour, mesh_size)
    loads = [fem.TractionEdge(*body.edge(i), body.traction_profile or body.traction_direction)
             for i in body.loaded_edges]
    clamps = [body.edge(i) for i in body.clamped_edges]
    return fem.solve_plane_stress(points, triangles, body.E, body.nu, clamps, loads)


@functools.lru_cache(maxsize=8)
def body_model(body_name: str, mesh_size: float | None = None) -> BodyModel:
    """Solve the body once for a unit traction and scale it to the body's tip deflection.

    Cached: the sequences of one body share one solve (the problem is linear in the load).
    """
    body = get_body(body_name)
    unit = _solve_unit_traction(body, body.mesh_size if mesh_size is None else float(mesh_size))
    contour = _dense_boundary(unit, CONTOUR_SPACING)
    peak = float(np.max(np.linalg.norm(unit.displacement(contour), axis=1)))
    traction_max = body.tip_deflection / peak
    return BodyModel(body, unit.scaled(traction_max), traction_max, contour)


# --------------------------------------------------------------------------------------- truth loads
LOAD_UNITS = ("force: traction units (Pa, per unit thickness) x image px, image axes; moment: "
              "x image px^2 about the image point of the reference origin (the pose's x, y), "
              "M = x fy - y fx; frame k = load_k x the load-1 resultant, rotated by the pose "
              "rotation, force x scale, moment x scale^2")


def _rotated(vector: np.ndarray, rotation_deg: float) -> np.ndarray:
    theta = np.deg2rad(rotation_deg)
    c, s = np.cos(theta), np.sin(theta)
    return np.array([c * vector[0] - s * vector[1], s * vector[0] + c * vector[1]])


def traction_profile(model: BodyModel, spacing: float = 1.0) -> dict:
    """The applied traction at load factor 1 along the loaded edges (reference px and axes)."""
    body = model.body
    points, tractions = [], []
    for i in body.loaded_edges:
        a, b = body.edge(i)
        length = float(np.linalg.norm(b - a))
        k = max(2, int(np.ceil(length / spacing)))
        xy = a + (np.arange(k) + 0.5)[:, None] / k * (b - a)
        along = (b - a) / length
        normal = np.repeat(np.array([[along[1]], [-along[0]]]), k, axis=1)
        points.append(xy)
        tractions.append(model.traction_max * body.traction(xy.T, normal).T)
    return {"reference_xy": np.round(np.vstack(points), 4).tolist(),
            "traction": np.vstack(tractions).tolist()}


def unit_resultants(model: BodyModel) -> dict[str, np.ndarray]:
    """(fx, fy, moment) at load factor 1 in reference axes and px: the applied loads on the
    contact region and the support reactions (from the FEM's nodal forces)."""
    return {"contact": model.unit_field.applied_resultant(), "support": model.unit_field.reaction_resultant()}


def truth_loads(model: BodyModel, frames: Sequence) -> dict:
    """Per-frame truth loads on each named region, JSON-ready (see ``LOAD_UNITS``)."""
    unit = unit_resultants(model)
    per_frame = []
    for k, frame in enumerate(frames):
        row = {"frame": k, "load": float(frame.load)}
        for name, (fx, fy, moment) in unit.items():
            force = _rotated(np.array([fx, fy]), frame.pose.rotation_deg) * frame.load * frame.pose.scale
            row[name] = {"fx": float(force[0]), "fy": float(force[1]),
                         "moment": float(moment * frame.load * frame.pose.scale ** 2)}
        per_frame.append(row)
    return {"units": LOAD_UNITS, "regions": {k: list(v) for k, v in model.body.regions.items()},
            "unloaded": "every other part of the boundary is traction-free",
            "frames": per_frame, "traction_profile": {"contact": traction_profile(model)}}


# --------------------------------------------------------------------------------------- poses
def _drift(rng: np.random.Generator, limit: float, t: np.ndarray) -> np.ndarray:
    """A smooth path from 0: a ramp (1 − cos πt)/2 plus a bump sin(πt)/2, never beyond ±limit."""
    ramp, bump = rng.uniform(-0.6, 0.6) * limit, rng.uniform(-0.8, 0.8) * limit
    return ramp * (1.0 - np.cos(np.pi * t)) / 2.0 + bump * np.sin(np.pi * t) / 2.0


def _drifting_poses(rng: np.random.Generator, n_frames: int) -> list[Pose]:
    t = np.linspace(0.0, 1.0, n_frames)
    dx, dy = _drift(rng, MAX_SHIFT_PX, t), _drift(rng, MAX_SHIFT_PX, t)
    rotation, scale = _drift(rng, MAX_ROTATION_DEG, t), 1.0 + _drift(rng, MAX_SCALE_CHANGE, t)
    x0, y0 = INIT_POSE_XY
    return [Pose.from_degrees(float(x0 + dx[k]), float(y0 + dy[k]), float(rotation[k]), float(scale[k]))
            for k in range(n_frames)]


#: the pose parameters a set can keep still (``still=``): x, y (px), rotation, scale
POSE_PARAMETERS = ("x", "y", "rotation", "scale")


def _held_still(poses: list[Pose], still: Sequence[str]) -> list[Pose]:
    """``poses`` with the ``still`` parameters at frame 0's values (the init pose's). Applied
    after the draws, so the other parameters are those of the set without ``still``."""
    unknown = sorted(set(still) - set(POSE_PARAMETERS))
    if unknown:
        raise ValueError(f"still: unknown pose parameter(s) {', '.join(unknown)}; "
                         f"expected any of {', '.join(POSE_PARAMETERS)}")
    first = poses[0]
    return [Pose(first.x if "x" in still else p.x, first.y if "y" in still else p.y,
                 first.theta if "rotation" in still else p.theta,
                 first.scale if "scale" in still else p.scale) for p in poses]


def _random_poses(rng: np.random.Generator, n_frames: int) -> list[Pose]:
    """Frame 0 at the init pose, the others independent draws within the drift limits."""
    x0, y0 = INIT_POSE_XY
    poses = [Pose(x0, y0, 0.0, 1.0)]
    for _ in range(n_frames - 1):
        dx, dy = rng.uniform(-MAX_SHIFT_PX, MAX_SHIFT_PX, 2)
        rotation = float(rng.uniform(-MAX_ROTATION_DEG, MAX_ROTATION_DEG))
        scale = float(1.0 + rng.uniform(-MAX_SCALE_CHANGE, MAX_SCALE_CHANGE))
        poses.append(Pose.from_degrees(float(x0 + dx), float(y0 + dy), rotation, scale))
    return poses


# --------------------------------------------------------------------------------------- rendering
def render(
    polygons_with_intensities: Sequence[tuple[np.ndarray, float]],
    shape: tuple[int, int] = IMAGE_SHAPE,
    blur: float = BLUR_SIGMA,
    noise: float = NOISE_SIGMA,
    rng: np.random.Generator | None = None,
    background: float = BACKGROUND_GREY,
    supersample: int = SUPERSAMPLE,
) -> np.ndarray:
    """Paint opaque polygons in order, anti-aliased; then Gaussian blur, add noise, round to uint8.

    Each polygon is filled on a ``supersample``× canvas (a fine pixel is inside when its centre is,
    even-odd rule) and area-averaged back, so a pixel's grey is the covered-area mix. Pixel (col, row)
    has its centre at (x, y) = (col, row). ``rng`` is required when ``noise > 0``.
    """
    rows, cols = shape
    canvas = np.full((rows * supersample, cols * supersample), background, dtype=np.float32)
    for polygon, grey in polygons_with_intensities:
        # Supersampled pixel j covers [j/s − 1/2, (j+1)/s − 1/2) in image x; its centre is x_ss = j.
        fine = (np.asarray(polygon, float) + 0.5) * supersample - 0.5
        # Work in the polygon's bounding box only: clutter items are small next to the frame.
        lo = np.clip(np.floor(fine.min(axis=0)).astype(int), 0, [canvas.shape[1], canvas.shape[0]])
        hi = np.clip(np.ceil(fine.max(axis=0)).astype(int) + 1, 0, [canvas.shape[1], canvas.shape[0]])
        if np.any(hi <= lo):
            continue  # entirely outside the frame
        box = canvas[lo[1]:hi[1], lo[0]:hi[0]]
        box[_centres_inside(fine - lo, box.shape)] = grey
    image = cv2.resize(canvas, (cols, rows), interpolation=cv2.INTER_AREA).astype(np.float64)
    if blur > 0:
        image = cv2.GaussianBlur(image, (0, 0), sigmaX=blur, sigmaY=blur, borderType=cv2.BORDER_REPLICATE)
    if noise > 0:
        if rng is None:
            raise ValueError("render: noise > 0 needs an explicit numpy.random.Generator (rng)")
        image = image + rng.normal(0.0, noise, size=image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def _centres_inside(polygon: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Boolean mask of the pixels whose centres (integer x, y) lie inside the polygon (even-odd).

    An exact scanline fill. cv2.fillPoly was measured to include pixels up to ~0.45 px outside
    the edge (a 1 % area excess for a 30 px ellipse at 4× supersampling, ~0.1 px outward shift of
    the rendered edge), too much bias for sub-pixel ground truth; this rule has none.
    """
    rows, cols = shape
    a, b = polygon, np.roll(polygon, -1, axis=0)
    y_lo, y_hi = np.minimum(a[:, 1], b[:, 1]), np.maximum(a[:, 1], b[:, 1])
    first = np.clip(np.ceil(y_lo), 0, rows).astype(int)  # rows j with y_lo ≤ j < y_hi (half-open:
    last = np.clip(np.ceil(y_hi), 0, rows).astype(int)  # a vertex on a row is counted once)
    counts = np.maximum(last - first, 0)
    edge = np.repeat(np.arange(a.shape[0]), counts)
    row = np.repeat(first, counts) + (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts))
    slope = (b[edge, 0] - a[edge, 0]) / (b[edge, 1] - a[edge, 1])
    x = a[edge, 0] + (row - a[edge, 1]) * slope
    order = np.lexsort((x, row))
    row, x = row[order], x[order]
    # Crossings pair up within a row (an even count per row for a closed polygon).
    starts, ends = slice(0, None, 2), slice(1, None, 2)
    start_col = np.clip(np.ceil(x[starts]), 0, cols).astype(int)
    end_col = np.clip(np.ceil(x[ends]), 0, cols).astype(int)
    steps = np.zeros((rows, cols + 1), dtype=np.int32)
    np.add.at(steps, (row[starts], start_col), 1)
    np.add.at(steps, (row[ends], end_col), -1)
    return np.cumsum(steps, axis=1)[:, :cols] > 0


def _ellipse(center, radii, angle_deg: float = 0.0, sides: int = 48) -> np.ndarray:
    t = 2.0 * np.pi * np.arange(sides) / sides
    local = np.column_stack([radii[0] * np.cos(t), radii[1] * np.sin(t)])
    return apply_pose(local, Pose.from_degrees(center[0], center[1], angle_deg, 1.0))


def _bar(start, end, width: float) -> np.ndarray:
    """A thin rectangle around the segment start → end."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    along = (end - start) / np.linalg.norm(end - start)
    side = 0.5 * width * np.array([-along[1], along[0]])
    return np.array([start - side, end - side, end + side, start + side])


def _rectangle(x0, y0, x1, y1) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


# --------------------------------------------------------------------------------------- occlusion
def covered_fraction(contour_xy: np.ndarray, occluder_xy: np.ndarray) -> float:
    """Fraction of a closed contour's length whose points lie inside the occluder polygon.

    Each sub-segment counts by its midpoint; the contour is ~1 px dense, so this is good to ~0.1 %.
    """
    ends = np.roll(contour_xy, -1, axis=0)
    lengths = np.linalg.norm(ends - contour_xy, axis=1)
    midpoints = 0.5 * (contour_xy + ends)
    inside = fem.points_in_polygon(midpoints, np.asarray(occluder_xy, float))
    return float(np.sum(lengths[inside]) / np.sum(lengths))


def _base_occluder(contour_xy: np.ndarray, base_xy: np.ndarray, target: float) -> tuple[np.ndarray, float]:
    """A tall image-aligned tube from the left reaching over the body's base to cover ``target``.

    The tube's right end is found by bisection on the covered fraction (monotone in that end).
    """
    lo_x, lo_y = contour_xy.min(axis=0)
    hi_x, hi_y = contour_xy.max(axis=0)
    margin = 40.0
    top, bottom = min(lo_y, base_xy[1]) - margin, max(hi_y, base_xy[1]) + margin
    left = lo_x - 3.0 * margin

    def tube(end_x: float) -> np.ndarray:
        return _rectangle(left, top, end_x, bottom)

    a, b = lo_x, hi_x
    for _ in range(40):
        mid = 0.5 * (a + b)
        a, b = (mid, b) if covered_fraction(contour_xy, tube(mid)) < target else (a, mid)
    occluder = tube(0.5 * (a + b))
    return occluder, covered_fraction(contour_xy, occluder)


# --------------------------------------------------------------------------------------- clutter
@dataclass(frozen=True)
class _Clutter:
    """A spurious scene item: a polygon, its grey, its slow drift (px/frame) and its layer."""

    kind: str
    polygon: np.ndarray
    grey: float
    velocity: np.ndarray
    in_front: bool  # drawn over the body (lines crossing it) or behind it (background objects)

    def at(self, frame: int) -> np.ndarray:
        return self.polygon + frame * self.velocity

    def describe(self) -> dict:
        return {"kind": self.kind, "grey": round(self.grey, 3), "in_front": self.in_front,
                "velocity_px_per_frame": np.round(self.velocity, 4).tolist(),
                "polygon_frame0": np.round(self.polygon, 3).tolist()}


def _slow_velocity(rng: np.random.Generator) -> np.ndarray:
    """Half the items stay fixed, the others drift by at most 0.6 px per frame."""
    if rng.random() < 0.5:
        return np.zeros(2)
    return rng.uniform(-0.6, 0.6, 2)


def _clutter(rng: np.random.Generator, contour_xy: np.ndarray, shape: tuple[int, int],
             corners: Sequence[int], focus: int) -> list[_Clutter]:
    """Background clutter whose edges sit next to the body's boundary (cf. Fig. 18 of the paper).

    Everything is drawn behind the body, so its outline stays visible (object grey 60 against the
    background or against a clutter grey of 120–160, never darker):

    - wires (grey 120–160, 1.5–3 px) lying almost parallel to the long edges, running from
      1–5 px under the body out to 3–8 px beyond it, so the body's motion keeps covering and
      uncovering them right at its boundary; and wires parallel to a long edge 4–8 px outside;
    - bars and blobs (grey 120–160) touching the body from outside, their ends under it;
    - a shade patch (grey 120–160) whose edge passes under the body near ``focus`` (the loaded
      finger) at a shallow angle;
    - away from the body: lit patches (grey 120–160) holding blobs of exactly the object's grey
      (same inner side as the body, different outer side), blobs of grey 10–30 or 40–220, a line.

    ``corners`` are the indices of the body's polygon vertices in ``contour_xy`` (CCW, ~1 px
    apart); runs between consecutive corners are its straight (if deformed) edges.
    """
    rows, cols = shape
    n = len(contour_xy)
    items: list[_Clutter] = []
    normals = vertex_normals(contour_xy)
    still = np.zeros(2)

    def touching_grey() -> float:
        return float(rng.uniform(*TOUCHING_GREY_RANGE))

    def run_points(i: int) -> np.ndarray:
        a, b = corners[i], corners[(i + 1) % len(corners)]
        return np.arange(a, b if b > a else b + n) % n

    runs = [run_points(i) for i in range(len(corners))]
    long_runs = [r for r in runs if len(r) >= 120]
    run_weights = np.array([len(r) for r in long_runs], float)
    run_weights /= run_weights.sum()

    def chord(run: np.ndarray, length: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Two contour points ``length`` px apart on ``run`` (10 px from its corners), outward normal."""
        length = min(length, len(run) - 20)
        first = int(rng.integers(10, len(run) - 10 - int(length) + 1))
        p, q = contour_xy[run[first]], contour_xy[run[first + int(length)]]
        along = (q - p) / np.linalg.norm(q - p)
        return p, q, np.array([along[1], -along[0]])

    for k in range(4):  # wires crossing under the boundary at a shallow angle
        run = long_runs[rng.choice(len(long_runs), p=run_weights)]
        p, q, out = chord(run, rng.uniform(110.0, 220.0))
        under, beyond = -rng.uniform(1.0, 5.0), rng.uniform(3.0, 8.0)
        o0, o1 = (under, beyond) if k % 2 == 0 else (beyond, under)
        items.append(_Clutter("under_wire", _bar(p + o0 * out, q + o1 * out, rng.uniform(1.5, 3.0)),
                              touching_grey(), still, False))
    for _ in range(2):  # wires parallel to a long edge, a few px outside
        run = long_runs[rng.choice(len(long_runs), p=run_weights)]
        p, q, out = chord(run, rng.uniform(80.0, 160.0))
        o0, o1 = rng.uniform(4.0, 8.0, 2)
        items.append(_Clutter("parallel_wire", _bar(p + o0 * out, q + o1 * out, rng.uniform(1.5, 3.0)),
                              touching_grey(), still, False))

    for _ in range(N_FIBRES):  # short fibres (debris) lying around the boundary, some under it
        index = int(rng.integers(n))
        tangent = np.array([-normals[index, 1], normals[index, 0]])
        center = contour_xy[index] + rng.uniform(*FIBRE_OFFSET) * normals[index] + rng.uniform(-5, 5) * tangent
        angle = np.arctan2(tangent[1], tangent[0]) + np.deg2rad(rng.uniform(-FIBRE_SPREAD_DEG, FIBRE_SPREAD_DEG))
        half = 0.5 * rng.uniform(8.0, 35.0) * np.array([np.cos(angle), np.sin(angle)])
        items.append(_Clutter("fibre", _bar(center - half, center + half, rng.uniform(2.0, 3.0)),
                              touching_grey(), still, False))

    interior = np.concatenate([r[15:-15] for r in runs if len(r) > 40])
    for index in rng.choice(interior, size=3, replace=False):  # bars touching from outside
        angle = np.deg2rad(rng.uniform(-60.0, 60.0))
        c, s = np.cos(angle), np.sin(angle)
        direction = np.array([c * normals[index, 0] - s * normals[index, 1],
                              s * normals[index, 0] + c * normals[index, 1]])
        start = contour_xy[index] - rng.uniform(2.0, 5.0) * normals[index]
        items.append(_Clutter("touching_bar", _bar(start, start + rng.uniform(30.0, 90.0) * direction,
                                                    rng.uniform(4.0, 12.0)), touching_grey(), still, False))
    for index in rng.choice(interior, size=2, replace=False):  # blobs touching from outside
        radius = rng.uniform(10.0, 22.0)
        center = contour_xy[index] + normals[index] * 0.8 * radius  # overlaps the edge a little
        items.append(_Clutter("touching_blob", _ellipse(center, (radius, radius * rng.uniform(0.6, 1.0)),
                                                         rng.uniform(0, 180)), touching_grey(), still, False))

    # A shade patch whose edge passes near the focus point at 5–25° to the boundary there.
    tangent = np.array([-normals[focus, 1], normals[focus, 0]])
    angle = np.deg2rad(rng.choice([-1.0, 1.0]) * rng.uniform(5.0, 25.0))
    c, s = np.cos(angle), np.sin(angle)
    along = np.array([c * tangent[0] - s * tangent[1], s * tangent[0] + c * tangent[1]])
    away = np.array([along[1], -along[0]])
    if np.dot(away, normals[focus]) < 0:
        away = -away
    through = contour_xy[focus] + rng.uniform(-4.0, 6.0) * normals[focus]
    half, depth = rng.uniform(60.0, 120.0), rng.uniform(80.0, 140.0)
    patch = np.array([through - half * along, through + half * along,
                      through + half * along + depth * away, through - half * along + depth * away])
    items.append(_Clutter("shade_patch", patch, touching_grey(), still, False))

    def free_spot(pad: float) -> np.ndarray:
        # Somewhere in the frame but away from the body's bounding box, so it does not hide it.
        lo, hi = contour_xy.min(axis=0) - pad, contour_xy.max(axis=0) + pad
        for _ in range(200):
            spot = rng.uniform([pad, pad], [cols - pad, rows - pad])
            if np.any(spot < lo) or np.any(spot > hi):
                return spot
        return np.array([pad, pad])

    for _ in range(2):
        center = free_spot(50.0)
        size = rng.uniform(70.0, 110.0, 2)
        patch = _rectangle(*(center - size / 2), *(center + size / 2))
        velocity = _slow_velocity(rng)
        items.append(_Clutter("lit_patch", patch, rng.uniform(120.0, 160.0), velocity, False))
        blob = _ellipse(center, rng.uniform(14.0, 24.0, 2), rng.uniform(0, 180))
        items.append(_Clutter("object_grey_blob_on_patch", blob, OBJECT_GREY, velocity, False))
    for _ in range(3):
        center = free_spot(30.0)
        grey = rng.uniform(*DARK_GREY_RANGE) if rng.random() < 0.5 else rng.uniform(40.0, 220.0)
        items.append(_Clutter("blob", _ellipse(center, rng.uniform(8.0, 28.0, 2), rng.uniform(0, 180)),
                              grey, _slow_velocity(rng), False))
    start = free_spot(20.0)
    end = np.clip(start + rng.uniform(-150.0, 150.0, 2), 0, [cols - 1, rows - 1])
    if np.linalg.norm(end - start) > 10.0:
        items.append(_Clutter("line", _bar(start, end, rng.uniform(1.5, 3.0)), rng.uniform(*DARK_GREY_RANGE),
                              _slow_velocity(rng), False))
    return items


# --------------------------------------------------------------------------------------- sequences
@dataclass
class FrameTruth:
    """One rendered frame and its truth (image coordinates, px)."""

    image: np.ndarray  # (rows, cols) uint8
    pose: Pose
    load: float  # load factor in [0, 1]; traction = load × BodyModel.traction_max
    fiducials_xy: np.ndarray  # (f, 2) = pose(ref + u_FEM(ref))
    contour_xy: np.ndarray  # (m, 2) deformed FEM boundary polygon, CCW from vertex 0
    covered_fraction: float | None = None  # occlusion set: share of the boundary under the tube


@dataclass
class _FramePlan:
    pose: Pose
    load: float
    fiducials_xy: np.ndarray
    contour_xy: np.ndarray
    layers: list[tuple[np.ndarray, float]]
    covered_fraction: float | None = None


@dataclass
class _SequencePlan:
    frames: list[_FramePlan]
    noise_rng: np.random.Generator
    parameters: dict = field(default_factory=dict)


def _check_names(body_name: str, set_name: str) -> None:
    if body_name not in _BODIES:
        raise ValueError(f"unknown body {body_name!r}; allowed: {', '.join(BODY_NAMES)}")
    if set_name not in SET_NAMES:
        raise ValueError(f"unknown set {set_name!r}; allowed: {', '.join(SET_NAMES)}")


def _pipette(model: BodyModel, pose: Pose, load: float) -> np.ndarray:
    """A thin bar along the load direction whose end sits on the indented boundary (drawn behind)."""
    body = model.body
    starts = np.array([body.edge(i)[0] for i in body.loaded_edges])
    ends = np.array([body.edge(i)[1] for i in body.loaded_edges])
    contact_ref = 0.5 * (starts.mean(axis=0) + ends.mean(axis=0))
    contact = contact_ref + model.displacement(contact_ref[None], load)[0]
    push = body.traction_direction / np.linalg.norm(body.traction_direction)
    width = 0.8 * float(np.sum(np.linalg.norm(ends - starts, axis=1)))  # a bit narrower than the load
    # Start 3 px inside the body (hidden behind it) so the bar visibly touches the boundary.
    bar_ref = _bar(contact + 3.0 * push, contact - 260.0 * push, width)
    return apply_pose(bar_ref, pose)


def _loaded_point(model: BodyModel, load: float) -> tuple[np.ndarray, np.ndarray]:
    """The deformed middle of the loaded edges (reference px) and the unit outward normal there."""
    body = model.body
    mids = np.array([0.5 * (a + b) for a, b in (body.edge(i) for i in body.loaded_edges)])
    middle = mids[np.argmin(np.linalg.norm(mids - mids.mean(axis=0), axis=1))]
    normals = vertex_normals(body.contour)
    nearest = int(np.argmin(np.linalg.norm(body.contour - middle, axis=1)))
    normal = normals[nearest]
    if len(body.loaded_edges) == 1:  # a single edge: its own normal
        a, b = body.edge(body.loaded_edges[0])
        along = (b - a) / np.linalg.norm(b - a)
        normal = np.array([along[1], -along[0]])
    return middle + model.displacement(middle[None], load)[0], normal


def _probe_layers(model: BodyModel, pose: Pose, load: float) -> list[tuple[np.ndarray, float]]:
    """What touches the body at its load, drawn behind it (its outline stays the body's own)."""
    probe = model.body.probe
    if probe == "pipette":
        return [(_pipette(model, pose, load), PIPETTE_GREY)]
    if probe == "push":
        return [(_pipette(model, pose, load), PROBE_GREY)]
    if probe == "indenter":
        contact, normal = _loaded_point(model, load)
        radius = 2.0 * INDENTER_SIGMA_PX
        disc = _ellipse(contact + (radius - 3.0) * normal, (radius, radius), 0.0, sides=64)
        stem = _bar(contact + radius * normal, contact + 300.0 * normal, radius)
        return [(apply_pose(stem, pose), PROBE_GREY), (apply_pose(disc, pose), PROBE_GREY)]
    if probe == "aspiration":
        # Two walls along the pipette axis (the normal at the arc's middle, undeformed), their
        # inner faces at the ends of the aspirated arc; they start 3 px inside the cell (hidden).
        body = model.body
        ends = [body.edge(i)[k] for i in body.loaded_edges for k in (0, 1)]
        middle, normal = _loaded_point(model, 0.0)
        side = np.array([-normal[1], normal[0]])
        half_gap = float(np.max(np.abs((np.array(ends) - middle) @ side)))
        start = float(np.min((np.array(ends) - middle) @ normal)) - 3.0
        walls = []
        for sign in (-1.0, 1.0):
            offset = middle + sign * (half_gap + 0.5 * PIPETTE_WALL_PX) * side
            walls.append((apply_pose(_bar(offset + start * normal, offset + 260.0 * normal,
                                          PIPETTE_WALL_PX), pose), PROBE_GREY))
        return walls
    return []


def _plan_sequence(body_name: str, set_name: str, seed: int, mesh_size: float | None,
                   noise: float = NOISE_SIGMA, still: Sequence[str] = ()) -> _SequencePlan:
    _check_names(body_name, set_name)
    model = body_model(body_name, mesh_size)
    body = model.body
    seeds = np.random.SeedSequence([int(seed), BODY_NAMES.index(body_name), SET_NAMES.index(set_name)])
    plan_rng, noise_rng = (np.random.default_rng(s) for s in seeds.spawn(2))

    if set_name == "training":
        n_frames = TRAINING_FRAMES
        poses = _random_poses(plan_rng, n_frames)
        loads = np.concatenate([[0.0], plan_rng.uniform(0.2, 1.0, n_frames - 1)])
    else:
        n_frames = SEQUENCE_FRAMES
        poses = _drifting_poses(plan_rng, n_frames)
        loads = np.linspace(0.0, 1.0, n_frames)
    poses = _held_still(poses, still)

    clutter: list[_Clutter] = []
    clutter_log: list[list[dict]] = []
    frames: list[_FramePlan] = []
    targets = np.linspace(*OCCLUDED_FRACTION_RANGE, n_frames)
    # Clutter placement: the polygon's corners in the dense contour (a round body has none: its
    # whole outline is one run), and the loaded edge's middle.
    corner_vertices = body.contour[turning_angles_deg(body.contour) > CLUTTER_CORNER_DEG]
    if not len(corner_vertices):
        corner_vertices = body.contour[:1]
    corners = [int(np.argmin(np.linalg.norm(model.reference_contour - v, axis=1))) for v in corner_vertices]
    loaded_mid = np.mean([0.5 * (a + b) for a, b in (body.edge(i) for i in body.loaded_edges)], axis=0)
    focus = int(np.argmin(np.linalg.norm(model.reference_contour - loaded_mid, axis=1)))
    for k, (pose, load) in enumerate(zip(poses, loads)):
        contour = apply_pose(model.reference_contour + model.displacement(model.reference_contour, load), pose)
        fiducials = apply_pose(body.fiducials + model.displacement(body.fiducials, load), pose)
        if set_name == "spurious" and k == 0:
            clutter = _clutter(plan_rng, contour, IMAGE_SHAPE, corners, focus)
            clutter_log.append([c.describe() for c in clutter])
        elif set_name == "training":
            clutter = _clutter(plan_rng, contour, IMAGE_SHAPE, corners, focus)  # new clutter every frame
            clutter_log.append([c.describe() for c in clutter])
        frame_index = 0 if set_name == "training" else k  # training clutter does not drift
        behind = [(c.at(frame_index), c.grey) for c in clutter if not c.in_front]
        in_front = [(c.at(frame_index), c.grey) for c in clutter if c.in_front]
        layers = behind
        layers = layers + _probe_layers(model, pose, load)
        layers = layers + [(contour, OBJECT_GREY)] + in_front
        covered = None
        if set_name == "occlusion":
            base = apply_pose(np.mean([body.edge(i)[0] for i in body.clamped_edges], axis=0)[None], pose)[0]
            occluder, covered = _base_occluder(contour, base, targets[k])
            layers = layers + [(occluder, OCCLUDER_GREY)]
        frames.append(_FramePlan(pose, float(load), fiducials, contour, layers, covered))

    parameters = {
        "generator": "bemtrack_cli.synth.sequences",
        "body": body.name,
        "set": set_name,
        "seed": int(seed),
        "seed_sequence_entropy": [int(seed), BODY_NAMES.index(body_name), SET_NAMES.index(set_name)],
        "frames": n_frames,
        "image_shape_rows_cols": list(IMAGE_SHAPE),
        "object_grey": OBJECT_GREY,
        "background_grey": BACKGROUND_GREY,
        "blur_sigma_px": BLUR_SIGMA,
        "noise_sigma_grey": float(noise),
        "still": [name for name in POSE_PARAMETERS if name in still],
        "supersample": SUPERSAMPLE,
        "contour_spacing_px": CONTOUR_SPACING,
        "pose_model": "r' = X + S R(theta) (r + u), R = [[cos, -sin], [sin, cos]] on (x, y)",
        "fem": {
            "element": "ElementVector(ElementTriP2), plane stress, unit thickness",
            "mesh_size_px": float(body.mesh_size if mesh_size is None else mesh_size),
            "nodes": int(model.unit_field.points.shape[0]),
            "triangles": int(model.unit_field.triangles.shape[0]),
            "E": body.E,
            "nu": body.nu,
            "clamped_edges": list(body.clamped_edges),
            "loaded_edges": list(body.loaded_edges),
            "traction_direction": body.traction_direction.tolist(),
            "traction_profile": body.profile_description,
            "traction_max": model.traction_max,
            "max_boundary_displacement_at_load_1_px": body.tip_deflection,
        },
        "reference_contour": body.contour.tolist(),
        "reference_fiducials": body.fiducials.tolist(),
        "poses": [{"x": f.pose.x, "y": f.pose.y, "rotation_deg": f.pose.rotation_deg, "scale": f.pose.scale,
                   "load": f.load} for f in frames],
    }
    if set_name == "occlusion":
        parameters["occluder"] = {"grey": OCCLUDER_GREY, "covered_fraction": [f.covered_fraction for f in frames],
                                  "polygons": [np.round(f.layers[-1][0], 3).tolist() for f in frames]}
    if clutter_log:
        parameters["clutter"] = clutter_log if set_name == "training" else clutter_log[0]
    if body.probe == "pipette":
        parameters["pipette_grey"] = PIPETTE_GREY
    elif body.probe:
        parameters["probe"] = {"kind": body.probe, "grey": PROBE_GREY}
    parameters["loads"] = truth_loads(model, frames)
    return _SequencePlan(frames, noise_rng, parameters)


def make_sequence(body_name: str, set_name: str, seed: int = 0, *, mesh_size: float | None = None,
                  noise: float = NOISE_SIGMA, still: Sequence[str] = ()) -> list[FrameTruth]:
    """Render one set (``control`` | ``occlusion`` | ``spurious`` | ``training``) of a body.

    ``mesh_size`` overrides the body's FEM element size (coarser is faster, for tests).
    ``noise``: the pixel noise's standard deviation in grey levels (0: none). The scene (poses,
    loads, clutter) does not depend on it, so one seed at two noise levels shows the same
    motion: what the noise alone changes. ``still``: pose parameters (:data:`POSE_PARAMETERS`)
    kept at frame 0's values, the others drifting as without it (e.g. ``("rotation",)``: a
    body that does not turn).
    Frame 0 of every set shows the undeformed body at the init pose (320, 240, 0°, 1).
    """
    plan = _plan_sequence(body_name, set_name, seed, mesh_size, noise, still)
    return [FrameTruth(render(f.layers, IMAGE_SHAPE, BLUR_SIGMA, noise, plan.noise_rng), f.pose, f.load,
                       f.fiducials_xy, f.contour_xy, f.covered_fraction) for f in plan.frames]


def sequence_parameters(body_name: str, set_name: str, seed: int = 0, *, mesh_size: float | None = None,
                        noise: float = NOISE_SIGMA, still: Sequence[str] = ()) -> dict:
    """The generator's parameters for one set (JSON-ready): seed, material, load, poses, clutter."""
    return _plan_sequence(body_name, set_name, seed, mesh_size, noise, still).parameters
