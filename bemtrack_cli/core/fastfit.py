"""The fit's per-point pass compiled with Numba: nearest edge, residual, cost, √W J rows, JᵀWr.

`TemplateProblem` (core/optimize.py) evaluates one trial point of the Levenberg–Marquardt fit as
a string of numpy calls over the M template points: the nearest-edge lookup in the label map
(core/edges.py ``NearestEdgeGrid``), the 'line' residuals and their gates
(``TemplateProblem._residuals_from``, ``_orientation_gate``), the robust cost
(core/error.py), then for the normal equations the rows of √W J (``_fill_jacobian``) and
JᵀWr (``directional_gradient``). Each call is a few µs to tens of µs of overhead on ~1000
points, and together they were most of a frame. :func:`line_terms` does the same arithmetic
in one compiled loop over the points, point by point, for the default configuration (the
'line' distance, a label-map nearest edge with normals, the Cauchy or least-squares measure,
with or without the orientation gate); the numpy code stays the reference and the path for
every other configuration, and tests/test_fastfit.py holds the two to the same numbers.
Around it: :func:`transform` moves a newly deformed template in one pass, and
:func:`pose_stage` runs the whole pose-only LM stage (3–4 iterations a frame) as one call.

The rows are float32, as the numpy path's (JᵀWJ only shapes the step, see
``optimize._normal_equations``); cost, residuals and JᵀWr are float64. core/edges.py compiles
its sub-pixel step with :func:`lazy_jit` too. Numba compiles a loop on first use and caches it
beside its source file (``cache=True``). Importing Numba and loading that code cost ~0.5 s a
process (compiling them, the first time after an install, ~10 s), so a run uses the loops only
when it is long enough to win that back (``TrackSettings.compiled``, decided per run by
``optimizer.compiled: auto`` and :func:`worth_compiling`). Without Numba, or with
``BEMTRACK_NUMBA=0`` in the environment, :data:`AVAILABLE` is False and the numpy code runs.

The same numbers "to rounding" means on a well-posed fit: the two paths sum in different orders
(JᵀWr, JᵀWJ's rows), and a nearly free fit can turn that 1e-16 into another end point (README
"Speed": one Sunnybrook slice's edge-offset calibration).
"""

from __future__ import annotations

import functools
import importlib.util
import math
import os
from dataclasses import dataclass

import numpy as np

from .linalg import gram

#: stands in for absent template normals (no orientation gate): one array type, one compilation
_NO_NORMALS = np.zeros((0, 2))

#: True when the compiled pass is used (numba installed and not turned off by BEMTRACK_NUMBA=0).
#: numba itself is imported at the first compiled call, not with this module.
AVAILABLE = importlib.util.find_spec("numba") is not None and os.environ.get("BEMTRACK_NUMBA", "1") != "0"


#: point-frames (template points × frames of a run) from which the compiled loops pay for their
#: one-off cost. Measured 2026-12-22 (README "Speed"): loading Numba and the cached
#: code costs ~0.5 s a process (an 8-frame run 0.77–1.02 s against 0.31–0.39 s), and the loops
#: save 1.6–2.3 µs a template point a frame (the gripper 4.05 → 2.44 ms, the dense gripper
#: 5.20 → 2.83 ms in one bench_track run): break-even ~250 000. The threshold is kept at three
#: times that, for slower disks and for the first run after an install, which compiles the
#: loops (~10 s).
BREAK_EVEN_POINT_FRAMES = 750_000


def worth_compiling(n_frames: int, n_points: int) -> bool:
    """True when a run of ``n_frames`` frames of an ``n_points`` template is long enough for the
    compiled loops to save more than they cost to load (``optimizer.compiled: auto``)."""
    return AVAILABLE and n_frames * n_points >= BREAK_EVEN_POINT_FRAMES


