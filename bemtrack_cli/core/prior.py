"""Deformation priors that act only where the edges cannot see (no bias on what they do see).

The strain-energy penalty α Σ λ_j c_j² (core/optimize.py) pulls every mode towards the undeformed
shape, so a large deformation comes out shrunk. Edges, however, measure only the displacement
*normal* to the boundary; what they leave undetermined is the poorly observed subspace of the
modes (tangential sliding along straight or round edges and its interior consequences). This
module rotates the mode basis so that the prior can act there alone:

    O = Σ_i B_iᵀ n_i n_iᵀ B_i     (m × m: normal displacement of template point i per mode)

Eigen-directions of O with μ_j ≤ τ · max μ are *unobserved*; the strain energy of their departure
from the minimum-energy completion of the observed part is the prior on them (diagonalised within
that subspace), and the observed directions get no prior at all. The returned model's
``mode_energy`` holds those per-mode prior weights, so the optimiser's penalty α Σ w_j c_j² is
unchanged in form.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.linalg import eigh as _generalized_eigh
from scipy.linalg.lapack import dpotrf as _dpotrf

from . import bem
from .linalg import gram
from .model import Model

__all__ = ["HOLD_THRESHOLD", "INIT_HOLD", "NULL_THRESHOLD", "FrameHold", "Hold",
           "contact_traction_gram", "in_mode_basis", "load_prior", "normal_rows", "observability",
           "unobserved_prior"]


def normal_rows(template_map: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(M, m): n_iᵀ B_i, each template point's normal motion per mode, for template map B (2M, m)
    and unit normals (M, 2)."""
    B = np.asarray(template_map, dtype=np.float64).reshape(len(normals), 2, -1)
    return np.einsum("ik,ikm->im", normals, B)


