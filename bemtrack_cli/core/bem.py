"""Boundary element method for 2-D linear elasticity (paper Sect. 3, corrected as in docs/numerics.md §2).

Kelvin kernels with P = source (collocation) point, Q = field point, r_,i = (x_i(Q) − x_i(P))/r.
F′ u = G t with u (4N,) ordered node by node and t (6N,) ordered element by element, local node by
local node. The rigid-body diagonal gives F′ without free terms or principal values.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mesh import Mesh, element_geometry, shape_functions
from .quadrature import gauss_legendre, gauss_unit, log_gauss


@dataclass(frozen=True)
class Material:
    E: float
    nu: float
    plane: str = "stress"   # 'stress' (the paper's model) or 'strain'

    @property
    def mu(self) -> float:
        """Shear modulus from the TRUE ν (plane stress keeps μ; only ν is replaced in the kernels)."""
        return self.E / (2.0 * (1.0 + self.nu))

    @property
    def kernel_nu(self) -> float:
        """Poisson ratio that goes into the plane-strain-form kernels: ν̄ = ν/(1+ν) for plane stress."""
        return self.nu / (1.0 + self.nu) if self.plane == "stress" else self.nu


# --- kernels -------------------------------------------------------------------------------

def _constants(material: Material):
    nu = material.kernel_nu
    c1 = 1.0 / (8.0 * np.pi * material.mu * (1.0 - nu))
    c2 = 3.0 - 4.0 * nu
    c3 = -1.0 / (4.0 * np.pi * (1.0 - nu))
    c4 = 1.0 - 2.0 * nu
    return c1, c2, c3, c4


def kelvin_kernels(d: np.ndarray, normal: np.ndarray, material: Material):
    """U_lk and T_lk for offsets d = x(Q) − x(P) (n, 2) and outward normals at Q (n, 2).

    Returns U, T of shape (n, 2, 2), first index l = load direction at P, second k = component at Q.
    T is not symmetric in (l, k).
    """
    c1, c2, c3, c4 = _constants(material)
    r = np.hypot(d[:, 0], d[:, 1])
    rx, ry = d[:, 0] / r, d[:, 1] / r
    nx, ny = normal[:, 0], normal[:, 1]
    drdn = rx * nx + ry * ny
    # component by component: (n, 2, 2) broadcasts of δ_lk and r_,l r_,k cost more than the sums
    rxy = rx * ry
    log_term = c2 * np.log(1.0 / r)
    U = np.empty((len(r), 2, 2))
    U[:, 0, 0] = c1 * (log_term + rx * rx)
    U[:, 1, 1] = c1 * (log_term + ry * ry)
    U[:, 0, 1] = U[:, 1, 0] = c1 * rxy
    scale = c3 / r
    twist = c4 * (rx * ny - nx * ry)            # c4 (r_,l n_k − n_l r_,k) for (l, k) = (0, 1)
    T = np.empty((len(r), 2, 2))
    T[:, 0, 0] = scale * (drdn * (c4 + 2.0 * rx * rx))
    T[:, 1, 1] = scale * (drdn * (c4 + 2.0 * ry * ry))
    T[:, 0, 1] = scale * (drdn * (2.0 * rxy) - twist)
    T[:, 1, 0] = scale * (drdn * (2.0 * rxy) + twist)
    return U, T


# --- regular (non-coincident) integration with adaptive subdivision -------------------------

def _adaptive_pieces(points: np.ndarray, element_nodes: np.ndarray, ratio: float, max_depth: int = 48):
    """Split [-1, 1] per (point, element) pair until each piece is ≤ ratio × its distance to the point.

    points: (p, 2) the source point of each pair; element_nodes: (p, 3, 2).
    Returns (pair index, a, b) of the accepted pieces.
    """
    pair = np.arange(len(points))
    a = np.full(len(points), -1.0)
    b = np.full(len(points), 1.0)
    probe = np.linspace(0.0, 1.0, 7)
    done_pair, done_a, done_b = [], [], []
    for depth in range(max_depth):
        xi = a[:, None] + (b - a)[:, None] * probe[None, :]
        x, _, _ = element_geometry(element_nodes[pair][:, None], xi)
        length = np.sum(np.linalg.norm(np.diff(x, axis=1), axis=2), axis=1)
        dist = np.min(np.linalg.norm(x - points[pair][:, None, :], axis=2), axis=1)
        ok = (length <= ratio * dist) | (depth == max_depth - 1)
        done_pair.append(pair[ok])
        done_a.append(a[ok])
        done_b.append(b[ok])
        if ok.all():
            break
        pair, a, b = pair[~ok], a[~ok], b[~ok]
        mid = 0.5 * (a + b)
        pair = np.concatenate([pair, pair])
        a, b = np.concatenate([a, mid]), np.concatenate([mid, b])
    return np.concatenate(done_pair), np.concatenate(done_a), np.concatenate(done_b)


def _regular_integrals(points: np.ndarray, elem_of_pair: np.ndarray, mesh: Mesh, material: Material,
                       n_gauss: int, ratio: float):
    """∫ U N_b J dξ and ∫ T N_b J dξ for each (point, element) pair; shapes (p, 2, 3, 2)."""
    element_nodes = mesh.nodes[mesh.elements[elem_of_pair]]
    piece_pair, a, b = _adaptive_pieces(points, element_nodes, ratio)
    order = np.argsort(piece_pair, kind="stable")           # pieces grouped by pair
    piece_pair, a, b = piece_pair[order], a[order], b[order]
    g, w = gauss_legendre(n_gauss)
    xi = (0.5 * (a + b))[:, None] + (0.5 * (b - a))[:, None] * g[None, :]     # (pieces, q)
    weight = (0.5 * (b - a))[:, None] * w[None, :]
    q_pair = np.repeat(piece_pair, n_gauss)
    xi, weight = xi.ravel(), weight.ravel()
    x, jac, normal = element_geometry(element_nodes[q_pair], xi)
    U, T = kelvin_kernels(x - points[q_pair], normal, material)
    n_pieces = len(piece_pair)
    nj = (shape_functions(xi) * (jac * weight)[:, None]).reshape(n_pieces, n_gauss, 3)
    # One small (4 × q)·(q × 3) product per piece instead of a (points, 2, 3, 2) temporary,
    # then the pieces of each pair summed.
    starts = np.flatnonzero(np.r_[True, piece_pair[1:] != piece_pair[:-1]])

    def integrate(kernel):
        per_piece = np.matmul(kernel.reshape(n_pieces, n_gauss, 4).transpose(0, 2, 1), nj)  # (pieces, lk, b)
        per_pair = np.add.reduceat(per_piece, starts, axis=0) if len(starts) < n_pieces else per_piece
        return per_pair.reshape(-1, 2, 2, 3).transpose(0, 1, 3, 2)                        # (pairs, l, b, k)
    return integrate(U), integrate(T)


# --- coincident (singular) integration -------------------------------------------------------

def _coincident_sides(local: int):
    """For a source at local node `local`, the sides (ξ at τ=0, dξ/dτ) that map τ ∈ [0,1] outwards."""
    return {0: [(-1.0, 2.0)], 1: [(0.0, 1.0), (0.0, -1.0)], 2: [(1.0, -2.0)]}[local]


def _coincident_integrals(mesh: Mesh, material: Material, n_gauss: int):
    """Integrals over the elements that contain their collocation node, all elements at once.

    Returns (node i (R,), element e (R,), local a (R,), G blocks (R, 2, 3, 2), F blocks
    (R, 2, 3, 2) with the b = a column 0), R = 3 × elements, ordered element by element.
    """
    c1, c2, _, _ = _constants(material)
    g_tau, w_tau = gauss_unit(n_gauss)
    lg_tau, lw_tau = log_gauss(8)
    en = mesh.nodes[mesh.elements]                               # (N, 3, 2)
    n_el = len(en)
    g_blocks = np.zeros((n_el, 3, 2, 3, 2))
    f_blocks = np.zeros((n_el, 3, 2, 3, 2))
    for a in range(3):
        p = en[:, a]                                             # (N, 2) the collocation nodes
        for xi0, h in _coincident_sides(a):
            # Smooth parts with ordinary Gauss in τ, every element at the same τ points.
            xi = xi0 + h * g_tau
            x, jac, normal = element_geometry(en[:, None], np.broadcast_to(xi, (n_el, len(xi))))
            d = x - p[:, None]                                   # (N, q, 2)
            r = np.hypot(d[..., 0], d[..., 1])
            rh = d / r[..., None]
            shp = shape_functions(xi)[None] * (jac * abs(h) * w_tau)[..., None]       # (N, q, 3)
            smooth_u = c1 * (-c2 * np.log(r / g_tau)[..., None, None] * np.eye(2)
                             + rh[..., :, None] * rh[..., None, :])                  # (N, q, 2, 2)
            g_blocks[:, a] += np.einsum("eqlk,eqb->elbk", smooth_u, shp)
            _, T = kelvin_kernels(d.reshape(-1, 2), normal.reshape(-1, 2), material)
            f_blocks[:, a] += np.einsum("eqlk,eqb->elbk", T.reshape(n_el, len(xi), 2, 2), shp)
            # ln(1/τ) part with the log-weighted rule.
            xi_l = xi0 + h * lg_tau
            _, jac_l, _ = element_geometry(en[:, None], np.broadcast_to(xi_l, (n_el, len(xi_l))))
            shp_l = shape_functions(xi_l)[None] * (jac_l * abs(h) * lw_tau)[..., None]
            g_blocks[:, a] += c1 * c2 * np.einsum("lk,eqb->elbk", np.eye(2), shp_l)
        f_blocks[:, a, :, a, :] = 0.0  # the coincident node's own term comes from the rigid-body diagonal
    nodes = mesh.elements.reshape(-1)
    elements = np.repeat(np.arange(n_el), 3)
    local = np.tile(np.arange(3), n_el)
    return nodes, elements, local, g_blocks.reshape(-1, 2, 3, 2), f_blocks.reshape(-1, 2, 3, 2)


# --- assembly ---------------------------------------------------------------------------------

def assemble(mesh: Mesh, material: Material, n_gauss: int = 12, ratio: float = 1.0):
    """F′ (4N, 4N) with the rigid-body diagonal, and G (4N, 6N)."""
    n_nodes, n_el = len(mesh.nodes), mesh.n_elements
    i_idx, e_idx = np.meshgrid(np.arange(n_nodes), np.arange(n_el), indexing="ij")
    i_idx, e_idx = i_idx.ravel(), e_idx.ravel()
    touching = np.any(mesh.elements[e_idx] == i_idx[:, None], axis=1)
    i_reg, e_reg = i_idx[~touching], e_idx[~touching]

    G = np.zeros((n_nodes, 2, n_el, 3, 2))
    F = np.zeros((n_nodes, 2, n_nodes, 2))
    chunk = max(1, 40000)
    for s in range(0, len(i_reg), chunk):
        i_c, e_c = i_reg[s:s + chunk], e_reg[s:s + chunk]
        u_int, t_int = _regular_integrals(mesh.nodes[i_c], e_c, mesh, material, n_gauss, ratio)
        G[i_c, :, e_c] = u_int
        _scatter_f(F, i_c, mesh.elements[e_c], t_int)

    nodes, elements, _, g_blocks, f_blocks = _coincident_integrals(mesh, material, max(n_gauss, 12))
    G[nodes, :, elements] = g_blocks
    _scatter_f(F, nodes, mesh.elements[elements], f_blocks)

    F = F.reshape(2 * n_nodes, 2 * n_nodes)
    G = G.reshape(2 * n_nodes, 6 * n_el)
    _rigid_body_diagonal(F)
    return F, G


def _scatter_f(F: np.ndarray, rows: np.ndarray, elem_nodes: np.ndarray, t_int: np.ndarray) -> None:
    """Add per-pair ∫T N_b blocks (p, 2, 3, 2) into F (rows, 2, 2N, 2) at (row, element node b)."""
    n_nodes = F.shape[2]
    flat = F.reshape(-1)
    load, b, k = np.meshgrid(np.arange(2), np.arange(3), np.arange(2), indexing="ij")
    idx = ((rows[:, None, None, None] * 2 + load[None]) * n_nodes + elem_nodes[:, None, :, None]) * 2 + k[None]
    flat += np.bincount(idx.ravel(), weights=t_int.ravel(), minlength=flat.size)


def _rigid_body_diagonal(F: np.ndarray) -> None:
    """F′_ii = −Σ_{j≠i} F′_ij (2×2 blocks): rigid translations produce no traction."""
    n = F.shape[0] // 2
    blocks = F.reshape(n, 2, n, 2)
    idx = np.arange(n)
    blocks[idx, :, idx, :] = 0.0
    blocks[idx, :, idx, :] = -blocks.sum(axis=2)


# --- Neumann solve, equilibrium ----------------------------------------------------------------

def neumann_operator(F: np.ndarray, G: np.ndarray, n_rigid: int = 3):
    """The paper's Eq. 25: A = V diag(1/w) Uᵀ G with the n_rigid smallest singular values of F′
    dropped. Returns (A, singular values of F′ in descending order)."""
    U, w, Vt = np.linalg.svd(F)
    keep = len(w) - n_rigid
    A = (Vt[:keep].T / w[:keep]) @ (U[:, :keep].T @ G)
    return A, w


def rigid_modes(nodes: np.ndarray) -> np.ndarray:
    """Orthonormal basis (2n, 3) of the nodal rigid motions: x and y translation, rotation."""
    basis = np.zeros((2 * len(nodes), 3))
    basis[0::2, 0] = 1.0
    basis[1::2, 1] = 1.0
    centred = nodes - nodes.mean(axis=0)
    basis[0::2, 2] = -centred[:, 1]
    basis[1::2, 2] = centred[:, 0]
    q, _ = np.linalg.qr(basis)
    return q


def neumann_operator_lu(F: np.ndarray, G: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Same A = F′⁺ G as :func:`neumann_operator`, from two LU factorisations instead of an SVD.

    The right null space of F′ is known (rigid motions Q_r). With M = F′ + X Q_rᵀ (any X making
    M regular; M Q_r = X), the left null space is spanned by M⁻ᵀ Q_r, and with orthonormal Q_l
    F′⁺ = (F′ + Q_l Q_rᵀ)⁻¹ − Q_r Q_lᵀ. About 20× cheaper than the SVD at 256 elements.
    """
    from scipy.linalg import lu_factor, lu_solve
    Qr = rigid_modes(nodes)
    scale = np.abs(F).max()
    X = scale * Qr                                   # F′ has no component along Q_r: M is regular
    M = lu_factor(F + X @ Qr.T)
    Ql, _ = np.linalg.qr(lu_solve(M, Qr, trans=1))
    K = lu_factor(F + scale * Ql @ Qr.T)
    # (F′ + s Q_l Q_rᵀ)⁻¹ = F′⁺ + Q_r Q_lᵀ / s on the two complementary subspaces
    return lu_solve(K, G) - (Qr / scale) @ (Ql.T @ G)