@dataclass(frozen=True)
class LineTerms:
    """One trial point's data terms (the priors are added by the caller).

    data_cost : Σ wᵢ ρ(dᵢ²) over the template points (point weights wᵢ).
    rows : (k, n) float32, the rows of √W J: one along the edge normal per matched point, one
        along the tangent per matched point that slides past its edge point.
    gradient : (n,) float64, JᵀWr.
    sq : (M,) float64, the squared residual distances (gate_distance² for unmatched points).
    """

    data_cost: float
    rows: np.ndarray
    gradient: np.ndarray
    sq: np.ndarray


def line_terms(problem, edges, z: np.ndarray, n_params: int) -> LineTerms:
    """The data terms of ``problem`` at ``z`` for the first ``n_params`` parameters; the caller
    checks :func:`supports` first (``TemplateProblem.line_terms``)."""
    moved = problem.transform(z)
    rotated = problem._rotated_reference(z)
    theta, scale = float(z[0]) / problem.radius, float(z[1]) / problem.radius
    rows, gradient, sq = _outputs(len(moved), n_params)
    line_pass = _compiled_line_pass()
    while True:
        cost, n_rows = line_pass(moved, rotated, theta, scale, problem.radius,
                                 *_pass_inputs(problem, edges), rows, gradient, sq)
        if n_rows >= 0:
            return LineTerms(cost, rows[:n_rows], gradient, sq)
        edges.grow()         # a point beyond the map's first box: the whole region, as nearest() does


def _outputs(n_points: int, n_params: int):
    """Empty (rows, JᵀWr, d²) for the pass: at most two rows per point."""
    return np.empty((2 * n_points, n_params), dtype=np.float32), np.empty(n_params), np.empty(n_points)


def _pass_inputs(problem, edges) -> tuple:
    """What the pass reads besides the points and the pose, in its argument order: the float32
    mode blocks, the label map of edges.NearestEdgeGrid (read as its nearest() reads it), the
    edge points and normals, the gates and the robust measure."""
    min_cos = -1.0 if problem.min_cos is None else problem.min_cos
    ref_normals = problem.ref_normals if problem.ref_normals is not None else _NO_NORMALS
    return (problem.mode_blocks32, edges._labels, edges._point_of_label, edges._width, edges._height,
            edges._origin_x, edges._origin_y, edges.grown, edges.points, edges.normals, ref_normals,
            problem.min_cos is not None, min_cos, problem.slide_tolerance, problem.gate_distance,
            problem.gate_sq, problem.point_weights, problem.measure.kind == "lse",
            float(problem.measure.scale) ** 2)


def pose_stage(problem, edges, z: np.ndarray, budget: int, tol: float, stats: dict,
               max_retries: int, stall_move: float):
    """``optimize._lm_stage`` on the four pose parameters, compiled: (z, converged), or None
    where it does not apply (then the numpy stage runs).

    The pose-only stage takes 3–4 Levenberg–Marquardt iterations a frame. Each is a pass over
    the points (as :func:`line_terms`) and a 4 × 4 solve, and in Python its steps around them
    cost as much as the pass itself; here the whole stage is one compiled call. The same
    iteration as the numpy stage: the same damping schedule, stops and counts, JᵀWJ from the
    same product; only the 4 × 4 system is solved by a Cholesky factorisation of its own (the
    same step to ~1e-16). The deformation does not change in this stage, so neither do the
    priors: their cost at z is added to every trial's.
    """
    if not (problem.compiled and not problem.has_targets and problem.hold is None
            and supports(problem, edges)):
        return None
    z = np.array(z, dtype=np.float64)
    problem.transform(z)                            # q of this deformation, kept by the problem
    deformed = problem._reference
    n_points = len(deformed)
    work = (*_outputs(n_points, 4),                  # rows, JᵀWr, d²
            *(np.empty((n_points, 2)) for _ in range(2)), np.empty(4),   # moved, rotated; trial z
            *(np.empty((n_points, 2)) for _ in range(2)),                # the trial's points
            np.empty((4, 4)), np.empty(4), np.empty((4, 4)), np.empty(4),  # H, g, A, step
            np.zeros(3), np.zeros(4, dtype=np.int64))                    # state, counters
    counters = work[-1]
    stage = _compiled_pose_stage()
    prior = problem._prior_cost(z)
    while True:
        status = stage(deformed, z, budget, tol, max_retries, stall_move, prior, problem.radius,
                       *_pass_inputs(problem, edges), *work)
        if status >= 0:
            break
        edges.grow()      # a point beyond the map's first box: the whole region, as nearest() does
    stats["iterations"] += int(counters[1])
    stats["evaluations"] += int(counters[3])
    return z, bool(status)


