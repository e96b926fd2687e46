#!/usr/bin/env python
"""Peak memory (RSS) of `bemtrack track` on a video, against the number of frames.

    python benchmarks/bench_memory.py [--frames 500 2000] [--size 96 128] [--video]

Writes a small synthetic MJPG video per frame count (a dark disc drifting on a bright, noisy
background; the template is the disc's outline traced from a first-frame mask, in image
coordinates), tracks it in a fresh Python process with overlays off, and prints that process's
peak RSS (``resource.getrusage``, Linux ru_maxrss in KiB). Frames are decoded one at a time, so
the peak should not grow with the frame count; target: < 400 MB and flat from 500 to 2000
frames. ``--video`` also writes the overlays and an overlay video (encoded frame by frame).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]

CHILD = """
import resource, sys
from bemtrack_cli.cli import main
try:
    main(sys.argv[1:], standalone_mode=False)
finally:
    print("PEAK_RSS_KIB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)
"""


def write_video(path: Path, n_frames: int, rows: int, cols: int, seed: int = 0) -> np.ndarray:
    """The video, and the first frame's disc mask (uint8 0/255)."""
    rng = np.random.default_rng(seed)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (cols, rows))
    if not writer.isOpened():
        raise SystemExit("OpenCV cannot write MJPG .avi here")
    yy, xx = np.mgrid[:rows, :cols]
    radius = min(rows, cols) / 4
    first_mask = None
    for k in range(n_frames):
        cx = cols / 2 + 3 * np.sin(2 * np.pi * k / 200)
        cy = rows / 2 + 2 * np.cos(2 * np.pi * k / 300)
        inside = (xx - cx) ** 2 + (yy - cy) ** 2 <= radius ** 2
        frame = np.where(inside, 60.0, 200.0) + rng.normal(0, 3, (rows, cols))
        frame = cv2.GaussianBlur(frame, (0, 0), 1.0)
        writer.write(cv2.cvtColor(np.clip(frame, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR))
        if first_mask is None:
            first_mask = (inside * 255).astype(np.uint8)
    writer.release()
    return first_mask


def measure(n_frames: int, rows: int, cols: int, with_video: bool) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        mask = write_video(tmp / "clip.avi", n_frames, rows, cols)
        cv2.imwrite(str(tmp / "mask.png"), mask)
        (tmp / "disc.yaml").write_text(yaml.safe_dump({
            "template": {"mask": "mask.png"}, "mesh": {"nodes": 40},
            "material": {"E": 1.0e4, "nu": 0.45}, "edges": {"low": 20, "high": 60}}))
        args = ["track", str(tmp / "clip.avi"), "-c", str(tmp / "disc.yaml"), "-o", str(tmp / "run"),
                "-q"] + (["--video", str(tmp / "overlay.avi")] if with_video else ["--no-overlays"])
        started = time.perf_counter()
        done = subprocess.run([sys.executable, "-c", CHILD, *args], capture_output=True, text=True,
                              cwd=REPO, env={"PYTHONPATH": str(REPO), "PATH": ""})
        wall = time.perf_counter() - started
        peak = [ln for ln in done.stderr.splitlines() if ln.startswith("PEAK_RSS_KIB")]
        if done.returncode != 0 or not peak:
            raise SystemExit(f"track failed ({done.returncode}):\n{done.stderr[-2000:]}")
        poses = (tmp / "run" / "poses.csv").read_text().splitlines()
        return {"frames": n_frames, "size": f"{cols}x{rows}", "tracked_rows": len(poses) - 1,
                "peak_rss_mb": int(peak[-1].split()[1]) / 1024, "wall_s": round(wall, 1),
                "overlay_video": with_video}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[500, 2000])
    parser.add_argument("--size", type=int, nargs=2, default=[96, 128], metavar=("ROWS", "COLS"))
    parser.add_argument("--video", action="store_true", help="also write overlays + overlay video")
    args = parser.parse_args()
    results = [measure(n, *args.size, args.video) for n in args.frames]
    for r in results:
        print(json.dumps(r))
    growth = results[-1]["peak_rss_mb"] - results[0]["peak_rss_mb"]
    print(f"peak RSS {results[0]['peak_rss_mb']:.0f} MB at {results[0]['frames']} frames, "
          f"{results[-1]['peak_rss_mb']:.0f} MB at {results[-1]['frames']} frames "
          f"(growth {growth:+.0f} MB; target < 400 MB and flat)")


if __name__ == "__main__":
    main()
