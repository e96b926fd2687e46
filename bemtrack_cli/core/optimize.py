"""Fitting the deformable template to an edge field: pose (θ, S, X) + deformation modes c.

Template transformation (paper Eq. 27): r' = X + S·R(θ)·(r + u), u = B c with B the precomputed
template map (model.template_map). Internally the parameters are scaled so that a unit step in
each moves template points by about one pixel: z = [θ·ρ, S·ρ, X_x, X_y, c…] with ρ the template's
RMS radius. That makes damping, tolerances and BFGS steps meaningful in pixels.

Two solvers minimise the same objective E = Σ ρ(d_i²) + α Σ λ_j c_j² (+ β Σ |r'_i − y_i|² with
motion targets y_i, see ``TemplateProblem.targets``):
- ``gn``: Levenberg–Marquardt on iteratively reweighted residuals (Cauchy weights ρ'(d²)), nearest
  edges re-found at every iteration;
- ``bfgs``: the paper's BFGS (scipy), with analytic gradients or, for the paper-faithful
  configuration, finite differences.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dposv as _dposv
from scipy.optimize import minimize

from . import fastfit
from .edges import NearestEdge
from .error import ErrorMeasure
from .geometry import Pose
from .linalg import gram


@dataclass(frozen=True)
class FitResult:
    pose: Pose
    coeffs: np.ndarray       # (m,) deformation mode amplitudes, px
    cost: float
    iterations: int
    evaluations: int
    converged: bool
    message: str
    distances: np.ndarray    # (M,) final point-to-nearest-edge distances, image px


class TemplateProblem:
    """The objective for one model; nearest edges come from a NearestEdge per frame."""

    def __init__(self, ref_points: np.ndarray, template_map: np.ndarray, mode_energy: np.ndarray,
                 measure: ErrorMeasure, regularization: float = 0.0, distance: str = "line",
                 slide_tolerance: float = 1.0, ref_normals: np.ndarray | None = None,
                 max_angle_deg: float | None = None, gate_distance: float = 3.0,
                 point_weights: np.ndarray | None = None):
        self.ref = np.asarray(ref_points, dtype=np.float64)
        n_points = len(self.ref)
        self.B = np.asarray(template_map, dtype=np.float64).reshape(n_points, 2, -1)
        self.B_flat = self.B.reshape(2 * n_points, -1)
        # (m, 2M): c @ B_flatᵀ walks it row by row, about half the time of B_flat @ c (2124 × 40)
        self._B_flat_T = np.ascontiguousarray(self.B_flat.T)
        self.Bx = np.ascontiguousarray(self.B[:, 0, :])     # (M, m) x-displacement per mode
        self.By = np.ascontiguousarray(self.B[:, 1, :])
        # The mode matrices transposed, (m, M): Jacobians are filled as (n, rows), one contiguous
        # row per parameter. The float32 copies are for the Gauss–Newton matrix JᵀWJ only: it
        # shapes the LM step, while the gradient JᵀWr (float64) decides where the iteration
        # stops, so the fit's end point does not depend on H's precision.
        self._BxT = {np.dtype(np.float64): np.ascontiguousarray(self.Bx.T)}
        self._ByT = {np.dtype(np.float64): np.ascontiguousarray(self.By.T)}
        self._BxT[np.dtype(np.float32)] = self._BxT[np.dtype(np.float64)].astype(np.float32)
        self._ByT[np.dtype(np.float32)] = self._ByT[np.dtype(np.float64)].astype(np.float32)
        # per point (M, 2, m), for Jacobian rows of a few points (one contiguous gather)
        self._B_points = {np.dtype(np.float64): self.B, np.dtype(np.float32): self.B.astype(np.float32)}
        self.mode_blocks32 = self._B_points[np.dtype(np.float32)]   # core/fastfit.py's pass
        self.energy = np.asarray(mode_energy, dtype=np.float64)
        self.measure = measure
        self.alpha = float(regularization)
        if distance not in ("line", "point"):
            raise ValueError(f"distance must be 'line' or 'point', got {distance!r}")
        self.distance = distance
        self.slide_tolerance = float(slide_tolerance)
        # The last two residual evaluations, newest first: LM re-evaluates an accepted trial point
        # (normal equations, stage and fit ends), and after a rejected trial the point before it.
        self._residual_cache: list[tuple] = []
        # the same for the compiled pass (core/fastfit.py): (key, n_params, LineTerms)
        self._terms_cache: list[tuple] = []
        self._reference_key = self._transform_key = None
        # Orientation gate: a template point whose nearest edge runs across it (normals more than
        # max_angle apart) is not matched; it costs ρ(gate_distance²) instead of pulling.
        self.ref_normals = None if ref_normals is None else np.asarray(ref_normals, dtype=np.float64)
        self.min_cos = None if max_angle_deg is None else float(np.cos(np.radians(max_angle_deg)))
        self._ref_normals_conj = None if self.ref_normals is None else \
            _as_complex(np.ascontiguousarray(self.ref_normals)).conj()
        self.gate_distance = float(gate_distance)
        self.gate_sq = float(gate_distance) ** 2
        self.radius = float(np.sqrt(np.mean(np.sum((self.ref - self.ref.mean(0)) ** 2, axis=1))))
        self.n_modes = self.B.shape[2]
        # per-point weights (e.g. 0 next to corners, where blur rounds the imaged edge off)
        self.point_weights = np.ones(n_points) if point_weights is None else np.asarray(point_weights, float)
        # Optional motion targets y (M, 2), e.g. the previous solution moved by optical flow: a
        # quadratic pull β (r' − y)ᵀ W (r' − y) per point, W (M, 2, 2) saying which directions of
        # y are measured (None = all). Set per frame by ``fit`` (None = edges only).
        self.targets: np.ndarray | None = None
        self.target_metric: np.ndarray | None = None
        self.target_weight = 0.0
        # Per-frame hold (core/prior.py FrameHold): ``frame_prior.update`` sets ``hold`` after the
        # pose-only stage of each fit; ``fit`` clears it. None = no hold (the default).
        self.frame_prior = None
        self.hold = None
        # Static contact-traction prior (core/prior.py load_prior), a Hold-like term on the
        # modes for the whole run; None = off (the default)
        self.load_prior = None
        # (M,) bool, the template points an occluder covers this frame (core/occlusion.py; set by
        # the tracker, which takes them out of point_weights for the fit), or None; full_weights:
        # point_weights with them, which the hold's observability counts
        self.covered = None
        self.full_weights = None
        # True while the fit starts from the configured initial pose (no frame kept yet; set by
        # the tracker): the hold then keeps what the outline cannot see there (core/prior.py
        # FrameHold.init_pose_factor)
        self.from_init = False
        # (m,) the modes' change over the last kept frame (set by the tracker), or None: the hold
        # of a covered part where loads act is centred on the previous deformation plus this
        # (core/prior.py FrameHold.centre)
        self.trend = None
        # the compiled per-point pass where it applies (core/fastfit.py); False = numpy only
        self.compiled = True

    # --- parameter packing ---
    def pack(self, pose: Pose, coeffs: np.ndarray) -> np.ndarray:
        return np.concatenate([[pose.theta * self.radius, pose.scale * self.radius, pose.x, pose.y],
                               coeffs])

    def unpack(self, z: np.ndarray) -> tuple[Pose, np.ndarray]:
        return Pose(float(z[2]), float(z[3]), float(z[0] / self.radius), float(z[1] / self.radius)), z[4:]

    # --- geometry ---
    def deformed_reference(self, coeffs: np.ndarray) -> np.ndarray:
        # LM evaluates the same coefficients several times per iteration (normal equations, step
        # size check, trial cost): the last result is kept. Callers must not modify it.
        # the bytes alone: the coefficients are always float64 vectors of one length here
        key = coeffs.tobytes()
        if self._reference_key != key:
            self._reference = self.ref + (coeffs @ self._B_flat_T).reshape(-1, 2)
            self._reference.setflags(write=False)
            self._reference_key = key
        return self._reference

    def transform(self, z: np.ndarray) -> np.ndarray:
        """Template points in the image, X + S R(θ) q (M, 2); the last result is kept."""
        key = z.tobytes()                 # z is always a float64 vector (pack, the solvers)
        if self._transform_key != key:
            theta, scale = float(z[0]) / self.radius, float(z[1]) / self.radius
            coeffs = z[4:]
            if self.compiled and fastfit.AVAILABLE and coeffs.tobytes() != self._reference_key:
                # a new deformation: deformed, rotated and moved in one compiled pass
                # (core/fastfit.py), about half the numpy steps' time for 1000 points
                q, rotated, moved = fastfit.transform(self, coeffs, theta, scale, float(z[2]), float(z[3]))
                q.setflags(write=False)
                self._reference, self._reference_key = q, coeffs.tobytes()
                self._rotated = rotated
            else:
                q = self.deformed_reference(coeffs)
                # R q is kept too: the Jacobian and the gradient at z need it. As complex numbers
                # R q = q·e^{iθ} and X + S R q is one multiply-add, a fraction of an (M, 2) @ (2, 2)
                rotated = _as_complex(q) * complex(np.cos(theta), np.sin(theta))
                self._rotated = rotated.view(np.float64).reshape(-1, 2)
                moved = (rotated * scale + complex(z[2], z[3])).view(np.float64).reshape(-1, 2)
            moved.setflags(write=False)
            self._transformed = moved
            self._transform_key = key
        return self._transformed

    def _rotated_reference(self, z: np.ndarray) -> np.ndarray:
        """R(θ) q of the deformed reference at z (M, 2), from :meth:`transform`'s cache."""
        self.transform(z)
        return self._rotated

    def jacobian(self, z: np.ndarray, n_params: int | None = None) -> np.ndarray:
        """∂r'/∂z, shape (M, 2, n) (n = all parameters, or only the first n_params)."""
        n = 4 + self.n_modes if n_params is None else n_params
        return np.stack([self.directional_jacobian(z, np.array([1.0, 0.0]), n),
                         self.directional_jacobian(z, np.array([0.0, 1.0]), n)], axis=1)

    def directional_jacobian(self, z: np.ndarray, direction: np.ndarray, n_params: int | None = None,
                             rows: np.ndarray | None = None) -> np.ndarray:
        """dᵀ ∂r'/∂z for directions d (M, 2) or (2,): the Jacobian of a projected residual.

        Projecting before multiplying keeps the mode block at one batched (1×2)·(2×m) product per
        point instead of an (M, 2, m) rotation: d·(S R B c) = S (Rᵀd)·(B c). ``d`` need not be a
        unit vector: a direction scaled by √w gives the rows of √W J directly (the LM normal
        equations use that).
        """
        n = 4 + self.n_modes if n_params is None else n_params
        n_rows = len(self.ref) if rows is None else len(rows)
        d = np.ascontiguousarray(np.broadcast_to(direction, (n_rows, 2)), dtype=np.float64)
        J = np.empty((n, n_rows))
        self._fill_jacobian(z, _as_complex(d), J, rows)
        return J.T

    def _fill_jacobian(self, z: np.ndarray, direction: np.ndarray, out: np.ndarray,
                       rows: np.ndarray | None = None) -> None:
        """Write (dᵀ ∂r'/∂z)ᵀ for the directions d = dx + i·dy (complex, (k,)) into ``out`` (n, k),
        one row per parameter; float64, or float32 (from float32 mode matrices) for the normal
        equations."""
        n = out.shape[0]
        theta, scale = float(z[0]) / self.radius, float(z[1]) / self.radius
        rq = _as_complex(self._rotated_reference(z))          # R q
        if rows is not None:                     # only these template points (e.g. sliding ones)
            rq = rq[rows]
        # conj(R q)·d = dᵀ(R q) + i dᵀ⊥(R q): the scale row and (dR q = ⊥(R q)) the angle row
        along = rq.conj() * direction
        np.multiply(along.imag, scale / self.radius, out=out[0])
        np.multiply(along.real, 1.0 / self.radius, out=out[1])
        out[2] = direction.real
        out[3] = direction.imag
        if n == 4:
            return
        # S Rᵀ d per point (one complex product), times the point's (2 × m) mode block
        local = direction * (scale * np.exp(-1j * theta))
        local_x, local_y = local.real.astype(out.dtype), local.imag.astype(out.dtype)
        if rows is not None:
            # a few rows: the points' mode blocks gathered whole, then transposed into place
            B = self._B_points[out.dtype][rows, :, :n - 4]
            out[4:] = (B[:, 0] * local_x[:, None] + B[:, 1] * local_y[:, None]).T
            return
        BxT, ByT = self._BxT[out.dtype][:n - 4], self._ByT[out.dtype][:n - 4]
        np.multiply(BxT, local_x, out=out[4:])
        out[4:] += ByT * local_y

    @staticmethod
    def in_image_axes(r: np.ndarray, frame) -> np.ndarray:
        """Residual 2-vectors of :meth:`residuals` as image-axis vectors (M, 2): r₀ n + r₁ t in
        the edge frame of the 'line' distance, r itself for the 'point' distance."""
        if frame is None or frame[0] is None:
            return r
        # with t = i·n: r₀ n + r₁ t = (r₀ + i r₁)·n as complex numbers, one product
        return (_as_complex(r) * _as_complex(frame[0])).view(np.float64).reshape(-1, 2)

    def directional_gradient(self, z: np.ndarray, e: np.ndarray, n_params: int | None = None
                             ) -> np.ndarray:
        """Σ_i e_iᵀ ∂r'_i/∂z for per-point vectors e (M, 2), without forming the Jacobian.

        With e_i = w_i r_i (r in image axes, :meth:`in_image_axes`) this is JᵀWr of the normal
        equations and half the gradient of Σ w_i |r_i|² (edge association held fixed).
        """
        n = 4 + self.n_modes if n_params is None else n_params
        theta, scale = z[0] / self.radius, z[1] / self.radius
        e_c = _as_complex(np.ascontiguousarray(e, dtype=np.float64))
        # as complex numbers: Σ conj(R q)·e = Σ (R q)ᵀe + i Σ (R q)×e (the scale and angle rows)
        along = np.vdot(_as_complex(self._rotated_reference(z)), e_c)
        total = e_c.sum()
        g = np.empty(n)
        g[0] = (scale / self.radius) * along.imag
        g[1] = along.real / self.radius
        g[2], g[3] = total.real, total.imag
        if n > 4:
            # S Bᵀ Rᵀ e: Rᵀe per point by one complex product, then one product by the (2M, m)
            # mode matrix (x and y rows interleaved, as Rᵀe's floats are)
            local = (e_c * np.exp(-1j * theta)).view(np.float64)
            B = self.B_flat if n - 4 == self.n_modes else self.B_flat[:, :n - 4]
            g[4:] = scale * (local @ B)
        return g

    # --- objective ---
    def residuals(self, z: np.ndarray, edges: NearestEdge):
        """Residual 2-vectors r (M, 2), the frame they are expressed in, and squared distances (M,).

        'point' (paper Eq. 2): r = r' − w, the offset to the nearest edge point.
        'line': r = (nᵀe, slide(tᵀe)) in the edge's normal/tangent frame, with slide(s) =
        sign(s)·max(0, |s| − δ): the distance to the edge's tangent line near the edge point, and
        to the point beyond δ px along it. Edge points are ~1 px apart, so point-to-point distances
        have a tangential floor that makes ICP-style iterations crawl; the line form removes it.
        """
        key = (edges.token, z.tobytes())
        for cached_key, cached in self._residual_cache:
            if cached_key == key:
                return cached
        moved = self.transform(z)
        nearest, normals = edges.nearest(moved)
        result = self._residuals_from(moved - nearest, normals, self._orientation_gate(z, normals))
        self._residual_cache = [(key, result), *self._residual_cache[:1]]
        return result

    def _orientation_gate(self, z: np.ndarray, normals: np.ndarray | None) -> np.ndarray | None:
        """Template points whose normal R(θ)·n_ref is within max_angle of their edge's (M,), or
        None without the gate."""
        if self.min_cos is None or self.ref_normals is None or normals is None:
            return None
        # cos of the angle between R(θ) n_ref and n: Re(conj(n_ref e^{iθ}) n), as complex numbers
        turned = self._ref_normals_conj * np.exp(-1j * z[0] / self.radius)
        return np.abs((turned * _as_complex(normals)).real) >= self.min_cos

    def _residuals_from(self, e: np.ndarray, normals: np.ndarray | None, gate: np.ndarray | None = None):
        """(r, frame, sq) from the offsets e = r' − w; points outside ``gate`` are unmatched (r = 0,
        sq = gate_distance²). One pass: the gate goes into the same mask as the tangential one."""
        if self.distance == "point" or normals is None:
            sq = np.einsum("ij,ij->i", e, e)
            if gate is None:
                return e, None, sq
            return e * gate[:, None], (None, None, None, gate), np.where(gate, sq, self.gate_sq)
        # 2-vectors as complex numbers (this runs at every cost evaluation): with t = i·n (n turned
        # by +90°), conj(n)·e = nᵀe + i tᵀe gives both components in one product
        normal_c = normals.view(np.complex128)[:, 0]
        tangents = (1j * normal_c).view(np.float64).reshape(-1, 2)
        local = e.view(np.complex128)[:, 0] * normal_c.conj()
        along_normal, along_tangent = local.real, local.imag
        tolerance = self.slide_tolerance
        off_point = np.abs(along_tangent)
        sliding = off_point > tolerance
        slide = np.copysign(np.maximum(off_point - tolerance, 0.0), along_tangent)  # sign(s)·max(0, |s| − δ)
        # Far along the tangent means the nearest edge *ends* before this point: the template point
        # has no edge (occluded or missing), so it is left unmatched instead of dragging the
        # template along the edge towards the edge's end.
        matched = off_point <= self.gate_distance
        if gate is not None:
            matched &= gate
        sq = np.where(matched, along_normal**2 + slide**2, self.gate_sq)
        r = np.empty_like(e)
        np.multiply(along_normal, matched, out=r[:, 0])
        np.multiply(slide, matched, out=r[:, 1])
        return r, (normals, tangents, sliding, matched), sq

    def residual_jacobian(self, z: np.ndarray, frame, n_params: int | None = None) -> np.ndarray:
        """∂r/∂z (M, 2, n) for the residuals of ``residuals`` (edge association held fixed)."""
        if frame is None:
            return self.jacobian(z, n_params)
        normals, tangents, sliding, matched = frame
        if normals is None:                      # point distance with the orientation gate
            return self.jacobian(z, n_params) * matched[:, None, None]
        along_normal = self.directional_jacobian(z, normals, n_params) * matched[:, None]
        along_tangent = self.directional_jacobian(z, tangents, n_params) * (sliding & matched)[:, None]
        return np.stack([along_normal, along_tangent], axis=1)

    def _objective(self, sq: np.ndarray, z: np.ndarray) -> float:
        return float(np.dot(self.point_weights, self.measure.rho(sq))) + self._prior_cost(z)

    def quadratic_terms(self) -> list:
        """The priors added as |Fᵀ(z − z_c)|² terms (core/prior.py Hold): the per-frame hold and
        the contact-traction prior, those that are on."""
        return [term for term in (self.hold, self.load_prior) if term is not None]

    def _prior_cost(self, z: np.ndarray) -> float:
        """The objective's terms besides the edges: strain energy, the hold, motion targets."""
        c = z[4:]
        value = float(self.alpha * np.dot(self.energy * c, c))
        for term in self.quadratic_terms():
            value += term.cost(z)
        if self.targets is not None:
            miss = self.transform(z) - self.targets
            value += self.target_weight * float(np.einsum("ij,ij->", miss, self._metric(miss)))
        return value

    def _metric(self, vectors: np.ndarray) -> np.ndarray:
        """W v per point (v: (M, 2) or (M, 2, n)); identity without a target metric."""
        if self.target_metric is None:
            return vectors
        spec = "mij,mj->mi" if vectors.ndim == 2 else "mij,mjk->mik"
        return np.einsum(spec, self.target_metric, vectors)

    @property
    def has_targets(self) -> bool:
        return self.targets is not None and self.target_weight != 0.0

    def target_terms(self, z: np.ndarray, n_params: int) -> tuple[np.ndarray, np.ndarray]:
        """β JᵀJ and β Jᵀ(r' − y) of the motion-target term (zeros without targets)."""
        if not self.has_targets:
            return np.zeros((n_params, n_params)), np.zeros(n_params)
        J = self.jacobian(z, n_params)                       # (M, 2, n)
        miss = self.transform(z) - self.targets
        H = np.einsum("mik,mil->kl", J, self._metric(J))
        g = np.einsum("mik,mi->k", J, self._metric(miss))
        return self.target_weight * H, self.target_weight * g

    def cost(self, z: np.ndarray, edges: NearestEdge, n_params: int | None = None) -> float:
        """The objective at z. With ``n_params`` (the LM stages) the normal equations for that
        many parameters are prepared in the same pass where the compiled one applies."""
        terms = self.line_terms(z, edges, n_params)
        if terms is not None:
            return terms.data_cost + self._prior_cost(z)
        _, _, sq = self.residuals(z, edges)
        return self._objective(sq, z)

    def squared_distances(self, z: np.ndarray, edges: NearestEdge) -> np.ndarray:
        """(M,) squared residual distances at z (gate_distance² for unmatched points)."""
        terms = self.line_terms(z, edges)
        return terms.sq if terms is not None else self.residuals(z, edges)[2]

    def line_terms(self, z: np.ndarray, edges: NearestEdge, n_params: int | None = None):
        """The compiled pass's :class:`~bemtrack_cli.core.fastfit.LineTerms` at z for (at least)
        ``n_params`` parameters, the last two kept; None where it does not apply, or with
        ``n_params=None`` when none is kept for z."""
        if not self.compiled or self.has_targets or not fastfit.supports(self, edges):
            return None
        key = (edges.token, z.tobytes(), self.measure)      # the measure changes when annealing
        for cached_key, cached_n, cached in self._terms_cache:
            if cached_key == key and (n_params is None or cached_n >= n_params):
                return cached
        if n_params is None:
            return None
        terms = fastfit.line_terms(self, edges, z, n_params)
        self._terms_cache = [(key, n_params, terms), *self._terms_cache[:1]]
        return terms

    def cost_and_gradient(self, z: np.ndarray, edges: NearestEdge):
        r, frame, sq = self.residuals(z, edges)
        w = self.measure.weight(sq) * self.point_weights
        grad = 2.0 * self.directional_gradient(z, w[:, None] * self.in_image_axes(r, frame))
        grad[4:] += 2.0 * self.alpha * self.energy * z[4:]
        for term in self.quadratic_terms():
            grad += 2.0 * term.normal_terms(z, len(z))[1]
        if self.has_targets:
            grad += 2.0 * self.target_terms(z, len(z))[1]
        return self._objective(sq, z), grad