def supports(problem, edges) -> bool:
    """True when :func:`line_terms` covers this problem and nearest-edge field."""
    return (AVAILABLE and problem.distance == "line" and problem.measure.kind in ("cauchy", "lse")
            and getattr(edges, "_labels", None) is not None and edges.normals is not None
            and len(edges.points) > 0)


def _line_pass_py(moved, rotated, theta, scale, radius, B, labels, point_of_label, width, height,
                  origin_x, origin_y, grown, points, normals, ref_normals, gated, min_cos, tolerance,
                  gate, gate_sq, point_weights, lse, scale_sq, rows, gradient, sq):
    """Per template point i: its nearest edge point p and normal n in the label map, the
    residual r = (nᵀe, slide(tᵀe)) of e = r'ᵢ − p, its gates, ρ and the weight, and then the
    rows √w·dᵀ∂r'/∂z (d = n, and d = t when sliding) and w·r·dᵀ∂r'/∂z summed into JᵀWr.
    Returns (Σ wᵢρᵢ, number of rows), or (0, −1) when a point falls outside a map that has not
    grown to its whole region yet. The formulas are those of core/optimize.py, per point.

    The mode blocks B (M, 2, m) are float32, as the numpy path's for JᵀWJ: half the bytes of
    float64, so that they stay in a core's cache between the calls of a fit (680 KB as float64
    for 1062 points and 40 modes, more than the 512 KB L2 of the machine in README "Speed").
    JᵀWr sums them in float64 and differs from the numpy path's by ~1e-9 of its size, far below
    what moves a well-posed fit's end point (tests/test_fastfit.py).
    """
    n_params = gradient.shape[0]
    n_modes = n_params - 4
    c, s = math.cos(theta), math.sin(theta)
    sc, ms = scale * c, scale * -s              # S e^{−iθ}
    for a in range(n_params):
        gradient[a] = 0.0
    g_angle = g_scale = g_x = g_y = 0.0        # the pose part of JᵀWr, in registers
    cost = 0.0
    n_rows = 0
    for i in range(moved.shape[0]):
        x, y = moved[i, 0], moved[i, 1]
        ix = int(np.rint(x)) - origin_x
        iy = int(np.rint(y)) - origin_y
        if not grown and (ix < 0 or ix >= width or iy < 0 or iy >= height):
            return 0.0, -1
        ix = min(max(ix, 0), width - 1)
        iy = min(max(iy, 0), height - 1)
        edge = point_of_label[labels[iy * width + ix]]
        nx, ny = normals[edge, 0], normals[edge, 1]
        ex, ey = x - points[edge, 0], y - points[edge, 1]
        along_normal = ex * nx + ey * ny          # conj(n)·e = nᵀe + i tᵀe, t = i·n
        along_tangent = ey * nx - ex * ny
        off_point = abs(along_tangent)
        matched = off_point <= gate
        if gated:                                  # |cos| between R(θ) n_ref and n
            turned_x = ref_normals[i, 0] * c - ref_normals[i, 1] * s
            turned_y = ref_normals[i, 0] * s + ref_normals[i, 1] * c
            matched = matched and abs(turned_x * nx + turned_y * ny) >= min_cos
        if matched:
            slide = math.copysign(max(off_point - tolerance, 0.0), along_tangent)
            d2 = along_normal * along_normal + slide * slide
        else:
            slide = 0.0
            d2 = gate_sq
        sq[i] = d2
        weight = point_weights[i]
        cost += weight * (d2 if lse else math.log1p(0.5 * d2 / scale_sq))
        if not matched or weight == 0.0:
            continue
        w = weight if lse else weight / (2.0 * scale_sq + d2)
        root_w = math.sqrt(w)
        rx, ry = rotated[i, 0], rotated[i, 1]
        # w r S Rᵀd summed over the point's rows: its mode part of JᵀWr is Bᵢᵀ times that
        local_wx = local_wy = 0.0
        for tangent_row in range(2 if off_point > tolerance else 1):
            if tangent_row:
                dx, dy, residual = -ny, nx, slide
            else:
                dx, dy, residual = nx, ny, along_normal
            wr = w * residual
            # conj(R q)·d: the scale row (real part) and the angle row (imaginary part)
            j_angle = (rx * dy - ry * dx) * scale / radius
            j_scale = (rx * dx + ry * dy) / radius
            g_angle += wr * j_angle
            g_scale += wr * j_scale
            g_x += wr * dx
            g_y += wr * dy
            rows[n_rows, 0] = root_w * j_angle
            rows[n_rows, 1] = root_w * j_scale
            rows[n_rows, 2] = root_w * dx
            rows[n_rows, 3] = root_w * dy
            # √w S Rᵀd, times the point's (2 × m) mode block: formed as optimize._fill_jacobian
            # does, (√w d)·(S e^{−iθ}) as complex numbers, so that the float32 rows are the
            # numpy path's; w r S Rᵀd (its share of JᵀWr) is √w r times the same
            a, b = dx * root_w, dy * root_w
            local_x, local_y = a * sc - b * ms, a * ms + b * sc
            local_wx += root_w * residual * local_x
            local_wy += root_w * residual * local_y
            root_x, root_y = np.float32(local_x), np.float32(local_y)
            for k in range(n_modes):
                rows[n_rows, 4 + k] = B[i, 0, k] * root_x + B[i, 1, k] * root_y
            n_rows += 1
        for k in range(n_modes):
            gradient[4 + k] += local_wx * B[i, 0, k] + local_wy * B[i, 1, k]
    gradient[0] = g_angle
    gradient[1] = g_scale
    gradient[2] = g_x
    gradient[3] = g_y
    return cost, n_rows


