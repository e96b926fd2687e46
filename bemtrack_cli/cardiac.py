"""The Sunnybrook cardiac job: a patient folder in, per-slice ES scores out (docs/cardiac.md).

The job: start the template from an expert end-diastolic (ED) endocardial contour, track a
short-axis slice through the cardiac cycle to end-systole (ES), and score the tracked ES contour
against the expert ES contour. ``bemtrack cardiac`` (:mod:`bemtrack_cli.cardiac_cli`) drives it;
this module does the bookkeeping, from nothing but the patient folder:

* :func:`load_patient` reads the DICOM headers of ``PATIENT/dicom`` (slices by SliceLocation,
  phases by TriggerTime, the pixel size from PixelSpacing) and indexes the expert contour files
  ``PATIENT/contours/IM-0001-NNNN-{i,o}contour-manual.txt`` by the (slice, phase) of image
  ``NNNN`` (its InstanceNumber). Of the two contoured phases of a slice, ED is the one with the
  larger cavity and ES the smaller (diastole fills the ventricle): no phase numbers, pixel
  sizes or image counts are assumed;
* converting the expert files to image coordinates (:data:`EXPERT_OFFSET`) and to truth
  ``contour.csv`` rows (``frame`` = phase label, as ``bemtrack track`` labels DICOM frames);
* one track per slice and direction through :func:`bemtrack_cli.pipeline.run_track`, the ES
  scores, the hold-still floor, forward/backward fusion and the area over the cycle
  (``area.png``);
* training the NN edge classifier on the expert contours of several slices at once.

Coordinate convention of the expert files (measured, see :func:`expert_offset_fit`): the
points are ``x y`` with x = column, y = row, but their origin is the *corner* of pixel (0, 0):
image coordinates (pixel centres, as bemtrack uses) are the file's minus 0.5 px in x and y.
This is the Sunnybrook files' convention (checked on both patients), not a patient constant.
"""

from __future__ import annotations

import logging
import os
import re
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import files, readers
from .batch import BatchRow, RowTask, make_executor, manifest_csv
from .core import classifier as clf
from .core.edges import detect_edges
from .core.evaluate import contour_metrics, distance_to_polygon, polygon_area
from .core.polarity import contour_normals
from .errors import BemtrackError, InputError

log = logging.getLogger(__name__)

__all__ = ["EXPERT_OFFSET", "DATA_ENV", "DIRECTIONS", "ExpertContours", "SliceContours", "Patient",
           "load_patient", "find_expert_contours", "read_expert_contour", "check_in_image",
           "truth_rows", "write_truth_csv", "band_means", "expert_offset_fit", "run_contours",
           "run_areas", "score_es", "hold_still", "offset_contour", "fuse_contours",
           "slice_overrides", "measure_edge_offset", "train_classifier_on_slices",
           "evaluate_patient", "summarise", "format_table", "plot_areas", "default_data_root",
           "FAILURE_MM", "SUSPECT_COLUMNS", "flow_carried_contours", "suspect_frames",
           "detector_features", "mark_suspect_frames", "detector_report", "format_detector"]

#: (dx, dy) added to the expert file's points to get image (pixel-centre) coordinates.
EXPERT_OFFSET = (-0.5, -0.5)
#: Environment variable naming the folder that holds the Sunnybrook patient folders.
DATA_ENV = "BEMTRACK_SUNNYBROOK"
#: Tracking directions from ED to ES: backward through the cycle (chosen) or forward.
DIRECTIONS = ("bwd", "fwd")

_CONTOUR_NAME = re.compile(r"IM-\d+-(\d+)-([io])contour-manual\.txt$")


def default_data_root(repo: Path | None = None) -> Path:
    """Where the Sunnybrook patient folders are: ``$BEMTRACK_SUNNYBROOK``, else
    ``../shared/data/sunnybrook`` beside the repository (which may not exist)."""
    if os.environ.get(DATA_ENV):
        return Path(os.environ[DATA_ENV])
    repo = Path(__file__).resolve().parents[1] if repo is None else repo
    return (repo / ".." / "shared" / "data" / "sunnybrook").resolve()


