#!/usr/bin/env python
"""Soak test of `bemtrack track --resume`: a long sequence tracked once straight through, and once
with SIGKILLs at random moments (no clean-up runs, as a power cut or the OOM killer) each followed
by `--resume`. The outputs must be the same, and the peak memory of each process flat.

    python benchmarks/bench_soak.py [--frames 2000] [--kills 5] [--seed 0] [--keep DIR]

Frames are small synthetic ones (160x120, a bright disk drifting on a dark background), so the
run is dominated by what is under test: row, overlay and state writes and their recovery.
Compared: every per-frame CSV byte for byte except poses.csv's ``seconds`` (a wall time), the
overlay file names (their labels print the ms per frame) and that each PNG decodes, run.json's
per-frame records (frame order, lost, quality). Exit 1 when anything differs.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
SIZE = (120, 160)                # rows, cols
RADIUS = 22.0

CONFIG = """\
template:
  contour: {contour}
mesh: {{nodes: 24}}
material: {{E: 1.0e4, nu: 0.3}}
init: {{x: {x}, y: {y}}}
edges: {{low: 20, high: 60, sigma: 1.0}}
track: {{min_quality: 0.3}}
fiducials: [[0, 0]]
"""


def disk_centre(k: int) -> tuple[float, float]:
    """The disk's centre in frame k: a slow Lissajous drift, sub-pixel from frame to frame."""
    return 80 + 12 * np.sin(k / 97.0), 60 + 8 * np.sin(k / 61.0)


def make_sequence(folder: Path, n_frames: int) -> Path:
    folder.mkdir(parents=True)
    rows, cols = np.mgrid[0:SIZE[0], 0:SIZE[1]].astype(float)
    for k in range(n_frames):
        cx, cy = disk_centre(k)
        inside = np.clip(RADIUS + 0.5 - np.hypot(cols - cx, rows - cy), 0, 1)   # anti-aliased edge
        cv2.imwrite(str(folder / f"{k:05d}.png"), (40 + 160 * inside).astype(np.uint8))
    t = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    contour = np.round(np.column_stack([RADIUS * np.cos(t), RADIUS * np.sin(t)]), 4).tolist()
    x, y = disk_centre(0)
    config = folder.parent / "soak.yaml"
    config.write_text(CONFIG.format(contour=contour, x=x, y=y))
    return config


def bemtrack(seq: Path, config: Path, out: Path, *extra: str) -> subprocess.Popen:
    code = "import sys; from bemtrack_cli.cli import main; main(sys.argv[1:])"
    return subprocess.Popen([sys.executable, "-c", code, "track", str(seq), "--config", str(config),
                             "-o", str(out), "-q", *extra], env={**os.environ, "PYTHONPATH": str(REPO)})


def watch(child: subprocess.Popen, out: Path, kill_at: int | None, rng) -> tuple[int, float, int]:
    """Wait for the child (SIGKILL it once state.json records ``kill_at`` frames, after a random
    0-40 ms more so the kill lands anywhere in a frame's writes); returns its exit code, peak
    RSS in MB (sampled every 20 ms) and the frames state.json recorded when it ended."""
    process, peak = psutil.Process(child.pid), 0
    while child.poll() is None:
        try:
            peak = max(peak, process.memory_info().rss)
        except psutil.Error:
            pass
        if kill_at is not None and frames_done(out) >= kill_at:
            time.sleep(rng.uniform(0, 0.04))
            child.send_signal(signal.SIGKILL)
            break
        time.sleep(0.02)
    return child.wait(), peak / 2**20, frames_done(out)


def frames_done(out: Path) -> int:
    try:
        return len(json.loads((out / "state.json").read_text())["done"])
    except (OSError, ValueError, KeyError):
        return 0


def differences(straight: Path, resumed: Path) -> list[str]:
    found = []
    for name in ("nodes.csv", "tractions.csv", "fiducials.csv", "contour.csv"):
        if (straight / name).read_bytes() != (resumed / name).read_bytes():
            found.append(f"{name} differs")

    def poses(path):
        with open(path / "poses.csv", newline="") as fh:
            return [{k: v for k, v in row.items() if k != "seconds"} for row in csv.DictReader(fh)]
    if poses(straight) != poses(resumed):
        found.append("poses.csv differs (apart from seconds)")
    names = sorted(p.name for p in (straight / "overlays").iterdir())
    if names != sorted(p.name for p in (resumed / "overlays").iterdir()):
        found.append("overlay files differ")
    unreadable = [p.name for p in (resumed / "overlays").iterdir() if cv2.imread(str(p)) is None]
    if unreadable:
        found.append(f"unreadable overlays: {unreadable[:5]}")

    def records(path):
        info = json.loads((path / "run.json").read_text())
        return [(r["frame"], r["lost"], r["quality"]) for r in info["frames"]], info["status"]
    if records(straight) != records(resumed):
        found.append("run.json frame records differ")
    leftovers = [p.name for p in resumed.rglob("*.tmp")] + [p.name for p in resumed.glob(".bemtrack.lock")]
    if leftovers:
        found.append(f"left behind: {leftovers}")
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=2000, help="sequence length (default 2000)")
    parser.add_argument("--kills", type=int, default=5, help="SIGKILLs during the run (default 5)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep", type=Path, help="work in this folder and keep it")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    work = args.keep or Path(tempfile.mkdtemp(prefix="bemtrack-soak-"))
    try:
        seq = work / "seq"
        if seq.exists():
            shutil.rmtree(work)
        config = make_sequence(seq, args.frames)

        started = time.perf_counter()
        code, straight_peak, _ = watch(bemtrack(seq, config, work / "straight"), work / "straight", None, rng)
        straight_s = time.perf_counter() - started
        print(f"uninterrupted: exit {code}, {args.frames} frames in {straight_s:.1f} s, "
              f"peak RSS {straight_peak:.0f} MB")

        targets = sorted(rng.choice(np.arange(1, args.frames - 1), size=args.kills, replace=False))
        out, segments = work / "killed", []
        for k, target in enumerate(targets):
            extra = ["--resume"] if k else []
            code, peak, done = watch(bemtrack(seq, config, out, *extra), out, int(target), rng)
            segments.append((code, peak, done))
            print(f"segment {k + 1}: killed (exit {code}) with {done} frames recorded, peak RSS {peak:.0f} MB")
        code, peak, done = watch(bemtrack(seq, config, out, "--resume"), out, None, rng)
        segments.append((code, peak, done))
        print(f"final --resume: exit {code}, {done} frames recorded, peak RSS {peak:.0f} MB")

        peaks = [p for _, p, _ in segments]
        problems = differences(work / "straight", out)
        if code != 0:
            problems.append(f"the final resume exited {code}")
        kills = sum(1 for c, _, _ in segments if c == -signal.SIGKILL)
        if kills < args.kills:
            problems.append(f"only {kills} of {args.kills} kills landed before the run ended")
        print(f"peak RSS per process: min {min(peaks):.0f} MB, max {max(peaks):.0f} MB "
              f"(uninterrupted {straight_peak:.0f} MB)")
        print("outputs identical to the uninterrupted run" if not problems else
              "DIFFERENT: " + "; ".join(problems))
        return 1 if problems else 0
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
