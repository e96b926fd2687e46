"""Edge polarity and intensity-profile gates learned from the first frame (beyond the paper).

In cardiac MRI the blood pool is bright and the myocardium dark, so the endocardium is an edge
whose bright side faces *into* the template. A few pixels outside lies a second, often stronger
edge — the epicardium against bright fat or the right ventricle's blood — whose bright side
faces *out*. Both run parallel to the template, so the matcher's unsigned orientation gate
(``error.max_angle_deg``) cannot tell them apart, and a contracting cavity can let the template
jump onto the outer edge. Two gates, both labelled by the template itself on the first frame
(no training data, no other slice):

* **polarity** (:func:`polarity_keep`): keep an edge pixel only when its gradient (dark → bright)
  points into the current contour, ``n · n_out < −cos_min`` with ``n_out`` the outward normal of
  the nearest contour point;
* **profile** (:func:`profile_keep`): in addition, its bright-side and dark-side samples must look
  like the first frame's: :func:`learn_profile` takes the median sample vectors inside and
  outside the template on the first frame (``S+`` = the pool side, ``S−`` = the wall side);
  an edge is kept when the RMS difference of its ``[S+, S−]`` from them is below ``tolerance``
  times the first frame's contrast (median ``S+`` − median ``S−``).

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

__all__ = ["PROFILE_KINDS", "ProfileModel", "contour_normals", "learn_profile", "polarity_keep",
           "profile_distance", "profile_keep", "ProfileGate", "band_profiles", "profile_shift"]

#: classifier kinds this module implements
PROFILE_KINDS = ("polarity", "profile")


@dataclass(frozen=True)
class ProfileModel:
    """The first frame's edge profile: median bright-side (inside) and dark-side (outside)
    sample vectors ``(n_samples,)`` and their contrast ``median(inside) − median(outside)``."""
    inside: np.ndarray
    outside: np.ndarray
    contrast: float
    step: float = 1.0

    @property
    def n_samples(self) -> int:
        return len(self.inside)


def contour_normals(contour: np.ndarray) -> np.ndarray:
    """Outward unit normals ``(n, 2)`` of a closed polygon's vertices (either orientation)."""
    contour = np.asarray(contour, dtype=np.float64)
    normals = vertex_normals(contour)
    return normals if signed_area(contour) > 0 else -normals


def learn_profile(image: np.ndarray, points: np.ndarray, normals: np.ndarray, contour: np.ndarray,
                  n_samples: int, step: float = 1.0, reach: float = 3.0) -> ProfileModel:
    """Median bright-side/dark-side sample vectors of the template's own edges on ``image``.

    The template labels the frame it was drawn on: the edge pixels (``points``, unit gradient
    ``normals``) within ``reach`` px of ``contour`` that pass :func:`polarity_keep` are its
    boundary; ``inside = median S+`` and ``outside = median S−`` over them (the same sampling as
    :func:`profile_distance`). Raises :class:`BemtrackError` when there are none or the inside
    is not brighter (the gate assumes a bright interior such as the blood pool)."""
    from .geometry import distance_to_polygon
    points = np.asarray(points, dtype=np.float64)
    contour = np.asarray(contour, dtype=np.float64)
    near = distance_to_polygon(points, contour) <= reach if len(points) else np.zeros(0, bool)
    near[near] = polarity_keep(points[near], normals[near], contour)
    if not near.any():
        raise BemtrackError("classifier.kind profile: no edge with a bright inside within "
                            f"{reach:g} px of the template on the first frame; the gate learns the "
                            "profile from those (check edges.low/high and the template's position)")
    S_plus, S_minus = sample_along_normals(image, points[near], normals[near], n_samples, step)
    inside = np.median(S_plus.astype(np.float64), axis=0)
    outside = np.median(S_minus.astype(np.float64), axis=0)
    contrast = float(np.median(inside) - np.median(outside))
    if not contrast > 0:
        raise BemtrackError(f"classifier.kind polarity/profile: the first frame is not brighter "
                            f"inside the template than outside it (median {np.median(inside):.4g} "
                            f"inside, {np.median(outside):.4g} outside); these gates need a bright "
                            "interior (e.g. the blood pool)")
    return ProfileModel(inside, outside, contrast, step)


