"""The precomputed deformation model (`bemtrack precompute`): everything that does not change per frame.

Deformation parameterisation (docs/numerics.md §5–6). rank(A Z) = 4N − 3 < 6N − 3, so optimising over the
traction parameters y is rank-deficient. We use instead the orthonormal basis of the displacements
that tractions can produce (the left singular vectors of A Z), rotated into eigen-modes of the strain
energy ½∫t·u dΓ (computed with the minimum-norm traction of each displacement). A deformation is then

    u_nodes = D c,   t = T c,   strain energy / thickness = ½ E Σ λ_i c_i²

with c in pixels, D orthonormal and λ_i dimensionless, sorted from the softest mode up. The fitted
shape does not depend on E; E, thickness and pixel size only scale the reported tractions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse

from . import bem
from .errors import GeometryError
from .geometry import distance_to_polyline, points_in_polygon
from .mesh import Mesh, match_mask, sample_boundary


@dataclass(frozen=True, eq=False)
class Model:
    mesh: Mesh
    material: bem.Material
    equilibrium: str
    A: np.ndarray                 # (4N, 6N) u = A t
    P: np.ndarray                 # (6N, 3) equilibrium constraints (6N, 2) for 'force'
    Z: np.ndarray                 # (6N, 6N − k) basis of equilibrated tractions
    singular_values: np.ndarray   # of F′, descending (solver 'svd'; empty for 'lu')
    rigid_residual: float         # ‖F′ Q_r‖ / ‖F′‖: how exactly rigid motions are in F′'s null space
    modes: np.ndarray             # (4N, m) orthonormal nodal displacement modes D
    mode_tractions: np.ndarray    # (6N, m) traction of each unit mode (units of E)
    mode_energy: np.ndarray       # (m,) λ_i, dimensionless stiffness of each mode
    template_points: np.ndarray   # (M, 2) reference template points on the mesh boundary
    template_element: np.ndarray  # (M,) element of each template point
    template_xi: np.ndarray       # (M,) local coordinate of each template point
    template_map: np.ndarray      # (2M, m) template point displacements = template_map @ c
    fiducials: np.ndarray         # (F, 2) reference fiducials
    fiducial_map: np.ndarray      # (2F, m)
    fiducial_on_boundary: np.ndarray  # (F,) bool

    @property
    def n_modes(self) -> int:
        return self.modes.shape[1]


def deformation_modes(A: np.ndarray, Z: np.ndarray, mass: np.ndarray, rel_tol: float = 1e-9,
                      null_displacements: np.ndarray | None = None, constraints: np.ndarray | None = None):
    """Orthonormal displacement modes ordered by strain energy, their tractions and stiffnesses.

    Returns (D (4N, r), T (6N, r), λ (r,) in units of E), r = rank(A Z).

    ``null_displacements`` (4N, k), orthonormal: displacements that no traction produces (the
    rigid motions, outside the range of A = F′⁺G), with ``constraints`` P (Z = null(Pᵀ)). When
    A Z has rank 4N − k its range is known, and the modes come from one QR instead of the SVD
    of A Z (:func:`_modes_in_known_range`); otherwise, or without them, the SVD decides the rank.
    """
    if null_displacements is not None and constraints is not None:
        modes = _modes_in_known_range(A, constraints, mass, null_displacements, rel_tol)
        if modes is not None:
            return modes
    AZ = A @ Z
    Us, sigma, Vst = np.linalg.svd(AZ, full_matrices=False)
    rank = int(np.count_nonzero(sigma > rel_tol * sigma[0]))
    Us, sigma, Vs = Us[:, :rank], sigma[:rank], Vst[:rank].T
    min_norm_traction = Z @ (Vs / sigma)                 # (6N, r): traction giving u = Us e_i
    return _energy_modes(Us, min_norm_traction, mass)


def _energy_modes(U: np.ndarray, min_norm_traction: np.ndarray, mass: np.ndarray):
    """The basis U rotated into eigen-modes of the strain energy ∫ t·u dΓ between its columns."""
    # M couples each element's tractions with its own three nodes: sparse, so M U costs O(N²)
    stiffness = min_norm_traction.T @ (scipy.sparse.csr_array(mass) @ U)   # ∫ t·u dΓ between modes
    stiffness = 0.5 * (stiffness + stiffness.T)
    energy, rot = np.linalg.eigh(stiffness)
    return U @ rot, min_norm_traction @ rot, energy


def _modes_in_known_range(A: np.ndarray, P: np.ndarray, mass: np.ndarray, null: np.ndarray,
                          rel_tol: float):
    """deformation_modes when range(A Z) is the complement of ``null``; None if its rank is short.

    With U an orthonormal basis of that complement and Ã = A Z Zᵀ = A − (A Q₁)Q₁ᵀ (Q₁ an
    orthonormal basis of range(P), the complement of Z), the minimum-norm equilibrated tractions giving
    u = U e_i are the columns of Ã⁺U = B⁺ with B = UᵀÃ of full row rank: from Bᵀ = Q R,
    B⁺ = Q R⁻ᵀ. One QR of a (6N × r) matrix instead of the SVD of A Z, with no product by the
    dense Z (measured here at 256 elements: 2–3× faster).
    """
    n_null = null.shape[1]
    complete, _ = np.linalg.qr(null, mode="complete")
    U = complete[:, n_null:]                               # (4N, 4N − k)
    Q1, _ = np.linalg.qr(P)                                # (6N, k): Z Zᵀ = I − Q₁Q₁ᵀ
    A_equilibrated = A - (A @ Q1) @ Q1.T                   # A Z Zᵀ
    Q, R = scipy.linalg.qr(A_equilibrated.T @ U, mode="economic", check_finite=False)
    diagonal = np.abs(np.diag(R))
    if diagonal.min() <= rel_tol * diagonal.max():
        return None                                        # not of rank 4N − k: the SVD decides
    min_norm_traction = scipy.linalg.solve_triangular(R, Q.T, check_finite=False).T   # Q R⁻ᵀ
    # exactly equilibrated: rounding in Ã leaves components along range(P) that A would amplify
    min_norm_traction -= Q1 @ (Q1.T @ min_norm_traction)
    return _energy_modes(U, min_norm_traction, mass)


def continuous_traction_basis(mesh: Mesh, load_mask: np.ndarray) -> np.ndarray:
    """C (6N, k): element-local traction DOFs from nodal tractions on the masked elements.

    Inside a loaded region the traction is continuous (one value per node and component, shared
    by the two elements meeting there) except at corners, where each element keeps its own. The
    jumps at smooth nodes hardly move the boundary, so as free parameters they would be a
    near-null space of A (the analogue of the full model's rank(A Z) = 4N − 3 < 6N − 3).
    """
    element_mask = np.asarray(load_mask, dtype=bool).reshape(-1, 6).any(axis=1)
    keys: dict[tuple, int] = {}
    rows, cols = [], []
    for e in np.flatnonzero(element_mask):
        for local in range(3):
            node = int(mesh.elements[e, local])
            for k in range(2):
                key = (node, k) if not mesh.corner[node] else (node, int(e), k)
                rows.append(6 * e + 2 * local + k)
                cols.append(keys.setdefault(key, len(keys)))
    C = np.zeros((6 * mesh.n_elements, len(keys)))
    C[rows, cols] = 1.0
    return C


def _restricted_modes(A: np.ndarray, P: np.ndarray, mass: np.ndarray, mesh: Mesh, load_mask: np.ndarray):
    """Modes from continuous tractions on the masked elements only (T and Z in 6N rows)."""
    C = continuous_traction_basis(mesh, load_mask)
    if C.shape[1] <= P.shape[1]:
        raise GeometryError("loads.contact/support cover too little of the mesh to carry a "
                            "self-balanced load; widen the ranges or use more mesh nodes")
    Z_loaded = bem.equilibrium_basis(C.T @ P)
    D, T_loaded, energy = deformation_modes(A @ C, Z_loaded, C.T @ mass)
    return D, C @ T_loaded, energy, C @ Z_loaded


def _boundary_polyline(mesh: Mesh, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    points, element, xi, _ = sample_boundary(mesh, spacing)
    return points, element, xi


def classify_fiducials(mesh: Mesh, fiducials: np.ndarray, tol: float = 1e-6):
    """Split fiducials into boundary points (with element, ξ) and interior points; reject outside ones.

    Inside the body = inside the outer loop and inside none of its holes."""
    fine, element, xi = _boundary_polyline(mesh, spacing=min(0.05, mesh.perimeter / 2000))
    loops = mesh.loops()
    loop_of_point = np.searchsorted(np.cumsum([len(lp) for lp in loops]), element, side="right")
    dist = np.full(len(fiducials), np.inf)
    inside = np.zeros(len(fiducials), dtype=bool)
    for k in range(len(loops)):
        polyline = fine[loop_of_point == k]
        dist = np.minimum(dist, distance_to_polyline(fiducials, polyline))
        in_loop = points_in_polygon(fiducials, polyline)
        inside = in_loop if k == 0 else inside & ~in_loop
    on_boundary = dist <= tol * mesh.perimeter + 1e-9
    outside = np.flatnonzero(~inside & ~on_boundary)
    if outside.size:
        listed = ", ".join(f"{i} ({fiducials[i, 0]:g}, {fiducials[i, 1]:g})" for i in outside[:5])
        raise GeometryError(f"fiducials outside the template contour: {listed}; fiducials must lie "
                            "inside the body or on its boundary (reference coordinates)")
    nearest = np.argmin(np.linalg.norm(fiducials[:, None] - fine[None], axis=2), axis=1)
    return on_boundary, element[nearest], xi[nearest]


def build_model(mesh: Mesh, material: bem.Material, *, equilibrium: str = "full", spacing: float = 1.0,
                match=None, fiducials: np.ndarray | None = None, n_modes: int | None = None,
                solver: str = "lu", load_mask: np.ndarray | None = None) -> Model:
    """Assemble, solve and reduce everything the tracker needs (the paper's off-line part).

    solver 'svd' is the paper's Neumann solve (Eq. 25); 'lu' gives the same A (to ~1e-14) from
    two LU factorisations using the known rigid null space, several times faster.

    ``load_mask`` (6N,) bool: the traction DOFs where loads may act (``loads.contact`` and
    ``loads.support``, core/forces.py ``traction_dof_mask``); the rest of the boundary is
    traction-free. The modes are then built from the equilibrated tractions of those DOFs only
    (P and Z restricted to them), so every deformation is one the declared loads can produce.
    """
    F, G = bem.assemble(mesh, material)
    if solver == "svd":
        A, sv = bem.neumann_operator(F, G)
    elif solver == "lu":
        A, sv = bem.neumann_operator_lu(F, G, mesh.nodes), np.zeros(0)
    else:
        raise ValueError(f"solver must be 'lu' or 'svd', got {solver!r}")
    rigid_residual = float(np.linalg.norm(F @ bem.rigid_modes(mesh.nodes)) / np.linalg.norm(F))
    P = bem.equilibrium_matrix(mesh, equilibrium)
    mass = bem.traction_displacement_mass(mesh)
    if load_mask is None:
        Z = bem.equilibrium_basis(P)
        D, T, energy = deformation_modes(A, Z, mass,
                                     null_displacements=bem.rigid_modes(mesh.nodes), constraints=P)
    else:
        D, T, energy, Z = _restricted_modes(A, P, mass, mesh, load_mask)
    energy = energy / material.E
    if n_modes is not None:
        D, T, energy = D[:, :n_modes], T[:, :n_modes], energy[:n_modes]

    points, element, xi, arclength = sample_boundary(mesh, spacing)
    keep = match_mask(mesh, arclength, match)
    if not keep.any():
        raise GeometryError("template.match selects no part of the contour")
    points, element, xi = points[keep], element[keep], xi[keep]
    template_map = bem.boundary_interpolation(mesh, element, xi) @ D

    fiducials = np.zeros((0, 2)) if fiducials is None else np.asarray(fiducials, dtype=np.float64)
    fid_map = np.zeros((2 * len(fiducials), D.shape[1]))
    on_boundary = np.zeros(len(fiducials), dtype=bool)
    if len(fiducials):
        on_boundary, f_elem, f_xi = classify_fiducials(mesh, fiducials)
        rows_b = np.flatnonzero(on_boundary)
        rows_i = np.flatnonzero(~on_boundary)
        fid_map = fid_map.reshape(len(fiducials), 2, -1)
        if rows_b.size:
            phi = bem.boundary_interpolation(mesh, f_elem[rows_b], f_xi[rows_b]) @ D
            fid_map[rows_b] = phi.reshape(len(rows_b), 2, -1)
        if rows_i.size:
            SU, ST = bem.somigliana_operators(fiducials[rows_i], mesh, material)
            fid_map[rows_i] = (SU @ T - ST @ D).reshape(len(rows_i), 2, -1)
        fid_map = fid_map.reshape(2 * len(fiducials), -1)

    return Model(mesh=mesh, material=material, equilibrium=equilibrium, A=A, P=P, Z=Z,
                 singular_values=sv, rigid_residual=rigid_residual, modes=D, mode_tractions=T, mode_energy=energy,
                 template_points=points, template_element=element, template_xi=xi,
                 template_map=template_map, fiducials=fiducials, fiducial_map=fid_map,
                 fiducial_on_boundary=on_boundary)


# --- artifact arrays (io.py writes them; no pickling) -----------------------------------------

MODEL_FORMAT_VERSION = 1
_MESH_FIELDS = ("nodes", "elements", "corner", "node_arclength", "contour", "vertex_arclength")
_MODEL_FIELDS = ("A", "P", "Z", "singular_values", "modes", "mode_tractions", "mode_energy",
                 "template_points", "template_element", "template_xi", "template_map",
                 "fiducials", "fiducial_map", "fiducial_on_boundary")


def model_to_arrays(model: Model) -> dict[str, np.ndarray]:
    """Flat dict of arrays: the model.npz contract names (README) (nodes, elements, A, P, Z) and the rest."""
    arrays = {name: getattr(model.mesh, name) for name in _MESH_FIELDS}
    arrays.update({name: getattr(model, name) for name in _MODEL_FIELDS})
    arrays["perimeter"] = np.array(model.mesh.perimeter)
    arrays["rigid_residual"] = np.array(model.rigid_residual)
    arrays["flipped"] = np.array(model.mesh.flipped)
    arrays["material"] = np.array([model.material.E, model.material.nu])
    arrays["plane"] = np.array(model.material.plane)
    arrays["equilibrium"] = np.array(model.equilibrium)
    return arrays


def model_from_arrays(arrays) -> Model:
    mesh = Mesh(**{name: np.asarray(arrays[name]) for name in _MESH_FIELDS},
                perimeter=float(arrays["perimeter"]), flipped=bool(arrays["flipped"]))
    E, nu = (float(v) for v in arrays["material"])
    material = bem.Material(E, nu, str(arrays["plane"]))
    return Model(mesh=mesh, material=material, equilibrium=str(arrays["equilibrium"]),
                 rigid_residual=float(arrays["rigid_residual"]),
                 **{name: np.asarray(arrays[name]) for name in _MODEL_FIELDS})
