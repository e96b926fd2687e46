#!/usr/bin/env python
"""Min-of-N per-frame cost of the tracker's own step, for A/B runs against another checkout.

    PYTHONPATH=$PWD python benchmarks/bench_min_of_n.py [--set control] [--passes 7] [override ...]
    # the same code before a change:
    git worktree add /tmp/old <commit> && (cd /tmp/old && PYTHONPATH=$PWD python \
        /path/to/benchmarks/bench_min_of_n.py)

bench_track.py reports medians against the full-frame floor measured beside them; on a shared
machine the load changes between runs, and the minimum over passes is the figure least disturbed
by other jobs. The passes are bench_track's (floor and tracker alternating frame by frame); this
prints the minima over passes of edges + fit (median over frames, wall), of the floor and of the
process CPU time of the step, with the fiducial error and total iterations (which must not change
between A and B when a change is only about speed). Overrides are dotted config keys, e.g.
``template.spacing=0.75`` for the dense template.

Instruction counts do not move with the machine's load. Under callgrind, ``--callgrind`` counts
only the tracker's passes (no floor, OpenCV on one thread; one warm-up pass uncounted):

    OPENBLAS_NUM_THREADS=1 valgrind --tool=callgrind --instr-atstart=no \
        $(python -c 'import sys; print(sys.executable)') benchmarks/bench_min_of_n.py --callgrind
    # "Collected : N": N / (passes x frames) instructions per frame

Both settings matter: through a wrapper script such as pyenv's ``python`` shim valgrind counts
the shell, not Python (an empty profile, no "Collected"); and without OPENBLAS_NUM_THREADS=1 the
JᵀWJ syrk of the full stage (threaded by OpenBLAS from ~250 rows) adds its worker thread's
spin-waiting, which valgrind's serialised threads inflate ~10× (4.3 G instead of 0.39 G for the
dense template, 2026-12-15); the results are bit-identical either way.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_track  # noqa: E402  (the sample sets, the passes and their figures)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", default="control", help="sample set under sample_data/gripper")
    parser.add_argument("--passes", type=int, default=7)
    parser.add_argument("overrides", nargs="*", help="dotted config keys, key=value")
    parser.add_argument("--callgrind", action="store_true",
                        help="count instructions of the tracker's passes (run under valgrind --tool=callgrind "
                             "--instr-atstart=no)")
    args = parser.parse_args()
    frames, labels, truth = bench_track.load_set(args.set)
    if args.callgrind:
        count_instructions(frames, labels, args.overrides, args.passes)
        return
    f = bench_track.measure(frames, labels, truth, args.overrides, args.passes)
    print(f"{f['points']} points, min of {args.passes} passes: edges + fit {f['min_track']:.2f} ms/frame "
          f"(median over frames), floor {f['min_floor']:.2f} ms = {f['min_track'] / f['min_floor']:.2f}x; "
          f"CPU {f['min_cpu_track']:.2f} ms/frame (floor {f['min_cpu_floor']:.2f}); fiducial error "
          f"{f['error']:.4f} px, {f['total_iterations']} iterations")


def count_instructions(frames, labels, overrides, passes) -> None:
    """The tracker's passes with callgrind's instrumentation on (callgrind_control -i)."""
    import cv2

    from bemtrack_cli import build
    from bemtrack_cli.config import load_config
    from bemtrack_cli.core.track import Tracker

    cv2.setNumThreads(0)          # worker threads' spinning would count too
    config = load_config(bench_track.CONFIG, overrides)
    model = build.model_for_tracking(config, None)
    settings = build.settings_from_config(config)

    def one_pass():
        tracker = Tracker(model, settings, build.init_pose(config))
        for label, image in zip(labels, frames):
            tracker.step(label, image)

    one_pass()
    switch = ["callgrind_control", "-i"]
    subprocess.run([*switch, "on", str(os.getpid())], check=True, capture_output=True)
    for _ in range(passes):
        one_pass()
    subprocess.run([*switch, "off", str(os.getpid())], check=True, capture_output=True)
    print(f"{len(model.template_points)} points: {passes} passes x {len(frames)} frames counted; "
          f"instructions per frame = callgrind's 'Collected' / {passes * len(frames)}")


if __name__ == "__main__":
    main()
