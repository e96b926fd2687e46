"""Edge polarity and intensity-profile gates learned from the first frame (beyond the paper).

In cardiac MRI the blood pool is bright and the myocardium dark, so the endocardium is an edge
whose bright side faces *into* the template. A few pixels outside lies a second, often stronger
edge — the epicardium against bright fat or the right ventricle's blood — whose bright side
faces *out*. Both run parallel to the template, so the matcher's unsigned orientation gate
(``error.max_angle_deg``) cannot tell them apart, and a contracting cavity can let the template
jump onto the outer edge. Three gates, all labelled by the template itself on the first frame
(no training data, no other slice):

* **polarity** (:func:`polarity_keep`): keep an edge pixel only when its gradient (dark → bright)
  points into the current contour, ``n · n_out < −cos_min`` with ``n_out`` the outward normal of
  the nearest contour point — or out of it for a dark object on a brighter background (the
  synthetic bodies of bemtrack_cli/synth): :class:`ProfileGate` learns which from the first
  frame (:func:`interior_is_bright`);
* **profile** (:func:`profile_keep`): in addition, its inside and outside samples must look
  like the first frame's: :func:`learn_profile` takes the median sample vectors inside and
  outside the template on the first frame (``S+``/``S−``, whichever side is the inside); an
  edge is kept when the RMS difference of its ``[inside, outside]`` from them is below
  ``tolerance`` times the first frame's contrast (``|median inside − median outside|``);
* **interior** (``sides='inside'``): the same with the inside samples alone. The outside of a
  boundary changes along it and over time (background, a probe pressed on it, clutter lying
  behind it), its inside is the object's own; an edge displaced onto clutter next to the
  object (a fibre or wire touching the boundary, whose outer edge merges with the body's under
  the blur) keeps the object's polarity and orientation but has clutter on its inner side.

:class:`ProfileGate` is the stateful edge filter for tracking: the driver tells it the current
contour before each frame (:meth:`ProfileGate.follow`); the first image it filters (the frame
the template was drawn on) teaches it the profiles. Arrays in, arrays out: no file access.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .edge_samples import sample_along_normals
from .errors import BemtrackError
from .geometry import signed_area, vertex_normals

__all__ = ["PROFILE_KINDS", "SIDES", "ProfileModel", "contour_normals", "interior_is_bright",
           "learn_profile", "polarity_keep", "profile_distance", "profile_keep", "ProfileGate",
           "band_profiles", "profile_shift"]

#: classifier kinds this module implements
PROFILE_KINDS = ("polarity", "profile", "interior")
#: which samples the profile gates compare: both sides of the edge, or the inside alone
SIDES = ("both", "inside")


@dataclass(frozen=True)
class ProfileModel:
    """The first frame's edge profile: median inside and outside sample vectors
    ``(n_samples,)`` and their contrast ``|median(inside) − median(outside)|``; the inside is
    the bright side ``S+`` when ``bright_inside``, else the dark side ``S−``."""
    inside: np.ndarray
    outside: np.ndarray
    contrast: float
    step: float = 1.0
    bright_inside: bool = True

    @property
    def n_samples(self) -> int:
        return len(self.inside)

    def sides(self, S_plus: np.ndarray, S_minus: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(inside, outside)`` sample vectors from the bright (``S+``) and dark (``S−``) ones."""
        return (S_plus, S_minus) if self.bright_inside else (S_minus, S_plus)


def contour_normals(contour: np.ndarray) -> np.ndarray:
    """Outward unit normals ``(n, 2)`` of a closed polygon's vertices (either orientation)."""
    contour = np.asarray(contour, dtype=np.float64)
    normals = vertex_normals(contour)
    return normals if signed_area(contour) > 0 else -normals


def interior_is_bright(image: np.ndarray, contour: np.ndarray, n_samples: int = 4,
                       step: float = 1.0) -> bool:
    """Whether the object inside ``contour`` is brighter than its surroundings on ``image``:
    the median of the :func:`band_profiles` inside the contour against the median outside it
    (a bright blood pool in a dark wall: True; a dark body on a bright background: False)."""
    inside, outside = band_profiles(image, contour, n_samples, step)
    return bool(np.median(inside) >= np.median(outside))