def _as_complex(pairs: np.ndarray) -> np.ndarray:
    """(M, 2) float64 pairs (last axis contiguous) as M complex numbers x + iy, without a copy."""
    return pairs.view(np.complex128)[:, 0]


def annealing_scales(measure: ErrorMeasure, steps: int) -> list[float]:
    """Cauchy scales from 2^(steps−1)·σ down to σ (graduated non-convexity); [σ] for LSE."""
    if measure.kind == "lse" or steps <= 1:
        return [measure.scale]
    return [measure.scale * 2.0 ** k for k in range(steps - 1, -1, -1)]


def fit_gauss_newton(problem: TemplateProblem, edges: NearestEdge, z0: np.ndarray, *,
                     max_iter: int = 50, tol: float = 1e-3, pose_iters: int = 5,
                     anneal: int = 1) -> tuple[np.ndarray, dict]:
    """Levenberg–Marquardt / IRLS.

    A few pose-only iterations first absorb the inter-frame motion so that the deformation modes
    are not spent on misalignment. With ``anneal`` > 1 the Cauchy scale starts 2^(anneal−1) times
    wider and halves per stage: a wide basin first, the configured robustness at the end.
    """
    z = np.array(z0, dtype=np.float64)
    stats = {"iterations": 0, "evaluations": 0, "converged": False, "message": ""}
    final = problem.measure
    for k, scale in enumerate(annealing_scales(final, anneal)):
        problem.measure = ErrorMeasure(final.kind, scale)
        stages = ((4, pose_iters), (len(z), max_iter)) if k == 0 else ((len(z), max_iter),)
        for n_active, budget in stages:
            if budget <= 0:
                continue
            # the pose-only stage only has to bring the template close; the full stage finishes
            stage_tol = max(tol, 0.05) if n_active == 4 else tol
            if scale != final.scale:
                stage_tol = max(stage_tol, 0.01 * scale)
            z, converged = _lm_stage(problem, edges, z, n_active, budget, stage_tol, stats)
            stats["converged"] = converged
            # pose aligned: which directions this frame cannot see, held to where the fit started
            # (and, under an occluder, where the full stage starts: FrameHold.weak_restart)
            if n_active == 4 and problem.frame_prior is not None:
                z = problem.frame_prior.update(problem, edges, z, start=z0)
    problem.measure = final
    stats["message"] = "converged" if stats["converged"] else f"no convergence in {max_iter} iterations"
    return z, stats


