"""Frame-to-frame tracking: edges → (classifier) → nearest-edge field → fit → per-frame result.

Pure: images come in as arrays, results go out as dataclasses; the CLI writes the files.
Frame 0 starts from the configured pose with zero traction; every later frame from the previous
good solution. A frame with no edges, or whose fit leaves too few template points on an edge, is
reported as lost (a result, not an exception).

Per frame only the window of ``roi_margin`` around the predicted template (the previous solution)
is converted, blurred, Canny-thresholded and classified, so the cost follows the contour, not the
image; a frame that the window loses is tracked again on the whole frame. ``n_edges`` and the
overlay's edges are those of that window.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .edges import (
    EdgeMap,
    NearestEdge,
    NearestEdgeGrid,
    detect_edges,
    detect_edges_in,
    window_box,
    window_pad,
)
from .error import ErrorMeasure
from .errors import BadFrameError, BemtrackError
from .flow import flow_at
from .forces import support_rotation
from .geometry import rotation
from .mesh import element_geometry
from .model import Model
from .occlusion import COVERED_TOLERANCE, covered_points, interior_reference
from .optimize import FitResult, Pose, TemplateProblem, fit
from .prior import FrameHold, load_prior


@dataclass(frozen=True)
class TrackSettings:
    """Everything that decides how a frame is tracked, with the package's one set of defaults.

    The config dataclasses (:mod:`bemtrack_cli.config`) take their defaults from these fields, so
    a run from Python and the same run from the CLI agree. ``regularization`` is per template
    point (the penalty weight does not depend on the point density); :func:`make_problem`
    multiplies it by the number of template points.
    """

    edge_low: float = 50.0
    edge_high: float = 150.0
    edge_sigma: float = 1.0
    subpixel: bool = True
    measure: ErrorMeasure = ErrorMeasure("cauchy", 1.0)
    method: str = "gn"
    max_iter: int = 50
    tol: float = 1e-3
    regularization: float = 0.5  # strain-energy penalty weight per template point
    distance: str = "line"       # 'line' (edge tangent near the edge point) or 'point' (paper Eq. 2)
    finite_difference: bool = False
    anneal: int = 1              # Cauchy scale stages (2^(k−1)·σ … σ); 1 = the paper's fixed scale
    max_angle_deg: float | None = 45.0  # orientation gate between template and edge normals; None = off
    gate: float = 3.0            # px along the edge beyond which a point is unmatched
    edge_offset: float | tuple = 0.0  # px the boundary lies outside the detected edge (or per point)
    corner_clearance: float = 1.0  # px: template points this close to a corner are not fitted
    quality_radius: float = 2.0
    min_quality: float = 0.5
    roi_margin: float = 60.0     # px around the previous template where edges are used
    nearest: str = "grid"        # 'grid' (distance-transform labels) or 'kdtree' (exact)
    flow_weight: float = 0.0     # β of the optical-flow motion targets per point; 0 = edges only
    flow_window: int = 5         # px, Farnebäck averaging window
    # Edges only in the window of roi_margin around the predicted template (plus band_pad px of
    # blur/Sobel/classifier support): the same edges as the whole frame there, at the window's
    # cost. A frame the window loses is tracked again on the whole frame. False = whole frame.
    band: bool = True
    # None = the support of edge_sigma's blur (core/edges.py window_pad: 8 px for σ = 1)
    band_pad: float | None = None
    # px the nearest-edge grid reaches beyond the box of the template and the usable edges: how
    # far template points may wander in one fit before a lookup clips to the grid's border.
    grid_margin: float = 24.0
    # Per-frame hold of the free directions this frame's edges do not see (core/prior.py
    # FrameHold): the share-of-observability threshold below which a direction is held to the
    # previous frame's deformation; 0 = off. Meaningful with the 'unobserved' prior only.
    hold: float = 0.0
    # With the hold: the share of the first frame's interior contrast by which a template point's
    # inner band may change before the point counts as covered (core/occlusion.py); 0 = off.
    occlusion: float = COVERED_TOLERANCE
    # Elements where loads may act (loads.contact), which decide how the hold predicts a covered
    # part (core/prior.py FrameHold); None = loads may act anywhere.
    contact_elements: tuple | None = None
    # The contact-traction prior's strength κ and the elements it integrates over (loads.contact;
    # core/prior.py load_prior); 0 or None = off.
    load_prior: float = 0.0
    load_elements: tuple | None = None
    # Mesh nodes of a clamped support (loads.support with loads.clamp): tractions and forces are
    # reported in its axes, turned by θ + ω (core/forces.py support_rotation); None = the pose's.
    support_nodes: tuple | None = None
    # The fit's per-point pass and the sub-pixel step compiled (core/fastfit.py) when Numba is
    # there; False = the numpy code (the same numbers to rounding). `optimizer.compiled: auto`
    # decides per run (api.track_iter, fastfit.worth_compiling).
    compiled: bool = True

    @property
    def finds_cover(self) -> bool:
        """The covered-point test runs (core/occlusion.py): it comes with the hold."""
        return self.hold > 0 and self.occlusion > 0


# classifier hook: (image, edges) -> boolean keep mask
EdgeFilter = Callable[[np.ndarray, EdgeMap], np.ndarray]


@dataclass(frozen=True, eq=False)
class FrameResult:
    label: int
    pose: Pose
    coeffs: np.ndarray
    cost: float
    iterations: int
    converged: bool
    lost: bool
    quality: float           # fraction of template points within quality_radius of an edge
    message: str
    template_xy: np.ndarray  # (M, 2) deformed template points, image px
    nodes_xy: np.ndarray     # (2N, 2) deformed mesh nodes, image px
    fiducials_xy: np.ndarray  # (F, 2) image px
    tractions: np.ndarray    # (N, 3, 2) boundary tractions in image axes, units of E
    n_edges: int
    n_rejected: int
    kept_edges: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 2)))
    rejected_edges: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 2)))
    timings: dict = field(default_factory=dict)
    file: str = ""           # where the frame came from (file name, 'page 3', ...), if known
    skipped: bool = False    # an unreadable frame, recorded and not tracked
    # rad: ω, the body's own axes (a clamped support's) turned from the pose's; loads are
    # reported in image axes turned by θ + ω (core/forces.py support_rotation). 0 = unclamped.
    axes_turn: float = 0.0

    # The public names (bemtrack_cli.FrameResult): frame index and image-px geometry.
    @property
    def frame(self) -> int:
        return self.label

    @property
    def contour(self) -> np.ndarray:
        return self.template_xy

    @property
    def nodes(self) -> np.ndarray:
        return self.nodes_xy

    @property
    def fiducials(self) -> np.ndarray:
        return self.fiducials_xy


def template_normals(model: Model) -> np.ndarray:
    """Outward unit normals of the undeformed template points (reference frame)."""
    element_nodes = model.mesh.nodes[model.mesh.elements[model.template_element]]
    _, _, normals = element_geometry(element_nodes, model.template_xi)
    return normals


def corner_weights(model: Model, clearance: float) -> np.ndarray:
    """0 for template points within ``clearance`` px of a corner node, 1 elsewhere.

    Blur rounds an imaged corner off by about its width, so edge points there sit inside the true
    corner; left in, they bias the fitted scale by a few hundredths of a pixel.
    """
    corners = model.mesh.nodes[model.mesh.corner]
    if clearance <= 0 or not len(corners):
        return np.ones(len(model.template_points))
    dist = np.min(np.linalg.norm(model.template_points[:, None] - corners[None], axis=2), axis=1)
    return (dist > clearance).astype(float)


def make_problem(model: Model, settings: TrackSettings) -> TemplateProblem:
    normals = template_normals(model)
    # With an edge offset d the points matched to edges are the template moved d px inwards; the
    # reported contour stays the template itself (e.g. experts' endocardium outside the bright edge).
    offset = np.broadcast_to(np.asarray(settings.edge_offset, dtype=np.float64),
                             (len(model.template_points),))
    matched_points = model.template_points - offset[:, None] * normals
    n_points = len(model.template_points)
    problem = TemplateProblem(matched_points, model.template_map, model.mode_energy,
                              settings.measure, settings.regularization * n_points, settings.distance,
                              ref_normals=normals, max_angle_deg=settings.max_angle_deg,
                              gate_distance=settings.gate,
                              point_weights=corner_weights(model, settings.corner_clearance))
    if settings.hold > 0:
        contact = None if settings.contact_elements is None else np.asarray(settings.contact_elements, int)
        problem.frame_prior = FrameHold(model, normals, settings.hold, radius=settings.gate,
                                        contact_elements=contact)
    problem.load_prior = load_prior(model, normals, settings.load_elements, settings.load_prior)
    problem.compiled = settings.compiled
    return problem


def _image_points(pose: Pose, ref_points: np.ndarray) -> np.ndarray:
    """X + S R(θ) r for reference points r (M, 2): as complex numbers one multiply-add."""
    r = np.ascontiguousarray(ref_points, dtype=np.float64).view(np.complex128)[:, 0]
    turn = pose.scale * complex(np.cos(pose.theta), np.sin(pose.theta))
    return (r * turn + complex(pose.x, pose.y)).view(np.float64).reshape(-1, 2)


def template_xy(model: Model, pose: Pose, coeffs: np.ndarray) -> np.ndarray:
    """The deformed template points in image coordinates (M, 2)."""
    n_pts = len(model.template_points)
    return _image_points(pose, model.template_points + (model.template_map @ coeffs).reshape(n_pts, 2))


def frame_geometry(model: Model, pose: Pose, coeffs: np.ndarray, support_nodes: tuple | None = None):
    """Deformed template, nodes and fiducials in image coordinates; tractions in image axes, and
    ω (rad), the turn of the body's axes from the pose's (0 without ``support_nodes``).

    The tractions are turned by θ + ω: with a clamped support the body's axes are the support's
    (core/forces.py support_rotation), not the pose's."""
    template = template_xy(model, pose, coeffs)
    displacement = (model.modes @ coeffs).reshape(-1, 2)
    nodes = _image_points(pose, model.mesh.nodes + displacement)
    fiducials = _image_points(pose, model.fiducials + (model.fiducial_map @ coeffs).reshape(-1, 2)) \
        if len(model.fiducials) else np.zeros((0, 2))
    turn = 0.0
    if support_nodes:
        held = np.asarray(support_nodes, dtype=np.intp)
        turn = support_rotation(model.mesh.nodes[held], displacement[held])
    tractions = (model.mode_tractions @ coeffs).reshape(-1, 3, 2) @ rotation(pose.theta + turn).T
    return template, nodes, fiducials, tractions, turn