# --- the patient folder -----------------------------------------------------------------------

@dataclass(frozen=True)
class ExpertContours:
    """Expert contour files of one patient: (slice, phase) -> path, endo- and epicardial."""
    folder: Path
    endo: Mapping[tuple[int, int], Path]
    epi: Mapping[tuple[int, int], Path]

    def phases(self, slice_index: int) -> list[int]:
        """Phases with an endocardial contour on this slice."""
        return sorted(p for s, p in self.endo if s == slice_index)

    def endo_path(self, slice_index: int, phase: int) -> Path:
        try:
            return self.endo[(slice_index, phase)]
        except KeyError:
            raise InputError(f"{self.folder}: no expert endocardial contour for slice "
                             f"{slice_index} phase {phase}; this slice has phases "
                             f"{self.phases(slice_index) or 'none'}") from None


def find_expert_contours(folder: str | Path,
                         slice_phase_of: Mapping[int, tuple[int, int]]) -> ExpertContours:
    """Index ``IM-0001-NNNN-{i,o}contour-manual.txt`` files by (slice, phase).

    ``slice_phase_of`` maps a DICOM InstanceNumber to its (slice index, phase position), as
    :func:`load_patient` reads them from the headers."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: contour folder not found")
    endo, epi = {}, {}
    for path in sorted(folder.iterdir()):
        match = _CONTOUR_NAME.search(path.name)
        if match is None:
            continue
        number = int(match.group(1))
        if number not in slice_phase_of:
            raise InputError(f"{path}: drawn on image {number}, but no DICOM file of the series "
                             f"has InstanceNumber {number}")
        (endo if match.group(2) == "i" else epi)[slice_phase_of[number]] = path
    if not endo:
        raise InputError(f"{folder}: no IM-*-icontour-manual.txt files")
    return ExpertContours(folder, endo, epi)


@dataclass(frozen=True)
class SliceContours:
    """The expert ED and ES endocardial contours of one slice (ED = the larger cavity)."""
    index: int
    ed_phase: int
    es_phase: int
    ed_file: Path
    es_file: Path
    instances: tuple[int, int]      # InstanceNumbers of the ED and ES images


@dataclass(frozen=True)
class Patient:
    """One patient folder: its DICOM series (headers only) and its expert contours."""
    folder: Path
    dicom: Path
    slices: tuple                   # readers.SliceInfo per slice, as ``--slice`` numbers them
    pixel_size_mm: float
    experts: ExpertContours
    contoured: Mapping[int, SliceContours]
    skipped: Mapping[int, str] = field(default_factory=dict)   # slice -> why it is not scored

    @property
    def name(self) -> str:
        return self.folder.name

    def n_phases(self, slice_index: int) -> int:
        return self.slices[slice_index].n_frames

    def frames(self, slice_index: int, direction: str) -> list[int]:
        """Phase labels from ED to ES, backward (ED, ED−1, …) or forward (ED, ED+1, …, wrapping)."""
        contours = self.contoured[slice_index]
        n = self.n_phases(slice_index)
        step = -1 if direction == "bwd" else 1
        count = (step * (contours.es_phase - contours.ed_phase)) % n
        return [(contours.ed_phase + step * k) % n for k in range(count + 1)]


def _resolve_patient_folder(folder: str | Path) -> Path:
    folder = Path(folder)
    if not folder.exists() and not folder.is_absolute() and os.environ.get(DATA_ENV):
        folder = Path(os.environ[DATA_ENV]) / folder      # a bare patient name
    if not folder.is_dir():
        raise InputError(f"{folder}: patient folder not found (expected PATIENT/dicom and "
                         f"PATIENT/contours; the Sunnybrook Cardiac Data, see docs/cardiac.md)")
    for sub in ("dicom", "contours"):
        if not (folder / sub).is_dir():
            raise InputError(f"{folder}: no {sub}/ folder (expected PATIENT/dicom with the "
                             f"series and PATIENT/contours with the expert contour files)")
    return folder


def load_patient(folder: str | Path) -> Patient:
    """Read a Sunnybrook patient folder: slices, phases, pixel size, contoured slices.

    Raises :class:`InputError` when the series cannot be ordered into cardiac phases (a file
    without TriggerTime), has no PixelSpacing, or a contour file names an image not in it."""
    folder = _resolve_patient_folder(folder)
    dicom = folder / "dicom"
    slices = tuple(readers.dicom_slices(dicom))
    no_trigger = [Path(f).name for s in slices for f, t in zip(s.files, s.trigger_times) if t is None]
    if no_trigger:
        shown = ", ".join(no_trigger[:5]) + (", ..." if len(no_trigger) > 5 else "")
        raise InputError(f"{dicom}: {len(no_trigger)} DICOM file(s) have no TriggerTime ({shown}); "
                         "the cardiac phases cannot be ordered without it")
    pixel_size = readers.open_sequence(dicom, slice_index=0).pixel_spacing_mm
    if not pixel_size:
        raise InputError(f"{dicom}: the DICOM files have no PixelSpacing; the scores in mm need it")
    slice_phase_of = {number: (s.index, phase) for s in slices
                      for phase, number in enumerate(s.instance_numbers)}
    experts = find_expert_contours(folder / "contours", slice_phase_of)
    contoured, skipped = {}, {}
    for index in sorted({s for s, _ in experts.endo}):
        phases = experts.phases(index)
        if len(phases) != 2:
            skipped[index] = f"expert endocardium at {len(phases)} phase(s) {phases}, need ED and ES"
            continue
        areas = [abs(polygon_area(read_expert_contour(experts.endo_path(index, p)))) for p in phases]
        es, ed = (phases[0], phases[1]) if areas[0] < areas[1] else (phases[1], phases[0])
        numbers = slices[index].instance_numbers
        contoured[index] = SliceContours(index, ed, es, experts.endo_path(index, ed),
                                         experts.endo_path(index, es), (numbers[ed], numbers[es]))
    return Patient(folder, dicom, slices, float(pixel_size), experts, contoured, skipped)


def read_expert_contour(path: str | Path, offset: Sequence[float] = EXPERT_OFFSET) -> np.ndarray:
    """An expert contour in image coordinates: ``(n, 2)`` (x, y), file points + ``offset``.

    Raises :class:`InputError` for fewer than 3 points or non-finite coordinates."""
    points = files.read_points_file(path)
    if len(points) < 3:
        raise InputError(f"{path}: {len(points)} point(s); a contour needs at least 3")
    if not np.isfinite(points).all():
        raise InputError(f"{path}: contains non-finite coordinates")
    return points + np.asarray(offset, dtype=np.float64)


def check_in_image(contour: np.ndarray, shape: Sequence[int], path: str | Path) -> None:
    """Raise :class:`InputError` when a contour (image coordinates) leaves the image."""
    rows, cols = shape[:2]
    outside = ((contour[:, 0] < -0.5) | (contour[:, 0] > cols - 0.5)
               | (contour[:, 1] < -0.5) | (contour[:, 1] > rows - 0.5))
    if outside.any():
        k = int(np.argmax(outside))
        raise InputError(f"{path}: {int(outside.sum())} point(s) outside the {cols}x{rows} image, "
                         f"e.g. point {k + 1} at ({contour[k, 0] + 0.5:g}, {contour[k, 1] + 0.5:g}) "
                         f"(x = column, y = row)")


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
    normals = contour_normals(contour)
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
             es_phase: int, ed_phase: int, pixel_size: float,
             contours: Mapping[int, np.ndarray] | None = None) -> dict:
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


def offset_contour(contour: np.ndarray, distance: float) -> np.ndarray:
    """The contour moved ``distance`` px along its outward normals (negative = inward)."""
    return contour + distance * contour_normals(contour)


def hold_still(ed_truth: np.ndarray, es_truth: np.ndarray, pixel_size: float) -> dict:
    """The floor a tracker must beat: the ED contour scored unchanged against ES."""
    m = contour_metrics(ed_truth, es_truth, pixel_size)
    return {"mean_mm": m["mean_distance_mm"], "hausdorff_mm": m["hausdorff_mm"], "dice": m["dice"]}


# --- template, classifier and the per-slice runs ------------------------------------------------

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


def patient_overrides(patient: Patient, slice_index: int) -> list[str]:
    """The overrides that make the cardiac config track this slice of this patient: the template
    from the slice's expert ED contour and the pixel size from the DICOM PixelSpacing."""
    return (slice_overrides(patient.contoured[slice_index].ed_file)
            + [f"material.pixel_size={patient.pixel_size_mm:.9g}"])


