"""Edge-normal samples and the spurious-edge classifiers (paper Sect. 6.2, Eq. 36–38)."""

from __future__ import annotations

import sys

import cv2
import numpy as np
import pytest

from bemtrack_cli.core.classifier import (
    MlpWeights,
    check_samples,
    classify_edges,
    intensity_keep,
    mlp_predict,
    nn_keep,
    train_mlp,
    training_pairs,
    weights_from_arrays,
    weights_from_sklearn,
    weights_to_arrays,
)
from bemtrack_cli.core.edge_samples import FALLBACK_NORMAL, gradient_normals, sample_along_normals
from bemtrack_cli.core.geometry import distance_to_polygon, points_in_polygon
from bemtrack_cli.errors import ArtifactError, BemtrackError
from bemtrack_cli.synth import scenes
from bemtrack_cli.synth.scenes import synthetic_cluttered_scene

# Named tolerances and thresholds.
BILINEAR_TOL = 1e-3          # float32 remap vs float64 formula, intensities 0–255
RADIAL_MIN_COS = 0.97        # worst-case alignment of a disk's edge normal with the radius
OBJECT_TOL_PX = 1.5          # edge pixels this close to the true boundary count as object
NN_MIN_KEEP = 0.95           # fraction of object edge pixels the network must keep
NN_MIN_REJECT = 0.90         # fraction of spurious edge pixels the network must reject
SCENE_SHAPE = (480, 640)     # (rows, cols): the paper's 640×480 frames
SAMPLES = 5                  # the paper's edge-normal sample count
CANNY_LOW, CANNY_HIGH = 50, 150
TRAIN_SEEDS, TEST_SEED = (1, 2), 3


def canny_pixels(image: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(cv2.Canny(image, CANNY_LOW, CANNY_HIGH))
    return np.stack([cols, rows], axis=1).astype(np.float64)


def own_bilinear(image: np.ndarray, x: float, y: float) -> float:
    """Textbook bilinear interpolation at (x = col, y = row), clamped at the border."""
    rows, cols = image.shape
    x = min(max(x, 0.0), cols - 1.0)
    y = min(max(y, 0.0), rows - 1.0)
    x0, y0 = min(int(np.floor(x)), cols - 2), min(int(np.floor(y)), rows - 2)
    fx, fy = x - x0, y - y0
    top = (1 - fx) * image[y0, x0] + fx * image[y0, x0 + 1]
    bottom = (1 - fx) * image[y0 + 1, x0] + fx * image[y0 + 1, x0 + 1]
    return float((1 - fy) * top + fy * bottom)


def disk_image(shape=(90, 130), center=(61.3, 42.7), radius=27.0, inside=60, outside=200):
    rows, cols = shape
    yy, xx = np.mgrid[0:rows, 0:cols]
    disk = np.hypot(xx - center[0], yy - center[1]) < radius
    image = np.where(disk, inside, outside).astype(np.float32)
    image = cv2.GaussianBlur(image, (0, 0), 1.0)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8), np.asarray(center)


def circle_polygon(center, radius, n=180):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.asarray(center) + radius * np.stack([np.cos(t), np.sin(t)], axis=1)


# ---------------------------------------------------------------------------------------------
# Sampling and normals
# ---------------------------------------------------------------------------------------------

def test_samples_match_direct_bilinear_on_non_square_image():
    rng = np.random.default_rng(7)
    image = rng.uniform(0, 255, (37, 53)).astype(np.float32)       # non-square, rows != cols
    points = np.column_stack([rng.uniform(8, 44, 6), rng.uniform(8, 28, 6)])
    angles = rng.uniform(0, 2 * np.pi, 6)
    normals = np.column_stack([np.cos(angles), np.sin(angles)])
    n_samples, step = 4, 1.3
    S_plus, S_minus = sample_along_normals(image, points, normals, n_samples, step)
    assert S_plus.shape == S_minus.shape == (6, n_samples)
    for i, (p, n) in enumerate(zip(points, normals)):
        for j in range(1, n_samples + 1):
            ahead = p + j * step * n
            behind = p - j * step * n
            assert S_plus[i, j - 1] == pytest.approx(own_bilinear(image, *ahead), abs=BILINEAR_TOL)
            assert S_minus[i, j - 1] == pytest.approx(own_bilinear(image, *behind), abs=BILINEAR_TOL)