def _lm_stage(problem, edges, z, n_active, budget, tol, stats, max_retries: int = 6):
    """Levenberg–Marquardt on the first n_active parameters; True when converged.

    Converged means the proposed step moves no template point by more than ``tol`` px (checked
    before spending an edge query on it), or no damped step lowers
    the cost any more (or a step below ``STALL_MOVE`` px raises it).
    """
    if n_active == 4:               # the pose-only stage: one compiled call where it applies
        done = fastfit.pose_stage(problem, edges, z, budget, tol, stats, max_retries, STALL_MOVE)
        if done is not None:
            return done
    alpha_diag = np.zeros(n_active)
    alpha_diag[4:] = problem.alpha * problem.energy[:max(0, n_active - 4)]
    f = problem.cost(z, edges, n_active)
    stats["evaluations"] += 1
    damping = 1e-4
    for _ in range(budget):
        stats["iterations"] += 1
        H, g = _normal_equations(problem, edges, z, n_active)
        _diagonal(H)[:] += alpha_diag
        g += alpha_diag * z[:n_active]
        for term in problem.quadratic_terms():
            H_term, g_term = term.normal_terms(z, n_active)
            H += H_term
            g += g_term
        if problem.has_targets:               # edges only (the default): nothing to add
            H_target, g_target = problem.target_terms(z, n_active)
            H += H_target
            g += g_target
        moved = problem.transform(z)
        marquardt = _diagonal(H) + 1e-9     # the damped diagonal, per unit damping
        for _ in range(max_retries):
            A = H.copy()
            _diagonal(A)[:] += damping * marquardt
            step = _solve(A, g)
            if step is None:
                damping *= 10
                continue
            z_new = z.copy()
            z_new[:n_active] -= step
            move = float(np.abs(problem.transform(z_new) - moved).max())   # the method: no np.max wrapper
            if move < tol:
                return z, True          # the next step is below tolerance: done
            f_new = problem.cost(z_new, edges, n_active)
            stats["evaluations"] += 1
            if f_new <= f:
                z, f = z_new, f_new
                damping = max(damping / 3.0, 1e-7)
                break
            if move < STALL_MOVE:
                return z, True          # a tiny step that raises the cost: a local minimum
            damping *= 4.0
        else:
            return z, True              # no damped step lowers the cost: a local minimum
        # No stop on a predicted next step (this move times the last ratio): in a slowly
        # converging flat direction one small ratio ends the stage early, and on the
        # cell-aspiration control set that moved the fiducials by 0.25 px (tests/test_fidelity.py).
    return z, False


