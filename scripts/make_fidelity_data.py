#!/usr/bin/env python
"""Write the deformation-fidelity sets (issue 11) and their FEM truth, loads included.

    python scripts/make_fidelity_data.py --out data/fidelity [--seed 0] [--noise 3] [--still rotation]

writes ``<out>/<body>/<set>/`` for the bodies block, cell-push, cell-aspiration and beam and the
sets control, occlusion and spurious (the layout configs/fidelity.yaml expects). Deterministic.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

try:
    import bemtrack_cli  # noqa: F401
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bemtrack_cli.synth.sequences import POSE_PARAMETERS
from bemtrack_cli.synth_cmd import write_synthetic_set

BODIES = ("block", "cell-push", "cell-aspiration", "beam")
SETS = ("control", "occlusion", "spurious")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("data/fidelity"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--bodies", nargs="*", default=list(BODIES))
    parser.add_argument("--sets", nargs="*", default=list(SETS))
    parser.add_argument("--noise", type=float, default=None,
                        help="pixel noise in grey levels (default: the generator's 3; 0 = none)")
    parser.add_argument("--still", nargs="*", default=[], choices=POSE_PARAMETERS,
                        help="pose parameters kept at frame 0's values (the others drift as drawn)")
    args = parser.parse_args(argv)
    for body in args.bodies:
        for set_name in args.sets:
            n = write_synthetic_set(body, set_name, args.out / body / set_name, args.seed, args.noise,
                                    tuple(args.still))
            print(f"{body}/{set_name}: {n} frames", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
