#!/usr/bin/env python
"""Per-frame tracking time and accuracy on a 640×480 sequence with the 90-node gripper.

    python benchmarks/bench_track.py [--set control] [--repeat 3]

For each configuration: median ms/frame over the sequence (edges + fit, best of --repeat runs),
mean fiducial error against the FEM truth, and the ratio to the per-frame floor measured in the same
run (Canny + an exact Euclidean distance transform of the same frames). Targets: default solver
≤ 10 ms/frame and ≤ 3× the floor; ≥ 20× faster than the paper-faithful configuration (BFGS with
finite-difference gradients on Eq. 2 point distances) at equal or better accuracy.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from bemtrack_cli import build, files, readers
from bemtrack_cli.config import load_config
from bemtrack_cli.core.track import make_problem, track_one

REPO = Path(__file__).resolve().parents[1]
PAPER = ["error.distance=point", "error.max_angle_deg=null"]
VARIANTS = {
    "gn (default)": [],
    "bfgs, analytic gradient": ["optimizer.method=bfgs"],
    "gn, kdtree nearest edge": ["edges.nearest=kdtree"],
    "paper: bfgs, finite differences, Eq. 2": ["optimizer.method=bfgs", *PAPER],
}


def floor_ms(frames, config) -> float:
    """Canny (same pre-blur and thresholds) + exact L2 distance transform, per frame."""
    times = []
    for image in frames:
        start = time.perf_counter()
        blurred = cv2.GaussianBlur(image.astype(np.float32), (0, 0), config.edges.sigma)
        edges = cv2.Canny(np.clip(blurred, 0, 255).astype(np.uint8), config.edges.low, config.edges.high,
                          L2gradient=True)
        cv2.distanceTransform(255 - edges, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e3)


def run_variant(frames, labels, truth, config_path, overrides, finite_difference, repeat):
    config = load_config(config_path, overrides)
    model = build.model_for_tracking(config, None)
    settings = build.settings_from_config(config)
    if finite_difference:
        from dataclasses import replace
        settings = replace(settings, finite_difference=True)
    best, errors, iterations = None, [], []
    for _ in range(repeat):
        problem = make_problem(model, settings)
        pose, coeffs = build.init_pose(config), np.zeros(model.n_modes)
        times, errors, iterations = [], [], []
        for label, image in zip(labels, frames):
            result = track_one(image, label, model, problem, settings, pose, coeffs)
            pose, coeffs = result.pose, result.coeffs
            times.append(result.timings["total"])
            iterations.append(result.iterations)
            errors.append(np.linalg.norm(result.fiducials_xy - truth[label], axis=1).mean())
        median = float(np.median(times) * 1e3)
        best = median if best is None else min(best, median)
    return best, float(np.mean(errors)), float(np.median(iterations))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", default="control", help="sample set under sample_data/gripper")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    folder = REPO / "sample_data" / "gripper" / args.set
    config_path = REPO / "configs" / "gripper.yaml"
    source = readers.open_sequence(folder)
    frames = [source.read(i) for i in range(len(source))]
    labels = source.labels
    table = files.read_csv_columns(folder / "fiducials.csv", ["frame", "id", "x", "y"])
    truth = {int(f): np.column_stack([table["x"][table["frame"] == f], table["y"][table["frame"] == f]])
             for f in np.unique(table["frame"])}
    floor = floor_ms(frames, load_config(config_path))
    print(f"{len(frames)} frames {frames[0].shape[1]}x{frames[0].shape[0]} ({args.set}); "
          f"floor (Canny + exact distance transform) {floor:.2f} ms/frame")
    print(f"{'configuration':42} {'ms/frame':>9} {'x floor':>8} {'iters':>6} {'fid err px':>10}")
    results = {}
    for name, overrides in VARIANTS.items():
        fd = name.startswith("paper")
        ms, err, its = run_variant(frames, labels, truth, config_path, overrides, fd,
                                   1 if fd else args.repeat)
        results[name] = (ms, err)
        print(f"{name:42} {ms:>9.1f} {ms / floor:>8.1f} {its:>6.0f} {err:>10.3f}")
    default_ms, default_err = results["gn (default)"]
    paper_ms, paper_err = results["paper: bfgs, finite differences, Eq. 2"]
    print(f"default vs paper-faithful: {paper_ms / default_ms:.0f}x faster, "
          f"fiducial error {default_err:.3f} vs {paper_err:.3f} px")


if __name__ == "__main__":
    main()