def _diagonal(A: np.ndarray) -> np.ndarray:
    """The diagonal of a contiguous square matrix as a writable view (fancy indexing copies)."""
    return A.reshape(-1)[::len(A) + 1]


#: px: a rejected step smaller than this ends the stage. At that scale the cost's rises come from
#: edge points changing (the association is discrete), which more damping does not undo.
STALL_MOVE = 0.03


def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """A⁻¹b for the damped normal matrix (symmetric positive definite: one Cholesky through
    LAPACK's dposv, without numpy.linalg.solve's general LU and checks); None if singular."""
    _, x, info = _dposv(A, b, lower=False, overwrite_a=True, overwrite_b=False)
    return x if info == 0 else None


def _normal_equations(problem: TemplateProblem, edges: NearestEdge, z: np.ndarray, n_active: int):
    """JᵀWJ and JᵀWr of the IRLS-weighted residuals (data term only).

    JᵀWJ is built as (√W J)ᵀ(√W J) with :func:`bemtrack_cli.core.linalg.gram`, in float32: the weights go into the
    projection directions, so the rows of √W J come out of one Jacobian fill per block. JᵀWr is
    float64 and needs no Jacobian at all (:meth:`TemplateProblem.directional_gradient`).
    """
    terms = problem.line_terms(z, edges, n_active)
    if terms is not None:            # the compiled pass (core/fastfit.py) made the rows already
        rows = terms.rows if terms.rows.shape[1] == n_active else terms.rows[:, :n_active]
        return gram(rows).astype(np.float64), terms.gradient[:n_active].copy()
    r, frame, sq = problem.residuals(z, edges)
    w = problem.measure.weight(sq) * problem.point_weights
    # each block: the rows' projection directions √w·d as complex numbers, and the rows
    if frame is None or frame[0] is None:       # point distance: an x and a y row per point
        root_w = np.sqrt(w if frame is None else w * frame[3])
        blocks = [(root_w + 0j, None), (1j * root_w, None)]
    else:
        normals, _, sliding, matched = frame
        weighted_normals = _as_complex(normals) * np.sqrt(w * matched)
        # Normal rows for every matched point; tangent rows (t = i·n) only where a point slides past
        # its edge point (few of them), so their Jacobian is computed for those rows alone.
        blocks = [(weighted_normals, None)]
        rows = np.flatnonzero(sliding & matched)
        if rows.size:
            blocks.append((1j * weighted_normals[rows], rows))
    n_rows = sum(len(d) for d, _ in blocks)
    Js = np.empty((n_active, n_rows), dtype=np.float32)     # (√W J)ᵀ
    start = 0
    for direction, rows in blocks:
        problem._fill_jacobian(z, direction, Js[:, start:start + len(direction)], rows)
        start += len(direction)
    weighted = w[:, None] * problem.in_image_axes(r, frame)
    return gram(Js.T).astype(np.float64), problem.directional_gradient(z, weighted, n_active)