def test_samples_replicate_the_border_and_handle_many_points():
    rng = np.random.default_rng(3)
    image = rng.uniform(0, 255, (20, 31)).astype(np.float32)
    # A point on the left border sampling outwards sees the border column.
    S_plus, S_minus = sample_along_normals(image, np.array([[0.0, 5.0]]), np.array([[-1.0, 0.0]]), 3)
    np.testing.assert_allclose(S_plus[0], image[5, 0], atol=BILINEAR_TOL)
    # More positions than one remap row: the folded maps must come back in order.
    points = np.column_stack([rng.uniform(2, 28, 700), rng.uniform(2, 17, 700)])
    normals = np.tile([[0.0, 1.0]], (700, 1))
    S_plus, _ = sample_along_normals(image, points, normals, 2, step=0.0)   # step 0: at p itself
    expected = [own_bilinear(image, x, y) for x, y in points]
    np.testing.assert_allclose(S_plus[:, 0], expected, atol=BILINEAR_TOL)


def test_folded_remap_for_huge_edge_sets_gives_the_same_samples(monkeypatch):
    """Above SHRT_MAX edge pixels the maps are folded into fixed-width rows; same numbers."""
    from bemtrack_cli.core import edge_samples
    rng = np.random.default_rng(5)
    image = rng.uniform(0, 255, (40, 61)).astype(np.float32)
    points = np.column_stack([rng.uniform(0, 60, 999), rng.uniform(0, 39, 999)])
    angles = rng.uniform(0, 2 * np.pi, 999)
    normals = np.column_stack([np.cos(angles), np.sin(angles)])
    direct = sample_along_normals(image, points, normals, 3)
    monkeypatch.setattr(edge_samples, "_MAX_MAP_SIDE", 10)
    folded = sample_along_normals(image, points, normals, 3)
    np.testing.assert_array_equal(direct[0], folded[0])
    np.testing.assert_array_equal(direct[1], folded[1])


def test_normals_of_a_dark_disk_point_radially_outwards():
    image, center = disk_image()
    pixels = canny_pixels(image)
    assert len(pixels) > 100
    normals, valid = gradient_normals(image, pixels, sigma=1.0)
    assert valid.all()
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)
    radial = (pixels - center) / np.linalg.norm(pixels - center, axis=1, keepdims=True)
    cosines = np.einsum("ij,ij->i", normals, radial)
    # Gradient points dark → light: outwards for a dark disk on a light background.
    assert cosines.min() > RADIAL_MIN_COS, cosines.min()


def test_flat_image_normals_are_flagged_not_nan():
    image = np.full((12, 17), 100, np.uint8)
    normals, valid = gradient_normals(image, np.array([[3, 4], [10, 2]]))
    assert not valid.any()
    np.testing.assert_array_equal(normals, np.tile(FALLBACK_NORMAL, (2, 1)))


# ---------------------------------------------------------------------------------------------
# Intensity classifier (Eq. 37)
# ---------------------------------------------------------------------------------------------

def test_intensity_rule_matches_eq37_on_hand_made_vectors():
    C = 60.0
    # ‖[63, 64] − 60‖ = 5 exactly; ‖[200, 200] − 60‖ ≫ 5.
    S_plus = np.array([[63.0, 64.0], [200.0, 200.0], [200.0, 200.0], [63.0, 64.0]])
    S_minus = np.array([[200.0, 200.0], [63.0, 64.0], [200.0, 200.0], [63.0, 64.0]])
    np.testing.assert_array_equal(intensity_keep(S_plus, S_minus, C, 5.0), [False] * 4)
    np.testing.assert_array_equal(intensity_keep(S_plus, S_minus, C, 5.0 + 1e-9),
                                  [True, True, False, True])
    # The norm is over the whole vector: the same per-sample deviation needs H·sqrt(K).
    flat = np.full((1, 20), 70.0)
    far = np.full((1, 20), 200.0)
    assert not intensity_keep(flat, far, C, 10.0 * np.sqrt(5))[0]
    assert intensity_keep(flat, far, C, 10.0 * np.sqrt(20) + 1e-9)[0]