def measure_edge_offset(config, dicom: str | Path, slice_index: int, phase: int) -> float:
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


#: the batch manifest of an evaluation's runs, in its output folder
MANIFEST_FILE = "manifest.csv"


def patient_rows(patient: Patient, config_path: str | Path, slices: Sequence[int],
                 directions: Sequence[str] = ("bwd",), overrides: Sequence[str] = (),
                 classifier: str | Path | None = None) -> list[BatchRow]:
    """A patient's evaluation as batch rows (:class:`bemtrack_cli.batch.BatchRow`): one run per
    slice and direction, named ``s<K>-<direction>``, from the slice's expert ED contour
    (:func:`patient_overrides`) through its ED-to-ES phases. :func:`evaluate_patient` runs them
    through a batch executor; ``batch.manifest_csv`` writes them as a manifest."""
    return [BatchRow(name=f"s{s}-{d}", sequence=str(Path(patient.dicom).resolve()),
                     config=str(Path(config_path).resolve()),
                     frames=",".join(map(str, patient.frames(s, d))), slice_index=s,
                     classifier=str(Path(classifier).resolve()) if classifier else None,
                     overrides=tuple(patient_overrides(patient, s) + list(overrides)))
            for s in slices for d in directions]


def _run_rows(rows: Sequence, out: Path, executor, overlays: bool) -> None:
    """Track ``rows`` into ``out/<name>/`` through ``executor``; a BemtrackError naming every
    failed run (slice and direction) once all have finished."""
    tasks = [RowTask(row, str((out / row.name).resolve()), fresh=True, overlays=overlays)
             for row in rows]
    failed: list[str] = []

    def on_result(task, result, attempts) -> None:
        if result["status"] != "ok":
            s, d = task.row.name[1:].split("-")
            failed.append(f"slice {s} {d}: {result['message']}")
    executor.run(tasks, on_result)
    if failed:
        raise BemtrackError(failed[0] if len(failed) == 1 else "; ".join(sorted(failed)))


