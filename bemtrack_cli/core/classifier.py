"""Edge classifiers that reject spurious Canny edges (Greminger & Nelson 2008, Sect. 6.2).

Each edge pixel has two edge-normal sample vectors (see :mod:`.edge_samples`): ``S+`` on the
gradient side (lighter) and ``S-`` on the other side. A classifier keeps the pixel when either
vector looks like the interior of the tracked object:

* ``intensity`` (Eq. 37): keep when ``‖S+ − C‖ < H`` or ``‖S− − C‖ < H``, with the interior
  intensity ``C`` and threshold ``H``.
* ``nn`` (Eq. 38): keep when ``NN(S+) > 0.5`` or ``NN(S−) > 0.5`` for a one-hidden-layer
  logistic network. Tracking evaluates the network in plain numpy (:func:`mlp_predict`);
  only training (:func:`train_mlp`) needs scikit-learn.

Network input layouts (stored in :class:`MlpWeights.layout`):

* ``"side"`` — the paper's literal form: the input is the judged side's vector alone
  (``k = n_samples``).
* ``"pair"`` — the judged side's vector followed by the opposite side's vector
  (``k = 2·n_samples``); Eq. 38 becomes ``NN([S+, S−]) > 0.5 or NN([S−, S+]) > 0.5``. This lets
  the network tell the object's interior from a look-alike region that sits on a different
  background (same interior, different pair of sides), which one side alone cannot. It is the
  default of :func:`train_mlp` / :func:`training_pairs`.

Training pairs come from a known solution (the tracked boundary on a training frame): an edge
pixel within ``on_tol`` px of that boundary contributes its inward vector as a positive and its
outward vector as a negative; every other edge pixel contributes both vectors as negatives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .edge_samples import gradient_normals, sample_along_normals
from .errors import ArtifactError, BemtrackError
from .geometry import distance_to_polygon, points_in_polygon

__all__ = [
    "CLASSIFIER_KINDS", "LAYOUTS", "MlpWeights",
    "intensity_keep", "mlp_predict", "nn_keep", "classify_edges",
    "weights_to_arrays", "weights_from_arrays", "check_samples",
    "training_pairs", "train_mlp", "weights_from_sklearn",
]

CLASSIFIER_KINDS = ("none", "intensity", "nn")
LAYOUTS = ("side", "pair")

# Standard deviations below this are treated as 1 so a constant input column cannot divide by 0.
_MIN_SCALE = 1e-6


# --------------------------------------------------------------------------------------------
# Intensity classifier (Eq. 37)
# --------------------------------------------------------------------------------------------

def intensity_keep(S_plus: np.ndarray, S_minus: np.ndarray, C: float, H: float) -> np.ndarray:
    """Eq. 37: keep a pixel when ``‖S+ − C‖ < H`` or ``‖S− − C‖ < H`` (strict; ``= H`` is rejected).

    The norm is the Euclidean norm over the whole sample vector, so for a region that differs
    from ``C`` by ``d`` in every sample the distance is ``d·sqrt(n_samples)``: ``H`` scales with
    ``sqrt(n_samples)`` (``H = 15·sqrt(5) ≈ 33.5`` allows a 15-level mean deviation at 5 samples).
    Returns a bool ``(n,)`` mask.
    """
    S_plus = np.asarray(S_plus, dtype=np.float64)
    S_minus = np.asarray(S_minus, dtype=np.float64)
    d_plus = np.linalg.norm(S_plus - C, axis=1)
    d_minus = np.linalg.norm(S_minus - C, axis=1)
    return (d_plus < H) | (d_minus < H)


# --------------------------------------------------------------------------------------------
# Neural-network classifier (Eq. 38): weights, inference, storage
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MlpWeights:
    """A trained one-hidden-layer network, enough to run it with numpy alone.

    ``hidden = sigmoid(((X − mean) / scale) @ W1 + b1)``, ``p = sigmoid(hidden @ W2 + b2)``.
    ``W1`` is ``(k, hidden)``, ``b1`` ``(hidden,)``, ``W2`` ``(hidden, 1)``, ``b2`` ``(1,)``,
    ``mean``/``scale`` ``(k,)``; ``k = n_samples`` for layout ``"side"`` and ``2·n_samples`` for
    ``"pair"``. ``activation`` is always ``"logistic"`` (the only one :func:`mlp_predict` runs).
    """

    W1: np.ndarray
    b1: np.ndarray
    W2: np.ndarray
    b2: np.ndarray
    mean: np.ndarray
    scale: np.ndarray
    n_samples: int
    hidden: int
    activation: str = "logistic"
    layout: str = "pair"

    @property
    def n_inputs(self) -> int:
        return self.n_samples * (2 if self.layout == "pair" else 1)


def _sigmoid(z: np.ndarray) -> np.ndarray:
    # tanh form: the same logistic function without overflow warnings for large |z|.
    return 0.5 * (1.0 + np.tanh(0.5 * z))


def mlp_predict(weights: MlpWeights, X: np.ndarray) -> np.ndarray:
    """Network output probabilities ``(n,)`` (float64) for input rows ``X`` ``(n, k)``.

    Equals scikit-learn's ``MLPClassifier.predict_proba(X_standardised)[:, 1]`` for the model
    the weights were copied from.
    """
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != weights.W1.shape[0]:
        raise ValueError(f"X must be (n, {weights.W1.shape[0]}) for this network, got {X.shape}")
    hidden = _sigmoid(((X - weights.mean) / weights.scale) @ weights.W1 + weights.b1)
    return _sigmoid(hidden @ weights.W2 + weights.b2)[:, 0]


def _folded_first_layer(weights: MlpWeights) -> tuple[np.ndarray, np.ndarray]:
    """``W1``, ``b1`` with the standardisation folded in, so inference skips a pass over X."""
    W1 = weights.W1 / weights.scale[:, None]
    b1 = weights.b1 - (weights.mean / weights.scale) @ weights.W1
    return W1.astype(np.float32), b1.astype(np.float32)


def nn_keep(weights: MlpWeights, S_plus: np.ndarray, S_minus: np.ndarray) -> np.ndarray:
    """Eq. 38: keep a pixel when ``NN(S+) > 0.5`` or ``NN(S−) > 0.5`` (bool ``(n,)``).

    For layout ``"pair"`` the network sees ``[S+, S−]`` and ``[S−, S+]``. Runs in float32 and
    compares the output logit with 0 (``sigmoid(z) > 0.5 ⇔ z > 0``), which is the hot path of
    tracking; use :func:`mlp_predict` for probabilities.
    """
    S_plus = np.asarray(S_plus, dtype=np.float32)
    S_minus = np.asarray(S_minus, dtype=np.float32)
    K = weights.n_samples
    if S_plus.shape != S_minus.shape or S_plus.ndim != 2 or S_plus.shape[1] != K:
        raise ValueError(f"S_plus and S_minus must both be (n, {K}) for this network, "
                         f"got {S_plus.shape} and {S_minus.shape}")
    W1, b1 = _folded_first_layer(weights)
    W2 = weights.W2.astype(np.float32)
    b2 = np.float32(weights.b2[0])
    if weights.layout == "pair":
        # Split W1 into the judged-side and the opposite-side halves instead of concatenating.
        W_side, W_other = W1[:K], W1[K:]
        z_plus = S_plus @ W_side + S_minus @ W_other + b1
        z_minus = S_minus @ W_side + S_plus @ W_other + b1
    else:
        z_plus = S_plus @ W1 + b1
        z_minus = S_minus @ W1 + b1
    logit_plus = (_sigmoid(z_plus) @ W2)[:, 0] + b2
    logit_minus = (_sigmoid(z_minus) @ W2)[:, 0] + b2
    return (logit_plus > 0) | (logit_minus > 0)


_ARRAY_FIELDS = ("W1", "b1", "W2", "b2", "mean", "scale")


def weights_to_arrays(weights: MlpWeights) -> dict[str, np.ndarray]:
    """Plain arrays (no objects, loadable with ``allow_pickle=False``) for ``np.savez``.

    Keys: ``W1 b1 W2 b2 mean scale`` (float64), ``n_samples hidden`` (int64 scalars),
    ``activation layout`` (unicode scalars).
    """
    arrays = {name: np.asarray(getattr(weights, name), dtype=np.float64) for name in _ARRAY_FIELDS}
    arrays["n_samples"] = np.asarray(weights.n_samples, dtype=np.int64)
    arrays["hidden"] = np.asarray(weights.hidden, dtype=np.int64)
    arrays["activation"] = np.asarray(weights.activation, dtype=np.str_)
    arrays["layout"] = np.asarray(weights.layout, dtype=np.str_)
    return arrays


def weights_from_arrays(arrays) -> MlpWeights:
    """Rebuild :class:`MlpWeights` from :func:`weights_to_arrays` output (or an ``NpzFile``).

    Checks every key, shape and value; raises ``ValueError`` naming what is missing or
    inconsistent. Arrays from a file saved before ``layout`` existed are read as ``"side"``.
    """
    required = _ARRAY_FIELDS + ("n_samples", "hidden")
    missing = [key for key in required if key not in arrays]
    if missing:
        raise ValueError(f"classifier arrays are missing {', '.join(missing)} "
                         f"(need {', '.join(required)})")
    try:
        n_samples = int(np.asarray(arrays["n_samples"]).item())
        hidden = int(np.asarray(arrays["hidden"]).item())
        activation = str(np.asarray(arrays["activation"]).item()) if "activation" in arrays else "logistic"
        layout = str(np.asarray(arrays["layout"]).item()) if "layout" in arrays else "side"
    except (ValueError, TypeError) as exc:
        raise ValueError(f"classifier arrays: n_samples, hidden, activation and layout must be "
                         f"scalars ({exc})") from None
    if activation != "logistic":
        raise ValueError(f"classifier activation {activation!r} is not supported (only 'logistic')")
    if layout not in LAYOUTS:
        raise ValueError(f"classifier layout {layout!r} is not one of {', '.join(LAYOUTS)}")
    if n_samples < 1 or hidden < 1:
        raise ValueError(f"classifier n_samples and hidden must be >= 1, got {n_samples} and {hidden}")

    k = n_samples * (2 if layout == "pair" else 1)
    expected = {"W1": (k, hidden), "b1": (hidden,), "W2": (hidden, 1), "b2": (1,),
                "mean": (k,), "scale": (k,)}
    values = {}
    problems = []
    for name, shape in expected.items():
        value = np.asarray(arrays[name])
        if value.shape != shape:
            problems.append(f"{name} has shape {value.shape}, expected {shape}")
        elif not np.issubdtype(value.dtype, np.number):
            problems.append(f"{name} has dtype {value.dtype}, expected numbers")
        elif not np.all(np.isfinite(value)):
            problems.append(f"{name} has non-finite values")
        else:
            values[name] = value.astype(np.float64)
    if not problems and np.any(values["scale"] <= 0):
        problems.append("scale must be positive")
    if problems:
        raise ValueError(f"classifier arrays do not fit n_samples={n_samples}, hidden={hidden}, "
                         f"layout={layout!r}: " + "; ".join(problems))
    return MlpWeights(n_samples=n_samples, hidden=hidden, activation=activation, layout=layout,
                      **values)


def check_samples(weights: MlpWeights, n_samples: int) -> None:
    """Raise :class:`ArtifactError` when the network was trained for another sample count."""
    if weights.n_samples != n_samples:
        K = weights.n_samples
        raise ArtifactError(
            f"classifier was trained with {K} samples per side, config asks for {n_samples}; "
            f"retrain with `bemtrack train-classifier` or set classifier.samples: {K}")


# --------------------------------------------------------------------------------------------
# Dispatch
# --------------------------------------------------------------------------------------------

def classify_edges(kind: str, image: np.ndarray, pixels_xy: np.ndarray, normals: np.ndarray | None,
                   *, n_samples: int, C: float | None = None, H: float | None = None,
                   weights: MlpWeights | None = None, step: float = 1.0) -> np.ndarray:
    """Keep mask ``(n,)`` for the edge pixels under classifier ``kind``.

    ``kind`` is ``"none"`` (keep all), ``"intensity"`` (needs ``C`` and ``H``) or ``"nn"``
    (needs ``weights``; their ``n_samples`` must match). ``normals`` may be ``None`` to compute
    them with :func:`gradient_normals` (sigma 1). Pixels are sampled at their given positions.
    """
    pixels_xy = np.asarray(pixels_xy, dtype=np.float64)
    if kind == "none":
        return np.ones(len(pixels_xy), dtype=bool)
    if kind not in CLASSIFIER_KINDS:
        raise ValueError(f"classifier kind {kind!r} is not one of {', '.join(CLASSIFIER_KINDS)}")
    if kind == "intensity" and (C is None or H is None):
        raise ValueError("the intensity classifier needs C (classifier.intensity) and "
                         "H (classifier.threshold)")
    if kind == "nn":
        if weights is None:
            raise ValueError("the nn classifier needs trained weights (classifier.model)")
        check_samples(weights, n_samples)
    if normals is None:
        normals, _ = gradient_normals(image, pixels_xy)
    S_plus, S_minus = sample_along_normals(image, pixels_xy, normals, n_samples, step)
    if kind == "intensity":
        return intensity_keep(S_plus, S_minus, C, H)
    return nn_keep(weights, S_plus, S_minus)


# --------------------------------------------------------------------------------------------
# Geometry helpers for labelling (vectorised, chunked over points)
# --------------------------------------------------------------------------------------------

# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------

def _layout_rows(S_side: np.ndarray, S_other: np.ndarray, layout: str) -> np.ndarray:
    """Network input rows judging ``S_side`` (with ``S_other`` as context for ``"pair"``)."""
    if layout == "pair":
        return np.concatenate([S_side, S_other], axis=1)
    return S_side


def training_pairs(image: np.ndarray, pixels_xy: np.ndarray, normals: np.ndarray,
                   boundary_xy: np.ndarray, n_samples: int, on_tol: float = 1.5, *,
                   layout: str = "pair", step: float = 1.0
                   ) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Training pairs ``(X, y, counts)`` from one frame with a known object boundary.

    ``boundary_xy`` is the object's closed boundary polygon in image coordinates (e.g. the
    tracked deformed template). Edge pixels within ``on_tol`` px of it are on-object: the side
    whose point ``p ± 2n`` lies inside the polygon gives a positive (``y = 1``), the other side a
    negative. On-object pixels where both or neither of ``p ± 2n`` are inside (thin parts,
    sharp corners) are left out and counted as ``ambiguous``. Every other edge pixel gives two
    negatives. ``X`` is ``(N, k)`` float64 in the given ``layout``; ``y`` is ``(N,)`` int.
    ``counts = dict(positives=, negatives=, ambiguous=)``.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout {layout!r} is not one of {', '.join(LAYOUTS)}")
    points = np.asarray(pixels_xy, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    S_plus, S_minus = sample_along_normals(image, points, normals, n_samples, step)
    S_plus = S_plus.astype(np.float64)
    S_minus = S_minus.astype(np.float64)

    on_object = distance_to_polygon(points, boundary_xy) <= on_tol
    plus_inside = points_in_polygon(points + 2.0 * normals, boundary_xy)
    minus_inside = points_in_polygon(points - 2.0 * normals, boundary_xy)
    decided = plus_inside != minus_inside
    inward_plus = on_object & decided & plus_inside
    inward_minus = on_object & decided & minus_inside
    off_object = ~on_object

    positives = [_layout_rows(S_plus[inward_plus], S_minus[inward_plus], layout),
                 _layout_rows(S_minus[inward_minus], S_plus[inward_minus], layout)]
    negatives = [_layout_rows(S_minus[inward_plus], S_plus[inward_plus], layout),
                 _layout_rows(S_plus[inward_minus], S_minus[inward_minus], layout),
                 _layout_rows(S_plus[off_object], S_minus[off_object], layout),
                 _layout_rows(S_minus[off_object], S_plus[off_object], layout)]
    X_pos = np.concatenate(positives, axis=0)
    X_neg = np.concatenate(negatives, axis=0)
    X = np.concatenate([X_pos, X_neg], axis=0)
    y = np.concatenate([np.ones(len(X_pos), dtype=np.int64), np.zeros(len(X_neg), dtype=np.int64)])
    counts = dict(positives=int(len(X_pos)), negatives=int(len(X_neg)),
                  ambiguous=int(np.count_nonzero(on_object & ~decided)))
    return X, y, counts


def _binary_report(y_true: np.ndarray, y_pred: np.ndarray) -> dict[str, float]:
    tp = int(np.count_nonzero((y_pred == 1) & (y_true == 1)))
    fp = int(np.count_nonzero((y_pred == 1) & (y_true == 0)))
    fn = int(np.count_nonzero((y_pred == 0) & (y_true == 1)))
    return dict(accuracy=float(np.mean(y_pred == y_true)) if len(y_true) else float("nan"),
                precision=tp / (tp + fp) if tp + fp else 0.0,
                recall=tp / (tp + fn) if tp + fn else 0.0)


def _stratified_split(y: np.ndarray, holdout: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded stratified split into (train, test) index arrays; ``holdout`` of each class tested."""
    rng = np.random.default_rng(seed)
    train, test = [], []
    for label in np.unique(y):
        members = rng.permutation(np.flatnonzero(y == label))
        n_test = int(round(holdout * len(members)))
        test.append(members[:n_test])
        train.append(members[n_test:])
    return np.sort(np.concatenate(train)), np.sort(np.concatenate(test))


