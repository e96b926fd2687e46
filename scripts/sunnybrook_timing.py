"""Per-frame tracking time of the shipped cardiac config against the config before issue 12.

    BEMTRACK_SUNNYBROOK=/data/sunnybrook PYTHONPATH=$PWD python scripts/sunnybrook_timing.py [--repeats 3]

Tracks slices 4-6 of SC-HF-I-1 and SC-HF-I-4 backward from the expert ED contour with each
config in turn (alternating, so both see the same machine load), and prints per patient the
minimum over repeats of each run's median ms/frame and the ratio shipped / previous. The run
folders go to a temporary directory. See docs/cardiac.md, section 6 ("Speed").
"""

from __future__ import annotations

import argparse
import logging
import tempfile
from pathlib import Path

import numpy as np

from bemtrack_cli import cardiac

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "lv-sunnybrook.yaml"
#: `--set`s that turn the shipped config back into the one before issue 12
PREVIOUS = ["classifier.kind=none", "error.flow_weight=0", "error.scale=1.0",
            "optimizer.regularization=0.5"]
PATIENTS = ("SC-HF-I-1", "SC-HF-I-4")
SLICES = (4, 5, 6)


def median_frame_ms(patient: cardiac.Patient, slice_index: int, extra: list[str], out: Path) -> float:
    """One backward track of a slice (the job `cardiac eval` runs); its median ms/frame."""
    job = (str(patient.dicom), str(CONFIG), cardiac.patient_overrides(patient, slice_index) + extra,
           str(out), ",".join(map(str, patient.frames(slice_index, "bwd"))), slice_index, None, False)
    seconds = cardiac._track_job(job)
    if isinstance(seconds, str):
        raise SystemExit(seconds)
    return float(np.median(seconds) * 1e3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    logging.disable(logging.WARNING)       # the 16-bit threshold hint, once per run
    root = cardiac.default_data_root()
    times: dict[tuple[str, str, int], list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            for name in PATIENTS:
                patient = cardiac.load_patient(root / name)
                for config, extra in (("previous", PREVIOUS), ("shipped", [])):
                    for s in SLICES:
                        ms = median_frame_ms(patient, s, extra, Path(tmp) / f"{name}-{config}-{s}")
                        times.setdefault((name, config, s), []).append(ms)
    for name in PATIENTS:
        best = {c: [min(times[(name, c, s)]) for s in SLICES] for c in ("previous", "shipped")}
        print(f"{name}: previous {' '.join(f'{v:.1f}' for v in best['previous'])} ms/frame, "
              f"shipped {' '.join(f'{v:.1f}' for v in best['shipped'])} ms/frame "
              f"(slices {SLICES}); ratio {np.mean(best['shipped']) / np.mean(best['previous']):.2f}")


if __name__ == "__main__":
    main()