def _frame_ms(run_dir: Path) -> list[float]:
    """Per-frame tracking times (ms) recorded in a run's run.json."""
    frames = files.read_json(run_dir / "run.json").get("frames", [])
    return [f["timings_ms"]["total"] for f in frames if "total" in f.get("timings_ms", {})]


def _check_contours(patient: Patient, slices: Sequence[int]) -> None:
    shape = readers.open_sequence(patient.dicom, slice_index=slices[0]).read(0).shape
    for s in slices:
        c = patient.contoured[s]
        for path in (c.ed_file, c.es_file):
            check_in_image(read_expert_contour(path), shape, path)


def evaluate_patient(patient: Patient, config_path: str | Path, out: str | Path, *,
                     slices: Sequence[int] | None = None, directions: Sequence[str] = ("bwd",),
                     overrides: Sequence[str] = (), classifier: str | Path | None = None,
                     jobs: int = 1, overlays: bool = False, executor=None) -> dict:
    """Track every contoured slice (or ``slices``) of a patient from its expert ED contour to ES
    and score it: ``{"rows": [per-slice dict], "frame_ms": [...], "wall_s": float}``.

    The runs are the batch rows of :func:`patient_rows`, written to ``OUT/manifest.csv`` (so
    that ``bemtrack batch`` can run them again) and run through ``executor`` (from
    ``batch.make_executor``; default: ``jobs`` local processes, 1 = in this process, as
    ``bemtrack batch --jobs``). Run folders go to ``OUT/s<K>-<direction>``, the truth to
    ``OUT/s<K>-truth.csv``. Each row
    has the slice's ED/ES phases and images, the hold-still floor (``hold_mm``, ``hold_dice``),
    the experts' ES/ED area ratio, and per result ``d`` (each direction, plus ``fused`` with
    both) ``d_mm``, ``d_hd``, ``d_dice``, ``d_ratio``, ``d_ed_mm`` and ``d_lost``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    unknown = [d for d in directions if d not in DIRECTIONS]
    if unknown or not directions:
        raise BemtrackError(f"directions must be among {', '.join(DIRECTIONS)}, got {list(directions)}")
    available = sorted(patient.contoured)
    if slices is None:
        slices = available
    missing = [s for s in slices if s not in patient.contoured]
    if missing:
        raise InputError(f"{patient.folder}: slice(s) {missing} have no expert ED and ES contours; "
                         f"contoured slices: {available}")
    if not slices:
        raise InputError(f"{patient.folder}: no slice with expert ED and ES contours")
    _check_contours(patient, slices)
    started = time.perf_counter()
    runs = patient_rows(patient, config_path, slices, directions, overrides, classifier)
    files.write_text(out / MANIFEST_FILE, manifest_csv(runs))
    _run_rows(runs, out, executor if executor is not None else make_executor(jobs), overlays)
    suspect = {(s, d): mark_suspect_frames(out / f"s{s}-{d}", patient.dicom, s,
                                            patient.pixel_size_mm)
               for s in slices for d in directions}
    rows = [_score_slice(patient, s, out, directions) for s in slices]
    for row in rows:
        for d in directions:
            row[f"{d}_suspect"] = suspect[(row["slice"], d)]
        if "fused_mm" in row:
            row["fused_suspect"] = sum(suspect[(row["slice"], d)] for d in directions)
    frame_ms = [ms for s in slices for d in directions for ms in _frame_ms(out / f"s{s}-{d}")]
    return {"rows": rows, "frame_ms": frame_ms, "wall_s": time.perf_counter() - started}


def _score_slice(patient: Patient, s: int, out: Path, directions: Sequence[str]) -> dict:
    c = patient.contoured[s]
    px = patient.pixel_size_mm
    ed, es = read_expert_contour(c.ed_file), read_expert_contour(c.es_file)
    write_truth_csv(out / f"s{s}-truth.csv", {c.ed_phase: ed, c.es_phase: es})
    hold = hold_still(ed, es, px)
    phases = {"es_phase": c.es_phase, "ed_phase": c.ed_phase, "pixel_size": px}
    scores = {d: score_es(out / f"s{s}-{d}", es, ed, **phases) for d in directions}
    if len(directions) == 2:
        fused = fuse_contours(*(run_contours(out / f"s{s}-{d}") for d in directions))
        scores["fused"] = score_es(out / f"s{s}-{directions[0]}", es, ed, contours=fused, **phases)
        scores["fused"]["lost"] = sum(scores[d]["lost"] for d in directions)
    offset = files.read_json(out / f"s{s}-{directions[0]}" / "run.json").get("edge_offset_px")
    row = {"slice": s, "images": f"{c.instances[0]}/{c.instances[1]}", "ed_phase": c.ed_phase,
           "es_phase": c.es_phase, "edge_offset_px": np.nan if offset is None else offset,
           "hold_mm": hold["mean_mm"], "hold_dice": hold["dice"],
           "ratio_experts": scores[directions[0]]["ratio_experts"]}
    for d, sc in scores.items():
        row.update({f"{d}_mm": sc["es_mean_mm"], f"{d}_hd": sc["es_hausdorff_mm"],
                    f"{d}_dice": sc["es_dice"], f"{d}_ratio": sc["ratio_ours"],
                    f"{d}_ed_mm": sc["ed_mean_mm"], f"{d}_lost": sc["lost"]})
    return row


#: Failure detector thresholds (:func:`suspect_frames`), set on the backward runs of both patients
#: with three configs (docs/cardiac.md, section 6) and checked on the forward runs. A frame is
#: suspect when the cavity area changes by more than this fraction from the previous frame ...
MAX_AREA_STEP = 0.2
#: ... or the band outside the contour got brighter by more than this fraction of the first
#: frame's contrast (the contour slid into the pool) ...
MAX_OUTSIDE_BRIGHTENING = 0.3
#: ... or the band inside got darker by more than this (the contour jumped onto the outer wall) ...
MAX_INSIDE_DARKENING = 0.35
#: ... or the tracked contour lies farther than this (mean contour distance, mm) from where the
#: image's optical flow alone carried the first frame's contour ...
MAX_FLOW_GAP_MM = 1.75
#: ... and farther than this fraction of how far the flow carried it (a basal slice moves 5-7 mm
#: and through the plane, where the flow alone is off by ~2 mm without the track being wrong).
MAX_FLOW_GAP_FRACTION = 0.8
SUSPECT_COLUMNS = ["area_change", "inside_shift", "outside_shift", "flow_gap_mm", "flow_motion_mm",
                   "suspect"]


def flow_carried_contours(images: Sequence[np.ndarray], contour: np.ndarray,
                          window: int = 5) -> list[np.ndarray]:
    """The first frame's contour carried through ``images`` by optical flow alone (Farnebäck,
    frame to frame, :func:`bemtrack_cli.core.flow.flow_at`): one ``(n, 2)`` contour per image,
    the first unchanged. No edges, no model: an estimate of the motion that fails differently
    from the edge-based track, so a large gap between them marks a frame to check."""
    from .core.flow import flow_at
    carried = [np.asarray(contour, dtype=np.float64)]
    for previous, current in zip(images, images[1:]):
        carried.append(carried[-1] + flow_at(previous, current, carried[-1], window=window)[0])
    return carried


def suspect_frames(area_change: np.ndarray, inside_shift: np.ndarray, outside_shift: np.ndarray,
                   flow_gap_mm: np.ndarray, flow_motion_mm: np.ndarray) -> np.ndarray:
    """The failure detector's rule, per frame (arrays of one run, ``(n_frames,)`` each): bool.

    Suspect when the area jumps (:data:`MAX_AREA_STEP`), the bands around the contour changed
    (:data:`MAX_OUTSIDE_BRIGHTENING`, :data:`MAX_INSIDE_DARKENING`), or the contour left the
    flow-carried one by more than :data:`MAX_FLOW_GAP_MM` and :data:`MAX_FLOW_GAP_FRACTION`
    of the flow's motion. NaN features (no contrast on the first frame) never flag."""
    with np.errstate(invalid="ignore"):
        return ((np.abs(area_change) > MAX_AREA_STEP) | (outside_shift > MAX_OUTSIDE_BRIGHTENING)
                | (inside_shift < -MAX_INSIDE_DARKENING)
                | ((flow_gap_mm > MAX_FLOW_GAP_MM)
                   & (flow_gap_mm > MAX_FLOW_GAP_FRACTION * flow_motion_mm)))


