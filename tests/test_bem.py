"""The boundary-element core against kernel identities and exact plane-stress fields (docs/numerics.md)."""

import numpy as np
import pytest
from bem_fixtures import (
    RECT,
    circle_mesh,
    constant_stress,
    nodal_tractions_from_stress,
    relative_error,
    remove_rigid,
)

from bemtrack_cli.core import bem
from bemtrack_cli.core.mesh import build_mesh
from bemtrack_cli.core.model import build_model, deformation_modes

E, NU = 1000.0, 0.3
STRESS = bem.Material(E, NU, "stress")
STRAIN = bem.Material(E, NU, "strain")


def _lame(material):
    """λ', μ of the plane-strain-form kernels (ν̄ for plane stress)."""
    nu, mu = material.kernel_nu, material.mu
    return 2 * mu * nu / (1 - 2 * nu), mu


def _kernel_at(q, material, normal=(1.0, 0.0)):
    q = np.atleast_2d(q)
    return bem.kelvin_kernels(q, np.tile(normal, (len(q), 1)), material)


# --- kernel identities -------------------------------------------------------------------------

@pytest.mark.parametrize("material", [STRESS, STRAIN])
def test_displacement_kernel_satisfies_navier(material):
    lam, mu = _lame(material)
    h = 1e-3
    for q in ([1.3, 0.4], [-0.7, 2.1]):
        q = np.array(q)

        def u(point):            # u[l, k]: displacement k at Q due to unit load l at the origin
            return _kernel_at(point, material)[0][0]
        offsets = [np.array([h, 0]), np.array([0, h])]
        lap = sum((u(q + o) - 2 * u(q) + u(q - o)) / h**2 for o in offsets)
        # grad(div u): d/dx_i of (du_x/dx + du_y/dy)
        def div(point, u=u):
            return ((u(point + offsets[0]) - u(point - offsets[0]))[:, 0]  # noqa: B023
                    + (u(point + offsets[1]) - u(point - offsets[1]))[:, 1]) / (2 * h)  # noqa: B023
        grad_div = np.stack([(div(q + o) - div(q - o)) / (2 * h) for o in offsets], axis=1)
        residual = mu * lap + (lam + mu) * grad_div
        assert np.abs(residual).max() < 1e-5 * np.abs(mu * lap).max()


@pytest.mark.parametrize("material", [STRESS, STRAIN])
def test_traction_kernel_is_hooke_traction_of_displacement_kernel(material):
    lam, mu = _lame(material)
    h = 1e-5
    rng = np.random.default_rng(0)
    for _ in range(4):
        q = rng.uniform(-2, 2, 2)
        n = rng.normal(size=2)
        n /= np.linalg.norm(n)
        grads = [(_kernel_at(q + o, material)[0][0] - _kernel_at(q - o, material)[0][0]) / (2 * h)
                 for o in (np.array([h, 0]), np.array([0, h]))]
        grad = np.stack(grads, axis=2)          # grad[l, k, j] = d u_k / d x_j for load l
        strain = 0.5 * (grad + grad.transpose(0, 2, 1))
        stress = lam * np.trace(strain, axis1=1, axis2=2)[:, None, None] * np.eye(2) + 2 * mu * strain
        expected = stress @ n                    # traction[l, k]
        T = _kernel_at(q, material, n)[1][0]
        assert np.allclose(T, expected, rtol=1e-6, atol=1e-9)
    # and the antisymmetric term really makes T non-symmetric
    T = _kernel_at([1.0, 0.5], material, (0.6, 0.8))[1][0]
    assert abs(T[0, 1] - T[1, 0]) > 1e-3 * np.abs(T).max()


def test_traction_kernel_integrates_to_minus_identity_around_source():
    theta = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
    radius = 1.0 + 0.3 * np.cos(3 * theta)       # a wavy closed curve around the source
    dr = -0.9 * np.sin(3 * theta)
    pts = np.column_stack([radius * np.cos(theta), radius * np.sin(theta)])
    tangent = np.column_stack([dr * np.cos(theta) - radius * np.sin(theta),
                               dr * np.sin(theta) + radius * np.cos(theta)])
    speed = np.linalg.norm(tangent, axis=1)
    normal = np.column_stack([tangent[:, 1], -tangent[:, 0]]) / speed[:, None]
    _, T = bem.kelvin_kernels(pts, normal, STRESS)
    integral = np.einsum("qlk,q->lk", T, speed) * (2 * np.pi / len(theta))
    assert np.allclose(integral, -np.eye(2), atol=1e-10)


