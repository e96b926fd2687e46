"""`bemtrack synth` and scripts/make_sample_data.py: write a synthetic set (frames + FEM truth)."""

from __future__ import annotations

from pathlib import Path

import cv2

from . import __version__, files
from .errors import BemtrackError

COORD_FORMAT = "{:.4f}"  # 0.1 millipixel: far below any tracking error, keeps the CSVs small
REGENERATE = "python scripts/make_sample_data.py --out sample_data"


def _point_rows(frame: int, points) -> list[list]:
    return [[frame, i, COORD_FORMAT.format(x), COORD_FORMAT.format(y)] for i, (x, y) in enumerate(points)]


def write_synthetic_set(body: str, set_name: str, folder: Path, seed: int = 0,
                        noise: float | None = None, still: tuple[str, ...] = ()) -> int:
    """Render one set and write 000.png…, poses.csv, fiducials.csv, contour.csv, truth.json.

    ``noise``: the pixel noise's standard deviation in grey levels (None: the generator's
    default, ``synth.sequences.NOISE_SIGMA``); ``still``: pose parameters kept at frame 0's
    values (``synth.sequences.POSE_PARAMETERS``)."""
    try:
        from .synth import sequences as synthetic
        noise = synthetic.NOISE_SIGMA if noise is None else float(noise)
        frames = synthetic.make_sequence(body, set_name, seed, noise=noise, still=still)
    except ImportError as exc:
        raise BemtrackError(f"synthetic sets need scikit-fem ({exc.name} missing): "
                            "pip install 'bemtrack[test]'") from None
    folder.mkdir(parents=True, exist_ok=True)
    for stale in folder.glob("*.png"):
        stale.unlink()
    parameters = synthetic.sequence_parameters(body, set_name, seed, noise=noise, still=still)
    parameters["package_version"] = __version__
    parameters["regenerate"] = REGENERATE
    for k, frame in enumerate(frames):
        path = folder / f"{k:03d}.png"
        if not cv2.imwrite(str(path), frame.image, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
            raise BemtrackError(f"{path}: could not write frame")
    with files.CsvWriter(folder / "poses.csv", ["frame", "x", "y", "rotation_deg", "scale", "load"]) as out:
        out.write_rows([[k, COORD_FORMAT.format(f.pose.x), COORD_FORMAT.format(f.pose.y),
                         f"{f.pose.rotation_deg:.6f}", f"{f.pose.scale:.8f}",
                         f"{f.load:.6f}"] for k, f in enumerate(frames)])
    with files.CsvWriter(folder / "fiducials.csv", ["frame", "id", "x", "y"]) as out:
        out.write_rows([row for k, f in enumerate(frames) for row in _point_rows(k, f.fiducials_xy)])
    with files.CsvWriter(folder / "contour.csv", ["frame", "point", "x", "y"]) as out:
        out.write_rows([row for k, f in enumerate(frames) for row in _point_rows(k, f.contour_xy)])
    files.write_json(folder / "truth.json", parameters)
    return len(frames)
