"""Edge polarity / profile gates and the profile-shift failure signal (core/polarity.py), on a
synthetic short-axis slice: a bright pool (r < 20 px) in a dark wall (20-26 px) in bright fat."""

import numpy as np
import pytest

from bemtrack_cli.config import parse_config
from bemtrack_cli.core import polarity
from bemtrack_cli.core.edges import detect_edges
from bemtrack_cli.errors import BemtrackError, ConfigError

CENTRE = np.array([64.0, 64.0])


def ring_image(pool_radius=20.0, wall=6.0, pool=200.0, myocardium=60.0, fat=160.0):
    ys, xs = np.mgrid[0:128, 0:128]
    r = np.hypot(xs - CENTRE[0], ys - CENTRE[1])
    return np.where(r < pool_radius, pool, np.where(r < pool_radius + wall, myocardium, fat))


def circle(radius, n=80, clockwise=False):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False) * (-1 if clockwise else 1)
    return CENTRE + radius * np.column_stack([np.cos(t), np.sin(t)])


@pytest.mark.parametrize("clockwise", [False, True])
def test_contour_normals_point_outward_in_either_orientation(clockwise):
    contour = circle(10, clockwise=clockwise)
    normals = polarity.contour_normals(contour)
    radial = (contour - CENTRE) / 10
    assert np.allclose(np.einsum("ij,ij->i", normals, radial), 1.0, atol=2e-3)


def test_polarity_keeps_the_pool_edge_and_drops_the_outer_wall_edge():
    image = ring_image()
    edges = detect_edges(image, 20, 60, 1.0, True)
    r = np.hypot(*(edges.points - CENTRE).T)
    inner, outer = np.abs(r - 20) < 1.5, np.abs(r - 26) < 1.5
    assert inner.sum() > 50 and outer.sum() > 50 and np.all(inner | outer)
    # the template sits between the two edges, as after a contraction: both are 3 px away
    keep = polarity.polarity_keep(edges.points, edges.normals, circle(23.0))
    assert keep[inner].all() and not keep[outer].any()
    # pixels beyond reach of the contour's box are dropped unjudged
    far = polarity.polarity_keep(edges.points, edges.normals, circle(5.0), reach=2.0)
    assert not far.any()


def test_profile_gate_learns_from_the_first_frame_and_rejects_other_profiles():
    image = ring_image()
    edges = detect_edges(image, 20, 60, 1.0, True)
    model = polarity.learn_profile(image, edges.points, edges.normals, circle(21.0), 4)
    assert model.contrast == pytest.approx(200 - 60, rel=0.15)
    assert model.inside[-1] == pytest.approx(200, rel=0.05)
    # the same pool edge in a frame where the inside is wall-dark (a papillary-like dark blob
    # edge against a dimmer region) is rejected, the frame's own pool edge kept
    dim = ring_image(pool=110.0)
    dim_edges = detect_edges(dim, 10, 30, 1.0, True)
    near = np.abs(np.hypot(*(dim_edges.points - CENTRE).T) - 20) < 1.5
    gate = polarity.profile_keep(dim, dim_edges.points, dim_edges.normals, circle(21.0), model, 0.25)
    assert not gate[near].any()
    same = polarity.profile_keep(image, edges.points, edges.normals, circle(21.0), model, 0.25)
    r = np.hypot(*(edges.points - CENTRE).T)
    assert same[np.abs(r - 20) < 1.5].mean() > 0.9


def test_profile_gate_needs_a_bright_inside_and_its_contour():
    image = 255.0 - ring_image()
    edges = detect_edges(image, 20, 60, 1.0, True)
    with pytest.raises(BemtrackError, match="bright inside"):
        polarity.learn_profile(image, edges.points, edges.normals, circle(21.0), 4)
    gate = polarity.ProfileGate("polarity", 4)
    with pytest.raises(BemtrackError, match="needs the current contour"):
        gate(image, edges)
    with pytest.raises(ValueError, match="positive tolerance"):
        polarity.ProfileGate("profile", 4)


def test_profile_gate_object_follows_the_contour():
    image = ring_image()
    edges = detect_edges(image, 20, 60, 1.0, True)
    gate = polarity.ProfileGate("profile", 4, 0.5, edges=lambda im: detect_edges(im, 20, 60, 1.0, True))
    gate.learn(image, circle(21.0))
    kept = gate(image, edges)
    r = np.hypot(*(edges.points - CENTRE).T)
    assert kept[np.abs(r - 20) < 1.5].all() and not kept[np.abs(r - 26) < 1.5].any()


def test_profile_shift_sees_a_contour_that_slid_into_the_pool_or_onto_the_wall():
    image = ring_image()
    first = polarity.band_profiles(image, circle(20.5))
    assert polarity.profile_shift(first, first) == (0.0, 0.0)
    inside, outside = polarity.profile_shift(first, polarity.band_profiles(image, circle(15.0)))
    assert outside > 0.5 and abs(inside) < 0.05            # outside band now pool-bright
    inside, outside = polarity.profile_shift(first, polarity.band_profiles(image, circle(26.0)))
    assert inside < -0.35                                   # inside band now wall-dark


def test_config_kinds_profile_needs_a_threshold():
    base = {"template": {"contour": [[0, 0], [10, 0], [0, 10]]}, "mesh": {"nodes": 6},
            "material": {"E": 1.0, "nu": 0.3}}
    assert parse_config({**base, "classifier": {"kind": "polarity"}}).classifier.kind == "polarity"
    with pytest.raises(ConfigError) as caught:
        parse_config({**base, "classifier": {"kind": "profile"}})
    assert "classifier.threshold: required when classifier.kind is 'profile'" in caught.value.problems[0]