# --- F′ rank and rigid modes --------------------------------------------------------------------

@pytest.mark.parametrize("n_nodes", [16, 48])
def test_f_prime_rank_and_rigid_null_space(n_nodes):
    mesh = build_mesh(RECT, n_nodes)
    F, _ = bem.assemble(mesh, STRESS)
    w = np.linalg.svd(F, compute_uv=False)
    assert np.all(w[-3:] <= 1e-12 * w[0])
    assert w[-4] >= 1e-3 * w[0]
    x = mesh.nodes
    for mode in (np.tile([1.0, 0.0], len(x)), np.tile([0.0, 1.0], len(x)),
                 np.column_stack([-x[:, 1], x[:, 0]]).ravel()):
        assert np.linalg.norm(F @ mode) <= 1e-11 * w[0] * np.linalg.norm(mode)


# --- exact fields -----------------------------------------------------------------------------

def _rect_cases():
    mu = STRESS.mu
    yc = 10.0
    return {
        "uniaxial": (constant_stress(sxx=1.0),
                     lambda x: np.column_stack([x[:, 0] / E, -NU * x[:, 1] / E])),
        "shear": (constant_stress(sxy=1.0),
                  lambda x: np.column_stack([x[:, 1] / (2 * mu), x[:, 0] / (2 * mu)])),
        "bending": (lambda x: np.einsum("n,ij->nij", x[:, 1] - yc, [[1.0, 0.0], [0.0, 0.0]]),
                    lambda x: np.column_stack([x[:, 0] * (x[:, 1] - yc) / E,
                                               -(x[:, 0] ** 2 + NU * (x[:, 1] - yc) ** 2) / (2 * E)])),
    }


@pytest.mark.slow
@pytest.mark.parametrize("case", ["uniaxial", "shear", "bending"])
@pytest.mark.parametrize("n_nodes", [16, 32, 64])
def test_rectangle_exact_fields(case, n_nodes):
    stress, exact = _rect_cases()[case]
    mesh = build_mesh(RECT, n_nodes)
    F, G = bem.assemble(mesh, STRESS)
    A, _ = bem.neumann_operator(F, G)
    u = A @ nodal_tractions_from_stress(mesh, stress)
    assert relative_error(u, exact(mesh.nodes).ravel(), mesh.nodes) <= 1e-10


def test_plane_strain_uniaxial():
    mesh = build_mesh(RECT, 32)
    F, G = bem.assemble(mesh, STRAIN)
    A, _ = bem.neumann_operator(F, G)
    u = A @ nodal_tractions_from_stress(mesh, constant_stress(sxx=1.0))
    x = mesh.nodes
    # plane strain: ε_xx = (1−ν²)/E σ, ε_yy = −ν(1+ν)/E σ
    exact = np.column_stack([(1 - NU**2) * x[:, 0] / E, -NU * (1 + NU) * x[:, 1] / E])
    assert relative_error(u, exact.ravel(), x) <= 1e-10
    # ... and it differs from plane stress by far more than that
    stress_exact = np.column_stack([x[:, 0] / E, -NU * x[:, 1] / E])
    assert relative_error(u, stress_exact.ravel(), x) > 1e-2


@pytest.mark.slow
def test_disk_constant_stress_converges_at_fourth_order():
    pressure, radius = 1.0, 10.0
    errors, sizes = [], []
    for n_el in (8, 16, 32, 64):
        mesh = circle_mesh(n_el, radius)
        F, G = bem.assemble(mesh, STRESS)
        A, _ = bem.neumann_operator(F, G)
        u = A @ nodal_tractions_from_stress(mesh, constant_stress(sxx=-pressure, syy=-pressure))
        exact = -(1 - NU) * pressure * mesh.nodes / E
        errors.append(relative_error(u, exact.ravel(), mesh.nodes))
        sizes.append(2 * np.pi * radius / n_el)
    slope = np.polyfit(np.log(sizes), np.log(errors), 1)[0]
    assert abs(slope - 4.0) <= 0.5, (slope, errors)
    assert errors[-1] <= 1e-6


