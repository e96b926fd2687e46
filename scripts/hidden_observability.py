#!/usr/bin/env python
"""How well the pose is pinned when part of the outline is hidden (issue 11, block occlusion).

    python scripts/hidden_observability.py configs/block.yaml --hide-below -60 -40 -31

For the undeformed template of a config, the fit's Gauss–Newton normal matrix over pose + all
modes is built from the normal motion of each template point (edges see only that), with the
config's prior on the penalised modes (α λ_j on the diagonal, as core/optimize.py adds it),
the contact-traction prior when ``optimizer.load_prior`` is on, and the fit's point weights.
Its inverse gives the standard deviation of each pose parameter per unit of edge noise (1 px
RMS, independent per point): for the whole outline, then with the points whose reference x is
below each ``--hide-below`` value (px, template frame) left out, as an occluder over the left
of the body would leave them. The free modes carry no prior, so a direction that only the
hidden points see shows up as a large deviation; ``scale info`` is the share of the scale's
information (1 / variance) the visible points keep. Linear, at the undeformed shape. The
per-frame hold (core/prior.py FrameHold) is left out: this is what the edges and the static
priors pin by themselves, before anything is held to the previous frame's value.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

try:
    import bemtrack_cli  # noqa: F401
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bemtrack_cli import build
from bemtrack_cli.config import load_config
from bemtrack_cli.core import prior
from bemtrack_cli.core.track import make_problem


def normal_rows(problem) -> np.ndarray:
    """(M, 4 + m): each template point's normal motion per unit of θ (rad), S, X, Y and mode."""
    centred = problem.ref - problem.ref.mean(axis=0)
    n = problem.ref_normals
    turn = n[:, 0] * -centred[:, 1] + n[:, 1] * centred[:, 0]
    stretch = np.einsum("ij,ij->i", n, centred)
    return np.column_stack([turn, stretch, n, prior.normal_rows(problem.B_flat, n)])


def pose_deviations(problem, visible: np.ndarray) -> np.ndarray:
    """Standard deviations of (θ deg, S, X px, Y px) per px of edge noise, from ``visible`` points."""
    J = normal_rows(problem)
    prior = np.concatenate([np.zeros(4), problem.alpha * np.asarray(problem.energy)])
    weights = problem.point_weights * visible
    normal = (J * weights[:, None]).T @ J + np.diag(prior)
    if problem.load_prior is not None:          # optimizer.load_prior: its half Hessian
        normal += problem.load_prior.normal_terms(np.zeros(len(normal)), len(normal))[0]
    normal += 1e-12 * np.abs(normal).max() * np.eye(len(normal))
    deviation = np.sqrt(np.diag(np.linalg.inv(normal))[:4])
    deviation[0] = np.degrees(deviation[0])
    return deviation


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", type=Path)
    parser.add_argument("--hide-below", type=float, nargs="*", default=[-60.0, -40.0, -31.0],
                        help="hide the template points with reference x below this (px); several")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        help="config override KEY=VALUE, as `bemtrack track --set`")
    args = parser.parse_args(argv)
    config = load_config(args.config, args.overrides)
    model = build.model_for_tracking(config, None)
    problem = make_problem(model, build.settings_from_config(config))
    print(f"{args.config}: {model.n_modes} modes, {int(np.sum(problem.energy == 0))} free; "
          "standard deviation per px of edge noise")
    print(f"{'hidden':>16s} {'theta deg':>11s} {'scale':>11s} {'x px':>11s} {'y px':>11s}"
          f" {'scale info':>11s}")
    rows = [("none", np.ones(len(problem.ref), bool))]
    rows += [(f"x < {cut:g} px", problem.ref[:, 0] >= cut) for cut in args.hide_below]
    whole = pose_deviations(problem, rows[0][1])
    for label, visible in rows:
        deviation = pose_deviations(problem, visible)
        share = (whole[1] / deviation[1]) ** 2      # the scale's information the visible part keeps
        print(f"{label:>16s} " + " ".join(f"{value:11.3g}" for value in deviation) + f" {share:11.2g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