# ---------------------------------------------------------------------------------------------
# Geometry used for labelling
# ---------------------------------------------------------------------------------------------

def test_polygon_distance_and_inside_agree_with_opencv():
    rng = np.random.default_rng(11)
    polygon = np.array([[10, 10], [80, 15], [70, 60], [40, 35], [15, 55]], dtype=np.float64)
    points = rng.uniform(0, 90, (300, 2))
    contour = polygon.astype(np.float32).reshape(-1, 1, 2)
    signed = np.array([cv2.pointPolygonTest(contour, (float(x), float(y)), True) for x, y in points])
    np.testing.assert_allclose(distance_to_polygon(points, polygon), np.abs(signed), atol=1e-4)
    clear = np.abs(signed) > 1e-6
    np.testing.assert_array_equal(points_in_polygon(points, polygon)[clear], signed[clear] > 0)


def test_training_pairs_label_the_inward_side_of_object_pixels():
    image, center = disk_image()
    # Claim only the disk as the object; add an off-object square to the frame.
    image[5:20, 5:20] = 120
    pixels = canny_pixels(image)
    normals, valid = gradient_normals(image, pixels)
    pixels, normals = pixels[valid], normals[valid]
    X, y, counts = training_pairs(image, pixels, normals, circle_polygon(center, 27.0), SAMPLES)
    on = distance_to_polygon(pixels, circle_polygon(center, 27.0)) <= OBJECT_TOL_PX
    assert counts["positives"] == np.count_nonzero(on) - counts["ambiguous"] > 100
    assert counts["negatives"] == counts["positives"] + 2 * np.count_nonzero(~on)
    assert X.shape == (len(y), 2 * SAMPLES) and y.sum() == counts["positives"]
    # Positives look into the dark disk (the judged side comes first in the 'pair' layout).
    assert X[y == 1, :SAMPLES][:, 1:].mean() < 80
    X_side, y_side, _ = training_pairs(image, pixels, normals, circle_polygon(center, 27.0),
                                       SAMPLES, layout="side")
    assert X_side.shape == (len(y), SAMPLES)
    np.testing.assert_array_equal(X_side, X[:, :SAMPLES])


# ---------------------------------------------------------------------------------------------
# Cluttered scene: NN vs intensity classifier
# ---------------------------------------------------------------------------------------------

def scene_edges(seed):
    image, boundary = synthetic_cluttered_scene(seed, SCENE_SHAPE)
    pixels = canny_pixels(image)
    normals, valid = gradient_normals(image, pixels)
    return image, boundary, pixels[valid], normals[valid]


@pytest.fixture(scope="module")
def trained():
    """A network trained on two frames (paper: 10 hidden nodes, 5 samples)."""
    X_parts, y_parts = [], []
    for seed in TRAIN_SEEDS:
        image, boundary, pixels, normals = scene_edges(seed)
        X, y, _ = training_pairs(image, pixels, normals, boundary, SAMPLES, OBJECT_TOL_PX)
        X_parts.append(X)
        y_parts.append(y)
    X, y = np.concatenate(X_parts), np.concatenate(y_parts)
    weights, report = train_mlp(X, y, hidden=10, seed=0)
    return weights, report, X, y


def keep_and_reject_rates(keep, is_object):
    return float(keep[is_object].mean()), float(1.0 - keep[~is_object].mean())


