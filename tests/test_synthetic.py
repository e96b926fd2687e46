"""The FEM ground truth and the synthetic sequence generator (core.fem, core.synthetic).

The FEM is checked against exact plane-stress fields (docs/numerics.md §10) and beam theory; the
generator's truth is recomputed independently from its stored pose and load with a fresh FEM solve.
Coarse meshes keep the whole file fast.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from bemtrack_cli.cli import main
from bemtrack_cli.cli import synth as synth_command
from bemtrack_cli.synth import fem
from bemtrack_cli.synth import sequences as synthetic

E_STEEL, NU_STEEL = 2.0e11, 0.3
COARSE_H = 10.0  # px: FEM element size used for generator tests
EXACT_FIELD_RTOL = 1e-8  # fields inside the P2 space are reproduced to round-off
CONVERGENCE_RTOL = 0.01  # tip deflection change between h and h/2
BEAM_THEORY_RTOL = 0.05  # slender cantilever vs Timoshenko
GREY_TOL = 4.0  # grey levels: mean of a region vs its nominal grey (noise σ = 3 averages out)
MARGIN_PX = 3  # erosion/dilation margin around the true contour for the grey checks


# ------------------------------------------------------------------------------------ helpers
def remove_rigid_motion(points: np.ndarray, u: np.ndarray) -> np.ndarray:
    """u minus its least-squares rigid part (translation + infinitesimal rotation)."""
    basis = np.zeros((2 * len(points), 3))
    basis[0::2, 0] = 1.0
    basis[1::2, 1] = 1.0
    basis[0::2, 2] = -points[:, 1]
    basis[1::2, 2] = points[:, 0]
    coef, *_ = np.linalg.lstsq(basis, u.ravel(), rcond=None)
    return (u.ravel() - basis @ coef).reshape(-1, 2)


def rectangle(width: float, height: float) -> np.ndarray:
    return np.array([[0.0, 0.0], [width, 0.0], [width, height], [0.0, height]])


def edges_of(polygon: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(polygon[i], polygon[(i + 1) % len(polygon)]) for i in range(len(polygon))]


def pose_transform(points: np.ndarray, x: float, y: float, rotation_deg: float, scale: float) -> np.ndarray:
    """Written out again here (not synthetic.apply_pose): X + S·R(θ)·r."""
    c, s = np.cos(np.deg2rad(rotation_deg)), np.sin(np.deg2rad(rotation_deg))
    return np.column_stack([x + scale * (c * points[:, 0] - s * points[:, 1]),
                            y + scale * (s * points[:, 0] + c * points[:, 1])])


def distance_to_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    a, b = polygon, np.roll(polygon, -1, axis=0)
    d = b - a
    s = np.clip(np.einsum("pkj,kj->pk", points[:, None] - a[None], d) / np.sum(d * d, axis=1), 0, 1)
    return np.min(np.linalg.norm(points[:, None] - (a[None] + s[..., None] * d[None]), axis=2), axis=1)


def polygon_mask(polygon: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    mask = np.zeros(shape, np.uint8)
    cv2.fillPoly(mask, [np.rint(polygon * 16).astype(np.int32).reshape(-1, 1, 2)], 1, cv2.LINE_8, shift=4)
    return mask


@pytest.fixture(scope="module")
def control_set():
    return synthetic.make_sequence("gripper", "control", seed=0, mesh_size=COARSE_H)


# ------------------------------------------------------------------------------------ FEM
@pytest.mark.parametrize("case", ["uniaxial", "shear"])
def test_fem_reproduces_exact_homogeneous_fields(case):
    """σ_xx = S (u = (S x/E, −ν S y/E)) and σ_xy = τ (u = (τ y, τ x)/2μ), loaded by t = σ·n on all edges."""
    width, height, load = 120.0, 45.0, 3.0e7
    mu = E_STEEL / (2 * (1 + NU_STEEL))
    if case == "uniaxial":
        stress = np.array([[load, 0.0], [0.0, 0.0]])
        def exact(p):
            return np.column_stack([load * p[:, 0] / E_STEEL, -NU_STEEL * load * p[:, 1] / E_STEEL])
    else:
        stress = np.array([[0.0, load], [load, 0.0]])
        def exact(p):
            return np.column_stack([load * p[:, 1], load * p[:, 0]]) / (2 * mu)
    polygon = rectangle(width, height)
    points, triangles = fem.mesh_polygon(polygon, 15.0)
    def traction(x, n):
        return np.einsum("ij,j...->i...", stress, n)  # t = σ·n with the facet normal
    field = fem.solve_plane_stress(points, triangles, E_STEEL, NU_STEEL, clamped_edges=(),
                                   traction_edges=[fem.TractionEdge(a, b, traction) for a, b in edges_of(polygon)])
    query = np.random.default_rng(1).uniform([0, 0], [width, height], (60, 2))
    query = np.vstack([query, points])
    error = remove_rigid_motion(query, field.displacement(query) - exact(query))
    scale = np.abs(remove_rigid_motion(query, exact(query))).max()
    assert np.abs(error).max() <= EXACT_FIELD_RTOL * scale


def gripper_tip_deflection(h: float) -> float:
    body = synthetic.gripper_body()
    points, triangles = fem.mesh_polygon(body.contour, h)
    field = fem.solve_plane_stress(points, triangles, body.E, body.nu, [body.edge(i) for i in body.clamped_edges],
                                   [fem.TractionEdge(*body.edge(2), body.traction_direction)])
    return float(np.linalg.norm(field.displacement(body.contour[3:4])[0]))


def test_fem_converges_for_the_clamped_gripper():
    coarse, fine = gripper_tip_deflection(COARSE_H), gripper_tip_deflection(COARSE_H / 2)
    assert abs(coarse - fine) <= CONVERGENCE_RTOL * fine


def test_fem_matches_timoshenko_cantilever():
    length, depth, shear = 200.0, 10.0, 1.0e5
    polygon = np.array([[0, -depth / 2], [length, -depth / 2], [length, depth / 2], [0, depth / 2]])
    points, triangles = fem.mesh_polygon(polygon, 2.5)
    field = fem.solve_plane_stress(points, triangles, E_STEEL, NU_STEEL, clamped_edges=[(polygon[3], polygon[0])],
                                   traction_edges=[fem.TractionEdge(polygon[1], polygon[2], (0.0, shear))])
    tip = field.displacement(np.array([[length, 0.0]]))[0, 1]
    force, inertia, mu = shear * depth, depth**3 / 12, E_STEEL / (2 * (1 + NU_STEEL))
    timoshenko = force * length**3 / (3 * E_STEEL * inertia) + force * length / (5 / 6 * mu * depth)
    assert tip == pytest.approx(timoshenko, rel=BEAM_THEORY_RTOL)


def test_mesh_follows_the_polygon_and_boundary_loop_is_ccw():
    body = synthetic.gripper_body()
    points, triangles = fem.mesh_polygon(body.contour, COARSE_H)
    loop = fem.boundary_loop(points, triangles)
    assert loop[0] == 0 and np.allclose(points[0], body.contour[0])
    assert distance_to_polygon(points[loop], body.contour).max() < 1e-9
    x, y = points[loop, 0], points[loop, 1]
    assert np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0
    for vertex in body.contour:  # every corner is a mesh node
        assert np.min(np.linalg.norm(points[loop] - vertex, axis=1)) < 1e-12


def test_displacement_outside_mesh_is_an_error():
    polygon = rectangle(50.0, 20.0)
    points, triangles = fem.mesh_polygon(polygon, 10.0)
    field = fem.solve_plane_stress(points, triangles, E_STEEL, NU_STEEL, [(polygon[3], polygon[0])],
                                   [fem.TractionEdge(polygon[1], polygon[2], (0.0, 1.0))])
    with pytest.raises(ValueError, match="outside the mesh"):
        field.displacement(np.array([[60.0, 10.0]]))


# ------------------------------------------------------------------------------------ generator truth
def test_fiducials_follow_an_independent_fem_solve_and_the_pose(control_set):
    parameters = synthetic.sequence_parameters("gripper", "control", seed=0, mesh_size=COARSE_H)
    body = synthetic.gripper_body()
    points, triangles = fem.mesh_polygon(body.contour, COARSE_H)
    clamp = (body.contour[5], body.contour[0])
    finger = fem.TractionEdge(body.contour[2], body.contour[3], body.traction_direction)
    unit = fem.solve_plane_stress(points, triangles, body.E, body.nu, [clamp], [finger])
    traction_max = parameters["fem"]["traction_max"]
    for frame in control_set:
        u = unit.displacement(body.fiducials) * traction_max * frame.load
        p = frame.pose
        expected = pose_transform(body.fiducials + u, p.x, p.y, p.rotation_deg, p.scale)
        assert np.abs(frame.fiducials_xy - expected).max() < 1e-9
    tip_motion = np.linalg.norm(unit.displacement(body.contour[3:4]) * traction_max)
    assert 10.0 <= tip_motion <= 15.0  # the finger tip moves ~10–15 px at the last frame


def test_poses_stay_within_the_drift_limits(control_set):
    loads = [f.load for f in control_set]
    assert loads[0] == 0.0 and loads[-1] == pytest.approx(1.0) and np.all(np.diff(loads) > 0)
    for f in control_set:
        assert abs(f.pose.rotation_deg) <= 4.0 and 0.98 <= f.pose.scale <= 1.02
        assert abs(f.pose.x - 320) <= 15.0 and abs(f.pose.y - 240) <= 15.0


@pytest.mark.parametrize("set_name", synthetic.SET_NAMES)
def test_frame0_is_the_undeformed_reference_at_the_init_pose(set_name):
    frame0 = synthetic.make_sequence("gripper", set_name, seed=0, mesh_size=COARSE_H)[0]
    body = synthetic.gripper_body()
    assert (frame0.pose.x, frame0.pose.y, frame0.pose.rotation_deg, frame0.pose.scale, frame0.load) == \
        (320.0, 240.0, 0.0, 1.0, 0.0)
    reference = frame0.contour_xy - [320.0, 240.0]
    assert distance_to_polygon(reference, body.contour).max() < 1e-9
    assert np.allclose(reference[0], body.contour[0], atol=1e-12)
    np.testing.assert_allclose(frame0.fiducials_xy, body.fiducials + [320.0, 240.0], atol=1e-12)
    spacing = np.linalg.norm(np.diff(np.vstack([reference, reference[:1]]), axis=0), axis=1)
    assert spacing.max() <= 1.0 + 1e-9 and spacing.min() > 0.3
    # counter-clockwise, vertex order kept: the corners appear in the contour in reference order
    corner_index = [int(np.argmin(np.linalg.norm(reference - v, axis=1))) for v in body.contour]
    assert corner_index == sorted(corner_index)


def test_frames_are_deterministic_for_a_seed(control_set):
    again = synthetic.make_sequence("gripper", "control", seed=0, mesh_size=COARSE_H)
    other = synthetic.make_sequence("gripper", "control", seed=1, mesh_size=COARSE_H)
    for a, b in zip(control_set, again):
        assert np.array_equal(a.image, b.image) and np.array_equal(a.contour_xy, b.contour_xy)
    assert not np.array_equal(control_set[-1].image, other[-1].image)
    assert control_set[0].image.shape == (480, 640) and control_set[0].image.dtype == np.uint8


def test_the_noise_level_changes_the_pixels_only(control_set):
    """``noise=0`` renders the same scene (poses, contours) without the pixel noise: the far
    background is exactly its grey there, and about 3 grey levels off it at the default."""
    clean = synthetic.make_sequence("gripper", "control", seed=0, mesh_size=COARSE_H, noise=0.0)
    corner = (slice(0, 40), slice(0, 40))           # background, far from the body
    for noisy, quiet in zip(control_set, clean):
        assert np.array_equal(noisy.contour_xy, quiet.contour_xy) and noisy.pose == quiet.pose
        assert np.all(quiet.image[corner] == synthetic.BACKGROUND_GREY)
        assert 2.5 < noisy.image[corner].std() < 3.5
    parameters = synthetic.sequence_parameters("gripper", "control", seed=0, mesh_size=COARSE_H, noise=0.0)
    assert parameters["noise_sigma_grey"] == 0.0


def test_a_still_pose_parameter_stays_at_frame_0_and_the_rest_drift_as_drawn(control_set):
    still = synthetic.make_sequence("gripper", "control", seed=0, mesh_size=COARSE_H,
                                    still=("rotation", "scale"))
    for drifting, kept in zip(control_set, still):
        assert kept.pose.theta == 0.0 and kept.pose.scale == 1.0
        assert (kept.pose.x, kept.pose.y) == (drifting.pose.x, drifting.pose.y)
    assert control_set[-1].pose.theta != 0.0 and control_set[-1].pose.scale != 1.0
    parameters = synthetic.sequence_parameters("gripper", "control", seed=0, mesh_size=COARSE_H,
                                               still=("scale", "rotation"))
    assert parameters["still"] == ["rotation", "scale"]
    assert all(p["rotation_deg"] == 0.0 and p["scale"] == 1.0 for p in parameters["poses"])
    with pytest.raises(ValueError, match="expected any of x, y, rotation, scale"):
        synthetic.make_sequence("gripper", "control", seed=0, mesh_size=COARSE_H, still=("turn",))


def test_the_cli_offers_the_generators_pose_parameters():
    still = next(p for p in synth_command.params if p.name == "still")
    assert tuple(still.type.choices) == synthetic.POSE_PARAMETERS


def test_synth_cli_writes_a_noise_free_set(tmp_path):
    out = tmp_path / "clean"
    result = CliRunner().invoke(main, ["synth", "cell", "control", "-o", str(out), "--noise", "0"])
    assert result.exit_code == 0, result.output
    assert json.loads((out / "truth.json").read_text())["noise_sigma_grey"] == 0.0
    assert np.all(cv2.imread(str(out / "000.png"), cv2.IMREAD_GRAYSCALE)[:40, :40] == 200)
    result = CliRunner().invoke(main, ["synth", "cell", "control", "-o", str(out), "--noise", "-1"])
    assert result.exit_code == 2 and "--noise" in result.output


def test_rendered_body_occupies_the_true_contour(control_set):
    kernel = np.ones((2 * MARGIN_PX + 1, 2 * MARGIN_PX + 1), np.uint8)
    for frame in control_set:
        mask = polygon_mask(frame.contour_xy, frame.image.shape)
        inside = cv2.erode(mask, kernel).astype(bool)
        outside = ~cv2.dilate(mask, kernel).astype(bool)
        assert abs(frame.image[inside].mean() - synthetic.OBJECT_GREY) < GREY_TOL
        assert abs(frame.image[outside].mean() - synthetic.BACKGROUND_GREY) < GREY_TOL


def test_render_is_antialiased_without_edge_bias():
    """The grey-weighted area and centroid of a rendered ellipse match the polygon's."""
    t = 2 * np.pi * np.arange(360) / 360
    polygon = np.column_stack([100.3 + 31 * np.cos(t), 70.6 + 17 * np.sin(t)])
    image = synthetic.render([(polygon, 0.0)], (150, 220), blur=0.0, noise=0.0, background=100.0)
    weight = (100.0 - image) / 100.0
    rows, cols = np.mgrid[: image.shape[0], : image.shape[1]]
    x, y = polygon[:, 0], polygon[:, 1]
    area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    assert weight.sum() == pytest.approx(area, rel=2e-3)
    assert (weight * cols).sum() / weight.sum() == pytest.approx(100.3, abs=0.01)
    assert (weight * rows).sum() / weight.sum() == pytest.approx(70.6, abs=0.01)
    assert len(np.unique(image)) > 10  # edge pixels take intermediate greys