def learn_profile(image: np.ndarray, points: np.ndarray, normals: np.ndarray, contour: np.ndarray,
                  n_samples: int, step: float = 1.0, reach: float = 3.0,
                  bright_inside: bool = True) -> ProfileModel:
    """Median inside/outside sample vectors of the template's own edges on ``image``.

    The template labels the frame it was drawn on: the edge pixels (``points``, unit gradient
    ``normals``) within ``reach`` px of ``contour`` that pass :func:`polarity_keep` are its
    boundary; ``inside`` and ``outside`` are the medians over them of the samples on the
    contour's inner and outer side (the same sampling as :func:`profile_distance`): ``S+`` and
    ``S−`` for a ``bright_inside`` object, ``S−`` and ``S+`` for a dark one. Raises
    :class:`BemtrackError` when there are none or the inside is not brighter (darker)."""
    from .geometry import distance_to_polygon
    points = np.asarray(points, dtype=np.float64)
    contour = np.asarray(contour, dtype=np.float64)
    shade = "bright" if bright_inside else "dark"
    near = distance_to_polygon(points, contour) <= reach if len(points) else np.zeros(0, bool)
    near[near] = polarity_keep(points[near], normals[near], contour, bright_inside=bright_inside)
    if not near.any():
        raise BemtrackError(f"classifier.kind profile: no edge with a {shade} inside within "
                            f"{reach:g} px of the template on the first frame; the gate learns the "
                            "profile from those (check edges.low/high and the template's position)")
    S_plus, S_minus = sample_along_normals(image, points[near], normals[near], n_samples, step)
    S_in, S_out = (S_plus, S_minus) if bright_inside else (S_minus, S_plus)
    inside = np.median(S_in.astype(np.float64), axis=0)
    outside = np.median(S_out.astype(np.float64), axis=0)
    contrast = float(np.median(inside) - np.median(outside)) * (1.0 if bright_inside else -1.0)
    if not contrast > 0:
        raise BemtrackError(f"classifier.kind polarity/profile: the first frame is not "
                            f"{'brighter' if bright_inside else 'darker'} inside the template than "
                            f"outside it (median {np.median(inside):.4g} inside, "
                            f"{np.median(outside):.4g} outside); these gates need an interior "
                            "that differs from its surroundings")
    return ProfileModel(inside, outside, contrast, step, bright_inside)


def polarity_keep(points: np.ndarray, normals: np.ndarray, contour: np.ndarray,
                  min_cos: float = 0.0, reach: float | None = None,
                  bright_inside: bool = True) -> np.ndarray:
    """Keep (bool ``(n,)``) the edge pixels whose gradient points into ``contour`` (out of it
    when not ``bright_inside``: a dark object).

    ``normals`` are the edges' unit gradient directions (dark → bright); a pixel is kept when
    ``normals · n_out < −min_cos`` (``> min_cos`` for a dark object) for the outward normal
    ``n_out`` of the nearest contour vertex (``min_cos = 0``: anything pointing the right way
    at all). With ``reach`` pixels outside the contour's bounding box grown by ``reach`` px are
    dropped unjudged (tracking only looks near the contour, and judging far edges would cost a
    nearest-vertex query each)."""
    points = np.asarray(points, dtype=np.float64)
    contour = np.asarray(contour, dtype=np.float64)
    keep = np.zeros(len(points), dtype=bool)
    judged = np.ones(len(points), dtype=bool) if reach is None else np.all(
        (points >= contour.min(axis=0) - reach) & (points <= contour.max(axis=0) + reach), axis=1)
    if judged.any():
        _, nearest = cKDTree(contour).query(points[judged])
        outward = contour_normals(contour)[nearest]
        normals = np.asarray(normals, dtype=np.float64)[judged]
        facing = np.einsum("ij,ij->i", normals, outward)
        keep[judged] = (facing < -min_cos) if bright_inside else (facing > min_cos)
    return keep


def profile_distance(image: np.ndarray, points: np.ndarray, normals: np.ndarray,
                     model: ProfileModel, sides: str = "both") -> np.ndarray:
    """RMS difference ``(n,)`` of each edge pixel's ``[inside, outside]`` samples from the
    model's (``sides='inside'``: of its inside samples alone), in units of the model's contrast."""
    if sides not in SIDES:
        raise ValueError(f"sides must be one of {', '.join(SIDES)}, got {sides!r}")
    S_plus, S_minus = sample_along_normals(image, points, normals, model.n_samples, model.step)
    S_in, S_out = model.sides(S_plus, S_minus)
    diff = S_in - model.inside if sides == "inside" else np.concatenate(
        [S_in - model.inside, S_out - model.outside], axis=1)
    return np.sqrt(np.mean(np.square(diff, dtype=np.float64), axis=1)) / model.contrast


def profile_keep(image: np.ndarray, points: np.ndarray, normals: np.ndarray, contour: np.ndarray,
                 model: ProfileModel, tolerance: float, min_cos: float = 0.0,
                 reach: float | None = None, sides: str = "both") -> np.ndarray:
    """:func:`polarity_keep` (the model's polarity) and a profile within ``tolerance``
    (:func:`profile_distance` over ``sides``)."""
    keep = polarity_keep(points, normals, contour, min_cos, reach, model.bright_inside)
    if keep.any():
        keep[keep] = profile_distance(image, points[keep], normals[keep], model, sides) < tolerance
    return keep