@pytest.mark.slow
def test_nn_keeps_object_edges_and_rejects_clutter_on_held_out_frame(trained):
    weights, report, _, _ = trained
    image, boundary, pixels, normals = scene_edges(TEST_SEED)
    is_object = distance_to_polygon(pixels, boundary) <= OBJECT_TOL_PX
    assert 200 < is_object.sum() < 0.5 * len(pixels), "the scene should be mostly clutter"

    nn = classify_edges("nn", image, pixels, normals, n_samples=SAMPLES, weights=weights)
    C, H = scenes.OBJECT_INTENSITY, 25.0 * np.sqrt(SAMPLES)
    intensity = classify_edges("intensity", image, pixels, normals, n_samples=SAMPLES, C=C, H=H)
    nn_keep_rate, nn_reject_rate = keep_and_reject_rates(nn, is_object)
    int_keep_rate, int_reject_rate = keep_and_reject_rates(intensity, is_object)
    print(f"\nedges {len(pixels)} (object {is_object.sum()}); training report {report}"
          f"\n  nn:        keeps {nn_keep_rate:.3f} of object, rejects {nn_reject_rate:.3f} of spurious"
          f"\n  intensity: keeps {int_keep_rate:.3f} of object, rejects {int_reject_rate:.3f} of spurious"
          f" (C={C:g}, H={H:.1f})")
    assert nn_keep_rate >= NN_MIN_KEEP
    assert nn_reject_rate >= NN_MIN_REJECT
    # The paper found the intensity rule weaker: look-alikes on other backgrounds pass it.
    assert int_reject_rate < nn_reject_rate
    assert report["recall"] > 0.95 and report["positives"] > 1000


@pytest.mark.slow
def test_side_layout_follows_the_paper_literally(trained):
    """Layout 'side' (input = one side's vector only) still trains and runs through nn_keep."""
    _, _, X, y = trained
    weights, report = train_mlp(X[:, :SAMPLES], y, hidden=10, seed=0, layout="side")
    assert weights.layout == "side" and weights.W1.shape == (SAMPLES, 10)
    image, boundary, pixels, normals = scene_edges(TEST_SEED)
    is_object = distance_to_polygon(pixels, boundary) <= OBJECT_TOL_PX
    S_plus, S_minus = sample_along_normals(image, pixels, normals, SAMPLES)
    keep_rate, reject_rate = keep_and_reject_rates(nn_keep(weights, S_plus, S_minus), is_object)
    print(f"\n  nn side layout: keeps {keep_rate:.3f}, rejects {reject_rate:.3f}")
    assert keep_rate >= NN_MIN_KEEP


# ---------------------------------------------------------------------------------------------
# Network: numpy inference equals scikit-learn; storage; checks; determinism
# ---------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_mlp_predict_equals_sklearn_predict_proba(trained):
    from sklearn.neural_network import MLPClassifier
    _, _, X, y = trained
    subset = np.random.default_rng(0).choice(len(X), 3000, replace=False)
    X, y = X[subset], y[subset]
    mean, scale = X.mean(axis=0), X.std(axis=0)
    model = MLPClassifier(hidden_layer_sizes=(7,), activation="logistic", solver="lbfgs",
                          max_iter=200, random_state=4).fit((X - mean) / scale, y)
    weights = weights_from_sklearn(model, mean, scale, layout="pair")
    expected = model.predict_proba((X - mean) / scale)[:, 1]
    np.testing.assert_allclose(mlp_predict(weights, X), expected, rtol=0, atol=1e-12)


@pytest.mark.slow
def test_nn_keep_is_eq38_over_mlp_predict(trained):
    weights, _, _, _ = trained
    image, _, pixels, normals = scene_edges(TEST_SEED)
    S_plus, S_minus = sample_along_normals(image, pixels, normals, SAMPLES)
    p_plus = mlp_predict(weights, np.hstack([S_plus, S_minus]))
    p_minus = mlp_predict(weights, np.hstack([S_minus, S_plus]))
    expected = (p_plus > 0.5) | (p_minus > 0.5)
    keep = nn_keep(weights, S_plus, S_minus)
    # nn_keep runs in float32; only outputs within a hair of 0.5 may flip.
    borderline = (np.abs(p_plus - 0.5) < 1e-4) | (np.abs(p_minus - 0.5) < 1e-4)
    np.testing.assert_array_equal(keep[~borderline], expected[~borderline])