def test_render_needs_an_explicit_generator_for_noise():
    with pytest.raises(ValueError, match="Generator"):
        synthetic.render([], (10, 12), noise=3.0, rng=None)


def test_occluder_covers_30_to_40_percent_of_the_boundary():
    frames = synthetic.make_sequence("gripper", "occlusion", seed=0, mesh_size=COARSE_H)
    tubes = synthetic.sequence_parameters("gripper", "occlusion", seed=0, mesh_size=COARSE_H)["occluder"]["polygons"]
    for frame, tube in zip(frames, tubes):
        assert 0.30 <= frame.covered_fraction <= 0.40
        # independent recount: fine samples along the contour, cv2's point-in-polygon test
        closed = np.vstack([frame.contour_xy, frame.contour_xy[:1]])
        fine = np.vstack([a + np.linspace(0, 1, 8, endpoint=False)[:, None] * (b - a)
                          for a, b in zip(closed[:-1], closed[1:])])
        tube32 = np.asarray(tube, np.float32)
        inside = [cv2.pointPolygonTest(tube32, (float(px), float(py)), False) >= 0 for px, py in fine]
        assert np.mean(inside) == pytest.approx(frame.covered_fraction, abs=0.01)
        # the tube really is drawn: its grey dominates the covered part of the image
        tube_mask = polygon_mask(np.asarray(tube), frame.image.shape).astype(bool)
        assert abs(np.median(frame.image[tube_mask]) - synthetic.OCCLUDER_GREY) < GREY_TOL