class ProfileGate:
    """Edge filter ``(image, edges) -> keep`` for tracking with the polarity, profile or
    interior gate.

    ``follow(contour)`` before each frame sets the contour the polarity refers to (the current
    solution); the first image filtered teaches, against the contour followed then (which must
    be the template on the frame it was drawn on), whether the object is brighter or darker
    than its surroundings (:func:`interior_is_bright`) and, for ``kind='profile'``/``'interior'``,
    the profile (``'interior'`` compares the inside samples only)."""

    image_coordinates = True   # compares edges with a contour in image px: give it the whole frame

    def __init__(self, kind: str, n_samples: int, tolerance: float | None = None,
                 min_cos: float = 0.0, step: float = 1.0, edges=None, reach: float | None = 15.0):
        if kind not in PROFILE_KINDS:
            raise ValueError(f"kind must be one of {', '.join(PROFILE_KINDS)}, got {kind!r}")
        if kind != "polarity" and not (tolerance and tolerance > 0):
            raise ValueError(f"the {kind} gate needs a positive tolerance")
        self.kind, self.n_samples, self.tolerance = kind, n_samples, tolerance
        self.min_cos, self.step, self.reach = min_cos, step, reach
        # edges(image) -> EdgeMap on the first frame (the tracker's own detector settings)
        self.edges = edges
        self.contour: np.ndarray | None = None
        self.model: ProfileModel | None = None
        self.bright_inside: bool | None = None    # learned on the first frame

    def follow(self, contour: np.ndarray) -> None:
        """The contour of the current solution (image coordinates), before the next frame."""
        self.contour = np.array(contour, dtype=np.float64)

    @property
    def sides(self) -> str:
        return "inside" if self.kind == "interior" else "both"

    def learn(self, image: np.ndarray, contour: np.ndarray) -> None:
        """Learn the polarity (and the profile, ``kind='profile'``/``'interior'``) from the frame
        the template was drawn on and follow that contour."""
        self.follow(contour)
        self.bright_inside = interior_is_bright(image, self.contour, self.n_samples, self.step)
        if self.kind != "polarity":
            edges = self.edges(image)
            self.model = learn_profile(image, edges.points, edges.normals, self.contour,
                                       self.n_samples, self.step, bright_inside=self.bright_inside)

    def __call__(self, image: np.ndarray, edges) -> np.ndarray:
        if self.contour is None:
            raise BemtrackError("the polarity/profile edge filter needs the current contour "
                                "(call follow(contour) before filtering)")
        if self.bright_inside is None:
            self.bright_inside = interior_is_bright(image, self.contour, self.n_samples, self.step)
        if self.kind == "polarity":
            return polarity_keep(edges.points, edges.normals, self.contour, self.min_cos, self.reach,
                                 self.bright_inside)
        if self.model is None:
            self.model = learn_profile(image, edges.points, edges.normals, self.contour,
                                       self.n_samples, self.step, bright_inside=self.bright_inside)
        return profile_keep(image, edges.points, edges.normals, self.contour, self.model,
                            self.tolerance, self.min_cos, self.reach, self.sides)


# --- failure detection: does the tracked contour still look like the first frame's? -------------

def band_profiles(image: np.ndarray, contour: np.ndarray, n_samples: int = 4, step: float = 1.0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Mean intensity ``(n,)`` over ``n_samples`` samples inside and outside each vertex of a
    closed contour, along its outward normals: ``(inside, outside)``."""
    contour = np.asarray(contour, dtype=np.float64)
    S_out, S_in = sample_along_normals(image, contour, contour_normals(contour), n_samples, step)
    return S_in.mean(axis=1, dtype=np.float64), S_out.mean(axis=1, dtype=np.float64)


def profile_shift(first: tuple[np.ndarray, np.ndarray], current: tuple[np.ndarray, np.ndarray]
                  ) -> tuple[float, float]:
    """How the bands around a tracked contour changed since the first frame, point by point
    (the same material points), in units of the first frame's contrast: ``(inside, outside)``
    = median change of the inside and of the outside band.

    A contour that stays on the endocardium keeps a bright inside and a dark outside (shifts
    near 0). One that slid into the pool gets a brighter outside (``outside`` > 0); one that
    jumped outwards onto the epicardium gets a darker inside (``inside`` < 0)."""
    (in0, out0), (in1, out1) = first, current
    contrast = float(np.median(in0) - np.median(out0))
    if not contrast > 0:
        return float("nan"), float("nan")
    return float(np.median(in1 - in0) / contrast), float(np.median(out1 - out0) / contrast)
