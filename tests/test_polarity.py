"""Edge polarity / profile / interior gates and the profile-shift failure signal
(core/polarity.py), on a synthetic short-axis slice: a bright pool (r < 20 px) in a dark wall
(20-26 px) in bright fat; and on a dark body on a bright background with a probe and clutter
next to it, as in the synthetic fidelity sets (bemtrack_cli/synth/sequences.py)."""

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
    with pytest.raises(ValueError, match="interior gate needs a positive tolerance"):
        polarity.ProfileGate("interior", 4)


def test_profile_gate_object_follows_the_contour():
    image = ring_image()
    edges = detect_edges(image, 20, 60, 1.0, True)
    gate = polarity.ProfileGate("profile", 4, 0.5, edges=lambda im: detect_edges(im, 20, 60, 1.0, True))
    gate.learn(image, circle(21.0))
    assert gate.bright_inside is True
    kept = gate(image, edges)
    r = np.hypot(*(edges.points - CENTRE).T)
    assert kept[np.abs(r - 20) < 1.5].all() and not kept[np.abs(r - 26) < 1.5].any()


def test_polarity_gate_learns_a_dark_object_from_the_first_frame():
    """The inverted slice: a dark pool in a bright wall. The gate learns from the first frame
    that the inside is the darker side and keeps the pool's edge, whose gradient points out of
    the contour, dropping the wall's outer edge (gradient pointing in)."""
    image = 255.0 - ring_image()
    edges = detect_edges(image, 20, 60, 1.0, True)
    r = np.hypot(*(edges.points - CENTRE).T)
    inner, outer = np.abs(r - 20) < 1.5, np.abs(r - 26) < 1.5
    assert not polarity.interior_is_bright(image, circle(21.0))
    assert polarity.interior_is_bright(ring_image(), circle(21.0))
    gate = polarity.ProfileGate("polarity", 4)
    gate.learn(image, circle(21.0))
    gate.follow(circle(23.0))
    keep = gate(image, edges)
    assert gate.bright_inside is False
    assert keep[inner].all() and not keep[outer].any()
    # the profile learned with the dark side as the inside
    model = polarity.learn_profile(image, edges.points, edges.normals, circle(21.0), 4,
                                   bright_inside=False)
    assert model.contrast == pytest.approx(200 - 60, rel=0.15)
    assert model.inside[-1] == pytest.approx(255 - 200, rel=0.1)


def _bar(a, b, width):
    a, b = np.asarray(a, float), np.asarray(b, float)
    along = (b - a) / np.linalg.norm(b - a)
    side = 0.5 * width * np.array([-along[1], along[0]])
    return np.array([a - side, b - side, b + side, a + side])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_interior_gate_keeps_a_probed_boundary_and_drops_clutter_lying_along_it(seed):
    """A dark disc (grey 60, r = 30 px) on a bright background (200), rendered as the fidelity
    sets are (blur 1 px, noise 3): a bright probe (150) pressed on its right, a thin wire of
    clutter grey (110, 2.5 px) lying along its left side, touching it. The wire's outer edge
    has the body's polarity and orientation, 2-4 px out; its inner side is wire, not body.
    The interior gate (inside samples alone) drops it and keeps the edge against the probe;
    the profile gate (both sides) drops the probe's edge too, whose outside is not background."""
    from bemtrack_cli.synth.sequences import render
    centre, radius = np.array([64.0, 64.0]), 30.0
    t = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    disc = centre + radius * np.column_stack([np.cos(t), np.sin(t)])
    probe = _bar(centre + [radius - 3, 0], centre + [radius + 60, 0], 16)
    wire = _bar(centre + [-radius - 1.2, -25], centre + [-radius - 1.2, 25], 2.5)
    first = render([(disc, 60.0)], (128, 160), noise=3.0, rng=np.random.default_rng(100))
    image = render([(probe, 150.0), (wire, 110.0), (disc, 60.0)], (128, 160), noise=3.0,
                   rng=np.random.default_rng(seed))
    detect = lambda im: detect_edges(im, 20, 60, 1.0, True)  # noqa: E731
    edges = detect(image)
    d = np.hypot(*(edges.points - centre).T) - radius
    angle = np.degrees(np.arctan2(*(edges.points - centre).T[::-1]))
    at_probe = (np.abs(angle) < 12) & (np.abs(d) < 1.5)
    wire_edge = (np.abs(np.abs(angle) - 180) < 25) & (d > 1.5) & (d < 4)
    clean = (np.abs(np.abs(angle) - 90) < 30) & (np.abs(d) < 1)
    assert at_probe.sum() >= 10 and wire_edge.sum() >= 15 and clean.sum() >= 40
    kept = {}
    for kind in ("interior", "profile"):
        gate = polarity.ProfileGate(kind, 5, 0.1, edges=detect)
        gate.learn(first, disc)
        assert gate.bright_inside is False
        kept[kind] = gate(image, edges)
    assert kept["interior"][at_probe].all() and kept["interior"][clean].all()
    assert kept["interior"][wire_edge].mean() <= 0.2
    assert not kept["profile"][at_probe].any()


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
    with pytest.raises(ConfigError) as caught:
        parse_config({**base, "classifier": {"kind": "interior"}})
    assert "classifier.threshold: required when classifier.kind is 'interior'" in caught.value.problems[0]
    gate = parse_config({**base, "classifier": {"kind": "interior", "threshold": 0.1}}).classifier
    assert (gate.kind, gate.threshold) == ("interior", 0.1)