def test_spurious_clutter_lies_behind_the_body_next_to_its_boundary():
    parameters = synthetic.sequence_parameters("gripper", "spurious", seed=0, mesh_size=COARSE_H)
    clutter = parameters["clutter"]
    kinds = [item["kind"] for item in clutter]
    assert kinds.count("fibre") >= 40 and kinds.count("touching_bar") >= 2 and kinds.count("touching_blob") >= 2
    assert {"under_wire", "parallel_wire", "shade_patch", "object_grey_blob_on_patch"} <= set(kinds)
    assert not any(item["in_front"] for item in clutter)  # the outline stays visible
    frames = synthetic.make_sequence("gripper", "spurious", seed=0, mesh_size=COARSE_H)
    contour = frames[0].contour_xy
    near = []
    for item in clutter:
        polygon = np.asarray(item["polygon_frame0"])
        distance = distance_to_polygon(polygon, contour).min()
        if distance < 15.0:  # next to or under the jaw: darker than the background, brighter than the jaw
            near.append(item)
            assert synthetic.OBJECT_GREY + 30 <= item["grey"] < synthetic.BACKGROUND_GREY - 60
    assert len(near) >= 50
    # the jaw's outline keeps its contrast: just inside it reads the jaw's grey in every frame
    kernel = np.ones((2 * MARGIN_PX + 1, 2 * MARGIN_PX + 1), np.uint8)
    for frame in frames:
        inside = cv2.erode(polygon_mask(frame.contour_xy, frame.image.shape), kernel).astype(bool)
        assert abs(frame.image[inside].mean() - synthetic.OBJECT_GREY) < GREY_TOL


