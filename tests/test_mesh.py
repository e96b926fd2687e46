"""Meshing: orientation, corners on element ends, arc-length spacing, template sampling, errors."""

import numpy as np
import pytest
from render_helpers import GRIPPER

from bemtrack_cli.core.geometry import signed_area
from bemtrack_cli.core.mesh import build_mesh, match_mask, node_normals, sample_boundary
from bemtrack_cli.errors import GeometryError


def test_gripper_mesh_has_corners_on_element_ends_and_ccw_nodes():
    mesh = build_mesh(GRIPPER, 90)
    assert mesh.nodes.shape == (90, 2) and mesh.elements.shape == (45, 3)
    corner_nodes = np.flatnonzero(mesh.corner)
    assert len(corner_nodes) == 6 and np.all(corner_nodes % 2 == 0)     # element boundaries
    for vertex in GRIPPER:
        assert np.min(np.linalg.norm(mesh.nodes[corner_nodes] - vertex, axis=1)) < 1e-9
    assert signed_area(mesh.nodes) > 0
    # mid nodes halfway (by arc length) between their element's end nodes on straight sides
    start, mid, end = (mesh.nodes[mesh.elements[:, k]] for k in range(3))
    assert np.allclose(mid, 0.5 * (start + end), atol=1e-9)


def test_clockwise_contour_is_reversed_and_match_ranges_follow():
    clockwise = GRIPPER[::-1].copy()
    mesh = build_mesh(clockwise, 90)
    assert mesh.flipped and signed_area(mesh.contour) > 0
    normals = node_normals(mesh)
    centroid = mesh.nodes.mean(axis=0)
    # outward normals point away from the body on the long straight sides
    top = np.argmin(mesh.nodes[:, 1] + 1e-3 * np.abs(mesh.nodes[:, 0]))
    assert np.dot(normals[top], mesh.nodes[top] - centroid) > 0
    # the same physical edge selected in either orientation gives the same template points
    pts_a, _, _, s_a = sample_boundary(build_mesh(GRIPPER, 90))
    pts_b, _, _, s_b = sample_boundary(mesh)
    keep_a = match_mask(build_mesh(GRIPPER, 90), s_a, [(0, 1)])       # edge from vertex 0 to 1
    n = len(GRIPPER)
    keep_b = match_mask(mesh, s_b, [(n - 2, n - 1)])                  # the same edge, reversed list
    assert keep_a.sum() == keep_b.sum() > 100
    assert np.allclose(np.sort(pts_a[keep_a][:, 0]), np.sort(pts_b[keep_b][:, 0]), atol=1e-6)


def test_template_points_are_about_one_pixel_apart_on_the_boundary():
    mesh = build_mesh(GRIPPER, 90)
    points, element, xi, _ = sample_boundary(mesh, spacing=1.0)
    gaps = np.linalg.norm(np.diff(np.vstack([points, points[:1]]), axis=0), axis=1)
    assert 0.8 < np.median(gaps) <= 1.0 and gaps.max() < 1.5
    assert np.all(np.abs(xi) < 1) and set(element) == set(range(45))


def test_smooth_contour_without_corners_spreads_nodes_evenly():
    angle = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    ellipse = np.column_stack([60 * np.cos(angle), 35 * np.sin(angle)])
    mesh = build_mesh(ellipse, 40)
    assert not mesh.corner.any()
    spacing = np.diff(np.append(mesh.node_arclength, mesh.perimeter))
    assert np.allclose(spacing, mesh.perimeter / 40, rtol=1e-9)


@pytest.mark.parametrize("contour, nodes, message", [
    ([[0, 0], [10, 0]], 8, "at least 3 vertices"),
    ([[0, 0], [10, 0], [10, 0], [0, 10]], 8, "repeated vertices / zero-length edges at 1-2"),
    ([[0, 0], [10, 10], [10, 0], [0, 10]], 8, "intersects itself: edge 0-1 crosses edge 2-3"),
    ([[0, 0], [10, 0], [10, 10], [0, 10]], 9, "even integer"),
    ([[0, 0], [10, 0], [10, 10], [0, 10]], 6, "4 corners"),
    ([[0, 0], [10, 0], [20, 0]], 8, "encloses no area"),
])
def test_bad_geometry_is_a_clear_error(contour, nodes, message):
    with pytest.raises(GeometryError, match=message.replace("(", r"\(")):
        build_mesh(np.asarray(contour, float), nodes)


# --- bodies with holes ------------------------------------------------------------------------

def _square(half, center=(0.0, 0.0)):
    cx, cy = center
    return np.array([[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half],
                     [cx - half, cy + half]])