def detector_features(images: Sequence[np.ndarray], contours: Sequence[np.ndarray],
                      pixel_size: float = 1.0) -> dict[str, np.ndarray]:
    """Per-frame detector features of one run: tracked ``contours`` (same material points, in
    tracking order) on their ``images``. Keys: :data:`SUSPECT_COLUMNS` but ``suspect``."""
    from .core.polarity import band_profiles, profile_shift
    first = band_profiles(images[0], contours[0])
    shifts = np.array([profile_shift(first, band_profiles(im, c)) for im, c in zip(images, contours)])
    areas = np.array([abs(polygon_area(c)) for c in contours])
    carried = flow_carried_contours(images, contours[0])
    gap = [contour_metrics(c, f, pixel_size)["mean_distance_mm"] for c, f in zip(contours, carried)]
    motion = [contour_metrics(f, carried[0], pixel_size)["mean_distance_mm"] for f in carried]
    return {"area_change": np.concatenate([[0.0], areas[1:] / areas[:-1] - 1.0]),
            "inside_shift": shifts[:, 0], "outside_shift": shifts[:, 1],
            "flow_gap_mm": np.asarray(gap), "flow_motion_mm": np.asarray(motion)}


def mark_suspect_frames(run_dir: str | Path, dicom: str | Path, slice_index: int,
                        pixel_size: float = 1.0) -> int:
    """Add the failure detector's columns to RUN_DIR/poses.csv; returns the suspect frames.

    Per tracked frame: ``area_change`` (cavity area / previous frame's − 1), ``inside_shift`` and
    ``outside_shift`` (:func:`bemtrack_cli.core.polarity.profile_shift` against the run's first
    frame, same material points), ``flow_gap_mm`` (mean distance from the contour that optical
    flow alone carried from the first frame, :func:`flow_carried_contours`), ``flow_motion_mm``
    (how far that contour moved) and ``suspect`` (:func:`suspect_frames`). Rewrites the file
    with the extra columns (existing columns unchanged)."""
    import csv
    path = Path(run_dir) / "poses.csv"
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        columns = [c for c in reader.fieldnames or [] if c not in SUSPECT_COLUMNS]
        poses = list(reader)
    contours = run_contours(run_dir)
    source = readers.open_sequence(dicom, slice_index=slice_index)
    tracked = [row for row in poses if int(row["frame"]) in contours]
    for row in poses:
        row.update(dict.fromkeys(SUSPECT_COLUMNS, ""))
    if tracked:
        frames = [int(row["frame"]) for row in tracked]
        images = [source.read(source.labels.index(f)) for f in frames]
        features = detector_features(images, [contours[f] for f in frames], pixel_size)
        flags = suspect_frames(**features)
        for k, row in enumerate(tracked):
            row.update({name: f"{values[k]:.4f}" for name, values in features.items()})
            row["suspect"] = "true" if flags[k] else "false"
    with files.CsvWriter(path, columns + SUSPECT_COLUMNS) as writer:
        writer.write_rows([[row.get(c, "") for c in columns + SUSPECT_COLUMNS] for row in poses])
    return int(sum(row["suspect"] == "true" for row in poses))