def test_training_set_has_four_frames_with_truth():
    frames = synthetic.make_sequence("gripper", "training", seed=0, mesh_size=COARSE_H)
    assert len(frames) == 4 and all(f.contour_xy.shape[1] == 2 for f in frames)
    assert len({round(f.load, 6) for f in frames}) == 4


def test_cell_control_set_builds():
    frames = synthetic.make_sequence("cell", "control", seed=0, mesh_size=8.0)
    assert len(frames) == 8 and frames[0].fiducials_xy.shape == (6, 2)
    # the indentation moves the loaded point (reference (60, 0)) inwards by about the set depth
    last = frames[-1]
    reference = pose_transform(np.array([[60.0, 0.0]]), last.pose.x, last.pose.y, last.pose.rotation_deg,
                               last.pose.scale)
    assert 4.0 < np.min(np.linalg.norm(last.contour_xy - reference, axis=1)) < 12.0


@pytest.mark.parametrize("set_name", ["spurious", "training"])
def test_cell_clutter_sets_build(set_name):
    """A round body has no corners: its whole outline is one run for the clutter (this crashed)."""
    frames = synthetic.make_sequence("cell", set_name, seed=0, mesh_size=8.0)
    assert len(frames) == (4 if set_name == "training" else 8)
    control = synthetic.make_sequence("cell", "control", seed=0, mesh_size=8.0)
    # clutter of other greys around the cell: many more pixels differ from the control frame's
    # than the noise alone would make (noise sigma 3 grey levels)
    differs = np.abs(frames[0].image.astype(float) - control[0].image.astype(float)) > 20
    assert differs.mean() > 0.01


def test_unknown_names_list_the_allowed_values():
    with pytest.raises(ValueError, match="control, occlusion, spurious, training"):
        synthetic.make_sequence("gripper", "blurry")
    with pytest.raises(ValueError, match="gripper, cell"):
        synthetic.make_sequence("jaw", "control")