def polarity_keep(points: np.ndarray, normals: np.ndarray, contour: np.ndarray,
                  min_cos: float = 0.0, reach: float | None = None) -> np.ndarray:
    """Keep (bool ``(n,)``) the edge pixels whose gradient points into ``contour``.

    ``normals`` are the edges' unit gradient directions (dark → bright); a pixel is kept when
    ``normals · n_out < −min_cos`` for the outward normal ``n_out`` of the nearest contour vertex
    (``min_cos = 0``: anything pointing inwards at all). With ``reach`` pixels outside the
    contour's bounding box grown by ``reach`` px are dropped unjudged (tracking only looks near
    the contour, and judging far edges would cost a nearest-vertex query each)."""
    points = np.asarray(points, dtype=np.float64)
    contour = np.asarray(contour, dtype=np.float64)
    keep = np.zeros(len(points), dtype=bool)
    judged = np.ones(len(points), dtype=bool) if reach is None else np.all(
        (points >= contour.min(axis=0) - reach) & (points <= contour.max(axis=0) + reach), axis=1)
    if judged.any():
        _, nearest = cKDTree(contour).query(points[judged])
        outward = contour_normals(contour)[nearest]
        normals = np.asarray(normals, dtype=np.float64)[judged]
        keep[judged] = np.einsum("ij,ij->i", normals, outward) < -min_cos
    return keep


def profile_distance(image: np.ndarray, points: np.ndarray, normals: np.ndarray,
                     model: ProfileModel) -> np.ndarray:
    """RMS difference ``(n,)`` of each edge pixel's ``[S+, S−]`` from the model's
    ``[inside, outside]``, in units of the model's contrast."""
    S_plus, S_minus = sample_along_normals(image, points, normals, model.n_samples, model.step)
    diff = np.concatenate([S_plus - model.inside, S_minus - model.outside], axis=1)
    return np.sqrt(np.mean(np.square(diff, dtype=np.float64), axis=1)) / model.contrast


def profile_keep(image: np.ndarray, points: np.ndarray, normals: np.ndarray, contour: np.ndarray,
                 model: ProfileModel, tolerance: float, min_cos: float = 0.0,
                 reach: float | None = None) -> np.ndarray:
    """:func:`polarity_keep` and a profile within ``tolerance`` (:func:`profile_distance`)."""
    keep = polarity_keep(points, normals, contour, min_cos, reach)
    if keep.any():
        keep[keep] = profile_distance(image, points[keep], normals[keep], model) < tolerance
    return keep


class ProfileGate:
    """Edge filter ``(image, edges) -> keep`` for tracking with the polarity or profile gate.

    ``follow(contour)`` before each frame sets the contour the polarity refers to (the current
    solution); the first image filtered teaches the profile (``kind='profile'``) against the
    contour followed then, which must be the template on the frame it was drawn on."""

    image_coordinates = True   # compares edges with a contour in image px: give it the whole frame

    def __init__(self, kind: str, n_samples: int, tolerance: float | None = None,
                 min_cos: float = 0.0, step: float = 1.0, edges=None, reach: float | None = 15.0):
        if kind not in PROFILE_KINDS:
            raise ValueError(f"kind must be one of {', '.join(PROFILE_KINDS)}, got {kind!r}")
        if kind == "profile" and not (tolerance and tolerance > 0):
            raise ValueError("the profile gate needs a positive tolerance")
        self.kind, self.n_samples, self.tolerance = kind, n_samples, tolerance
        self.min_cos, self.step, self.reach = min_cos, step, reach
        # edges(image) -> EdgeMap on the first frame (the tracker's own detector settings)
        self.edges = edges
        self.contour: np.ndarray | None = None
        self.model: ProfileModel | None = None

    def follow(self, contour: np.ndarray) -> None:
        """The contour of the current solution (image coordinates), before the next frame."""
        self.contour = np.array(contour, dtype=np.float64)

    def learn(self, image: np.ndarray, contour: np.ndarray) -> None:
        """Learn the profile from the frame the template was drawn on (``kind='profile'``) and
        follow that contour."""
        self.follow(contour)
        if self.kind == "profile":
            edges = self.edges(image)
            self.model = learn_profile(image, edges.points, edges.normals, self.contour,
                                       self.n_samples, self.step)

    def __call__(self, image: np.ndarray, edges) -> np.ndarray:
        if self.contour is None:
            raise BemtrackError("the polarity/profile edge filter needs the current contour "
                                "(call follow(contour) before filtering)")
        if self.kind == "polarity":
            return polarity_keep(edges.points, edges.normals, self.contour, self.min_cos, self.reach)
        if self.model is None:
            self.model = learn_profile(image, edges.points, edges.normals, self.contour,
                                       self.n_samples, self.step)
        return profile_keep(image, edges.points, edges.normals, self.contour, self.model,
                            self.tolerance, self.min_cos, self.reach)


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