def element_moments(mesh: Mesh, n_gauss: int = 8):
    """∫ N_b J dξ, ∫ N_b x J dξ and ∫ N_b y J dξ for every element and local node; each (N, 3)."""
    g, w = gauss_legendre(n_gauss)
    en = mesh.nodes[mesh.elements]
    x, jac, _ = element_geometry(en[:, None], np.broadcast_to(g, (len(en), len(g))))
    shp = shape_functions(g)                                   # (q, 3)
    jw = jac * w                                               # (N, q)
    m0 = jw @ shp
    mx = (jw * x[..., 0]) @ shp
    my = (jw * x[..., 1]) @ shp
    return m0, mx, my


def equilibrium_matrix(mesh: Mesh, mode: str = "full") -> np.ndarray:
    """P (6N, 3) (or (6N, 2) for mode='force'): Pᵀ t = (F_x, F_y, M) of the boundary tractions."""
    m0, mx, my = element_moments(mesh)
    n_el = mesh.n_elements
    P = np.zeros((n_el, 3, 2, 3))
    P[:, :, 0, 0] = m0
    P[:, :, 1, 1] = m0
    P[:, :, 0, 2] = -my
    P[:, :, 1, 2] = mx
    P = P.reshape(6 * n_el, 3)
    if mode == "force":
        return P[:, :2]
    if mode != "full":
        raise ValueError(f"equilibrium mode must be 'full' or 'force', got {mode!r}")
    return P


