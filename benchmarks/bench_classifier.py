"""Time the edge classifier's per-frame cost on a synthetic cluttered 640×480 frame.

Run: ``python benchmarks/bench_classifier.py [--runs 50]``. Prints, for 5 and 20 samples per
side, the median over ``--runs`` repetitions of: normals (blur + central differences at the edge
pixels), sampling (one cv2.remap over all edge pixels), NN inference (Eq. 38 keep mask), and
the intensity rule (Eq. 37) for comparison, plus the Canny time and edge count. Target: normals +
sampling + NN inference ≤ 3 ms per frame.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from bemtrack_cli.core.classifier import intensity_keep, nn_keep, train_mlp, training_pairs
from bemtrack_cli.core.edge_samples import as_float_image, gradient_normals, sample_along_normals
from bemtrack_cli.synth.scenes import synthetic_cluttered_scene

SHAPE = (480, 640)
CANNY_LOW, CANNY_HIGH = 50, 150


def median_ms(function, runs: int) -> float:
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def canny_pixels(image: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(cv2.Canny(image, CANNY_LOW, CANNY_HIGH))
    return np.stack([cols, rows], axis=1).astype(np.float64)


def training_set(frames, n_samples: int) -> tuple[np.ndarray, np.ndarray]:
    X_parts, y_parts = [], []
    for frame, boundary in frames:
        pixels = canny_pixels(frame)
        normals, valid = gradient_normals(frame, pixels)
        X, y, _ = training_pairs(frame, pixels[valid], normals[valid], boundary, n_samples)
        X_parts.append(X)
        y_parts.append(y)
    return np.concatenate(X_parts), np.concatenate(y_parts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--clutter", type=int, default=10, help="blobs in the synthetic frame")
    parser.add_argument("--threads", type=int, default=None,
                        help="cv2.setNumThreads (default: OpenCV's choice)")
    args = parser.parse_args()
    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    print(f"cv2 threads: {cv2.getNumThreads()}, runs: {args.runs}")

    training_frames = [synthetic_cluttered_scene(seed, SHAPE, n_blobs=args.clutter) for seed in (1, 2)]
    image, _ = synthetic_cluttered_scene(3, SHAPE, n_blobs=args.clutter)
    canny_ms = median_ms(lambda: cv2.Canny(image, CANNY_LOW, CANNY_HIGH), args.runs)
    pixels = canny_pixels(image)
    print(f"frame {SHAPE[1]}x{SHAPE[0]}: {len(pixels)} Canny edge pixels, Canny {canny_ms:.2f} ms")

    for n_samples in (5, 20):
        X, y = training_set(training_frames, n_samples)
        weights, _ = train_mlp(X, y, hidden=10, seed=0)

        normals, _ = gradient_normals(image, pixels)
        source = as_float_image(image)
        S_plus, S_minus = sample_along_normals(source, pixels, normals, n_samples)

        normals_ms = median_ms(lambda: gradient_normals(image, pixels), args.runs)
        sampling_ms = median_ms(
            lambda: sample_along_normals(image, pixels, normals, n_samples), args.runs)
        nn_ms = median_ms(lambda: nn_keep(weights, S_plus, S_minus), args.runs)
        intensity_ms = median_ms(lambda: intensity_keep(S_plus, S_minus, 60.0, 25.0 * n_samples ** 0.5),
                                 args.runs)

        def whole():
            n, _ = gradient_normals(image, pixels)
            sp, sm = sample_along_normals(image, pixels, n, n_samples)
            return nn_keep(weights, sp, sm)

        total_ms = median_ms(whole, args.runs)
        kept = int(whole().sum())
        print(f"samples {n_samples:2d}: normals {normals_ms:.2f} ms + sampling {sampling_ms:.2f} ms "
              f"+ nn inference {nn_ms:.2f} ms; end to end {total_ms:.2f} ms "
              f"(intensity rule {intensity_ms:.2f} ms); kept {kept}/{len(pixels)}")


if __name__ == "__main__":
    main()