def result_names(rows: Sequence[Mapping]) -> list[str]:
    """The results the rows hold, in table order (directions, then ``fused``)."""
    return [d for d in (*DIRECTIONS, "fused") if rows and f"{d}_mm" in rows[0]]


def summarise(rows: Sequence[Mapping], result: str, group: Iterable[int] | None = None) -> dict:
    """Mean ES distance, Hausdorff and Dice, median Dice, worst slice and the slices not better
    than hold-still, over the rows of ``group`` (slice indices; default all)."""
    chosen = [r for r in rows if group is None or r["slice"] in set(group)]
    if not chosen:
        return {}
    mm = np.array([r[f"{result}_mm"] for r in chosen])
    return {"slices": [r["slice"] for r in chosen], "mean_mm": float(mm.mean()),
            "mean_hd": float(np.mean([r[f"{result}_hd"] for r in chosen])),
            "mean_dice": float(np.mean([r[f"{result}_dice"] for r in chosen])),
            "median_dice": float(np.median([r[f"{result}_dice"] for r in chosen])),
            "max_mm": float(mm.max()), "hold_mm": float(np.mean([r["hold_mm"] for r in chosen])),
            "not_better": [r["slice"] for r in chosen if r[f"{result}_mm"] >= r["hold_mm"]]}