def equilibrium_basis(P: np.ndarray) -> np.ndarray:
    """Z = Q2 from the complete QR of P: an orthonormal basis of {t : Pᵀ t = 0}."""
    Q, _ = np.linalg.qr(P, mode="complete")
    return Q[:, P.shape[1]:]


def element_mass(mesh: Mesh, n_gauss: int = 8) -> np.ndarray:
    """(N, 3, 3) per element: ∫ φ_b φ_c dΓ of its quadratic shape functions."""
    g, w = gauss_legendre(n_gauss)
    en = mesh.nodes[mesh.elements]
    _, jac, _ = element_geometry(en[:, None], np.broadcast_to(g, (len(en), len(g))))
    shp = shape_functions(g)
    return np.einsum("eq,qb,qc->ebc", jac * w, shp, shp)


def traction_displacement_mass(mesh: Mesh, n_gauss: int = 8) -> np.ndarray:
    """M (6N, 4N) with tᵀ M u = ∫ t·u dΓ for interpolated t and u (twice the strain energy)."""
    mass = element_mass(mesh, n_gauss)                          # (N, 3, 3)
    n_el, n_nodes = mesh.n_elements, len(mesh.nodes)
    M = np.zeros((n_el, 3, 2, n_nodes, 2))
    e_idx = np.arange(n_el)
    for c in range(3):
        for k in range(2):
            np.add.at(M, (e_idx[:, None], np.arange(3)[None, :], k, mesh.elements[:, c][:, None], k),
                      mass[:, :, c])
    return M.reshape(6 * n_el, 2 * n_nodes)