# --- equilibrium --------------------------------------------------------------------------------

def test_equilibrium_basis_is_orthonormal_complement():
    mesh = build_mesh(RECT, 24)
    for mode, k in (("full", 3), ("force", 2)):
        P = bem.equilibrium_matrix(mesh, mode)
        Z = bem.equilibrium_basis(P)
        assert Z.shape == (6 * mesh.n_elements, 6 * mesh.n_elements - k)
        assert np.abs(P.T @ Z).max() <= 1e-12 * np.abs(P).max()
        assert np.allclose(Z.T @ Z, np.eye(Z.shape[1]), atol=1e-12)


def test_equilibrium_matrix_integrates_force_and_moment():
    mesh = circle_mesh(16, 10.0)
    P = bem.equilibrium_matrix(mesh, "full")
    # uniform tangential traction τ on a disk: no net force, moment 2π R² τ
    t = _tangential_traction(mesh, 1.0)
    fx, fy, moment = P.T @ t
    assert abs(fx) < 1e-10 and abs(fy) < 1e-10
    assert moment == pytest.approx(2 * np.pi * 100.0, rel=1e-4)


def _tangential_traction(mesh, tau):
    from bemtrack_cli.core.mesh import element_geometry
    en = mesh.nodes[mesh.elements]
    t = np.zeros((mesh.n_elements, 3, 2))
    for local, xi in enumerate((-1.0, 0.0, 1.0)):
        _, _, n = element_geometry(en, np.full(len(en), xi))
        t[:, local] = tau * np.column_stack([-n[:, 1], n[:, 0]])
    return t.ravel()


def _moment_response(mesh, equilibrium):
    """Tangential nodal displacement produced by a pure-moment traction after projection onto Z."""
    F, G = bem.assemble(mesh, STRESS)
    A, _ = bem.neumann_operator(F, G)
    Z = bem.equilibrium_basis(bem.equilibrium_matrix(mesh, equilibrium))
    moment_direction = bem.equilibrium_matrix(mesh, "full")[:, 2]
    t = moment_direction / np.abs(moment_direction).max()       # unit peak traction, zero net force
    u = (A @ (Z @ (Z.T @ t))).reshape(-1, 2)
    radial = mesh.nodes / np.linalg.norm(mesh.nodes, axis=1, keepdims=True)
    return radial[:, 0] * u[:, 1] - radial[:, 1] * u[:, 0]


@pytest.mark.slow
def test_full_equilibrium_excludes_pure_moment_and_force_only_leaves_zigzag():
    amplitudes = []
    typical = 10.0 / E   # order of a real deformation of this disk under unit traction
    for n_el in (16, 32):
        mesh = circle_mesh(n_el, 10.0)
        full = _moment_response(mesh, "full")
        force = _moment_response(mesh, "force")
        assert np.abs(full).max() < 1e-10 * typical
        # force-only: end and mid nodes move oppositely (zig-zag), as large as a real deformation
        assert np.all(np.sign(force[0::2]) == -np.sign(force[1::2]))
        amplitudes.append(np.abs(force).max())
    assert min(amplitudes) > 0.1 * typical
    assert amplitudes[1] > 0.5 * amplitudes[0]   # does not shrink with refinement


# --- material scaling ---------------------------------------------------------------------------

def test_neumann_operator_scales_as_inverse_E_and_nu_changes_shape():
    mesh = build_mesh(RECT, 24)
    A1, _ = bem.neumann_operator(*bem.assemble(mesh, bem.Material(1000.0, 0.3)))
    A2, _ = bem.neumann_operator(*bem.assemble(mesh, bem.Material(4000.0, 0.3)))
    assert np.allclose(A2 * 4.0, A1, rtol=1e-12, atol=1e-14 * np.abs(A1).max())
    A3, _ = bem.neumann_operator(*bem.assemble(mesh, bem.Material(1000.0, 0.45)))
    t = nodal_tractions_from_stress(mesh, constant_stress(sxx=1.0))
    u1, u3 = remove_rigid(A1 @ t, mesh.nodes), remove_rigid(A3 @ t, mesh.nodes)
    # normalised shapes differ (lateral contraction grows with ν)
    assert np.linalg.norm(u1 / np.linalg.norm(u1) - u3 / np.linalg.norm(u3)) > 1e-2


