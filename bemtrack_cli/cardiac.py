"""Helpers for the Sunnybrook cardiac job (patient SC-HF-I-1, see docs/cardiac.md).

The job: start the template from an expert end-diastolic (ED) endocardial contour, track a
short-axis slice through the cardiac cycle to end-systole (ES), and score the tracked ES contour
against the expert ES contour. This module does the bookkeeping around ``bemtrack track`` /
``bemtrack evaluate``:

* finding the expert contour files of a slice/phase (``IM-0001-NNNN-icontour-manual.txt``,
  image ``N`` = slice ``(N-1)//20``, phase ``(N-1)%20``);
* converting them to image coordinates (:data:`EXPERT_OFFSET`) and to truth ``contour.csv``
  rows (``frame`` = phase label, as ``bemtrack track`` labels DICOM frames);
* training the NN edge classifier on expert contours of several slices at once (``bemtrack
  train-classifier --slice K`` trains on one slice; this builds the same artifact from
  (slice, phase) frames of a multi-slice series), optionally on the contours moved onto the
  image edge by the measured ``edges.offset`` (:func:`measure_edge_offset`);
* per-slice scores, forward/backward fusion, the hold-still floor and the enclosed area over the
  cycle (``area.png``).

Also a small command line for the walkthrough in docs/cardiac.md::

    python -m bemtrack_cli.cardiac truth  CONTOURS --slice 5 -o truth.csv [--phases 18,7]
    python -m bemtrack_cli.cardiac area   RUN_DIR CONTOURS --slice 5 [-o RUN_DIR/area.png]

Coordinate convention of the expert files (measured, see :func:`expert_offset_fit`): the
points are ``x y`` with x = column, y = row, but their origin is the *corner* of pixel (0, 0):
image coordinates (pixel centres, as bemtrack uses) are the file's minus 0.5 px in x and y.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from . import files, readers
from .core import classifier as clf
from .core.edges import detect_edges
from .core.evaluate import contour_metrics, distance_to_polygon, polygon_area
from .errors import InputError

log = logging.getLogger(__name__)

__all__ = ["PHASES_PER_SLICE", "ED_PHASE", "ES_PHASE", "EXPERT_OFFSET", "PIXEL_SIZE_MM",
           "ExpertContours", "find_expert_contours", "image_number", "slice_phase",
           "read_expert_contour", "truth_rows", "write_truth_csv", "write_points_csv",
           "band_means", "expert_offset_fit", "run_contours", "run_areas", "score_es",
           "hold_still", "signed_distances", "offset_contour", "fuse_contours", "measure_edge_offset",
           "train_classifier_on_slices", "slice_overrides", "plot_areas", "main"]

PHASES_PER_SLICE = 20
ED_PHASE = 18
ES_PHASE = 7
#: (dx, dy) added to the expert file's points to get image (pixel-centre) coordinates.
EXPERT_OFFSET = (-0.5, -0.5)
#: PixelSpacing of SC-HF-I-1, mm/px.
PIXEL_SIZE_MM = 1.367188

_CONTOUR_NAME = re.compile(r"IM-\d+-(\d+)-([io])contour-manual\.txt$")


def image_number(slice_index: int, phase: int, phases: int = PHASES_PER_SLICE) -> int:
    """DICOM image number N (InstanceNumber, file N.dcm) of a slice and phase."""
    return slice_index * phases + phase + 1


def slice_phase(number: int, phases: int = PHASES_PER_SLICE) -> tuple[int, int]:
    """(slice, phase) of image number N: ((N-1)//20, (N-1)%20)."""
    return (number - 1) // phases, (number - 1) % phases


@dataclass(frozen=True)
class ExpertContours:
    """Expert contour files of one patient: (slice, phase) -> path, endo- and epicardial."""
    folder: Path
    endo: Mapping[tuple[int, int], Path]
    epi: Mapping[tuple[int, int], Path]

    def slices(self, phases: Sequence[int] = (ED_PHASE, ES_PHASE)) -> list[int]:
        """Slices with an endocardial contour at every one of ``phases`` (default ED and ES)."""
        found = {s for s, _ in self.endo}
        return sorted(s for s in found if all((s, p) in self.endo for p in phases))

    def endo_path(self, slice_index: int, phase: int) -> Path:
        try:
            return self.endo[(slice_index, phase)]
        except KeyError:
            have = sorted(p for s, p in self.endo if s == slice_index)
            raise InputError(f"{self.folder}: no expert endocardial contour for slice "
                             f"{slice_index} phase {phase} (image "
                             f"{image_number(slice_index, phase)}); this slice has phases "
                             f"{have or 'none'}") from None


def find_expert_contours(folder: str | Path, phases: int = PHASES_PER_SLICE) -> ExpertContours:
    """Index ``IM-0001-NNNN-{i,o}contour-manual.txt`` files by (slice, phase)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: contour folder not found")
    endo, epi = {}, {}
    for path in sorted(folder.iterdir()):
        match = _CONTOUR_NAME.search(path.name)
        if match is None:
            continue
        key = slice_phase(int(match.group(1)), phases)
        (endo if match.group(2) == "i" else epi)[key] = path
    if not endo:
        raise InputError(f"{folder}: no IM-*-icontour-manual.txt files")
    return ExpertContours(folder, endo, epi)


def read_expert_contour(path: str | Path, offset: Sequence[float] = EXPERT_OFFSET) -> np.ndarray:
    """An expert contour in image coordinates: ``(n, 2)`` (x, y), file points + ``offset``."""
    return files.read_points_file(path) + np.asarray(offset, dtype=np.float64)


def truth_rows(contours: Mapping[int, np.ndarray]) -> list[list]:
    """``contour.csv`` rows (frame, point, x, y) with frame = the phase label."""
    rows = []
    for phase in sorted(contours):
        rows += [[int(phase), i, float(x), float(y)] for i, (x, y) in enumerate(contours[phase])]
    return rows


def write_truth_csv(path: str | Path, contours: Mapping[int, np.ndarray]) -> Path:
    """Write a truth ``contour.csv`` for ``bemtrack evaluate --truth``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with files.CsvWriter(path, ["frame", "point", "x", "y"]) as writer:
        writer.write_rows(truth_rows(contours))
    return path


def write_points_csv(path: str | Path, points: np.ndarray) -> Path:
    """Write an ``x,y`` CSV (for ``template.contour_file``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with files.CsvWriter(path, ["x", "y"]) as writer:
        writer.write_rows([[float(x), float(y)] for x, y in points])
    return path


# --- checks of the expert contours against their images ---------------------------------------

def band_means(image: np.ndarray, contour: np.ndarray, width: float = 2.0) -> tuple[float, float]:
    """Mean intensity of the pixels within ``width`` px inside and outside the contour."""
    rows, cols = image.shape[:2]
    lo = np.maximum(np.floor(contour.min(axis=0) - width - 1), 0).astype(int)
    hi = np.minimum(np.ceil(contour.max(axis=0) + width + 1), [cols - 1, rows - 1]).astype(int)
    xs, ys = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
    centres = np.column_stack([xs.ravel(), ys.ravel()]).astype(np.float64)
    inside = clf.points_in_polygon(centres, contour)
    near = distance_to_polygon(centres, contour) <= width
    values = image[centres[:, 1].astype(int), centres[:, 0].astype(int)].astype(np.float64)
    return float(values[near & inside].mean()), float(values[near & ~inside].mean())


def _outward_normals(contour: np.ndarray) -> np.ndarray:
    tangent = np.roll(contour, -1, axis=0) - np.roll(contour, 1, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1), 1e-12)[:, None]
    normals = np.column_stack([tangent[:, 1], -tangent[:, 0]])
    if np.mean(np.sum((contour - contour.mean(axis=0)) * normals, axis=1)) < 0:
        normals = -normals
    return normals


def expert_offset_fit(image: np.ndarray, contour: np.ndarray, reach: float = 3.0,
                      sigma: float = 0.7) -> tuple[float, float, float]:
    """Where the image's bright-to-dark edge lies relative to a contour: ``(d0, tx, ty)``.

    Along each point's outward normal n the steepest intensity drop within ``reach`` px is at
    ``s``; a least-squares fit ``s = d0 + (tx, ty)·n`` splits it into a uniform inward/outward
    offset ``d0`` (the expert's drawing habit) and a translation ``(tx, ty)``: the image edge is
    at the contour + (tx, ty), so a coordinate-convention error shows up as a translation.
    """
    import cv2

    from .core.edges import _bilinear
    smooth = cv2.GaussianBlur(image.astype(np.float32), (0, 0), sigma) if sigma > 0 else image
    normals = _outward_normals(contour)
    steps = np.arange(-reach, reach + 1e-9, 0.25)
    profile = np.stack([_bilinear(smooth, contour + s * normals) for s in steps], axis=1)
    drop = np.gradient(profile, steps, axis=1)
    s_edge = steps[np.argmin(drop, axis=1)]
    A = np.column_stack([np.ones(len(contour)), normals])
    coef, *_ = np.linalg.lstsq(A, s_edge, rcond=None)
    return float(coef[0]), float(coef[1]), float(coef[2])


# --- runs: contours, areas, scores ------------------------------------------------------------

def run_contours(run_dir: str | Path) -> dict[int, np.ndarray]:
    """The tracked contour (deformed template points) of every frame in RUN_DIR/contour.csv."""
    table = files.read_csv_columns(Path(run_dir) / "contour.csv", ["frame", "point", "x", "y"])
    frames = table["frame"].astype(int)
    order = np.lexsort((table["point"].astype(int), frames))
    xy = np.column_stack([table["x"], table["y"]]).astype(np.float64)[order]
    frames = frames[order]
    return {int(f): xy[frames == f] for f in dict.fromkeys(table["frame"].astype(int).tolist())}


def run_areas(run_dir: str | Path) -> dict[int, float]:
    """Enclosed area (px², shoelace) of each frame's tracked contour, in tracking order."""
    return {f: abs(polygon_area(c)) for f, c in run_contours(run_dir).items()}


def score_es(run_dir: str | Path, es_truth: np.ndarray, ed_truth: np.ndarray, *,
             es_phase: int = ES_PHASE, ed_phase: int = ED_PHASE,
             pixel_size: float = PIXEL_SIZE_MM, contours: Mapping[int, np.ndarray] | None = None) -> dict:
    """ES scores of a run (mm, Dice), the ES/ED area ratio (ours vs the experts') and lost frames.

    ``contours``: score these ({phase: contour}, e.g. :func:`fuse_contours`) instead of the
    run's own; lost frames are still counted from RUN_DIR/poses.csv."""
    contours = run_contours(run_dir) if contours is None else contours
    for phase in (es_phase, ed_phase):
        if phase not in contours:
            raise InputError(f"{run_dir}: no tracked contour for phase {phase}")
    m = contour_metrics(contours[es_phase], es_truth, pixel_size)
    m_ed = contour_metrics(contours[ed_phase], ed_truth, pixel_size)
    ours = abs(polygon_area(contours[es_phase])) / abs(polygon_area(contours[ed_phase]))
    experts = abs(polygon_area(es_truth)) / abs(polygon_area(ed_truth))
    poses = files.read_csv_columns(Path(run_dir) / "poses.csv", ["frame"])
    lost = poses.get("lost")
    n_lost = int(np.isin(np.char.lower(lost.astype(str)), ("true", "1")).sum()) if lost is not None else 0
    return {"es_mean_mm": m["mean_distance_mm"], "es_hausdorff_mm": m["hausdorff_mm"],
            "es_dice": m["dice"], "ed_mean_mm": m_ed["mean_distance_mm"], "ed_dice": m_ed["dice"],
            "ratio_ours": ours, "ratio_experts": experts, "frames": len(contours), "lost": n_lost}


def fuse_contours(*runs: Mapping[int, np.ndarray]) -> dict[int, np.ndarray]:
    """Average the tracked contours of several runs frame by frame (phases they all have).

    Runs of one config share the template, so point i is the same material point in each:
    averaging forward and backward tracks at ES halves the drift they do not have in common."""
    common = [p for p in runs[0] if all(p in r and len(r[p]) == len(runs[0][p]) for r in runs)]
    return {p: np.mean([r[p] for r in runs], axis=0) for p in common}


def signed_distances(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Distance of each point to ``polygon``, negative inside it."""
    d = distance_to_polygon(points, polygon)
    return np.where(clf.points_in_polygon(points, polygon), -d, d)


def offset_contour(contour: np.ndarray, distance: float) -> np.ndarray:
    """The contour moved ``distance`` px along its outward normals (negative = inward)."""
    return contour + distance * _outward_normals(contour)


def hold_still(ed_truth: np.ndarray, es_truth: np.ndarray, pixel_size: float = PIXEL_SIZE_MM) -> dict:
    """The floor a tracker must beat: the ED contour scored unchanged against ES."""
    m = contour_metrics(ed_truth, es_truth, pixel_size)
    return {"mean_mm": m["mean_distance_mm"], "hausdorff_mm": m["hausdorff_mm"], "dice": m["dice"]}


# --- template and classifier ------------------------------------------------------------------

def slice_overrides(contour_file: str | Path, offset: Sequence[float] = EXPERT_OFFSET) -> list[str]:
    """``--set`` overrides that start the template from an expert contour file as it is.

    The file's points are the reference contour; the init pose is the pure translation
    ``offset`` (the file-to-image convention, :data:`EXPERT_OFFSET`), so on the first frame the
    template lies exactly on the expert contour in image coordinates. One fiducial sits at the
    contour's centroid (the LV centre, followed in fiducials.csv).
    """
    cx, cy = files.read_points_file(contour_file).mean(axis=0)
    return [f"template.contour_file={Path(contour_file).resolve()}",
            f"fiducials=[[{cx:.3f}, {cy:.3f}]]",
            f"init.x={offset[0]:g}", f"init.y={offset[1]:g}", "init.rotation_deg=0", "init.scale=1"]


def measure_edge_offset(config, dicom: str | Path, slice_index: int, phase: int = ED_PHASE) -> float:
    """What ``edges.offset: auto`` measures on the first frame (px, outward positive): the median
    signed distance from the edge fit to the init template. ``config`` starts the template on the
    contour drawn on (slice_index, phase) (see :func:`slice_overrides`)."""
    from .build import init_pose, model_for_tracking, settings_from_config
    from .core.track import calibrate_edge_offset
    model = model_for_tracking(config, None)
    settings = settings_from_config(config)
    source = readers.open_sequence(dicom, slice_index=slice_index)
    return calibrate_edge_offset(source.read(source.labels.index(phase)), model, settings,
                                 init_pose(config))


def train_classifier_on_slices(config, dicom: str | Path, items: Iterable[tuple[int, int, np.ndarray]],
                               out_path: str | Path, *, seed: int = 0) -> dict:
    """``bemtrack train-classifier`` over frames of several slices of one DICOM series.

    ``items``: (slice, phase, boundary polygon in image coordinates). Writes the same
    ``clf.npz`` artifact as the CLI command, so ``bemtrack track --classifier`` accepts it.
    """
    from .build import CLASSIFIER_FORMAT_VERSION, versions
    from .config import config_digest
    n = config.classifier.samples
    sources: dict[int, readers.FrameSource] = {}
    X_parts, y_parts = [], []
    counts = {"positives": 0, "negatives": 0, "frames": 0}
    used = []
    for slice_index, phase, polygon in items:
        if slice_index not in sources:
            sources[slice_index] = readers.open_sequence(dicom, slice_index=slice_index)
        source = sources[slice_index]
        image = source.read(source.labels.index(phase))
        edges = detect_edges(image, config.edges.low, config.edges.high, config.edges.sigma, False)
        X, y, c = clf.training_pairs(image, edges.pixels, edges.normals, polygon, n)
        X_parts.append(X)
        y_parts.append(y)
        counts["positives"] += int(c["positives"])
        counts["negatives"] += int(c["negatives"])
        counts["frames"] += 1
        used.append([int(slice_index), int(phase)])
    if not X_parts:
        raise InputError("no training frames given")
    X, y = np.vstack(X_parts), np.concatenate(y_parts)
    weights, report = clf.train_mlp(X, y, hidden=config.classifier.hidden, seed=seed)
    meta = {"kind": "classifier", "digest": config_digest(config, ("edges", "classifier")),
            "samples": n, "hidden": config.classifier.hidden, "seed": seed, "report": report,
            "images": str(dicom), "solutions": f"expert contours, (slice, phase) {used}",
            "versions": versions()}
    files.save_artifact(Path(out_path), clf.weights_to_arrays(weights), meta,
                     format_version=CLASSIFIER_FORMAT_VERSION)
    return {**report, **counts}


# --- area over the cycle ----------------------------------------------------------------------

def plot_areas(path: str | Path, curves: Mapping[str, Mapping[int, float]],
               experts: Mapping[str, Mapping[int, float]], *, pixel_size: float = PIXEL_SIZE_MM,
               title: str = "", es_phase: int = ES_PHASE, ed_phase: int = ED_PHASE) -> Path:
    """``area.png``: enclosed area (mm²) against tracking step, one line per curve, with the
    experts' ED and ES areas as stars and the ES/ED area ratio (ours vs the experts') in the
    legend. ``curves``: name -> {phase: area px²} in tracking order; ``experts``: name ->
    {phase: area px²} (same names; missing names are skipped)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    mm2 = pixel_size ** 2
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for k, (name, areas) in enumerate(curves.items()):
        phases = list(areas)
        colour = f"C{k % 10}"
        label = name
        theirs = experts.get(name, {})
        if es_phase in areas and ed_phase in areas:
            label += f": ES/ED {areas[es_phase] / areas[ed_phase]:.2f}"
            if es_phase in theirs and ed_phase in theirs:
                label += f" (experts {theirs[es_phase] / theirs[ed_phase]:.2f})"
        ax.plot(range(len(phases)), [areas[p] * mm2 for p in phases], "-o", ms=3, color=colour,
                label=label)
        for phase, area in theirs.items():
            if phase in phases:
                ax.plot(phases.index(phase), area * mm2, "*", ms=12, color=colour, mec="k")
        ax.set_xticks(range(len(phases)), [str(p) for p in phases])
    ax.set_xlabel("cardiac phase (tracking order); stars = experts' ED/ES areas")
    ax.set_ylabel("enclosed area, mm²")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# --- command line (docs/cardiac.md walkthrough) -----------------------------------------------

def main(argv: Sequence[str] | None = None) -> int:
    """``python -m bemtrack_cli.cardiac truth|area ...`` (see the module docstring)."""
    import argparse
    import sys
    parser = argparse.ArgumentParser(prog="python -m bemtrack_cli.cardiac",
                                     description="Sunnybrook helpers for docs/cardiac.md")
    sub = parser.add_subparsers(dest="command", required=True)
    truth = sub.add_parser("truth", help="expert endocardial contours of a slice -> contour.csv "
                                         "(frame = phase, image coordinates)")
    truth.add_argument("contours", type=Path, help="the folder of IM-*-icontour-manual.txt files")
    truth.add_argument("--slice", type=int, required=True)
    truth.add_argument("--phases", default=f"{ED_PHASE},{ES_PHASE}", help="default: 18,7")
    truth.add_argument("--inward", type=float, default=0.0, metavar="PX",
                       help="move the contours PX px inwards (e.g. the run's edge_offset_px, to "
                            "train the classifier on the image edge the tracker uses)")
    truth.add_argument("-o", "--output", type=Path, required=True)
    area = sub.add_parser("area", help="RUN_DIR/area.png: tracked area over the cycle, experts' "
                                       "ED/ES areas, ES/ED ratios")
    area.add_argument("run_dir", type=Path)
    area.add_argument("contours", type=Path)
    area.add_argument("--slice", type=int, required=True)
    area.add_argument("-o", "--output", type=Path)
    args = parser.parse_args(argv)
    try:
        experts = find_expert_contours(args.contours)
        if args.command == "truth":
            phases = [int(p) for p in args.phases.split(",")]
            contours = {p: offset_contour(read_expert_contour(experts.endo_path(args.slice, p)),
                                          -args.inward) for p in phases}
            print(write_truth_csv(args.output, contours))
            return 0
        areas = run_areas(args.run_dir)
        theirs = {p: abs(polygon_area(read_expert_contour(experts.endo_path(args.slice, p))))
                  for p in (ED_PHASE, ES_PHASE)}
        name = f"slice {args.slice}"
        out = plot_areas(args.output or args.run_dir / "area.png", {name: areas}, {name: theirs},
                         title=f"{args.run_dir.name}: LV cavity area (stars: experts)")
        if ED_PHASE in areas and ES_PHASE in areas:
            print(f"ES/ED area ratio: ours {areas[ES_PHASE] / areas[ED_PHASE]:.3f}, experts "
                  f"{theirs[ES_PHASE] / theirs[ED_PHASE]:.3f}")
        print(out)
        return 0
    except InputError as exc:
        print(f"Error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
