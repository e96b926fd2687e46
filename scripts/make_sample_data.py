#!/usr/bin/env python
"""Write the synthetic sample sequences and their FEM ground truth.

    python scripts/make_sample_data.py --out sample_data

writes ``<out>/gripper/{control,occlusion,spurious,training}/`` (frames ``000.png`` …, ``poses.csv``,
``fiducials.csv``, ``contour.csv``, ``truth.json``) and ``<out>/README.md``. ``--cell`` also writes
``<out>/cell/control/``. Deterministic: the same seed gives byte-identical files.
The numerics live in ``bemtrack_cli.synth.sequences``; this script only writes files.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

try:
    import bemtrack_cli  # noqa: F401  (only checks that the package imports)
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import bemtrack_cli  # noqa: F401  (only checks that the package imports)
from bemtrack_cli.synth import sequences as synthetic
from bemtrack_cli.synth_cmd import REGENERATE, write_synthetic_set


def write_set(folder: Path, body: str, set_name: str, seed: int) -> dict:
    n = write_synthetic_set(body, set_name, folder, seed)
    covered = [f.covered_fraction for f in synthetic.make_sequence(body, set_name, seed)]
    return {"frames": n, "covered": covered}


README = """# Synthetic sample sequences (FEM ground truth)

Regenerate (deterministic, byte-identical for the same code and seed):

    {command}

Each set folder holds frames `000.png …` (640 wide × 480 high, 8-bit grey) and its truth. The true
deformation comes from a plane-stress linear **FEM** (scikit-fem, quadratic P2 triangles), not from
the tracker's BEM, so a BEM bug cannot hide inside the truth. The body of `gripper/` is the jaw of
`configs/gripper.yaml` (same contour, fiducials, E = 2.0e11 Pa, ν = 0.3, init pose x = 320,
y = 240, 0°, scale 1): its base (x = −160) is clamped and a uniform pressure on the finger's outer
edge ((150, −60) → (175, −45)) bends it; the load factor ramps 0 → 1 over the frames, where 1
moves the finger tip by 12 px. The pose drifts smoothly (rotation ≤ 4°, translation ≤ 15 px,
scale 0.98–1.02); frame 0 is undeformed at the init pose. Rendering: jaw grey 60 on background
200, polygons filled at 4× supersampling and area-averaged (anti-aliased), Gaussian blur
σ = 1 px, noise σ = 3 grey levels. Track with

    bemtrack track sample_data/gripper/<set> --config configs/gripper.yaml

## Sets (the paper's Table 1)
| folder | frames | what it is |
|---|---|---|
| `gripper/control` | 8 | the jaw only |
| `gripper/occlusion` | 8 | plus a tube (grey 130) sliding over the jaw's base, covering {covered} of the boundary length (per frame in `truth.json` → `occluder.covered_fraction`) |
| `gripper/spurious` | 8 | plus static background clutter, all drawn behind the jaw so its whole outline stays visible (jaw grey 60 against the background or against clutter of grey 95–120): 80 short fibres (2–3 px wide, 8–35 px long, within ±30° of the local boundary direction) lying from 6 px under to 14 px beyond the outline; wires almost parallel to the long edges, from under the jaw out to 3–8 px beyond it, and 4–8 px outside; bars and blobs touching it from outside; a shade patch whose edge passes the finger at a shallow angle; away from the jaw, lit patches (grey 120–160) holding blobs of exactly the jaw's grey, blobs of grey 10–30 or 40–220 and a dark line. Free items drift ≤ 0.6 px/frame |
| `gripper/training` | 4 | other poses, loads and clutter instances of the same kinds per frame (for training the edge classifier); frame 0 at the init pose |
{cell_row}
## Truth files (columns as in the README)
- `poses.csv`: `frame, x, y, rotation_deg, scale, load`: the true pose r′ = X + S·R(θ)·(r + u),
  R(θ) = [[cos θ, −sin θ], [sin θ, cos θ]] on (x, y), and the load factor (traction =
  load × `fem.traction_max` of `truth.json`).
- `fiducials.csv`: `frame, id, x, y`: image coordinates of the fiducials, pose(ref + u_FEM(ref)).
- `contour.csv`: `frame, point, x, y`: the true deformed boundary, the FEM boundary polygon
  (vertices and P2 mid-side nodes included), counter-clockwise in reference order from contour
  vertex 0, about 1 px apart.
- `truth.json`: the generator's parameters: seed, material, mesh, traction, poses, clutter or
  occluder polygons, covered fractions.

Coordinates: x = column, y = row, pixel centres at integers.
"""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1].strip() or None)
    parser.add_argument("--out", default="sample_data", help="output folder (default: sample_data)")
    parser.add_argument("--seed", type=int, default=0, help="generator seed (default: 0)")
    parser.add_argument("--cell", action="store_true", help="also write cell/control (round cell and pipette)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    covered = []
    for set_name in synthetic.SET_NAMES:
        summary = write_set(out / "gripper" / set_name, "gripper", set_name, args.seed)
        covered += [c for c in summary["covered"] if c is not None]
        print(f"wrote {out / 'gripper' / set_name} ({summary['frames']} frames)", file=sys.stderr)
    cell_row = ""
    if args.cell:
        write_set(out / "cell" / "control", "cell", "control", args.seed)
        cell_row = ("| `cell/control` | 8 | a round cell (radius 60 px, 96-gon, E = 1e4, ν = 0.45) held on its "
                    "left, indented from the right by a pipette (a dark bar, grey 40, part of the scene) |\n")
        print(f"wrote {out / 'cell' / 'control'} (8 frames)", file=sys.stderr)
    command = REGENERATE + (" --cell" if args.cell else "") + ("" if args.seed == 0 else f" --seed {args.seed}")
    span = f"{100 * min(covered):.1f}–{100 * max(covered):.1f} %"
    (out / "README.md").write_text(README.format(command=command, covered=span, cell_row=cell_row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