# --- Somigliana interior points -----------------------------------------------------------------

def test_somigliana_reproduces_linear_field_even_near_boundary():
    mesh = build_mesh(RECT, 32)
    F, G = bem.assemble(mesh, STRESS)
    A, _ = bem.neumann_operator(F, G)
    t = nodal_tractions_from_stress(mesh, constant_stress(sxx=1.0, sxy=0.5))
    u_nodes = A @ t
    element_length = mesh.perimeter / mesh.n_elements
    interior = np.array([[20.0, 10.0], [5.0, 3.0], [33.0, 17.0],
                         [12.3, 0.01 * element_length],           # 0.01 element lengths from y = 0
                         [40.0 - 0.01 * element_length, 7.7]])
    SU, ST = bem.somigliana_operators(interior, mesh, STRESS)
    u_in = SU @ t - ST @ u_nodes
    # exact field = the same linear field plus the rigid motion the min-norm solution picked
    def exact(x):
        return np.column_stack([x[:, 0] / E + 0.5 * x[:, 1] / (2 * STRESS.mu),
                                -NU * x[:, 1] / E + 0.5 * x[:, 0] / (2 * STRESS.mu)])
    from bem_fixtures import rigid_basis
    coef, *_ = np.linalg.lstsq(rigid_basis(mesh.nodes), u_nodes - exact(mesh.nodes).ravel(), rcond=None)
    expected = exact(interior).ravel() + rigid_basis(interior) @ coef
    scale = np.abs(exact(mesh.nodes)).max()
    assert np.abs(u_in - expected).max() <= 1e-8 * scale


# --- the model's deformation modes ------------------------------------------------------------

def test_deformation_modes_are_orthonormal_energy_ordered_and_exact():
    mesh = build_mesh(RECT, 24)
    model = build_model(mesh, STRESS)
    D, T = model.modes, model.mode_tractions
    assert D.shape[1] == 4 * len(mesh.nodes) // 2 - 3
    assert np.allclose(D.T @ D, np.eye(D.shape[1]), atol=1e-10)
    assert np.all(np.diff(model.mode_energy) >= -1e-12) and model.mode_energy[0] > 0
    # each mode's traction is equilibrated and produces exactly that mode's displacement
    assert np.abs(model.P.T @ T).max() <= 1e-9 * np.abs(T).max()
    assert np.allclose(model.A @ T, D, atol=1e-9)


def test_modes_from_the_known_range_equal_the_svd_modes():
    """The QR path (range(A Z) = the complement of the rigid motions) gives the SVD's modes; with
    a null space that is not A Z's (one rigid motion too few) it defers to the SVD."""
    mesh = build_mesh(RECT, 24)
    F, G = bem.assemble(mesh, STRESS)
    A = bem.neumann_operator_lu(F, G, mesh.nodes)
    P = bem.equilibrium_matrix(mesh, "full")
    Z, mass, rigid = bem.equilibrium_basis(P), bem.traction_displacement_mass(mesh), bem.rigid_modes(mesh.nodes)
    D, T, energy = deformation_modes(A, Z, mass)
    for null in (rigid, rigid[:, :2]):
        D_qr, T_qr, energy_qr = deformation_modes(A, Z, mass, null_displacements=null, constraints=P)
        assert energy_qr.shape == energy.shape
        assert np.allclose(energy_qr, energy, rtol=1e-10, atol=0)
        sign = np.sign(np.sum(D * D_qr, axis=0))        # eigenvectors are defined up to sign
        assert np.abs(D_qr * sign - D).max() <= 1e-10
        assert np.abs(T_qr * sign - T).max() <= 1e-10 * np.abs(T).max()
        assert np.abs(P.T @ T_qr).max() <= 1e-9 * np.abs(T_qr).max()
        assert np.abs(A @ T_qr - D_qr).max() <= 1e-9


