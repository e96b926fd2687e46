#!/usr/bin/env python
"""Precompute wall time (assembly + SVD + QR + modes + maps) versus mesh size.

    python benchmarks/bench_precompute.py [--repeat 3]

Prints the median time for N = 16, 45 (the 90-node gripper), 128 and 256 elements, the process
CPU time of the same builds (all threads; less sensitive to other jobs than wall time), the fitted
scaling exponent t ∝ N^k and the load average. Targets on a 2-core machine (issue 13): 90-node
gripper ≤ 0.3 s, 256 elements ≤ 2 s.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from bemtrack_cli.core import bem
from bemtrack_cli.core.mesh import build_mesh
from bemtrack_cli.core.model import build_model

GRIPPER = np.array([[-160, -25], [110, -25], [150, -60], [175, -45], [135, 25], [-160, 25]], float)
FIDUCIALS = np.array([[-130, 0], [-60, 0], [0, 0], [60, 0], [110, 0], [150, -45]], float)


def timed(fn, repeat):
    """Median wall and process CPU seconds of ``repeat`` calls."""
    wall, cpu = [], []
    for _ in range(repeat):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return float(np.median(wall)), float(np.median(cpu))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    material = bem.Material(2e11, 0.3)
    build_model(build_mesh(GRIPPER, 16), material)          # warm-up (imports, BLAS threads)
    sizes, seconds = [], []
    print(f"{'elements':>8} {'assemble s':>11} {'full model s':>13} {'model cpu s':>12}")
    for n_el in (16, 45, 128, 256):
        mesh = build_mesh(GRIPPER, 2 * n_el)
        t_assemble, _ = timed(lambda: bem.assemble(mesh, material), args.repeat)
        t_model, cpu_model = timed(lambda: build_model(mesh, material, fiducials=FIDUCIALS), args.repeat)
        sizes.append(n_el)
        seconds.append(t_model)
        print(f"{n_el:>8} {t_assemble:>11.3f} {t_model:>13.3f} {cpu_model:>12.3f}")
    slope = np.polyfit(np.log(sizes[1:]), np.log(seconds[1:]), 1)[0]
    print(f"scaling exponent (45..256 elements): t ~ N^{slope:.2f}")
    print(f"targets: 45 elements {seconds[1]:.3f} s (<= 0.3), 256 elements {seconds[3]:.3f} s (<= 2)")
    print(f"load average during the run: {' '.join(f'{v:.1f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
