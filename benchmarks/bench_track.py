#!/usr/bin/env python
"""Per-frame tracking cost against the full-frame floor, on 640×480 and on a 1920×1440 canvas.

    python benchmarks/bench_track.py [--set control] [--rounds 5] [--headline-rounds 15] [--solvers]

Everything is measured in one run, so the ratios compare like with like on a loaded machine:

- the floor: Canny (same pre-blur and thresholds) + an exact Euclidean distance transform
  (cv2.DIST_L2, DIST_MASK_PRECISE) of the whole frame;
- bemtrack per frame, split into edges (+ classifier), fit (nearest-edge field + solver) and
  writing (the run's CSV rows and, by default, the PNG overlay), with frames/s of edges + fit;
- the same frames pasted into a 1920×1440 constant-background canvas (init pose shifted): the cost
  must follow the contour, not the image;
- a dense-template gripper (template.spacing so that ≥ 1000 template points are fitted).

The floor and the tracker alternate frame by frame (the floor of a frame right before the frame
is tracked; on the canvas rows the 640×480 frame's floor, the canvas's own is measured apart),
in ``--rounds`` passes over the sequence; each round gives the median over its frames
of both and their ratio. Reported: the median over rounds and the minimum over rounds (the figure
least disturbed by other jobs) of edges + fit and of the floor, the ratio of the medians and of the
minima, and process CPU time beside wall time. The headline (the issue's targets) runs the
gripper and the dense gripper, on 640×480 and on the canvas, alternately round by round, and
prints every round's ratio to the floor and the median over rounds of canvas / 640×480 (two
figures of the same round, so a change of machine load between the table's rows does not enter).
The tracker runs with the compiled loops (core/fastfit.py) as a long run does
(``optimizer.compiled: auto`` uses them from 750 000 point-frames; an 8-frame ``bemtrack track``
of the gripper runs the numpy code, whose rows are the "numpy fit" ones).
Targets (issue 13): edges + fit ≤ 1.0× the floor (overlays off), with default outputs ≤ 1.5×,
1920×1440 ≤ 1.3× of 640×480. ``--solvers`` adds the older solver comparison (BFGS, KD-tree, the
paper's configuration).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from bemtrack_cli import build, files, pipeline, readers
from bemtrack_cli.config import load_config
from bemtrack_cli.core.track import Tracker
from bemtrack_cli.threads import one_blas_thread

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "gripper.yaml"
CANVAS = (1440, 1920)            # rows, cols
DENSE = ["template.spacing=0.75"]  # 90 nodes, > 1000 template points on the gripper outline
PAPER = ["error.distance=point", "error.max_angle_deg=null"]
SOLVERS = {
    "bfgs, analytic gradient": ["optimizer.method=bfgs"],
    "gn, kdtree nearest edge": ["edges.nearest=kdtree"],
    "paper: bfgs, finite differences, Eq. 2": ["optimizer.method=bfgs", *PAPER],
}


def floor_seconds(image, config) -> float:
    """Full-frame Canny (same pre-blur and thresholds) + exact L2 distance transform of one frame."""
    start = time.perf_counter()
    blurred = cv2.GaussianBlur(image.astype(np.float32), (0, 0), config.edges.sigma)
    edges = cv2.Canny(np.clip(blurred, 0, 255).astype(np.uint8), config.edges.low, config.edges.high,
                      L2gradient=True)
    cv2.distanceTransform(255 - edges, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return time.perf_counter() - start


def on_canvas(frames, offset):
    """The frames pasted at ``offset`` (x, y) into a canvas of their background (border median)."""
    pasted = []
    for image in frames:
        border = np.concatenate([image[0], image[-1], image[:, 0], image[:, -1]])
        canvas = np.full(CANVAS, float(np.median(border)), dtype=image.dtype)
        canvas[offset[1]:offset[1] + image.shape[0], offset[0]:offset[0] + image.shape[1]] = image
        pasted.append(canvas)
    return pasted


def track_pass(frames, labels, model, settings, config, writer=None, overlays=False, finite_difference=False,
               floor_frames=None):
    """One pass over the sequence: per-frame (edges, fit, writing, floor) seconds and the results.

    The floor of each frame is measured right before the frame is tracked, so that both see the
    same machine load (other jobs on a shared machine change it from second to second); on
    ``floor_frames`` when given (the canvas rows: the 640×480 frames, see :func:`main`).
    """
    if finite_difference:
        settings = replace(settings, finite_difference=True)
    # the tracker's own frame-to-frame step, as `bemtrack track` runs it (no classifier)
    tracker = Tracker(model, settings, build.init_pose(config))
    rows, results = [], []
    with one_blas_thread():          # as api.track_iter tracks
        for label, image, floor_image in zip(labels, frames, floor_frames or frames):
            cpu_start = time.process_time()
            floor = floor_seconds(floor_image, config)
            cpu_floor = time.process_time() - cpu_start
            result = tracker.step(label, image)
            cpu_track = time.process_time() - cpu_start - cpu_floor
            t = result.timings
            write = 0.0
            if writer is not None:
                start = time.perf_counter()
                writer.write(result, f"{label:03d}.png", image if overlays else None)
                writer.sync()          # the fsyncs of `bemtrack track`'s per-frame checkpoint
                write = time.perf_counter() - start
            rows.append([t["edges"] + t["classify"], t["fit"] + t["flow"], write, floor, cpu_track, cpu_floor])
            results.append(result)
    if writer is not None:       # the background overlays still queued belong to this pass
        start = time.perf_counter()
        writer.close()
        rows[-1][2] += time.perf_counter() - start
    return np.array(rows), results


def round_figures(rows: np.ndarray) -> dict:
    """One round's per-frame medians (ms) from :func:`track_pass` rows; writing as a mean (the
    background queue drains at the end of the pass, in the last frame)."""
    ms = np.median(rows, axis=0) * 1e3
    return {"edges": ms[0], "fit": ms[1], "write": float(np.mean(rows[:, 2]) * 1e3),
            "track": float(np.median(rows[:, 0] + rows[:, 1]) * 1e3),
            "wall": float(np.mean(np.sum(rows[:, :3], axis=1)) * 1e3), "floor": ms[3],
            "cpu_track": ms[4], "cpu_floor": ms[5]}


def measure(frames, labels, truth, overrides, rounds, write=None, finite_difference=False, floor_frames=None):
    """Figures over ``rounds`` passes: per key the median over rounds (ms), ``min_track`` and
    ``min_floor`` (minimum over rounds), ``ratios`` (each round's edges + fit / floor), the
    fiducial error and iterations."""
    config = load_config(CONFIG, overrides)
    model = build.model_for_tracking(config, None)
    settings = build.settings_from_config(config)
    passes = []
    for _ in range(rounds):
        with tempfile.TemporaryDirectory() as tmp:
            # forces.png, drawn once per run at close, is not per-frame writing
            writer = None if write is None else pipeline.RunWriter(Path(tmp), model, config, append=False,
                                                                   pictures=False)
            rows, results = track_pass(frames, labels, model, settings, config, writer, write == "overlays",
                                       finite_difference, floor_frames)
        passes.append(round_figures(rows))
    figures = {key: float(np.median([f[key] for f in passes])) for key in passes[0]}
    errors = [np.linalg.norm(r.fiducials_xy - truth[r.label], axis=1).mean() for r in results]
    figures.update(min_track=min(f["track"] for f in passes), min_floor=min(f["floor"] for f in passes),
                   min_cpu_track=min(f["cpu_track"] for f in passes),
                   min_cpu_floor=min(f["cpu_floor"] for f in passes),
                   ratios=[f["track"] / f["floor"] for f in passes],
                   cpu_ratios=[f["cpu_track"] / f["cpu_floor"] for f in passes],
                   error=float(np.mean(errors)), iterations=float(np.median([r.iterations for r in results])),
                   total_iterations=sum(r.iterations for r in results),
                   points=len(model.template_points))
    return figures


def headline(labels, configurations, rounds):
    """Per-round figures of several configurations (name -> (frames, floor frames, overrides), no
    outputs) whose passes alternate round by round (the order turned every round), so that a
    burst of other jobs' load falls on all of them alike. Returns name -> list of round figures."""
    prepared = {}
    for name, (frames, floor_frames, overrides) in configurations.items():
        config = load_config(CONFIG, overrides)
        prepared[name] = (frames, floor_frames, build.model_for_tracking(config, None),
                          build.settings_from_config(config), config)
    figures = {name: [] for name in configurations}
    order = list(configurations)
    for k in range(rounds):
        for name in (order if k % 2 == 0 else order[::-1]):
            frames, floor_frames, model, settings, config = prepared[name]
            rows, _ = track_pass(frames, labels, model, settings, config, floor_frames=floor_frames)
            figures[name].append(round_figures(rows))
    return figures


def load_set(name):
    folder = REPO / "sample_data" / "gripper" / name
    source = readers.open_sequence(folder)
    frames = [source.read(i) for i in range(len(source))]
    table = files.read_csv_columns(folder / "fiducials.csv", ["frame", "id", "x", "y"])
    truth = {int(f): np.column_stack([table["x"][table["frame"] == f], table["y"][table["frame"] == f]])
             for f in np.unique(table["frame"])}
    return frames, source.labels, truth


def shifted_truth(truth, offset):
    return {label: xy + np.asarray(offset, float) for label, xy in truth.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", default="control", help="sample set under sample_data/gripper")
    parser.add_argument("--rounds", "--repeat", type=int, default=5, help="passes over the sequence")
    parser.add_argument("--headline-rounds", type=int, default=15,
                        help="rounds of the headline (gripper, dense gripper, on 640x480 and the canvas, alternating)")
    parser.add_argument("--solvers", action="store_true", help="also the older solver comparison")
    args = parser.parse_args()
    frames, labels, truth = load_set(args.set)
    base = load_config(CONFIG)
    offset = (CANVAS[1] - frames[0].shape[1]) // 2, (CANVAS[0] - frames[0].shape[0]) // 2
    canvas = on_canvas(frames, offset)
    canvas_pose = [f"init.x={base.init.x + offset[0]}", f"init.y={base.init.y + offset[1]}"]

    print(f"{len(frames)} frames {frames[0].shape[1]}x{frames[0].shape[0]} ({args.set}), per-frame "
          f"medians, ms; {args.rounds} rounds, the floor (full-frame Canny + exact distance transform) "
          f"and bemtrack alternating frame by frame; med = median over rounds, min = minimum over rounds")
    print(f"{'configuration':38} {'points':>6} {'floor':>13} {'edges':>6} {'fit':>6} {'write':>6} "
          f"{'e+f':>13} {'x floor':>11} {'wall':>6} {'cpu x':>6} {'fps':>5} {'iters':>5} {'fid err':>7}")
    print(f"{'':38} {'':>6} {'med':>6} {'min':>6} {'':>6} {'':>6} {'':>6} {'med':>6} {'min':>6} "
          f"{'med':>5} {'min':>5}")
    rows = [
        ("gripper, no outputs", frames, truth, [], None),
        ("gripper, CSVs (--no-overlays)", frames, truth, [], "csv"),
        ("gripper, CSVs + overlays (default)", frames, truth, [], "overlays"),
        (f"gripper on {CANVAS[1]}x{CANVAS[0]} canvas", canvas, shifted_truth(truth, offset), canvas_pose, None),
        ("gripper, numpy fit (compiled: never)", frames, truth, ["optimizer.compiled=never"], None),
        ("dense gripper (spacing 0.75)", frames, truth, DENSE, None),
        ("dense gripper, numpy fit", frames, truth, DENSE + ["optimizer.compiled=never"], None),
        ("dense gripper, default outputs", frames, truth, DENSE, "overlays"),
        (f"dense gripper on {CANVAS[1]}x{CANVAS[0]}", canvas, shifted_truth(truth, offset),
         DENSE + canvas_pose, None),
    ]
    figures = {}
    # The canvas rows alternate with the 640x480 floor, as the other rows do: a 1920x1440 floor (~30 ms
    # on both cores) before every frame leaves the tracker cold caches that a run does not have (it
    # made the canvas frames ~35 % slower). The canvas floor is measured on its own, for the table.
    canvas_floor = [floor_seconds(image, base) * 1e3 for image in canvas for _ in range(args.rounds)]
    for name, seq, seq_truth, overrides, write in rows:
        on_canvas_row = name.startswith(("gripper on", "dense gripper on"))
        f = measure(seq, labels, seq_truth, overrides, args.rounds, write,
                    floor_frames=frames if on_canvas_row else None)
        figures[name] = f
        # canvas rows: against the 640x480 floor (the cost must not follow the image)
        reference = figures["gripper, no outputs"] if on_canvas_row else f
        floor, min_floor = reference["floor"], reference["min_floor"]
        if on_canvas_row:
            f = {**f, "floor": float(np.median(canvas_floor)), "min_floor": float(np.min(canvas_floor))}
        cpu_ratio = f["cpu_track"] / reference["cpu_floor"]
        print(f"{name:38} {f['points']:>6} {f['floor']:>6.2f} {f['min_floor']:>6.2f} {f['edges']:>6.2f} "
              f"{f['fit']:>6.2f} {f['write']:>6.2f} {f['track']:>6.2f} {f['min_track']:>6.2f} "
              f"{f['track'] / floor:>5.2f} {f['min_track'] / min_floor:>5.2f} {f['wall']:>6.2f} "
              f"{cpu_ratio if write is None else float('nan'):>6.2f} {1e3 / f['track']:>5.0f} "
              f"{f['iterations']:>5.0f} {f['error']:>7.3f}")
    print(f"\nheadline: edges + fit / floor per round, the gripper and the dense gripper on 640x480 and on "
          f"the canvas alternating round by round ({args.headline_rounds} rounds; wall, CPU time in brackets):")
    passes = headline(labels, {"gripper": (frames, None, []), "dense gripper": (frames, None, DENSE),
                               "gripper canvas": (canvas, frames, canvas_pose),
                               "dense canvas": (canvas, frames, DENSE + canvas_pose)}, args.headline_rounds)
    for name in ("gripper", "dense gripper"):
        ratios = np.array([f["track"] / f["floor"] for f in passes[name]])
        cpu = np.array([f["cpu_track"] / f["cpu_floor"] for f in passes[name]])
        track, floor = min(f["track"] for f in passes[name]), min(f["floor"] for f in passes[name])
        print(f"  {name:14} {' '.join(f'{r:.2f}({c:.2f})' for r, c in zip(ratios, cpu))}")
        print(f"  {'':14} median {np.median(ratios):.2f} (CPU {np.median(cpu):.2f}), {np.sum(ratios <= 1.0)}"
              f"/{len(ratios)} rounds <= 1.0; min over rounds: edges + fit {track:.2f} ms, floor "
              f"{floor:.2f} ms = {track / floor:.2f}x")
    print(f"canvas {CANVAS[1]}x{CANVAS[0]} / 640x480, edges + fit of the same round (target <= 1.3x):")
    for name, small in (("gripper canvas", "gripper"), ("dense canvas", "dense gripper")):
        ratios = np.array([c["track"] / f["track"] for c, f in zip(passes[name], passes[small])])
        cpu = np.array([c["cpu_track"] / f["cpu_track"] for c, f in zip(passes[name], passes[small])])
        print(f"  {name:14} median {np.median(ratios):.2f} (CPU {np.median(cpu):.2f}), rounds "
              f"{ratios.min():.2f}-{ratios.max():.2f}; min over rounds {min(c['track'] for c in passes[name]):.2f} "
              f"against {min(f['track'] for f in passes[small]):.2f} ms")
    print("e+f = edges + fit; x floor = e+f / floor, of the medians and of the minima over rounds (on the "
          "canvas rows against the 640x480 floor, which they alternate with; their floor column is the "
          "canvas's own, measured apart); wall = edges + fit + writing (background overlays "
          "drained at the end); cpu x = process CPU time of the whole step over that of the same frames' "
          "floor (robust to other jobs' load; rows without writing)")
    print(f"load average during the run: {' '.join(f'{v:.1f}' for v in os.getloadavg())}")

    if args.solvers:
        print(f"\n{'solver comparison':42} {'ms/frame':>9} {'x floor':>8} {'iters':>6} {'fid err':>8}")
        for name, overrides in SOLVERS.items():
            fd = name.startswith("paper")
            f = measure(frames, labels, truth, overrides, 1 if fd else args.rounds, finite_difference=fd)
            print(f"{name:42} {f['track']:>9.1f} {f['track'] / f['floor']:>8.1f} {f['iterations']:>6.0f} "
                  f"{f['error']:>8.3f}")


if __name__ == "__main__":
    main()