def weights_from_sklearn(model, mean: np.ndarray, scale: np.ndarray, *, layout: str = "pair"
                         ) -> MlpWeights:
    """Copy a fitted one-hidden-layer logistic ``MLPClassifier`` into :class:`MlpWeights`.

    ``model`` must have been fitted on ``(X − mean) / scale``.
    """
    if getattr(model, "activation", None) != "logistic" or len(model.coefs_) != 2:
        raise ValueError("only a one-hidden-layer MLPClassifier with activation='logistic' "
                         "can be copied")
    n_inputs, hidden = model.coefs_[0].shape
    n_samples = n_inputs // 2 if layout == "pair" else n_inputs
    return weights_from_arrays(dict(
        W1=model.coefs_[0], b1=model.intercepts_[0], W2=model.coefs_[1], b2=model.intercepts_[1],
        mean=np.asarray(mean, dtype=np.float64), scale=np.asarray(scale, dtype=np.float64),
        n_samples=n_samples, hidden=hidden, activation="logistic", layout=layout))


def train_mlp(X: np.ndarray, y: np.ndarray, hidden: int = 10, seed: int = 0, holdout: float = 0.2,
              *, layout: str = "pair", alpha: float = 1e-2, balance: bool = True,
              max_iter: int = 500) -> tuple[MlpWeights, dict]:
    """Train the edge network on ``training_pairs`` output; returns ``(weights, report)``.

    Inputs are standardised (mean/scale stored in the weights); the network is scikit-learn's
    ``MLPClassifier(hidden_layer_sizes=(hidden,), activation='logistic', solver='lbfgs')``,
    deterministic for a given ``seed``. A stratified, seeded ``holdout`` fraction is kept out of
    training; ``report`` gives ``positives``, ``negatives`` (of all ``X``), and ``accuracy``,
    ``precision``, ``recall`` on that held-out part (on the training data when ``holdout=0``,
    flagged by ``evaluated_on``). ``layout`` must match how ``X`` was built.

    ``balance`` weights the two classes equally (a cluttered frame has ~10 negatives per positive,
    and an unweighted fit then drops object edges first); ``alpha`` is the L2 penalty, which at
    1e-2 generalises from two training frames noticeably better than sklearn's 1e-4.
    """
    try:
        from sklearn.neural_network import MLPClassifier
    except ImportError:
        raise BemtrackError("training the nn classifier needs scikit-learn: "
                            "pip install 'bemtrack[nn]'") from None
    import warnings

    from sklearn.exceptions import ConvergenceWarning

    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y).astype(np.int64)
    if layout not in LAYOUTS:
        raise ValueError(f"layout {layout!r} is not one of {', '.join(LAYOUTS)}")
    if X.ndim != 2 or len(X) != len(y):
        raise ValueError(f"X must be (N, k) with one label per row; got X {X.shape}, y {y.shape}")
    if layout == "pair" and X.shape[1] % 2:
        raise ValueError(f"layout 'pair' needs an even number of inputs, got {X.shape[1]}")
    if set(np.unique(y)) != {0, 1}:
        raise ValueError("training needs both positive (1) and negative (0) pairs; check that the "
                         "solution boundary lies on the object's edges")
    if not 0.0 <= holdout < 1.0:
        raise ValueError(f"holdout must be in [0, 1), got {holdout}")

    train_idx, test_idx = _stratified_split(y, holdout, seed)
    mean = X[train_idx].mean(axis=0)
    scale = X[train_idx].std(axis=0)
    scale = np.where(scale > _MIN_SCALE, scale, 1.0)
    model = MLPClassifier(hidden_layer_sizes=(hidden,), activation="logistic", solver="lbfgs",
                          alpha=alpha, max_iter=max_iter, random_state=seed)
    with warnings.catch_warnings():
        # lbfgs stopping at max_iter is expected and harmless here; the report shows the quality.
        warnings.simplefilter("ignore", ConvergenceWarning)
        y_train = y[train_idx]
        sample_weight = None
        if balance:
            share = np.mean(y_train == 1)
            sample_weight = np.where(y_train == 1, 0.5 / share, 0.5 / (1.0 - share))
        model.fit((X[train_idx] - mean) / scale, y_train, sample_weight=sample_weight)

    weights = weights_from_sklearn(model, mean, scale, layout=layout)

    eval_idx = test_idx if len(test_idx) else train_idx
    predicted = (mlp_predict(weights, X[eval_idx]) > 0.5).astype(np.int64)
    report = dict(positives=int(np.count_nonzero(y == 1)), negatives=int(np.count_nonzero(y == 0)),
                  **_binary_report(y[eval_idx], predicted),
                  evaluated_on="holdout" if len(test_idx) else "training",
                  n_train=int(len(train_idx)), n_eval=int(len(eval_idx)), iterations=int(model.n_iter_))
    return weights, report
