#!/usr/bin/env python
"""Per-frame fit time of the deformation priors on the fidelity sets (issue 11).

    python benchmarks/bench_prior.py [--bodies block beam] [--sets control occlusion] [--repeat 3]

For each body's set (written by ``bemtrack synth`` into a temporary folder, 8 frames), the same
frames are tracked with the body's config (configs/<body>.yaml, loads declared) under three priors:

- ``hold``: the default with declared loads — the 'unobserved' prior plus the per-frame hold of
  the directions a frame's matched edges do not see (core/prior.py FrameHold);
- ``unobserved``: the same static prior without the hold (``optimizer.hold=0``);
- ``energy``: the regularization prior, the strain energy on every mode (``optimizer.prior=energy``).

The figure is the median over frames of the CPU time of the fit (``core.track.fit``: the solver,
the hold's update included; edge detection and the nearest-edge field are the same for all three
and left out), from the median of --repeat passes that interleave the priors. CPU time with BLAS
on one thread, because wall-clock medians on a shared 2-core machine moved by ±40 % between
identical passes (measured while writing this). Target (issue 11):
``hold`` at most 20 % more per frame than ``energy``. Iterations per frame are printed as well,
since a prior that fits in fewer iterations is cheaper per frame even when each iteration costs more.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # before numpy: CPU time = this thread's work
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bemtrack_cli import build, readers  # noqa: E402
from bemtrack_cli.config import load_config  # noqa: E402
from bemtrack_cli.core import track  # noqa: E402
from bemtrack_cli.core.track import Tracker  # noqa: E402
from bemtrack_cli.synth_cmd import write_synthetic_set  # noqa: E402

PRIORS = {"hold": [], "unobserved": ["optimizer.hold=0"], "energy": ["optimizer.prior=energy"]}


class CpuTimedFit:
    """``core.track.fit`` with the CPU seconds of each call recorded (the tracker calls it by
    that module-level name)."""

    def __init__(self, fit):
        self.fit, self.seconds = fit, []

    def __call__(self, *args, **kwargs):
        start = time.process_time()
        try:
            return self.fit(*args, **kwargs)
        finally:
            self.seconds.append(time.process_time() - start)


def one_pass(frames, labels, config) -> tuple[float, float]:
    """Median fit CPU seconds and mean iterations per frame of one tracking pass."""
    model = build.model_for_tracking(config, None)
    tracker = Tracker(model, build.settings_from_config(config), build.init_pose(config))
    timed, original = CpuTimedFit(track.fit), track.fit
    track.fit = timed
    try:
        iterations = [tracker.step(label, image).iterations for label, image in zip(labels, frames)]
    finally:
        track.fit = original
    return float(np.median(timed.seconds)), float(np.mean(iterations))


def bench_set(folder: Path, body: str, repeat: int) -> dict:
    source = readers.open_sequence(folder)
    labels = list(source.labels)
    frames = [source.read(i) for i in range(len(source))]
    configs = {name: load_config(REPO / "configs" / f"{body}.yaml", overrides)
               for name, overrides in PRIORS.items()}
    timings = {name: [] for name in PRIORS}
    iterations = {}
    for _ in range(repeat):
        for name, config in configs.items():
            seconds, iters = one_pass(frames, labels, config)
            timings[name].append(seconds)
            iterations[name] = iters
    return {name: (float(np.median(t)), iterations[name]) for name, t in timings.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bodies", nargs="*", default=["block", "cell-push", "beam"])
    parser.add_argument("--sets", nargs="*", default=["control", "occlusion"])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    print(f"{'set':26s} " + " ".join(f"{name + ' ms':>14s}" for name in PRIORS)
          + f" {'hold/energy':>12s}  iterations (hold/unobserved/energy)")
    with tempfile.TemporaryDirectory() as tmp:
        for body in args.bodies:
            for set_name in args.sets:
                folder = Path(tmp) / body / set_name
                write_synthetic_set(body, set_name, folder)
                result = bench_set(folder, body, args.repeat)
                ms = {name: 1e3 * seconds for name, (seconds, _) in result.items()}
                iters = "/".join(f"{result[name][1]:.1f}" for name in PRIORS)
                print(f"{body + '/' + set_name:26s} " + " ".join(f"{ms[name]:14.1f}" for name in PRIORS)
                      + f" {ms['hold'] / ms['energy']:12.2f}  {iters}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