def transform(problem, coeffs: np.ndarray, theta: float, scale: float, x: float, y: float):
    """(q, R q, X + S R q) of ``problem``'s template, q = ref + B c (each (M, 2) float64), in one
    compiled pass over the points (``TemplateProblem.transform``)."""
    deformed, rotated, moved = (np.empty_like(problem.ref) for _ in range(3))
    _compiled_transform()(problem.ref, problem.B, np.ascontiguousarray(coeffs, dtype=np.float64),
                          math.cos(theta), math.sin(theta), scale, x, y, deformed, rotated, moved)
    return deformed, rotated, moved


def _transform_py(ref, B, coeffs, cos_t, sin_t, scale, x, y, deformed, rotated, moved):
    """Per template point: q = ref + B c, R q and X + S R q, the arithmetic of
    ``TemplateProblem.deformed_reference`` and ``transform`` (B c summed in another order:
    the same to ~1e-15 px)."""
    for i in range(ref.shape[0]):
        qx = 0.0
        qy = 0.0
        for k in range(coeffs.shape[0]):
            qx += B[i, 0, k] * coeffs[k]
            qy += B[i, 1, k] * coeffs[k]
        qx += ref[i, 0]
        qy += ref[i, 1]
        deformed[i, 0], deformed[i, 1] = qx, qy
        rx, ry = qx * cos_t - qy * sin_t, qx * sin_t + qy * cos_t
        rotated[i, 0], rotated[i, 1] = rx, ry
        moved[i, 0], moved[i, 1] = rx * scale + x, ry * scale + y