def fit_bfgs(problem: TemplateProblem, edges: NearestEdge, z0: np.ndarray, *, max_iter: int = 500,
             tol: float = 1e-3, finite_difference: bool = False) -> tuple[np.ndarray, dict]:
    """The paper's BFGS; ``finite_difference=True`` is the paper-faithful configuration."""
    if finite_difference:
        result = minimize(problem.cost, z0, args=(edges,), method="BFGS",
                          options={"maxiter": max_iter, "gtol": tol * len(problem.ref) * 1e-2})
    else:
        result = minimize(problem.cost_and_gradient, z0, args=(edges,), jac=True, method="BFGS",
                          options={"maxiter": max_iter, "gtol": tol * len(problem.ref) * 1e-2})
    # BFGS on a piecewise-smooth objective often ends on "precision loss" at the minimum: accept it
    # when the gradient is small relative to the data.
    converged = bool(result.success) or "precision" in str(result.message).lower()
    return result.x, {"iterations": int(result.nit), "evaluations": int(result.nfev),
                      "converged": converged, "message": str(result.message)}


def fit(problem: TemplateProblem, edges: NearestEdge, pose: Pose, coeffs: np.ndarray, *,
        method: str = "gn", max_iter: int = 50, tol: float = 1e-3,
        finite_difference: bool = False, anneal: int = 1,
        targets: np.ndarray | None = None, target_weight: float = 0.0,
        target_metric: np.ndarray | None = None) -> FitResult:
    """Fit from (pose, coeffs); ``targets`` (M, 2) image px with weight β (and per-point 2×2
    ``target_metric``) add the motion term."""
    z0 = problem.pack(pose, coeffs)
    problem.targets = None if targets is None or target_weight <= 0 else np.asarray(targets, float)
    problem.target_weight = float(target_weight) if problem.targets is not None else 0.0
    problem.target_metric = None if problem.targets is None or target_metric is None \
        else np.asarray(target_metric, float)
    try:
        if method == "gn":
            z, stats = fit_gauss_newton(problem, edges, z0, max_iter=max_iter, tol=tol, anneal=anneal)
        elif method == "bfgs":
            z, stats = fit_bfgs(problem, edges, z0, max_iter=max(10 * max_iter, 200), tol=tol,
                                finite_difference=finite_difference)
        else:
            raise ValueError(f"optimizer.method must be 'gn' or 'bfgs', got {method!r}")
        sq = problem.squared_distances(z, edges)
        cost = problem.cost(z, edges)
    finally:
        problem.targets, problem.target_metric, problem.target_weight = None, None, 0.0
        problem.hold = None
    new_pose, new_coeffs = problem.unpack(z)
    return FitResult(pose=new_pose, coeffs=np.array(new_coeffs), cost=cost,
                     iterations=stats["iterations"], evaluations=stats["evaluations"],
                     converged=stats["converged"], message=stats["message"], distances=np.sqrt(sq))