_NAMES = {"bwd": "backward", "fwd": "forward", "fused": "fused"}


def format_table(patient: Patient, rows: Sequence[Mapping], mid: Sequence[int] = ()) -> str:
    """The per-slice Markdown table (mm, Dice, area ratio, hold-still floor, lost frames) with
    the mean over ``mid`` (e.g. the mid-ventricular slices 3-7) and over all slices."""
    head = ("| slice | images ED/ES | phases ED→ES | direction | ES mean mm | HD mm | Dice | "
            "area ratio ours / experts | hold-still mm | lost | suspect frames |")
    lines = [f"{patient.name}: pixel size {patient.pixel_size_mm:g} mm (DICOM PixelSpacing)", "",
             head, "|" + "---|" * (head.count("|") - 1)]
    for d in result_names(rows):
        for r in rows:
            flag = "" if r[f"{d}_mm"] < r["hold_mm"] else " (not better than hold-still)"
            lines.append(f"| {r['slice']} | {r['images']} | {r['ed_phase']}→{r['es_phase']} | "
                         f"{_NAMES[d]} | {r[f'{d}_mm']:.2f} | {r[f'{d}_hd']:.2f} | "
                         f"{r[f'{d}_dice']:.3f} | {r[f'{d}_ratio']:.3f} / {r['ratio_experts']:.3f} | "
                         f"{r['hold_mm']:.2f}{flag} | {r[f'{d}_lost']} | "
                         f"{r.get(f'{d}_suspect', 0) or ''} |")
        for label, group in ((f"mean {_span(mid)}", mid), ("mean all", None)):
            summary = summarise(rows, d, group) if group is None or len(group) else {}
            if summary:
                lines.append(f"| **{label}** | | | {_NAMES[d]} | **{summary['mean_mm']:.2f}** | "
                             f"{summary['mean_hd']:.2f} | **{summary['mean_dice']:.3f}** "
                             f"(median {summary['median_dice']:.3f}) | | {summary['hold_mm']:.2f} | | |")
    lines += ["", *(format_detector(detector_report(rows, d), _NAMES[d]) for d in result_names(rows))]
    if patient.skipped:
        lines += ["", "not scored: " + "; ".join(f"slice {s}: {why}" for s, why in patient.skipped.items())]
    return "\n".join(lines)