def _pose_stage_py(deformed, z, budget, tol, max_retries, stall_move, prior, radius, B, labels,
                   point_of_label, width, height, origin_x, origin_y, grown, points, normals,
                   ref_normals, gated, min_cos, tolerance, gate, gate_sq, point_weights, lse,
                   scale_sq, rows, gradient, sq, moved, rotated, trial, trial_moved, trial_rotated,
                   H, g, A, step, state, counters):
    """The loop of ``optimize._lm_stage`` for n_active = 4 around the per-point pass, z updated
    in place. Returns 1 (converged) or 0 (the budget ran out), with the iterations and
    evaluations in ``counters[1]``, ``counters[3]``; or −1 when a point falls beyond a map
    that has not grown: the caller grows it and calls again with the same arrays, and the stage
    goes on from the evaluation that stopped, as ``line_terms`` does in the numpy stage (the
    grown map may break a tie between two edge pixels otherwise, so the stage does not start
    over). ``state`` holds (cost, damping, move) and ``counters`` (phase, iterations, retry,
    evaluations) across such calls; phase 1 = resume at the trial in ``trial``."""
    resume = counters[0] == 1
    n_rows = 0
    if not resume:
        _rotate_nb(deformed, z, radius, rotated, moved)
        cost, n_rows = _line_pass_nb(moved, rotated, z[0] / radius, z[1] / radius, radius, B, labels,
                                     point_of_label, width, height, origin_x, origin_y, grown,
                                     points, normals, ref_normals, gated, min_cos, tolerance, gate,
                                     gate_sq, point_weights, lse, scale_sq, rows, gradient, sq)
        if n_rows < 0:
            return -1                  # phase 0: this evaluation again
        state[0], state[1] = cost + prior, 1e-4
        counters[1], counters[3] = 0, 1
    f, damping = state[0], state[1]
    while True:
        if not resume:
            if counters[1] >= budget:
                return 0
            counters[1] += 1
            # JᵀWJ by the numpy stage's own float32 product (core/linalg.py gram) of the same
            # rows, so bit for bit its H: a float64 sum of its own moved the stage's end point by
            # ~1e-6 px on the gripper's occlusion set, the kind of difference an occluded frame
            # can turn into another minimum
            with _objmode_nb():
                _gram_into(rows, n_rows, H)
            g[:] = gradient
            counters[2] = 0
        accepted = False
        while counters[2] < max_retries:
            if resume:
                move = state[2]
                resume = False
            else:
                for a in range(4):
                    for b in range(4):
                        A[a, b] = H[a, b]
                    A[a, a] += damping * (H[a, a] + 1e-9)
                if not _cholesky_solve4_nb(A, g, step):
                    damping *= 10
                    counters[2] += 1
                    continue
                for a in range(4):
                    trial[a] = z[a] - step[a]
                _rotate_nb(deformed, trial, radius, trial_rotated, trial_moved)
                move = 0.0
                for i in range(moved.shape[0]):
                    move = max(move, abs(trial_moved[i, 0] - moved[i, 0]),
                               abs(trial_moved[i, 1] - moved[i, 1]))
                if move < tol:
                    return 1               # the next step is below tolerance: done
            cost, n_rows_trial = _line_pass_nb(
                trial_moved, trial_rotated, trial[0] / radius, trial[1] / radius, radius, B, labels,
                point_of_label, width, height, origin_x, origin_y, grown, points, normals,
                ref_normals, gated, min_cos, tolerance, gate, gate_sq, point_weights, lse, scale_sq,
                rows, gradient, sq)
            if n_rows_trial < 0:
                state[0], state[1], state[2] = f, damping, move
                counters[0] = 1
                return -1
            counters[3] += 1
            if cost + prior <= f:
                f = cost + prior
                z[:4] = trial[:4]
                moved[:] = trial_moved
                rotated[:] = trial_rotated
                n_rows = n_rows_trial
                damping = max(damping / 3.0, 1e-7)
                accepted = True
                break
            if move < stall_move:
                return 1                   # a tiny step that raises the cost: a local minimum
            damping *= 4.0
            counters[2] += 1
        if not accepted:
            return 1                       # no damped step lowers the cost: a local minimum


