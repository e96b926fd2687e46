#!/usr/bin/env python
"""Per-frame fit time of the deformation priors on the fidelity sets (issue 11).

    python benchmarks/bench_prior.py [--bodies block beam] [--sets control occlusion] [--repeat 3] [--own]

For each body's set (written by ``bemtrack synth`` into a temporary folder, 8 frames), the same
frames are tracked with the body's config (configs/<body>.yaml, loads declared) under three priors:

- ``hold``: the default with declared loads — the 'unobserved' prior plus the per-frame hold of
  the directions a frame's matched edges do not see (core/prior.py FrameHold);
- ``unobserved``: the same static prior without the hold (``optimizer.hold=0``);
- ``energy``: the regularization prior, the strain energy on every mode (``optimizer.prior=energy``).

The figure is the median over frames of the CPU time of the fit (``core.track.fit``: the solver,
the hold's update included) plus the covered-point test that comes with the hold
(``Tracker.covered``, core/occlusion.py); edge detection and the nearest-edge field are the same
for all three and left out, each frame's least over --repeat passes that interleave the priors. CPU time with
BLAS on one thread, because wall-clock medians on a shared 2-core machine moved by ±40 % between
identical passes (measured while writing this); the least over passes, because CPU time too grew
by up to 30 % between identical passes at load 5–6 on the 2 cores (18:54, 2026-12-15). Target (issue 11):
``hold`` at most 20 % more per frame than ``energy``. Iterations per frame are printed as well,
since a prior that fits in fewer iterations is cheaper per frame even when each iteration costs more,
and so is ``per iter.``: hold/energy of the fit CPU time summed over the frames divided by the
iterations — the cost of the prior's own work (the hold's update, its terms in
every iteration) apart from how many iterations the fit takes; ``--own`` times that work itself.
``frame ms h/e`` and ``frame h/e``: the whole frame (``Tracker.step``: edge detection, the
nearest-edge field, the fit and the frame's geometry), median over frames of the least over
passes, hold and energy, and their ratio: what a frame of a run costs with each prior.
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
from bemtrack_cli.core import prior, track  # noqa: E402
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


class HoldClock:
    """CPU seconds spent in the hold's own code (``FrameHold.update`` and the per-iteration
    ``Hold.normal_terms`` / ``Hold.cost`` that core/optimize.py calls), while installed."""

    def __init__(self):
        self.seconds = 0.0
        self.originals = {}

    def _timed(self, function):
        def timed(*args, **kwargs):
            start = time.process_time()
            try:
                return function(*args, **kwargs)
            finally:
                self.seconds += time.process_time() - start
        return timed

    def __enter__(self):
        self.originals = {(prior.FrameHold, "update"): prior.FrameHold.update,
                          (prior.Hold, "normal_terms"): prior.Hold.normal_terms,
                          (prior.Hold, "cost"): prior.Hold.cost}
        for (owner, name), function in self.originals.items():
            setattr(owner, name, self._timed(function))
        return self

    def __exit__(self, *exc):
        for (owner, name), function in self.originals.items():
            setattr(owner, name, function)


def one_pass(frames, labels, config) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit CPU seconds (with the covered-point test), iterations and whole-frame CPU seconds
    (``Tracker.step``: edges, nearest-edge field, fit, geometry) of each frame of one tracking
    pass (every fit call of a frame summed, retries included)."""
    model = build.model_for_tracking(config, None)
    tracker = Tracker(model, build.settings_from_config(config), build.init_pose(config))
    timed, original = CpuTimedFit(track.fit), track.fit
    track.fit = timed
    tracker.covered = covered = CpuTimedFit(tracker.covered)      # this tracker's own, an attribute
    seconds, iterations, whole = [], [], []
    try:
        for label, image in zip(labels, frames):
            calls, tests = len(timed.seconds), len(covered.seconds)
            start = time.process_time()
            iterations.append(tracker.step(label, image).iterations)
            whole.append(time.process_time() - start)
            seconds.append(sum(timed.seconds[calls:]) + sum(covered.seconds[tests:]))
    finally:
        track.fit = original
    return np.array(seconds), np.array(iterations, dtype=float), np.array(whole)


def bench_set(folder: Path, body: str, repeat: int, own: bool = False) -> dict:
    """Per prior: (median over frames of the frame's least fit CPU time over the passes, mean
    iterations per frame, that CPU time summed over frames per iteration).

    The fits are deterministic (same iterations every pass), so a frame's least time over the
    interleaved passes is the one least disturbed by the other processes on the machine.
    ``own``: also "own", the hold's own CPU seconds per frame (:class:`HoldClock`; the least
    over --repeat further passes)."""
    source = readers.open_sequence(folder)
    labels = list(source.labels)
    frames = [source.read(i) for i in range(len(source))]
    configs = {name: load_config(REPO / "configs" / f"{body}.yaml", overrides)
               for name, overrides in PRIORS.items()}
    timings = {name: [] for name in PRIORS}
    frame_timings = {name: [] for name in PRIORS}
    iterations = {}
    for _ in range(repeat):
        for name, config in configs.items():
            seconds, iters, whole = one_pass(frames, labels, config)
            timings[name].append(seconds)
            frame_timings[name].append(whole)
            iterations[name] = iters
    result = {}
    if own:             # separate passes: the clock's own calls would add to the figures above
        least = np.inf
        for _ in range(repeat):
            with HoldClock() as clock:
                one_pass(frames, labels, configs["hold"])
            least = min(least, clock.seconds / len(frames))
        result["own"] = least
    for name, passes in timings.items():
        least = np.min(passes, axis=0)                    # per frame, over the passes
        result[name] = (float(np.median(least)), float(np.mean(iterations[name])),
                        float(least.sum() / iterations[name].sum()),
                        float(np.median(np.min(frame_timings[name], axis=0))))
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bodies", nargs="*", default=["block", "cell-push", "beam"])
    parser.add_argument("--sets", nargs="*", default=["control", "occlusion"])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--own", action="store_true",
                        help="also time the hold's own code per frame (extra passes)")
    args = parser.parse_args(argv)
    print(f"{'set':26s} " + " ".join(f"{name + ' ms':>14s}" for name in PRIORS)
          + f" {'hold/energy':>12s} {'per iter.':>10s} {'frame ms h/e':>14s} {'frame h/e':>10s}"
          "  iterations (hold/unobserved/energy)")
    with tempfile.TemporaryDirectory() as tmp:
        for body in args.bodies:
            for set_name in args.sets:
                folder = Path(tmp) / body / set_name
                write_synthetic_set(body, set_name, folder)
                result = bench_set(folder, body, args.repeat, args.own)
                own = f"  own {1e3 * result.pop('own'):.2f} ms" if args.own else ""
                ms = {name: 1e3 * seconds for name, (seconds, _, _, _) in result.items()}
                frame_ms = {name: 1e3 * result[name][3] for name in PRIORS}
                iters = "/".join(f"{result[name][1]:.1f}" for name in PRIORS)
                per_iteration = result["hold"][2] / result["energy"][2]
                frames = f"{frame_ms['hold']:6.1f}/{frame_ms['energy']:<6.1f}"
                print(f"{body + '/' + set_name:26s} " + " ".join(f"{ms[name]:14.1f}" for name in PRIORS)
                      + f" {ms['hold'] / ms['energy']:12.2f} {per_iteration:10.2f} {frames:>14s}"
                      f" {frame_ms['hold'] / frame_ms['energy']:10.2f}  {iters}{own}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