def observability(template_map: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """O (m, m) = Σ_i B_iᵀ n_i n_iᵀ B_i for template map B (2M, m) and unit normals (M, 2)."""
    rows = normal_rows(template_map, normals)
    return rows.T @ rows


def in_mode_basis(model: Model, rotation: np.ndarray, energy: np.ndarray) -> Model:
    """The model with its modes replaced by ``modes @ rotation`` (m × k) and prior weights
    ``energy`` (k,): displacements, tractions, template and fiducial maps all change together."""
    n_fid = len(model.fiducials)
    return dataclasses.replace(
        model, modes=model.modes @ rotation, mode_tractions=model.mode_tractions @ rotation,
        mode_energy=np.asarray(energy, dtype=np.float64), template_map=model.template_map @ rotation,
        fiducial_map=model.fiducial_map @ rotation if n_fid else np.zeros((0, rotation.shape[1])))


def unobserved_prior(model: Model, normals: np.ndarray, threshold: float = 1e-2,
                     observed_weight: float = 0.0) -> tuple[Model, int]:
    """The model in a mode basis split into observed (prior weight 0) and unobserved directions
    (prior weight = strain-energy stiffness within that subspace); also the number unobserved.

    ``threshold`` τ: relative observability below which a direction counts as unobserved.
    ``observed_weight`` ε: the observed directions keep ε times their (conditional) strain energy
    (0 = none).

    The prior is the strain energy *conditional on the observed part*: with c = V_o a + V_u b
    (observed / unobserved eigen-directions of O), the energy aᵀK_oo a + 2aᵀK_ou b + bᵀK_uu b is
    written as aᵀ S a + b'ᵀ K_uu b' with b' = b + K_uu⁻¹ K_uo a and S = K_oo − K_ou K_uu⁻¹ K_uo
    (the Schur complement), i.e. the observed modes carry their minimum-energy completion
    −K_uu⁻¹ K_uo a in the unobserved directions, and only the departure b' from it is penalised.
    Centring the prior on b = 0 instead pulls the unobserved part of every real deformation to
    zero: an edge sees only normal motion, and the minimum-energy tangential completion of a
    given normal motion is the one with no tangential traction (a frictionless indenter's,
    pipette's or suction's), which is what b' = 0 gives. Measured on the block control set:
    mean fiducial error 0.094 → 0.055 px (README "Forces").
    """
    seen = observability(model.template_map, normals)
    mu, V = np.linalg.eigh(0.5 * (seen + seen.T))
    unobserved = mu <= threshold * mu.max()
    K = np.diag(model.mode_energy)
    Vu, Vo = V[:, unobserved], V[:, ~unobserved]
    K_uu, K_uo = Vu.T @ K @ Vu, Vu.T @ K @ Vo
    completion = np.linalg.solve(K_uu, K_uo) if unobserved.any() else np.zeros((0, Vo.shape[1]))
    schur = Vo.T @ K @ Vo - K_uo.T @ completion
    ko, Ro = np.linalg.eigh(0.5 * (schur + schur.T))
    ku, Ru = np.linalg.eigh(K_uu)
    rotation = np.hstack([(Vo - Vu @ completion) @ Ro, Vu @ Ru])
    weights = np.concatenate([observed_weight * np.maximum(ko, 0.0), np.maximum(ku, 0.0)])
    return in_mode_basis(model, rotation, weights), int(unobserved.sum())


def contact_traction_gram(model: Model, contact_elements) -> np.ndarray:
    """G (m, m) with cᵀ G c = ∫ |t(c)|² dΓ over the contact elements: the squared traction (units
    of E², times px) that the mode coefficients c put where loads may act."""
    mesh = model.mesh
    tractions = np.asarray(model.mode_tractions).reshape(mesh.n_elements, 3, 2, -1)
    elements = np.asarray(contact_elements, dtype=int)
    if not elements.size:
        return np.zeros((tractions.shape[-1],) * 2)
    mass = bem.element_mass(mesh)[elements]                         # (n, 3, 3)
    T = tractions[elements]                                         # (n, 3, 2, m)
    G = np.einsum("ebc,ebkm,eckn->mn", mass, T, T)
    return 0.5 * (G + G.T)


def load_prior(model: Model, normals: np.ndarray, contact_elements, strength: float) -> Hold | None:
    """The contact-traction prior κ/r₀ · ∫_contact |t(c)|² dΓ as a :class:`Hold` term, or None.

    Some loads barely move the outline: a thin beam's axial pull (~3000 units of force per
    0.05 px of stretch on the beam set) or a self-balanced pair at a corner. The edges pin their
    displacement to a few hundredths of a pixel and leave the load itself to the noise (beam
    control: the tip force 62 % off with its outline at 0.13 px). Tikhonov regularisation of the
    contact traction, as in traction force microscopy, picks the smallest load that explains
    what is seen. Its weight is set from the model, not tuned per body: with O the observability
    of the modes (:func:`observability`) and G the contact traction Gram, r₀ is the smallest
    generalized eigenvalue of G v = r O v on the range of G, the squared traction per squared
    normal displacement of the softest way of loading the contact. β = κ / r₀ gives that
    softest load a prior κ times what the edges see of it (a relative bias of ~κ), and a load
    r/r₀ times stiffer κ r/r₀ times: held to zero where r/r₀ ≫ 1/κ (the beam's axial modes,
    r/r₀ ≥ 2e4). ``strength`` κ: 0 = off (README "Forces").
    """
    if strength <= 0 or contact_elements is None:
        return None
    G = contact_traction_gram(model, contact_elements)
    g, U = np.linalg.eigh(G)
    if not g.size or g.max() <= 0:
        return None
    loaded = U[:, g > 1e-12 * g.max()]                    # directions that load the contact
    seen = observability(model.template_map, normals)
    seen = 0.5 * (seen + seen.T) + 1e-6 * np.abs(seen).max() * np.eye(len(seen))
    r0 = _generalized_eigh(loaded.T @ G @ loaded, loaded.T @ seen @ loaded, eigvals_only=True).min()
    F = np.zeros((4 + len(G), len(G)))
    F[4:] = U * np.sqrt(np.clip(g, 0.0, None) * strength / r0)
    return Hold([(np.arange(4 + len(G)), F, np.zeros(4 + len(G)))])


#: FrameHold's default threshold (``optimizer.hold``): chosen on block/occlusion (README "Forces").
HOLD_THRESHOLD = 0.25
#: FrameHold's weak-direction threshold (relative to the largest eigenvalue of O over pose + free
#: modes): chosen on cell-push control; 3e-4 to 3e-3 gave the same cell fits, 1e-2 broke them.
#: On cell-push the rotation's direction is at 1e-9..2e-5 and three more lie at 1.2e-4..2.5e-4;
#: those three carry the gain (5e-5, the rotation's alone: 0.378 px against 0.277).
WEAK_THRESHOLD = 3e-4
#: Directions of pose + free modes that the outline does not see at all (eigenvalue of O below
#: this × the largest): an undented circle's turn, at 1e-9 and below. Their pose part is held to
#: the configured initial pose on the first frame (:meth:`FrameHold.init_pose_factor`).
NULL_THRESHOLD = 1e-6
#: How stiffly (× the largest eigenvalue of O): as if 3 % as well seen as the best-seen
#: direction, 100 × WEAK_THRESHOLD. Chosen on cell-push (seed 0, 1e-6 / 100×), checked on
#: cell-aspiration and the other four draws (README "Forces").
INIT_HOLD = 3e-2


class FrameHold:
    """Per-frame temporal prior on the directions that this frame's edges do not see.

    The static split above is computed once, from the whole outline. When an occluder hides part
    of it, the free (unpenalised) directions that live on the hidden part are unobserved in that
    frame, and Cauchy tails or the occluder's own edges pull them anywhere — also through the
    pose: a smaller scale plus a stretch of the visible part moves only the hidden face. So per
    frame, after the pose-only stage, the observability of the pose and the free modes together
    (parameters z_k, k ∈ pose ∪ free) is recomputed over the points that actually have a valid
    edge match:

        O_vis = Σ_i v_i j_i j_iᵀ,   j_i = ∂(n_iᵀ r'_i)/∂z_k  (image normal motion of point i),
        v_i   = matched_i / (1 + d_i² / R²)

    (matched: the tangent and orientation gates of ``TemplateProblem``; d_i the distance to the
    nearest edge; R ``radius``), and O the same sum with v = 1 (all points; both weighted by the
    corner weights). The generalized eigenproblem O_vis a = μ O a gives μ ∈ [0, 1], the share of
    each direction's observability the frame sees. Directions with μ < ``threshold`` are held to
    where the fit starts (the previous frame's deformation at this frame's aligned pose), with
    the stiffness of the points that do not see them:

        κ Σ_p (1 − μ_p) (a_pᵀ O Δz)²,   Δz = z − z_start

    — each hidden point held as if it were matched where it was, only along what the visible
    points cannot see. Held on the change, not on c itself, so it does not shrink a deformation;
    with every point visible no direction is held and the fit is the static prior's.

    Points the tracker found covered by an occluder (``problem.covered``, core/occlusion.py) are
    out of the fit and have visibility 0. How their part is predicted depends on the loads:

    * none of them on ``contact_elements`` (where loads may act): the covered part carries no
      unknown load, so its shape follows from the visible loads through the model. It is left
      out of O as well: nothing is held there, and the directions only it would pin are
      completed by the weak-direction energy below (the least strain energy), their pose part
      held to where the fit started (:meth:`weak_pose_factor`). Beam occlusion, whose clamped
      root is covered: 0.758 → 0.139 px; the cells 0.904 → 0.569 and 1.932 → 0.608 (README
      "Forces").
    * some on it: the loads there are unknown and the covered part is held as above (block
      occlusion, which covers part of the indented face: 1.642 → 1.349 px; completed by energy
      instead it was 3.6 px, its scale shrinking 1 % a frame). The pose scale is then held to
      the previous frame's as well, with the stiffness the covered points give it,
      Σ_i (1 − v_i) (∂(n_iᵀ r'_i)/∂S)² (:meth:`scale_factor`): the covered part is where the
      body's length shows, and the fitted scale shrank 0.5 % a frame (block occlusion
      1.349 → 1.197 px, better on all five draws of README "Forces"). The held deformation is
      the previous one plus its last change (``problem.trend``, :meth:`centre`): 0.951 px.

    Under an occluder, on a frame with weak directions (a weak-direction energy term), the full
    stage also starts from the previous frame's values along them (:meth:`weak_restart`; the
    value :meth:`update` returns).
    """

    def __init__(self, model: Model, normals: np.ndarray, threshold: float = HOLD_THRESHOLD,
                 weight: float = 1.0, radius: float = 3.0, weak_threshold: float = WEAK_THRESHOLD,
                 contact_elements: np.ndarray | None = None):
        free = np.flatnonzero(np.asarray(model.mode_energy) == 0.0)
        self.columns = np.concatenate([np.arange(4), 4 + free])     # pose + free modes in z
        self.normals = np.asarray(normals, dtype=np.float64)
        self.threshold = float(threshold)
        self.weight = float(weight)
        self.radius_sq = float(radius) ** 2
        self.weak_threshold = float(weak_threshold)
        # template points where loads may act (all of them when that is not declared)
        elements = np.asarray(model.template_element)
        self.contact_points = np.ones(len(elements), bool) if contact_elements is None \
            else np.isin(elements, contact_elements)
        self.saw_hidden = True           # the last update found a point this frame does not see
        self.had_weak = False            # the last update found weak directions (see update)
        self._mode_cache = None          # (N, √w n, key) of :meth:`_mode_rows`
        self._mode_rows_gram = None
        # the free modes' (conditional) strain energy, in the units of mode_energy (λ = K / E):
        # the static prior gives them none, the weak directions below use it
        self.free_energy = np.zeros((len(free), len(free)))
        if self.weak_threshold > 0 and len(free):
            mass = bem.traction_displacement_mass(model.mesh)
            K = model.mode_tractions[:, free].T @ (mass @ model.modes[:, free]) / model.material.E
            self.free_energy = 0.5 * (K + K.T)

    def factor(self, J: np.ndarray, visibility: np.ndarray, eig=None) -> np.ndarray:
        """F (k, p) with hold = |Fᵀ Δz_k|², for normal-motion rows J (M, k) and visibilities (M,);
        ``eig``: the eigen-decomposition of JᵀJ if already computed."""
        mu, V = np.linalg.eigh(gram(J)) if eig is None else eig
        rank = mu > 1e-9 * mu.max()      # e.g. a circle's rotation: seen by no point, not held here
        mu, V = mu[rank], V[:, rank]
        whiten = V / np.sqrt(mu)         # O = I in these coordinates
        seen_gram = gram(J * np.sqrt(np.clip(visibility, 0.0, 1.0))[:, None])     # O_vis
        seen, U = np.linalg.eigh(whiten.T @ seen_gram @ whiten)
        poor = seen < self.threshold
        stiffness = np.sqrt(self.weight * np.clip(1.0 - seen[poor], 0.0, 1.0))
        return ((V * np.sqrt(mu)) @ U[:, poor]) * stiffness

    def weak_factor(self, eig, alpha: float) -> np.ndarray:
        """F_w (k, p) with penalty |F_wᵀ z_k|²: the free modes' strain energy along the directions
        of pose + free modes that the whole outline barely sees (eigenvalues of O = JᵀJ below
        ``weak_threshold`` × the largest), beyond its minimum given the rest.

        On a round cell such a direction is a rotation plus a shift of the dent along the outline
        by an asymmetric contact pressure: the dent alone pins the rotation, and with the free
        modes carrying no prior the fit took either (cell-push control: all of its 0.40 px error
        was a rotation, 1.4° at the last frame). The direction exists only once the cell is
        dented, so it is found per frame. With H the mode parts of those directions and E the
        free modes' energy, the penalty α cᵀ E H (Hᵀ E H)⁻¹ Hᵀ E c picks, among outlines that
        look alike, the one with the least strain energy (a pipette's symmetric push); the pose
        parts stay free. Zero when no direction is that weak (the block's frames; the beam has two
        such directions on every frame, its axial stretch among them).
        """
        mu, V = eig
        weak = self._weak(mu)
        if self.weak_threshold <= 0 or not weak.any() or not self.free_energy.size:
            return np.zeros((len(self.columns), 0))
        H = V[4:, weak]
        scaled = self.free_energy @ H                                # E H
        inner = H.T @ scaled                                         # Hᵀ E H
        w, U = np.linalg.eigh(0.5 * (inner + inner.T))
        keep = w > 1e-12 * max(w.max(), 0.0)
        F = np.zeros((len(self.columns), int(keep.sum())))
        F[4:] = scaled @ (U[:, keep] / np.sqrt(w[keep])) * np.sqrt(alpha)
        return F

    def weak_pose_factor(self, eig) -> np.ndarray:
        """F_p (k, p): under an occluder, the pose part of the weak directions held to where the
        fit started, as stiff as the outline would have to see a direction to count it seen:
        |F_pᵀ Δz|² = τ μ_max Σ_j (v_j,poseᵀ Δz_pose)² (τ ``weak_threshold``, v_j the weak
        eigenvectors of O). The weak-direction energy leaves their pose part free; with the
        covered side gone a round cell's turn then drifts (cell-push occlusion 0.678 → 0.569 px
        with this term; README "Forces")."""
        mu, V = eig
        return self._pose_part(V[:, self._weak(mu)], self.weak_threshold * mu.max())

    def weak_restart(self, eig, z: np.ndarray, start: np.ndarray) -> np.ndarray:
        """Under an occluder: ``z`` with its move from ``start`` along the weak directions of O
        taken back, z' = z − V_w V_wᵀ (z − start) on pose + free modes (V_w the eigenvectors of
        O below ``weak_threshold`` × its largest), where the full stage then starts.

        The pose-only stage fits the previous frame's shape to this frame's outline. Along a weak
        direction (a round cell's turn with its dent or tongue shifted back along the outline)
        the outline barely changes, so that stage's move there comes from how the shape has
        changed since the last frame, not from a turn. The full stage's cost is nearly flat
        there, so the fit ends near where it starts, and with the clamped side covered nothing
        else pins the turn: it drifted the same way frame after frame. On cell-aspiration
        occlusion (seed 4) the turn was 4.6° off at the last frame, the mean error 1.51 px; from
        the restart it is 0.28 px. Over five draws: cell-aspiration occlusion 0.82 → 0.44 px,
        cell-push occlusion 0.42 → 0.34 px (README "Forces"). The restart moves z only along
        the weak directions, so the outline stays the pose-only stage's to first order. On
        every frame, not only under an occluder, it lost the pose-only stage's real turn on
        cell-push control (0.115 → 0.226 px), so it is used only under an occluder."""
        mu, V = eig
        weak = V[:, self._weak(mu)]
        restarted = np.array(z, dtype=np.float64)
        moved = (restarted - np.asarray(start, dtype=np.float64))[self.columns]
        restarted[self.columns] -= weak @ (weak.T @ moved)
        return restarted

    def init_pose_factor(self, eig) -> np.ndarray:
        """F_0 (k, p): on the first frame (the fit starts from the configured initial pose), the
        pose part of the directions the outline does not see at all held there:
        |F_0ᵀ Δz|² = INIT_HOLD μ_max Σ_j (v_j,poseᵀ Δz_pose)², v_j the eigenvectors of O below
        NULL_THRESHOLD × its largest.

        An undented circle's turn is such a direction: any rotation fits its outline equally, and
        the edge noise turned the cells 0.07–0.42° on their first frame (cell-push spurious
        −0.42°, truth 0), a turn that later frames, whose dent sees it only weakly, kept. The
        initial pose is the user's statement of where the body is; later frames start from the
        previous one, and there the turn is left to the weak-direction energy. Cell-push control
        0.277 → 0.115 px, spurious 0.875 → 0.820 px (README "Forces")."""
        mu, V = eig
        return self._pose_part(V[:, mu < NULL_THRESHOLD * mu.max()], INIT_HOLD * mu.max())

    def _pose_part(self, directions: np.ndarray, stiffness: float) -> np.ndarray:
        """F (k, p) with |Fᵀ Δz|² = stiffness Σ_j (v_j,poseᵀ Δz_pose)² over the ``directions``
        (k, p) of pose + free modes: their pose part held, their modes left free."""
        F = np.zeros((len(self.columns), directions.shape[1]))
        F[:4] = directions[:4] * np.sqrt(stiffness)
        return F

    def _weak(self, mu: np.ndarray) -> np.ndarray:
        """Which eigenvalues of O are weak: below ``weak_threshold`` × the largest."""
        return mu < self.weak_threshold * mu.max()

    def _surely_no_weak(self, seen: np.ndarray) -> bool:
        """True only if :meth:`weak_factor` gives no term for O = ``seen``: no free modes, no
        threshold, or O − τ b I positive definite (one Cholesky) with b = O's largest absolute
        row sum ≥ its largest eigenvalue (Gershgorin), so that every eigenvalue exceeds τ × the
        largest. False means "decide from the eigenvalues": the proof is one-sided (b is 1.02–
        1.15 × the largest eigenvalue on the fidelity sets; the block's control frames have
        their smallest at 3.9e-4 of the largest, above τ b)."""
        if self.weak_threshold <= 0 or not self.free_energy.size:
            return True
        bound = np.abs(seen).sum(axis=1).max()
        shifted = seen - self.weak_threshold * bound * np.eye(len(seen))
        _, info = _dpotrf(shifted, lower=0, clean=0, overwrite_a=1)
        return info == 0

    def update(self, problem, edges, z: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
        """Set ``problem.hold`` for this fit (a :class:`Hold`, or None if nothing is held) and
        return where the full stage starts: ``z`` itself, or, under an occluder on a frame with
        a weak-direction term and a ``start``, :meth:`weak_restart`'s point (a new array).

        ``z``: the parameters after the pose-only stage; ``start``: where the fit started (the
        previous frame's solution; None = ``z``). The centre is :meth:`centre`."""
        matched, sq = self._matches(problem, edges, z)
        visibility = matched / (1.0 + sq / self.radius_sq)
        weights = self.observed_weights(problem)
        if problem.covered is not None:
            visibility = visibility * ~problem.covered
        # O_vis ⪰ (min_i v_i) O over the points that count, so every share μ is at least the
        # smallest visibility: with all of them above the threshold nothing can be held, and the
        # hold's eigen-decomposition is skipped (the control sets' usual frame).
        counted = weights > 0
        hidden = counted.any() and visibility[counted].min() < self.threshold
        self.saw_hidden = bool(hidden)   # for the tracker's covered-point test of the next frame
        if not hidden and self.weak_threshold <= 0:
            problem.hold = None
            return z
        J_pose, J_modes = self.jacobian(problem, z, weights)
        seen = self.observability_gram(J_pose, J_modes, z[1] / problem.radius)
        # The proof is tried only after a frame without weak directions: after one with them it
        # fails (a dented cell keeps its weak direction from frame to frame) and only adds its
        # Cholesky (~60 µs) to the eigh. Either way the eigenvalues decide the same terms.
        if not hidden and not self.had_weak and self._surely_no_weak(seen):
            problem.hold = None          # the block's control frames (k = 35): no eigh at all
            return z
        eig = np.linalg.eigh(seen)
        # where the pose holds below are held: the fit's start (shared, read only by Hold)
        held_at = None if start is None else np.array(start, dtype=np.float64)
        terms = []
        if hidden:
            J = np.hstack([J_pose, J_modes])
            F = self.factor(J, visibility, eig)
            if F.size:
                trend = problem.trend if self._covers_loads(problem) else None
                terms.append((self.columns, F, self.centre(J, visibility, z, start, trend)))
            if problem.covered is not None and held_at is not None:
                terms.append((self.columns, self.scale_factor(J, visibility), held_at))
        weak = self.weak_factor(eig, problem.alpha)
        self.had_weak = bool(weak.size)
        if problem.from_init and held_at is not None:
            unseen = self.init_pose_factor(eig)
            if unseen.size:
                terms.append((self.columns, unseen, held_at))
        if weak.size:
            terms.append((self.columns, weak, np.zeros(len(z))))
            if problem.covered is not None and held_at is not None:
                terms.append((self.columns, self.weak_pose_factor(eig), held_at))
                z = self.weak_restart(eig, z, held_at)
        problem.hold = Hold(terms) if terms else None
        return z

    @staticmethod
    def _matches(problem, edges, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(matched (M,), squared distances (M,)) at z, the gates of ``TemplateProblem``.

        Where the compiled pass applies, from the pass the full stage's first iteration makes
        at z (all parameters; ``TemplateProblem.line_terms`` keeps it, so that iteration reuses
        it, except on a frame where :meth:`weak_restart` moves z): unmatched points carry exactly
        gate_distance² there, and a matched point lands on that float only by chance. This
        saves the numpy residuals: 0.09–0.11 ms a call on the block, cell-push and beam control
        frames, against 0.04–0.05 ms for the pass (CPU time, one thread). Elsewhere
        ``TemplateProblem.residuals``."""
        terms = problem.line_terms(z, edges, len(z))
        if terms is not None:
            return terms.sq != problem.gate_sq, terms.sq
        _, frame, sq = problem.residuals(z, edges)
        return (np.ones(len(sq), bool) if frame is None else frame[3]), sq

    def scale_factor(self, J: np.ndarray, visibility: np.ndarray) -> np.ndarray:
        """F_s (k, 1): the scale held with the stiffness of the points that do not see it,
        |F_sᵀ Δz|² = Σ_i (1 − v_i) J_i1² Δz_1² (J's column 1 is the scale's normal motion, its
        rows scaled by √(point weight), so points that do not count add nothing)."""
        F = np.zeros((len(self.columns), 1))
        F[1, 0] = np.sqrt(float(np.clip(1.0 - visibility, 0.0, 1.0) @ J[:, 1] ** 2))
        return F

    def observed_weights(self, problem) -> np.ndarray:
        """The point weights O is summed with: the fit's, without the covered points, when
        none of them lies where loads may act; otherwise with them (see the class docstring)."""
        return problem.full_weights if self._covers_loads(problem) else problem.point_weights

    def _covers_loads(self, problem) -> bool:
        """True when points the tracker found covered lie where loads may act (their part is
        then held, not completed by the model; see the class docstring)."""
        covered = problem.covered
        return covered is not None and problem.full_weights is not None \
            and bool((covered & self.contact_points).any())

    def jacobian(self, problem, z: np.ndarray, weights: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
        """The normal-motion rows J = [J_pose | J_modes] (M, 4) and (M, free) at z, each row
        scaled by √(corner weight).

        The image normal of point i is R(θ) n_i, so its motion per mode is S (R n_i)ᵀ R B_i =
        S n_iᵀ B_i: the free-mode block is the scale times a matrix fixed per model and weights
        (kept; recomputing it was an eighth to a fifth of this update). Only the pose block depends
        on θ and the deformation. ``weights``: the point weights (default the problem's)."""
        N, weighted_normals, _ = self._mode_rows(problem, weights)
        c, s = np.cos(z[0] / problem.radius), np.sin(z[0] / problem.radius)
        J_pose = problem.directional_jacobian(z, weighted_normals @ np.array([[c, s], [-s, c]]), 4)
        return J_pose, (z[1] / problem.radius) * N

    def observability_gram(self, J_pose: np.ndarray, J_modes: np.ndarray, scale: float) -> np.ndarray:
        """O = JᵀJ from its blocks: the free-mode block is scale² × the kept N ᵀN (see
        :meth:`jacobian`), so only the pose rows' products (M × 4 × k) are computed per frame."""
        G = np.empty((len(self.columns), len(self.columns)))
        G[:4, :4] = gram(J_pose)
        G[:4, 4:] = J_pose.T @ J_modes
        G[4:, :4] = G[:4, 4:].T
        G[4:, 4:] = scale**2 * self._mode_rows_gram
        return G

    def _mode_rows(self, problem, weights: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, tuple]:
        """(N, √w_i n_i, key): N (M, free) = √w_i n_iᵀ B_i over the free modes, for
        ``problem``'s template map and corner weights, and the weighted reference normals (M, 2)
        whose rotation gives the pose rows; computed once per problem (again if its weights
        change). Also sets NᵀN."""
        weights = problem.point_weights if weights is None else weights
        key = (id(problem), weights.tobytes())
        if self._mode_cache is None or self._mode_cache[2] != key:
            free = self.columns[4:] - 4
            root_w = np.sqrt(weights)[:, None]
            N = root_w * (self.normals[:, :1] * problem.Bx[:, free] + self.normals[:, 1:] * problem.By[:, free])
            self._mode_cache = (N, self.normals * root_w, key)
            self._mode_rows_gram = gram(N) if N.shape[1] else np.zeros((0, 0))
        return self._mode_cache

    def centre(self, J: np.ndarray, visibility: np.ndarray, z: np.ndarray,
               start: np.ndarray | None, trend: np.ndarray | None = None) -> np.ndarray:
        """Where the held directions are held: the previous frame's deformation and scale, moved
        rigidly to where this frame's visible points put the body. With ``trend`` (m,), the
        modes' change over the last frame, the deformation is the previous one plus that change:
        a covered part where loads act keeps deforming as it did (constant rate). On block
        occlusion, where the hidden corner of the indented face grows with the load, 1.197 →
        0.951 px, better on four of five draws (README "Forces").

        z_c = start with (θ, X, Y) from the pose-only stage's z, corrected by the rigid motion Δ
        that keeps the visible points' normal motion unchanged when the scale goes back to
        start's: min_Δ Σ_i v_i (j_iᵀ(z_c − z))² over Δ (linear, 3 unknowns). Held at ``start``
        itself, the hidden part would also be held against the rigid motion the visible points
        see (a translation has a component in the held directions): the block, which moves 9 px
        left under its occluder, lagged (3.70 px mean fiducial error; 1.67 px centred here).
        The scale is not taken from the pose-only stage: that stage fits the previous shape to
        a more deformed one, and the visible part's extra compression shows as a smaller scale.
        """
        if start is None:
            return np.array(z, dtype=np.float64)
        centre = np.array(start, dtype=np.float64)
        centre[[0, 2, 3]] = z[[0, 2, 3]]
        if trend is not None:
            centre[4:] += trend
        offset = (centre - z)[self.columns]              # the scale (and modes) put back
        root_v = np.sqrt(np.clip(visibility, 0.0, 1.0))
        rigid = J[:, [0, 2, 3]] * root_v[:, None]         # pose columns come first in J
        shift, *_ = np.linalg.lstsq(rigid, -(J @ offset) * root_v, rcond=1e-9)
        centre[[0, 2, 3]] += shift
        return centre


class Hold:
    """The per-frame hold as ``problem.hold`` carries it: a sum of terms |Fᵀ (z − z_c)|², each
    over some columns of z (the hold itself, the weak directions).

    ``terms``: (columns, F, centre) per term, centre a full parameter vector. The terms are fixed
    for the whole fit while ``optimize._lm_stage`` asks for them at every iteration, so they are
    joined once into one matrix G (len(z), Σp) with the F's on their columns' rows and zeros
    elsewhere, and b = Gᵀ z_c per column block: the offsets are then Gᵀ z − b, one product per
    call instead of a loop over terms (~30 µs a call on the fidelity sets with two or three terms,
    ~0.4 ms a frame; benchmarks/bench_prior.py). The half Hessian G Gᵀ on the first n_active
    parameters is kept per n_active.
    """

    def __init__(self, terms):
        self.terms = [(np.asarray(columns), F, centre) for columns, F, centre in terms]
        size = len(self.terms[0][2]) if self.terms else 0
        blocks, held = [], []
        for columns, F, centre in self.terms:
            block = np.zeros((size, F.shape[1]))
            block[columns] = F
            blocks.append(block)
            held.append(F.T @ centre[columns])
        self._joined = np.hstack(blocks) if blocks else np.zeros((size, 0))
        self._held = np.concatenate(held) if held else np.zeros(0)
        self._hessians: dict[int, np.ndarray] = {}

    def _offsets(self, z: np.ndarray) -> np.ndarray:
        """Gᵀ z − b: every term's Fᵀ Δz, Δz = z − z_c on its columns, one after the other."""
        return self._joined.T @ z - self._held

    def cost(self, z: np.ndarray) -> float:
        """Σ |Fᵀ (z − z_c)|² over the terms."""
        a = self._offsets(z)
        return float(a @ a)

    def normal_terms(self, z: np.ndarray, n_active: int) -> tuple[np.ndarray, np.ndarray]:
        """The half Hessian Σ F Fᵀ and half gradient Σ F Fᵀ Δz on the first n_active parameters,
        as ``optimize._lm_stage`` adds them to JᵀWJ and JᵀWr (z: the full parameter vector)."""
        kept = self._joined[:n_active]
        if n_active not in self._hessians:
            self._hessians[n_active] = kept @ kept.T     # numpy's symmetric (syrk) product
        return self._hessians[n_active].copy(), kept @ self._offsets(z)