def test_mesh_with_a_hole_runs_the_hole_clockwise_after_the_outer_loop():
    from bemtrack_cli.core.geometry import signed_area
    from bemtrack_cli.core.mesh import build_mesh_with_holes
    hole = _square(3.0)[::-1]                        # given clockwise: orientation is normalised
    mesh = build_mesh_with_holes(_square(10.0), [hole], 40, [16])
    assert len(mesh.nodes) == 56 and mesh.n_elements == 28
    assert signed_area(mesh.nodes[:40]) > 0 > signed_area(mesh.nodes[40:])
    # every element stays inside its own loop; the holes' elements close on their first node
    assert mesh.elements[:20].max() < 40 <= mesh.elements[20:].min()
    assert mesh.elements[-1, 2] == 40
    # element normals point out of the body: into the hole on the hole's loop
    normals = node_normals(mesh)
    assert np.all(np.einsum("ij,ij->i", normals[40:], mesh.nodes[40:]) < 0)
    assert np.all(np.einsum("ij,ij->i", normals[:40], mesh.nodes[:40]) > 0)


@pytest.mark.parametrize("holes, message", [
    ([_square(3.0, (20.0, 0.0))], "hole 0 is not inside the outer contour"),
    ([_square(3.0, (7.0, 0.0))], "hole 0 touches or crosses the outer contour"),   # shares an edge
    ([np.array([[-10.0, -2.0], [0.0, -2.0], [0.0, 2.0], [-10.0, 2.0]])], "hole 0 touches or crosses the outer contour"),
    ([_square(3.0, (-4.0, 0.0)), _square(3.0, (1.0, 0.0))], "hole 1 touches or crosses hole 0"),
    ([_square(4.0), _square(1.0)], "hole 1 overlaps hole 0"),
    ([np.array([[0.0, 0.0], [2.0, 2.0], [2.0, 0.0], [0.0, 2.0]])], "hole 0: template contour intersects itself"),
    ([_square(3.0), _square(1.0, (6.0, 6.0))], "hole 1: needs an even number of nodes >= 6, got 5"),
])
def test_bad_holes_are_named(holes, message):
    from bemtrack_cli.core.mesh import build_mesh_with_holes
    counts = [16] * len(holes) if "nodes" not in message else [16, 5]
    with pytest.raises(GeometryError, match=message):
        build_mesh_with_holes(_square(10.0), holes, 40, counts)


def test_hole_corners_and_arc_lengths_follow_the_reversed_loop():
    from bemtrack_cli.core.mesh import build_mesh_with_holes, join_loops
    hole = build_mesh(_square(3.0), 16)
    mesh = build_mesh_with_holes(_square(10.0), [_square(3.0)], 40, [16])
    corners = mesh.nodes[40:][mesh.corner[40:]]
    assert len(corners) == 4 and np.allclose(np.abs(corners), 3.0)     # the hole's 4 corners kept
    # arc lengths along the clockwise hole increase from its node 0 and stay within its perimeter
    local = mesh.node_arclength[40:] - 80.0          # after the outer loop's perimeter
    assert 0.0 <= local[0] and np.all(np.diff(local) > 0) and local[-1] < hole.perimeter
    # consecutive hole nodes are as far apart along the loop as in space (straight sides)
    gaps = np.linalg.norm(np.diff(mesh.nodes[40:], axis=0), axis=1)
    assert np.allclose(np.diff(local), gaps)
    # loops() recovers the two loops' elements
    assert [len(lp) for lp in mesh.loops()] == [20, 8] and mesh.has_holes
    assert not join_loops(hole, []).has_holes


@pytest.mark.slow
def test_fiducials_in_the_ring_are_inside_and_in_the_hole_are_refused():
    from bemtrack_cli.core.bem import Material
    from bemtrack_cli.core.mesh import build_mesh_with_holes
    from bemtrack_cli.core.model import build_model
    mesh = build_mesh_with_holes(_square(10.0), [_square(3.0)], 40, [16])
    model = build_model(mesh, Material(1.0, 0.3), fiducials=np.array([[-6.5, -6.5], [3.0, 0.0]]))
    assert model.fiducial_on_boundary.tolist() == [False, True]        # in the wall; on the hole
    with pytest.raises(GeometryError, match=r"fiducials outside the template contour: 0 \(0, 0\)"):
        build_model(mesh, Material(1.0, 0.3), fiducials=np.array([[0.0, 0.0]]))
    with pytest.raises(GeometryError, match="not supported on a body with holes"):
        build_model(mesh, Material(1.0, 0.3), match=[(0, 2)])
