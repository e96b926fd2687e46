#!/usr/bin/env python
"""The fidelity suite on several draws of its sets: is a figure general or one draw's luck?

    python scripts/fidelity_draws.py --seeds 0 1 2 3 4 [--set optimizer.hold=0] [-j 2]

For each seed, the sets of configs/fidelity.yaml are drawn (``bemtrack synth`` with that
``--seed``; ``--noise`` and ``--still`` as there) into ``--data`` (default data/fidelity_draws,
``seed<S>/<body>/<set>``; existing folders are reused, one drawn otherwise is refused) and
tracked with the suite's configs, ``--set`` overrides applied to every set, into ``--out``
(default results/fidelity_draws). It prints, per set, the mean / worst fiducial error (px) of
each draw, the mean over the draws and how many draws meet the issue-11 limits (a control set
0.3 px mean and 1.0 px worst, the others 0.6 px mean). Seed 0 is the set
`make_fidelity_data.py` writes by default, the one configs/fidelity.yaml checks. The suite's
thresholds are not checked here: they were set on seed 0.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import yaml

try:
    import bemtrack_cli  # noqa: F401
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bemtrack_cli.synth.sequences import NOISE_SIGMA, POSE_PARAMETERS
from bemtrack_cli.synth_cmd import write_synthetic_set

REPO = Path(__file__).resolve().parents[1]
SUITE = REPO / "configs" / "fidelity.yaml"
#: issue 11's limits, px: a control set's mean and worst fiducial error, the others' mean
CONTROL_LIMIT, CONTROL_WORST, OTHER_LIMIT = 0.3, 1.0, 0.6


def draw_sets(root: Path, seed: int, sets: list[dict], noise: float | None, still: tuple[str, ...]) -> None:
    """Write every suite set for ``seed`` under root that is not there yet; one drawn with
    another seed, noise or still parameters is refused (SystemExit with an Error line)."""
    wanted = {"seed": seed, "noise_sigma_grey": NOISE_SIGMA if noise is None else float(noise),
              "still": [name for name in POSE_PARAMETERS if name in still]}
    for entry in sets:
        body, kind = Path(entry["path"]).parts[-2:]
        folder = root / body / kind
        truth = folder / "truth.json"
        if not truth.is_file():
            write_synthetic_set(body, kind, folder, seed, noise, still)
            continue
        drawn = json.loads(truth.read_text())
        differs = {key: drawn.get(key, []) for key, value in wanted.items() if drawn.get(key, []) != value}
        if differs:
            raise SystemExit(f"Error: {folder} was drawn with {differs}, not {wanted}; "
                             "remove it or give another --data")


def seed_suite(base: dict, root: Path, overrides: list[str]) -> dict:
    """The suite file for one draw: the sets' paths under ``root`` (absolute), their configs
    from configs/, one variant with the overrides, no thresholds."""
    suite = {key: value for key, value in base.items() if key not in ("thresholds", "variants")}
    suite["config"] = str(REPO / "configs" / base["config"])
    suite["sets"] = [{**entry, "path": str(root.joinpath(*Path(entry["path"]).parts[-2:]).resolve()),
                      "config": str(REPO / "configs" / entry["config"])} for entry in base["sets"]]
    settings = dict(item.split("=", 1) for item in overrides)
    suite["variants"] = [{"name": "draw", "label": " ".join(overrides) or "defaults",
                          "set": {key: yaml.safe_load(value) for key, value in settings.items()}}]
    return suite


def table(results: dict[int, dict[str, tuple[float, float]]]) -> list[str]:
    """Lines: a set per row, each draw's mean / worst px, the mean over the draws, the draws
    within the limit."""
    seeds = sorted(results)
    names = list(results[seeds[0]])
    lines = [f"{'set':28s}" + "".join(f"{'seed ' + str(s):>14s}" for s in seeds)
             + f"{'mean':>8s}  within"]
    for name in names:
        control = name.endswith("control")
        limit, worst = (CONTROL_LIMIT, CONTROL_WORST) if control else (OTHER_LIMIT, float("inf"))
        values = [results[s][name] for s in seeds]
        means = [mean for mean, _ in values]
        within = sum(mean <= limit and top <= worst for mean, top in values)
        rule = f"≤ {limit:g}" + (f" / {worst:g}" if control else "")
        lines.append(f"{name:28s}" + "".join(f"{m:>8.3f} / {w:<4.2f}" for m, w in values)
                     + f"{sum(means) / len(means):>8.3f}  {within}/{len(means)} {rule}")
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--data", type=Path, default=REPO / "data" / "fidelity_draws")
    parser.add_argument("--out", type=Path, default=REPO / "results" / "fidelity_draws")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        help="config override KEY=VALUE for every set, as `bemtrack track --set`")
    parser.add_argument("--sets", nargs="*", help="only these suite sets (names, e.g. beam-control)")
    parser.add_argument("--noise", type=float, default=None, help="as `bemtrack synth --noise`")
    parser.add_argument("--still", nargs="*", default=[], choices=POSE_PARAMETERS,
                        help="as `bemtrack synth --still`")
    parser.add_argument("-j", "--jobs", type=int, default=1)
    args = parser.parse_args(argv)
    base = yaml.safe_load(SUITE.read_text())
    if args.sets:
        unknown = sorted(set(args.sets) - {entry["name"] for entry in base["sets"]})
        if unknown:
            parser.error(f"--sets: not in {SUITE.name}: {', '.join(unknown)}")
        base["sets"] = [entry for entry in base["sets"] if entry["name"] in args.sets]
    for item in args.overrides:
        if "=" not in item:
            parser.error(f"--set {item}: expected KEY=VALUE")
    results = {}
    for seed in args.seeds:
        root = args.data / f"seed{seed}"
        draw_sets(root, seed, base["sets"], args.noise, tuple(args.still))
        out = args.out / f"seed{seed}"
        out.mkdir(parents=True, exist_ok=True)
        suite_file = out / "suite.yaml"
        suite_file.write_text(yaml.safe_dump(seed_suite(base, root, args.overrides), sort_keys=False))
        command = [sys.executable, "-m", "bemtrack_cli.cli", "evaluate", "--suite", str(suite_file),
                   "-o", str(out), "--force", "--jobs", str(args.jobs)]
        done = subprocess.run(command, capture_output=True, text=True)
        if done.returncode != 0:
            print(done.stdout + done.stderr, file=sys.stderr)
            return done.returncode
        entries = json.loads((out / "suite.json").read_text())["entries"]
        results[seed] = {e["set"]: (e["summary"]["fiducial_mean_px"], e["summary"]["fiducial_max_px"])
                         for e in entries}
        print(f"seed {seed}: {len(entries)} sets tracked -> {out}", file=sys.stderr, flush=True)
    print("\n".join(table(results)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