def test_weights_round_trip_through_npz(trained, tmp_path):
    weights, _, X, _ = trained
    path = tmp_path / "clf.npz"
    np.savez(path, **weights_to_arrays(weights))
    with np.load(path, allow_pickle=False) as stored:
        loaded = weights_from_arrays(stored)
    assert loaded.n_samples == weights.n_samples and loaded.layout == weights.layout
    np.testing.assert_array_equal(mlp_predict(loaded, X[:500]), mlp_predict(weights, X[:500]))


@pytest.mark.parametrize("breakage, message", [
    (lambda d: d.pop("W2"), "missing W2"),
    (lambda d: d.update(W1=d["W1"][:-1]), "W1 has shape"),
    (lambda d: d.update(n_samples=np.asarray(6)), "expected"),
    (lambda d: d.update(scale=-d["scale"]), "scale must be positive"),
    (lambda d: d.update(layout=np.asarray("both")), "layout 'both'"),
    (lambda d: d.update(activation=np.asarray("relu")), "activation 'relu'"),
    (lambda d: d.update(b1=np.full_like(d["b1"], np.nan)), "non-finite"),
])
def test_malformed_arrays_are_refused_clearly(trained, breakage, message):
    arrays = weights_to_arrays(trained[0])
    breakage(arrays)
    with pytest.raises(ValueError, match=message):
        weights_from_arrays(arrays)


def test_check_samples_names_the_fix(trained):
    weights = trained[0]
    check_samples(weights, SAMPLES)
    with pytest.raises(ArtifactError, match=r"trained with 5 samples per side, config asks for 20.*"
                                            r"bemtrack train-classifier.*classifier.samples: 5"):
        check_samples(weights, 20)
    image, _, pixels, normals = scene_edges(TEST_SEED)
    with pytest.raises(ArtifactError):
        classify_edges("nn", image, pixels, normals, n_samples=20, weights=weights)


@pytest.mark.slow
def test_same_seed_gives_identical_weights(trained):
    _, _, X, y = trained
    X, y = X[::4], y[::4]
    first, report_first = train_mlp(X, y, seed=5)
    second, report_second = train_mlp(X, y, seed=5)
    for name in ("W1", "b1", "W2", "b2", "mean", "scale"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
    assert report_first == report_second
    other, _ = train_mlp(X, y, seed=6)
    assert not np.array_equal(first.W1, other.W1)


# ---------------------------------------------------------------------------------------------
# Dispatch and failure messages
# ---------------------------------------------------------------------------------------------

def test_classify_edges_dispatch():
    image, center = disk_image()
    pixels = canny_pixels(image)
    assert classify_edges("none", image, pixels, None, n_samples=SAMPLES).all()
    normals, _ = gradient_normals(image, pixels)
    S_plus, S_minus = sample_along_normals(image, pixels, normals, SAMPLES)
    np.testing.assert_array_equal(
        classify_edges("intensity", image, pixels, normals, n_samples=SAMPLES, C=60, H=60),
        intensity_keep(S_plus, S_minus, 60, 60))
    with pytest.raises(ValueError, match="none, intensity, nn"):
        classify_edges("svm", image, pixels, normals, n_samples=SAMPLES)
    with pytest.raises(ValueError, match="needs C"):
        classify_edges("intensity", image, pixels, normals, n_samples=SAMPLES)
    with pytest.raises(ValueError, match="needs trained weights"):
        classify_edges("nn", image, pixels, normals, n_samples=SAMPLES)


def test_training_without_sklearn_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "sklearn.neural_network", None)
    X = np.random.default_rng(0).normal(size=(20, 4))
    with pytest.raises(BemtrackError, match=r"pip install 'bemtrack\[nn\]'"):
        train_mlp(X, np.arange(20) % 2)


def test_training_needs_both_classes():
    X = np.random.default_rng(0).normal(size=(20, 4))
    with pytest.raises(ValueError, match="both positive"):
        train_mlp(X, np.zeros(20, int))


def test_weights_are_a_frozen_dataclass(trained):
    from dataclasses import FrozenInstanceError
    with pytest.raises(FrozenInstanceError):
        trained[0].hidden = 3                                        # type: ignore[misc]
    assert isinstance(trained[0], MlpWeights)