# --- interpolation and interior points --------------------------------------------------------

def boundary_interpolation(mesh: Mesh, element: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """Φ (2M, 4N): displacement of boundary points (element, ξ) from nodal displacements."""
    n_nodes = len(mesh.nodes)
    shp = shape_functions(xi)
    Phi = np.zeros((len(element), 2, n_nodes, 2))
    rows = np.arange(len(element))
    for b in range(3):
        cols = mesh.elements[element, b]
        for k in range(2):
            np.add.at(Phi, (rows, k, cols, k), shp[:, b])
    return Phi.reshape(2 * len(element), 2 * n_nodes)


def somigliana_operators(points: np.ndarray, mesh: Mesh, material: Material,
                         n_gauss: int = 8, ratio: float = 0.5):
    """S_U (2p, 6N) and S_T (2p, 4N) with u(p) = S_U t − S_T u for interior points p.

    Near the boundary the subdivision is graded toward the nearest point, and the nearest node's
    displacement is subtracted (∮T = −I), which keeps the identity accurate to ~1e-13 even at a
    hundredth of an element length from the boundary (docs/numerics.md §7).
    """
    n_pts, n_el, n_nodes = len(points), mesh.n_elements, len(mesh.nodes)
    p_idx, e_idx = np.meshgrid(np.arange(n_pts), np.arange(n_el), indexing="ij")
    p_idx, e_idx = p_idx.ravel(), e_idx.ravel()
    u_int, t_int = _regular_integrals(points[p_idx], e_idx, mesh, material, n_gauss, ratio)
    SU = np.zeros((n_pts, 2, n_el, 3, 2))
    SU[p_idx, :, e_idx] = u_int
    ST = np.zeros((n_pts, 2, n_nodes, 2))
    _scatter_f(ST, p_idx, mesh.elements[e_idx], t_int)
    nearest = np.argmin(np.linalg.norm(points[:, None, :] - mesh.nodes[None], axis=2), axis=1)
    # u(p) = u(x0) + ∫U t − ∫T (u − u(x0))  ⇒  S_T[:, x0] −= I + Σ_j S_T[:, j]
    correction = np.eye(2)[None] + ST.sum(axis=2)
    ST[np.arange(n_pts), :, nearest, :] -= correction
    return SU.reshape(2 * n_pts, 6 * n_el), ST.reshape(2 * n_pts, 2 * n_nodes)