#: ES mean contour distance (mm) above which a slice counts as a failure the detector must flag.
FAILURE_MM = 2.5


def detector_report(rows: Sequence[Mapping], result: str, failure_mm: float = FAILURE_MM) -> dict:
    """How the failure detector did on these rows against the ES error: slices ``flagged``
    (any suspect frame), ``hits`` (flagged, ES error > ``failure_mm``), ``missed`` (> it, not
    flagged) and ``false_alarms`` (flagged, ≤ it); lists of slice indices."""
    flagged = [r["slice"] for r in rows if r.get(f"{result}_suspect", 0)]
    failed = [r["slice"] for r in rows if r[f"{result}_mm"] > failure_mm]
    return {"failure_mm": failure_mm, "flagged": flagged, "failed": failed,
            "hits": [s for s in failed if s in flagged],
            "missed": [s for s in failed if s not in flagged],
            "false_alarms": [s for s in flagged if s not in failed]}


def format_detector(report: Mapping, name: str = "") -> str:
    """One line: the flagged slices and the detector's hits / misses / false alarms."""
    def listed(slices):
        return ",".join(map(str, slices)) or "none"
    return (f"failure detector{' (' + name + ')' if name else ''}: flagged slices {listed(report['flagged'])}; "
            f"ES error > {report['failure_mm']:g} mm on {listed(report['failed'])}: "
            f"{len(report['hits'])} flagged, {len(report['missed'])} missed ({listed(report['missed'])}); "
            f"{len(report['false_alarms'])} false alarm(s) ({listed(report['false_alarms'])})")


def _span(slices: Sequence[int]) -> str:
    slices = sorted(slices)
    if slices and slices == list(range(slices[0], slices[-1] + 1)):
        return f"{slices[0]}-{slices[-1]}"
    return ",".join(map(str, slices))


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
               experts: Mapping[str, Mapping[int, float]], *, pixel_size: float,
               title: str = "") -> Path:
    """``area.png``: enclosed area (mm²) against tracking step, one line per curve, with the
    experts' ED and ES areas as stars and the ES/ED area ratio (ours vs the experts') in the
    legend. ``curves``: name -> {phase: area px²} in tracking order, from ED to ES; ``experts``:
    name -> {phase: area px²} at the ED and ES phases (same names; missing names are skipped)."""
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
        ed_phase, es_phase = phases[0], phases[-1]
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
