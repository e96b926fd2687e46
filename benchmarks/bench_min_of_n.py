#!/usr/bin/env python
"""Min-of-N per-frame cost of the tracker's own step, for A/B runs against another checkout.

    PYTHONPATH=$PWD python benchmarks/bench_min_of_n.py [--set control] [--passes 7] [override ...]
    # the same code before a change:
    git archive main | tar -x -C /tmp/old && (cd /tmp/old && PYTHONPATH=$PWD python \
        /path/to/benchmarks/bench_min_of_n.py)

bench_track.py reports medians against the full-frame floor measured beside them; on a shared
machine the load changes between runs, and the minimum over passes is the figure least disturbed
by other jobs. Prints the minimum over passes of the process CPU time per frame (whole step) and
of the per-pass median edges + fit wall time, with the fiducial error and total iterations (which
must not change between A and B when a change is only about speed). Overrides are dotted config
keys, e.g. ``template.spacing=0.75`` for the dense template.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_track  # noqa: E402  (the sample-set loader and config of the main benchmark)

from bemtrack_cli import build  # noqa: E402
from bemtrack_cli.config import load_config  # noqa: E402
from bemtrack_cli.core.track import Tracker  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", default="control", help="sample set under sample_data/gripper")
    parser.add_argument("--passes", type=int, default=7)
    parser.add_argument("overrides", nargs="*", help="dotted config keys, key=value")
    args = parser.parse_args()
    frames, labels, truth = bench_track.load_set(args.set)
    config = load_config(bench_track.CONFIG, args.overrides)
    model = build.model_for_tracking(config, None)
    settings = build.settings_from_config(config)
    cpu, wall = [], []
    for _ in range(args.passes):
        tracker = Tracker(model, settings, build.init_pose(config))
        start = time.process_time()
        results = [tracker.step(label, image) for label, image in zip(labels, frames)]
        cpu.append((time.process_time() - start) / len(frames))
        wall.append(np.median([r.timings["edges"] + r.timings["classify"] + r.timings["fit"] for r in results]))
    errors = [np.linalg.norm(r.fiducials_xy - truth[r.label], axis=1).mean() for r in results]
    print(f"{len(model.template_points)} points, min of {args.passes} passes: CPU {min(cpu) * 1e3:.2f} ms/frame, "
          f"edges + fit {min(wall) * 1e3:.2f} ms/frame (median over frames); fiducial error "
          f"{np.mean(errors):.4f} px, {sum(r.iterations for r in results)} iterations")


if __name__ == "__main__":
    main()