def _edge_field(edges: EdgeMap, usable: np.ndarray, template: np.ndarray, settings: TrackSettings):
    if settings.nearest == "kdtree":
        return NearestEdge.from_edges(edges, usable)
    # The grid must cover wherever template points may wander during the fit. It holds every
    # usable edge already; beyond that box only the template's own motion in one frame matters.
    edges = edges.subset(usable)
    points = edges.points
    (template_lo, template_hi), (points_lo, points_hi) = bounds(template), bounds(points)
    lo = np.minimum(template_lo, points_lo) - settings.grid_margin
    hi = np.maximum(template_hi, points_hi) + settings.grid_margin
    # Most fits stay within a few px of where they start: the map is computed over that box first
    # and over the whole region only if a template point leaves it (the same answers either way).
    first = template_lo - FIRST_GRID_MARGIN, template_hi + FIRST_GRID_MARGIN
    return NearestEdgeGrid(points, edges.normals, lo, hi, first=first)


#: px around the start template that the nearest-edge map covers first (see NearestEdgeGrid)
FIRST_GRID_MARGIN = 2.0


def bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi): the (x, y) minima and maxima of points (M, 2).

    Column by column: ``points.min(axis=0)`` reduces along the short axis of an (M, 2) array and
    took ~20 µs for 800 points against ~4 µs this way; it runs several times per frame.
    """
    x, y = points[:, 0], points[:, 1]
    return np.array([x.min(), y.min()]), np.array([x.max(), y.max()])


def calibrate_edge_offset(image: np.ndarray, model: Model, settings: TrackSettings, init: Pose,
                          edge_filter: EdgeFilter | None = None, per_point: bool = False,
                          window: int = 9, clip: tuple[float, float] = (-1.0, 4.0)):
    """Signed normal distance (px, outward positive) from the fitted edges to the init template.

    For a template drawn on the first frame (e.g. an expert contour) this is how far outside the
    image edge the drawn boundary lies; tracking with that offset keeps the drawing convention.
    Returns the median (float), or with ``per_point`` one offset per template point, clipped to
    ``clip`` px and smoothed over ``window`` points along the contour (a tuple), for drawings
    that sit on the edge in one place and outside it in another.
    """
    # A nearly free fit, so that the template reaches the edges wherever they are; the strain-energy
    # penalty would otherwise hold it part of the way and understate the offset.
    zero = dataclasses.replace(settings, edge_offset=0.0, regularization=1e-3 * settings.regularization)
    result = track_one(image, 0, model, make_problem(model, zero), zero, init,
                       np.zeros(model.n_modes), edge_filter)
    if result.lost:
        return 0.0
    drawn = _image_points(init, model.template_points)
    normals = template_normals(model) @ rotation(init.theta).T
    offsets = np.einsum("ij,ij->i", drawn - result.template_xy, normals) / init.scale
    if not per_point:
        return float(np.median(offsets))
    return tuple(float(v) for v in smooth_closed(np.clip(offsets, *clip), window))


def smooth_closed(values: np.ndarray, window: int) -> np.ndarray:
    """Moving average over ``window`` neighbours of values along a closed contour."""
    padded = np.concatenate([values[-window:], values, values[:window]])
    return np.convolve(padded, np.ones(window) / window, mode="same")[window:-window]


def _roi_edges(edges: EdgeMap, around: np.ndarray, margin: float) -> np.ndarray:
    lo, hi = bounds(around)
    lo, hi = lo - margin, hi + margin
    x, y = edges.points[:, 0], edges.points[:, 1]     # per column: a third of np.all(..., axis=1)
    return (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])


class Tracker:
    """Tracks frames one by one, each from the previous good solution.

    Holds what carries from frame to frame: the last good pose and deformation, the image that
    solution belongs to (the optical-flow targets start from it) and the frame size. After a
    lost or skipped frame the next one restarts from the last good solution, without flow.
    ``bemtrack_cli.track_iter`` is the loop that feeds it.

    Parameters
    ----------
    model, settings : Model, TrackSettings
    init : Pose
        Pose of the first frame (the last good pose when resuming).
    edge_filter : callable, optional
        The classifier hook ``(image, edges) -> keep mask``.
    coeffs : (m,) array, optional
        Deformation to start from (zero: the undeformed template).
    previous_image, frame_shape
        When resuming: the image the starting solution belongs to, and the sequence's frame size.
    trend, interior, look_for_cover : optional
        When resuming: what :meth:`carried` recorded (the modes' last change, the first frame's
        interior level and contrast, whether the next frame looks for an occluder).
    """

    def __init__(self, model: Model, settings: TrackSettings, init: Pose,
                 edge_filter: EdgeFilter | None = None, coeffs: np.ndarray | None = None,
                 previous_image: np.ndarray | None = None, frame_shape: tuple | None = None,
                 from_init: bool | None = None, trend: np.ndarray | None = None,
                 interior: tuple[float, float] | None = None, look_for_cover: bool = True):
        self.model = model
        self.edge_filter = edge_filter
        self.pose = init
        self.coeffs = np.zeros(model.n_modes) if coeffs is None else np.asarray(coeffs, float)
        self.previous_image = previous_image
        self.frame_shape = None if frame_shape is None else tuple(frame_shape)
        self.settings = settings
        self.problem = make_problem(model, settings)
        self.edge_offset_known = True   # False: measure it on the first frame (edges.offset: auto)
        self._template = (None, None)   # (key, template points) of the kept solution
        # (level, contrast) of the first frame, for covered points
        self._interior = None if interior is None else (float(interior[0]), float(interior[1]))
        self._look_for_cover = bool(look_for_cover)    # whether the last frame leaves anything to cover
        # no frame kept yet: fits start from the configured pose (None: when no coeffs are given;
        # a resumed run passes what its state recorded)
        self.from_init = coeffs is None if from_init is None else bool(from_init)
        # the modes' change over the last kept frame (its solution minus the one it started
        # from); None before the first kept frame and after a lost or skipped one. Where an
        # occluder covers a loaded part, the hold follows it (core/prior.py FrameHold.centre)
        self.trend = None if trend is None else np.asarray(trend, dtype=np.float64)

    #: the keyword arguments :meth:`carried` gives back (state.json keeps them for --resume)
    CARRIED = ("from_init", "trend", "interior", "look_for_cover")

    def carried(self) -> dict:
        """What the next frame's fit depends on besides the kept pose, deformation and image,
        as JSON-ready values (``bemtrack track`` keeps it in state.json so that ``--resume``
        tracks as an uninterrupted run): the keyword arguments of the same names."""
        return {"from_init": bool(self.from_init),
                "trend": None if self.trend is None else [float(v) for v in self.trend],
                "interior": None if self._interior is None else list(self._interior),
                "look_for_cover": bool(self._look_for_cover)}

    def use_compiled(self, compiled: bool) -> None:
        """Fit (and refine edges) with the compiled loops or the numpy code from now on."""
        self.settings = dataclasses.replace(self.settings, compiled=bool(compiled))
        self.problem.compiled = self.settings.compiled

    def use_edge_offset(self, offset: float | tuple) -> None:
        """Track with this edge offset from now on (e.g. one measured on the first frame)."""
        self.settings = dataclasses.replace(self.settings, edge_offset=offset)
        self.problem = make_problem(self.model, self.settings)
        self.edge_offset_known = True

    def step(self, label: int, image: np.ndarray) -> FrameResult:
        """Track one frame; a frame of another size than the first is a BadFrameError."""
        self._check_size(image, label)
        template = self.template()
        if hasattr(self.edge_filter, "follow"):   # polarity/profile gates: the current contour
            self.edge_filter.follow(template)
        fitted_weights = self.problem.point_weights
        covered = self.covered(image, template)
        if covered is not None:
            # covered points leave the fit; the hold still counts them (core/prior.py FrameHold)
            self.problem.covered, self.problem.full_weights = covered, fitted_weights
            self.problem.point_weights = fitted_weights * ~covered
        self.problem.from_init, self.problem.trend = self.from_init, self.trend
        try:
            result = track_one(image, label, self.model, self.problem, self.settings, self.pose,
                               self.coeffs, self.edge_filter, self.previous_image, template=template)
        finally:
            self.problem.point_weights = fitted_weights
            self.problem.covered = self.problem.full_weights = self.problem.trend = None
            self.problem.from_init = False
        # The next frame's test reads this frame: an occluder over the body leaves points
        # without an edge (the hold's hidden ones) or covered ones; with neither, it is skipped.
        self._look_for_cover = covered is not None or getattr(self.problem.frame_prior, "saw_hidden", True)
        if result.lost:
            self.previous_image = None     # the kept solution is an older frame's: no flow from it
            self.trend = None
        else:
            self.trend = np.asarray(result.coeffs, dtype=np.float64) - self.coeffs
            self.pose, self.coeffs, self.previous_image = result.pose, result.coeffs, image
            self.from_init = False
            # a copy: the result is the caller's to change
            self._template = ((self.pose, self.coeffs.tobytes()), result.template_xy.copy())
        return result

    def covered(self, image: np.ndarray, template: np.ndarray) -> np.ndarray | None:
        """The template points an occluder covers (core/occlusion.py), or None when the test is
        off (no hold, or ``settings.occlusion`` 0) or covers nothing.

        Read on the kept solution over the image it belongs to (this frame's own image before
        the first solution): the first frame teaches the interior's level. When more than
        :data:`MAX_COVERED` of the outline would be covered, the test says nothing (None): the
        interior as a whole changed (a lighting drift, bleaching) or the kept solution is off
        the body, and a fit on the rest would have too little to stand on. Skipped after a
        frame whose fit saw every point and had none covered (the control sets' frames): the
        test reads that frame, and an occluder over it would have hidden some."""
        if not self.settings.finds_cover or not self._look_for_cover:
            return None
        source = image if self.previous_image is None else self.previous_image
        if self._interior is None:
            self._interior = interior_reference(source, template)
        covered = covered_points(source, template, self._interior, self.settings.occlusion)
        return covered if covered.any() and covered.mean() <= MAX_COVERED else None

    def template(self) -> np.ndarray:
        """The kept solution's template points in the image (M, 2): the last good result's,
        without computing them again (a (2M × m) product per frame)."""
        key = (self.pose, np.asarray(self.coeffs, dtype=np.float64).tobytes())
        if self._template[0] != key:
            self._template = (key, template_xy(self.model, self.pose, self.coeffs))
        return self._template[1]

    def skip(self, label: int, reason: str) -> FrameResult:
        """Record an unreadable frame: a lost result at the kept solution, no flow across it."""
        self.previous_image, self.trend = None, None
        template, nodes, fiducials, tractions, turn = frame_geometry(
            self.model, self.pose, self.coeffs, self.settings.support_nodes)
        return FrameResult(label=label, pose=self.pose, coeffs=self.coeffs.copy(), cost=float("nan"),
                           iterations=0, converged=False, lost=True, quality=0.0,
                           message=f"skipped: {reason}", template_xy=template, nodes_xy=nodes,
                           fiducials_xy=fiducials, tractions=tractions, n_edges=0, n_rejected=0,
                           skipped=True, axes_turn=turn)

    def _check_size(self, image: np.ndarray, label: int) -> None:
        shape = tuple(np.shape(image)[:2])
        if self.frame_shape is None:
            check_template_fits(self.template(), shape)
            self.frame_shape = shape
        elif shape != self.frame_shape:
            rows, cols = shape
            raise BadFrameError(f"frame {label} is {cols}x{rows} px, the sequence's frames are "
                                f"{self.frame_shape[1]}x{self.frame_shape[0]}", "resize it or remove it")


#: The largest share of the outline :meth:`Tracker.covered` reports covered (the occlusion sets'
#: occluders cover 32–38 %); above it the test is taken to be wrong and nothing is covered.
MAX_COVERED = 0.75


#: How many frame widths (heights) the template may span at the start pose: beyond that the
#: init pose is a mistake (init.scale: 100 made a 4.9 GB, 16 s/frame working set).
MAX_TEMPLATE_SPAN = 4.0


def check_template_fits(template: np.ndarray, shape: tuple) -> None:
    """Refuse a start pose whose template spans more than :data:`MAX_TEMPLATE_SPAN` times the
    frame (BemtrackError naming the sizes), before any per-frame array is sized by it."""
    rows, cols = shape
    width, height = np.ptp(template, axis=0) if len(template) else (0.0, 0.0)
    if width > MAX_TEMPLATE_SPAN * cols or height > MAX_TEMPLATE_SPAN * rows:
        raise BemtrackError(f"the template at the start pose spans {width:.0f}x{height:.0f} px, more "
                            f"than {MAX_TEMPLATE_SPAN:g} times the {cols}x{rows} px frame; check "
                            "init.scale (and init.x, init.y)")


def track_one(image: np.ndarray, label: int, model: Model, problem: TemplateProblem,
              settings: TrackSettings, pose: Pose, coeffs: np.ndarray,
              edge_filter: EdgeFilter | None = None,
              previous_image: np.ndarray | None = None, *,
              template: np.ndarray | None = None) -> FrameResult:
    """Fit one frame starting from (pose, coeffs), the solution on ``previous_image`` if given
    (with ``settings.flow_weight`` > 0 the optical flow from it adds motion targets).
    ``template``: that solution's template points in the image, if known."""
    t0 = time.perf_counter()
    template = template_xy(model, pose, coeffs) if template is None else template
    box = _band_box(template, image.shape, settings)
    if box is not None:
        result = _track_edges(image, box, label, model, problem, settings, pose, coeffs, template,
                              edge_filter, previous_image)
        if not result.lost:
            return result
    # No window, or the window lost the object: the whole frame decides, exactly as without the
    # band (the edges the fit uses are the same; this only guards hysteresis across the border).
    result = _track_edges(image, None, label, model, problem, settings, pose, coeffs, template,
                          edge_filter, previous_image)
    result.timings["total"] = time.perf_counter() - t0
    return result


def _band_box(template: np.ndarray, shape, settings: TrackSettings):
    """The image window (x0, y0, x1, y1) whose edges the fit can use, or None for the whole frame."""
    if not settings.band:
        return None
    # one px more than the ROI: a sub-pixel edge point inside the ROI may come from a pixel outside
    margin = settings.roi_margin + 1.0
    lo, hi = bounds(template)
    pad = window_pad(settings.edge_sigma) if settings.band_pad is None else settings.band_pad
    return window_box(lo - margin, hi + margin, shape, pad)


def _band_edges(image: np.ndarray, box, template: np.ndarray, settings: TrackSettings,
                edge_filter: EdgeFilter | None):
    """Edges (image coordinates) of the window ``box`` (None = whole frame) and the classifier's
    keep mask, computed on the window's pixels only."""
    low, high, sigma, subpixel = settings.edge_low, settings.edge_high, settings.edge_sigma, settings.subpixel
    if box is None:
        edges = detect_edges(image, low, high, sigma, subpixel, compiled=settings.compiled)
        window, origin = image, np.zeros(2)
    else:
        edges = detect_edges_in(image, box, low, high, sigma, subpixel, compiled=settings.compiled)
        # only the ROI's edges: those are the whole frame's, the window's rim may not be
        edges = edges.subset(_roi_edges(edges, template, settings.roi_margin + 1.0))
        x0, y0, x1, y1 = box
        window, origin = image[y0:y1, x0:x1], np.array([x0, y0])
    t_edges = time.perf_counter()
    keep = np.ones(len(edges), dtype=bool)
    if edge_filter is not None and len(edges):
        local = EdgeMap(edges.pixels - origin.astype(np.int64), edges.points - origin, edges.normals,
                        edges.magnitude, tuple(window.shape[:2]))
        # a gate that compares edges with the contour works in image coordinates, on the frame
        keep = np.asarray(edge_filter(image, edges) if getattr(edge_filter, "image_coordinates", False)
                          else edge_filter(window, local), dtype=bool)
    return edges, keep, t_edges


def _track_edges(image, box, label, model, problem, settings, pose, coeffs, template, edge_filter,
                 previous_image) -> FrameResult:
    """track_one on the edges of window ``box`` (None = the whole frame)."""
    t0 = time.perf_counter()
    edges, keep, t_edges = _band_edges(image, box, template, settings, edge_filter)
    t_classify = time.perf_counter()
    usable = keep & _roi_edges(edges, template, settings.roi_margin)
    if keep.all():           # no classifier (the default): no copies of the edge points
        kept, rejected = edges.points, edges.points[:0]
    else:
        kept, rejected = edges.points[keep], edges.points[~keep]

    if not usable.any():
        return _lost_result(label, model, pose, coeffs, len(edges), int((~keep).sum()), kept, rejected,
                            "lost: no edges near the template" if len(edges) else "lost: no edges in frame",
                            {"edges": t_edges - t0, "classify": t_classify - t_edges, "flow": 0.0,
                             "fit": 0.0}, settings.support_nodes)
    t_flow = time.perf_counter()
    targets, metric = motion_targets(problem, pose, coeffs, previous_image, image, settings)
    flow_seconds = time.perf_counter() - t_flow
    field_ = _edge_field(edges, usable, template, settings)
    result: FitResult = fit(problem, field_, pose, coeffs, method=settings.method,
                            max_iter=settings.max_iter, tol=settings.tol,
                            finite_difference=settings.finite_difference, anneal=settings.anneal,
                            targets=targets, target_weight=settings.flow_weight,
                            target_metric=metric)
    t_fit = time.perf_counter()
    quality = float(np.mean(result.distances <= settings.quality_radius))
    lost = quality < settings.min_quality
    message = result.message if not lost else (
        f"lost: only {quality:.0%} of template points within {settings.quality_radius:g} px of an edge")
    template, nodes, fiducials, tractions, turn = frame_geometry(model, result.pose, result.coeffs,
                                                                 settings.support_nodes)
    return FrameResult(label=label, pose=result.pose, coeffs=result.coeffs, cost=result.cost,
                       iterations=result.iterations, converged=result.converged, lost=lost,
                       quality=quality, message=message, template_xy=template, nodes_xy=nodes,
                       fiducials_xy=fiducials, tractions=tractions, axes_turn=turn, n_edges=len(edges),
                       n_rejected=int((~keep).sum()), kept_edges=kept, rejected_edges=rejected,
                       timings={"edges": t_edges - t0, "classify": t_classify - t_edges,
                                "flow": flow_seconds, "fit": t_fit - t_classify - flow_seconds,
                                "total": t_fit - t0})


def motion_targets(problem: TemplateProblem, pose: Pose, coeffs: np.ndarray,
                   previous_image: np.ndarray | None, image: np.ndarray,
                   settings: TrackSettings):
    """Where the optical flow from the previous frame moves the matched template points (M, 2)
    and the per-point 2×2 confidence of that motion, or (None, None) (flow off, or no previous
    frame to measure it from)."""
    if settings.flow_weight <= 0 or previous_image is None:
        return None, None
    if np.shape(previous_image)[:2] != np.shape(image)[:2]:   # a resized frame: no flow across it
        return None, None
    start = problem.transform(problem.pack(pose, coeffs))
    moved, confidence = flow_at(previous_image, image, start, settings.flow_window)
    return start + moved, confidence


def _lost_result(label, model, pose, coeffs, n_edges, n_rejected, kept, rejected, message, timings,
                 support_nodes=None):
    template, nodes, fiducials, tractions, turn = frame_geometry(model, pose, coeffs, support_nodes)
    return FrameResult(label=label, pose=pose, coeffs=np.array(coeffs), cost=float("nan"), iterations=0,
                       converged=False, lost=True, quality=0.0, message=message, template_xy=template,
                       nodes_xy=nodes, fiducials_xy=fiducials, tractions=tractions, n_edges=n_edges,
                       n_rejected=n_rejected, kept_edges=kept, rejected_edges=rejected,
                       timings={**timings, "total": sum(timings.values())}, axes_turn=turn)