def _rotate(deformed, z, radius, rotated, moved):
    """R(θ) q and X + S R(θ) q of the deformed reference q for the pose in z (the arithmetic of
    ``TemplateProblem.transform`` as complex numbers)."""
    theta, scale = z[0] / radius, z[1] / radius
    c, s = math.cos(theta), math.sin(theta)
    for i in range(deformed.shape[0]):
        qx, qy = deformed[i, 0], deformed[i, 1]
        rx, ry = qx * c - qy * s, qx * s + qy * c
        rotated[i, 0], rotated[i, 1] = rx, ry
        moved[i, 0], moved[i, 1] = rx * scale + z[2], ry * scale + z[3]


def _gram_into(rows, n_rows, H):
    """H = RᵀR (float64) of the first n_rows rows of R, as ``optimize._normal_equations``
    computes it (called from compiled code through numba's object mode)."""
    H[:, :] = gram(rows[:n_rows])


def _cholesky_solve4(A, b, x):
    """x = A⁻¹b for a symmetric positive definite 4 × 4 A (overwritten by its Cholesky factor);
    False when A is not positive definite (LAPACK's dposv: info > 0)."""
    n = 4
    for j in range(n):
        d = A[j, j]
        for k in range(j):
            d -= A[j, k] * A[j, k]
        if not d > 0.0:
            return False
        d = math.sqrt(d)
        A[j, j] = d
        for i in range(j + 1, n):
            v = A[i, j]
            for k in range(j):
                v -= A[i, k] * A[j, k]
            A[i, j] = v / d
    for i in range(n):                       # L y = b
        v = b[i]
        for k in range(i):
            v -= A[i, k] * x[k]
        x[i] = v / A[i, i]
    for i in range(n - 1, -1, -1):           # Lᵀ x = y
        v = x[i]
        for k in range(i + 1, n):
            v -= A[k, i] * x[k]
        x[i] = v / A[i, i]
    return True


def lazy_jit(function, reassociate: bool = False):
    """A zero-argument function that returns ``function`` compiled by numba: compiled on the first
    call in a process (numba imported then), loaded from the cache beside the source file after
    the first run. Callers check :data:`AVAILABLE` first. ``reassociate``: the compiler may
    reorder sums (LLVM's reassoc and contract flags, nothing about NaN or infinities), which
    turns a per-point sum over the modes into vector arithmetic."""
    @functools.cache
    def compiled():
        import numba
        fastmath = {"reassoc", "contract"} if reassociate else False
        return numba.njit(cache=True, nogil=True, fastmath=fastmath)(function)
    return compiled


_compiled_line_pass = lazy_jit(_line_pass_py)
_compiled_transform = lazy_jit(_transform_py, reassociate=True)

#: the compiled functions the compiled pose stage calls, by these global names (numba resolves
#: them when it compiles the stage); None until :func:`_compiled_pose_stage` runs
_line_pass_nb = _rotate_nb = _cholesky_solve4_nb = _objmode_nb = None


@functools.cache
def _compiled_pose_stage():
    """:func:`_pose_stage_py` compiled, with the pass and the small helpers it calls."""
    import numba
    global _line_pass_nb, _rotate_nb, _cholesky_solve4_nb, _objmode_nb
    jit = numba.njit(cache=True, nogil=True)
    _line_pass_nb = _compiled_line_pass()
    _rotate_nb, _cholesky_solve4_nb = jit(_rotate), jit(_cholesky_solve4)
    _objmode_nb = numba.objmode
    # the object-mode block takes the GIL, so the stage does not release it
    return numba.njit(cache=True)(_pose_stage_py)