def test_lu_neumann_solve_equals_the_papers_svd_solve():
    mesh = build_mesh(RECT, 40)
    F, G = bem.assemble(mesh, STRESS)
    A_svd, _ = bem.neumann_operator(F, G)
    A_lu = bem.neumann_operator_lu(F, G, mesh.nodes)
    assert np.abs(A_lu - A_svd).max() <= 1e-10 * np.abs(A_svd).max()
    model = build_model(mesh, STRESS, solver="lu")
    assert model.rigid_residual < 1e-12


# --- bodies with holes (docs/numerics.md §10, the Lamé ring) -------------------------------------------

def _lame_ring_case(inner_radius=5.0, outer_radius=10.0, p_inner=1.0, p_outer=0.0):
    """Plane-stress Lamé cylinder: stress σ(x) and exact displacement u(x)."""
    a2, b2 = inner_radius**2, outer_radius**2
    A = (p_inner * a2 - p_outer * b2) / (b2 - a2)
    B = (p_inner - p_outer) * a2 * b2 / (b2 - a2)

    def stress(x):
        r2 = np.sum(x**2, axis=1)
        er = x / np.sqrt(r2)[:, None]
        et = np.column_stack([-er[:, 1], er[:, 0]])
        srr, stt = A - B / r2, A + B / r2
        return (srr[:, None, None] * er[:, :, None] * er[:, None, :]
                + stt[:, None, None] * et[:, :, None] * et[:, None, :])

    def displacement(x):
        r = np.linalg.norm(x, axis=1)
        ur = ((1 - NU) * A * r + (1 + NU) * B / r) / E
        return ur[:, None] * x / r[:, None]
    return stress, displacement


@pytest.mark.slow
def test_lame_ring_converges_like_numerics_table():
    """Annulus 5 < r < 10 under inner pressure: the hole run clockwise, nothing else special.
    Measured 1.9e-3, 1.2e-4, 7.5e-6 (max nodal error / max deformation) at 8, 16, 32 elements per
    loop, rate ~4: docs/numerics.md §10 annulus row for 16, 32, 64 elements in all (1.6e-3, 1e-4,
    6.5e-6). The hole run counter-clockwise instead gives an error of order 1."""
    from bemtrack_cli.core.mesh import join_loops
    stress, exact = _lame_ring_case()
    errors = []
    for n_el in (8, 16, 32):
        mesh = join_loops(circle_mesh(n_el, 10.0), [circle_mesh(n_el, 5.0)])
        F, G = bem.assemble(mesh, STRESS)
        A, singular = bem.neumann_operator(F, G)
        # three rigid motions are still the whole null space of F′
        assert singular[-3:].max() < 1e-8 * singular[0] < singular[-4]
        u = A @ nodal_tractions_from_stress(mesh, stress)
        errors.append(relative_error(u, exact(mesh.nodes).ravel(), mesh.nodes))
    assert errors[0] < 4e-3 and errors[1] < 3e-4 and errors[2] < 2e-5, errors
    slope = np.log2(errors[1] / errors[2])
    assert slope > 3.5, errors
    # the LU solve and the model path take the two loops as they are
    A_lu = bem.neumann_operator_lu(F, G, mesh.nodes)
    assert np.abs(A_lu - A).max() <= 1e-10 * np.abs(A).max()


def test_ring_model_builds_with_full_rank_modes():
    from bemtrack_cli.core.mesh import join_loops
    mesh = join_loops(circle_mesh(12, 10.0), [circle_mesh(8, 5.0)])
    model = build_model(mesh, STRESS)
    assert model.n_modes == 2 * len(mesh.nodes) - 3
    # every template point lies on its own loop's circle
    radius = np.linalg.norm(model.template_points, axis=1)
    on_hole = model.template_element >= 12
    assert np.allclose(radius[~on_hole], 10.0, atol=0.05) and np.allclose(radius[on_hole], 5.0, atol=0.05)
    assert on_hole.sum() > 20 and (~on_hole).sum() > 50
