"""The jobs of `bemtrack track` and `bemtrack train-classifier` on files: a run folder written
frame by frame from :func:`bemtrack_cli.api.track_iter` (with --resume and --force), and the
classifier's training pairs read from tracked solutions.

Files are read and written only through :mod:`bemtrack_cli.readers` and :mod:`bemtrack_cli.files`;
numbers come from :mod:`bemtrack_cli.core`. No click here, so batch, the suite runner and tests
call these directly.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import logging
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import api, build, draw, files, plots, readers, rundir
from .background import BackgroundWriter, InlineWriter
from .build import (
    CLASSIFIER_FORMAT_VERSION,
    init_pose,
    model_for_tracking,
    versions,
)
from .config import SECTIONS, Config, config_digest, load_config
from .core import classifier as clf
from .core.edges import detect_edges
from .core.mesh import boundary_from_nodes
from .core.model import Model
from .core.optimize import Pose
from .core.track import FrameResult, Tracker, TrackSettings, template_xy
from .errors import BadFrameError, BemtrackError, InputError, OutputError
from .forces_out import ForceWriter

log = logging.getLogger(__name__)

FRAME_CSVS = ("poses.csv", "nodes.csv", "tractions.csv", "fiducials.csv", "contour.csv", "forces.csv")
RUN_FILES = (*FRAME_CSVS, "forces.png", "summary.png", "run.json", "state.json", "overlays")

POSE_COLUMNS = ["frame", "file", "x", "y", "rotation_deg", "scale", "cost", "iterations",
                "converged", "seconds", "lost", "quality", "n_edges", "n_rejected", "message",
                "poor_fit", "body_rotation_deg"]


def poor_fit(result: FrameResult, min_fit: float) -> bool:
    """True when a tracked (not lost) frame leaves more than 1 − track.min_fit of the template
    off its edges: the deformation is not followed (e.g. beyond what the mesh can represent)."""
    return bool(not result.lost and result.quality < min_fit)


def with_sequence_pixel_size(config: Config, source: readers.FrameSource) -> Config:
    """The config with ``material.pixel_size`` from the sequence (TIFF tags, DICOM PixelSpacing)
    when the config leaves it unset; run.json then records it in its config."""
    if config.material.pixel_size is not None or source.pixel_spacing_mm is None:
        return config
    log.info("%s: pixel size %g mm from the file (material.pixel_size not set)", source.path,
             source.pixel_spacing_mm)
    material = dataclasses.replace(config.material, pixel_size=float(source.pixel_spacing_mm))
    return dataclasses.replace(config, material=material)


# --- run directory -----------------------------------------------------------------------------

@dataclass
class RunSummary:
    run_dir: Path
    frames: int = 0
    lost: int = 0
    not_converged: int = 0
    skipped: int = 0
    frame_seconds: list = field(default_factory=list)

    @property
    def median_ms(self) -> float | None:
        return float(np.median(self.frame_seconds) * 1e3) if self.frame_seconds else None

    def line(self) -> str:
        if not self.frames and not self.skipped:
            return f"nothing left to track -> {self.run_dir}"
        flags = [f"{self.lost} lost", f"{self.not_converged} not converged"]
        if self.skipped:
            flags.append(f"{self.skipped} skipped")
        median = "" if self.median_ms is None else f", median {self.median_ms:.1f} ms/frame"
        return f"tracked {self.frames} frames ({', '.join(flags)}){median} -> {self.run_dir}"


def prepare_run_dir(run_dir: Path, *, force: bool, resume: bool) -> None:
    """Refuse to overwrite a non-empty RUN_DIR unless --force (or --resume to continue it);
    --force deletes only the files bemtrack recorded writing there (:mod:`bemtrack_cli.rundir`)."""
    if run_dir.exists() and not run_dir.is_dir():
        raise InputError(f"{run_dir}: exists and is not a folder; choose another -o")
    rundir.refuse_symlinks(run_dir, RUN_FILES)
    existing = [p for p in run_dir.iterdir() if p.name not in rundir.BOOKKEEPING] if run_dir.exists() else []
    if existing and not (force or resume):
        raise BemtrackError(f"{run_dir}: not empty; pass --force to overwrite it or --resume to "
                            "continue an interrupted run")
    if force and not resume:
        rundir.clear_run_files(run_dir, RUN_FILES)
    rundir.remove_stale_temporaries(run_dir, RUN_FILES)
    try:
        (run_dir / "overlays").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(files.describe_os_error(exc, run_dir / "overlays", "cannot create")) from None


def _owning_run_dir(track):
    """Run ``track(seq, config, run_dir, ...)`` as the only owner of RUN_DIR: refused when RUN_DIR
    is (inside) the sequence or another live run holds it (:class:`bemtrack_cli.rundir.RunLock`),
    and an output error (disk full, read-only) says that ``--resume`` continues once it is fixed."""
    @functools.wraps(track)
    def owned(seq, config, run_dir, **options):
        run_dir = Path(run_dir)
        rundir.refuse_input_folder(run_dir, Path(seq))
        with rundir.RunLock(run_dir):
            try:
                return track(seq, config, run_dir, **options)
            except OutputError as exc:
                resumable = rundir.read_manifest(run_dir) is not None
                raise OutputError(f"{exc}; fix that, then run the same command with --resume"
                                  if resumable else str(exc)) from None
    return owned


class RunWriter:
    """Writes a run's contract files frame by frame. A frame's rows go to every CSV unsynced and
    are flushed; :meth:`sync` fsyncs them all at once, and run_track calls it before every
    state.json it writes, so state.json never records a frame whose rows a kill or a power cut
    could lose."""

    def __init__(self, run_dir: Path, model: Model, config: Config, append: bool,
                 manifest: rundir.Manifest | None = None, pictures: bool = True,
                 overlay_thread: bool = True):
        self.run_dir = run_dir
        self.pictures = pictures        # forces.png at close (off with --no-overlays)
        self.model = model
        self.config = config
        self.manifest = manifest
        force_cols = ["qx", "qy"] if config.material.thickness else []
        self.poses = files.CsvWriter(run_dir / "poses.csv", POSE_COLUMNS, append=append)
        self.nodes = files.CsvWriter(run_dir / "nodes.csv", ["frame", "node", "x", "y"], append=append)
        self.tractions = files.CsvWriter(run_dir / "tractions.csv",
                                      ["frame", "element", "local", "x", "y", "tx", "ty"] + force_cols,
                                      append=append)
        self.fiducials = files.CsvWriter(run_dir / "fiducials.csv", ["frame", "id", "x", "y"], append=append)
        self.contour = files.CsvWriter(run_dir / "contour.csv", ["frame", "point", "x", "y"], append=append)
        self.traction_scale = config.overlay.traction_scale
        # PNG overlays off the tracking loop, in frame order; inline in a batch worker
        self.overlays = BackgroundWriter() if overlay_thread else InlineWriter()
        self.forces = ForceWriter(run_dir, model, config, append=append)
        self.min_fit = config.track.min_fit

    def close(self) -> None:
        """Drain the overlays and close every file, all of them even when one fails (a full disk
        fails the first flush); the first error is raised after."""
        first_error = None
        closers = [writer.close for writer in (self.overlays, self.poses, self.nodes, self.tractions,
                                               self.fiducials, self.contour)]
        closers.append(lambda: self.forces.close(plot=self.pictures))
        for close in closers:
            try:
                close()
            except Exception as exc:  # noqa: BLE001 - re-raised below, after the other files
                first_error = first_error or exc
        if first_error is not None:
            raise first_error

    def _csvs(self) -> tuple[files.CsvWriter, ...]:
        return (self.poses, self.nodes, self.tractions, self.fiducials, self.contour, self.forces.writer)

    def sync(self) -> None:
        """Every row written so far on disk (flush + fsync of each CSV, in one pass)."""
        files.sync_all(self._csvs())

    def flush(self) -> None:
        """Every row written so far handed to the OS (a kill of this process loses none)."""
        for writer in self._csvs():
            writer.flush()

    def write_skipped(self, result: FrameResult) -> None:
        """An unreadable frame: a poses.csv row saying why, no geometry (flushed on return)."""
        self.poses.write_row([result.label, result.file, "", "", "", "", "", 0, False, "", True, 0.0,
                              0, 0, result.message, False, ""], sync=False)
        self.poses.flush()

    def write(self, result: FrameResult, name: str, image: np.ndarray | None) -> None:
        """One tracked frame's rows in every CSV, flushed when this returns (durable at the next
        :meth:`sync`), then its overlay queued."""
        label = result.label
        self.nodes.write_rows([[label, i, x, y] for i, (x, y) in enumerate(result.nodes_xy)], sync=False)
        self.fiducials.write_rows([[label, i, x, y] for i, (x, y) in enumerate(result.fiducials_xy)],
                                  sync=False)
        self.contour.write_rows([[label, i, x, y] for i, (x, y) in enumerate(result.template_xy)],
                                sync=False)
        element_nodes = self.model.mesh.elements
        rows = []
        thickness_m = self.config.material.thickness * 1e-3 if self.config.material.thickness else None
        for e in range(len(element_nodes)):
            for local in range(3):
                x, y = result.nodes_xy[element_nodes[e, local]]
                tx, ty = result.tractions[e, local]
                row = [label, e, local, x, y, tx, ty]
                if thickness_m:
                    row += [tx * thickness_m, ty * thickness_m]   # Pa·m = N/m of boundary
                rows.append(row)
        self.tractions.write_rows(rows, sync=False)
        self.forces.write(result, sync=False)
        self.poses.write_row([label, name, result.pose.x, result.pose.y, np.degrees(result.pose.theta),
                              result.pose.scale, result.cost, result.iterations, result.converged,
                              result.timings.get("total", 0.0), result.lost, result.quality,
                              result.n_edges, result.n_rejected, result.message,
                              poor_fit(result, self.min_fit),
                              np.degrees(result.pose.theta + result.axes_turn)], sync=False)
        self.flush()
        if image is not None:
            name = f"{label:03d}.png"
            if self.manifest is not None:
                self.manifest.record([f"overlays/{name}"])     # listed before it exists
            self.overlays.submit(lambda: write_overlay(self.run_dir / "overlays" / name,
                                                       self.overlay(result, image)))

    def overlay(self, result: FrameResult, image: np.ndarray) -> np.ndarray:
        tractions = result.tractions.reshape(-1, 2)
        magnitude = np.hypot(tractions[:, 0], tractions[:, 1])
        scale = self.traction_scale
        if scale is None:
            # automatic: the 90th-percentile arrow is 15 px long; the label states the scale
            typical = float(np.percentile(magnitude, 90)) if magnitude.size else 0.0
            scale = 15.0 / typical if typical > 0 else 0.0
        origins = result.nodes_xy[self.model.mesh.elements.reshape(-1)]
        show = self.config.overlay.show_edges
        arrows = f"  arrows 10 px = {10.0 / scale:.3g} Pa" if scale > 0 else ""
        label = (f"frame {result.label}  fit {result.quality:.0%}  {result.iterations} it  "
                 f"{result.timings.get('total', 0) * 1e3:.0f} ms{arrows}")
        return draw.render_overlay(
            image, contour_xy=boundary_from_nodes(result.nodes_xy), nodes_xy=result.nodes_xy,
            element_ends=np.arange(len(result.nodes_xy)) % 2 == 0, fiducials_xy=result.fiducials_xy,
            arrows_from=origins, arrows_vec=tractions * scale,
            edges_xy=result.kept_edges if show else None,
            rejected_xy=result.rejected_edges if show else None, label=label, lost=result.lost,
            legend=self.config.overlay.legend)


def write_overlay(path: Path, canvas: np.ndarray) -> None:
    """An overlay (BGR uint8) as an indexed PNG in draw's fixed palette: ~5 ms for 640×480
    drawn and written, against ~15 ms as a BGR PNG (docs/architecture.md, "Overlays")."""
    files.write_indexed_png(path, draw.palette_indices(canvas), draw.OVERLAY_PALETTE)


def _read_state(run_dir: Path) -> dict | None:
    path = run_dir / "state.json"
    return files.read_json(path) if path.exists() else None


@_owning_run_dir
def run_track(seq: Path, config: Config, run_dir: Path, *, model_path: Path | None = None,
              classifier_path: Path | None = None, frames: str | None = None, force: bool = False,
              resume: bool = False, on_bad_frame: str | None = None, slice_index: int | None = None,
              slice_location: float | None = None, overlays: bool = True,
              video: Path | None = None, overrides: Sequence[str] = (),
              progress: Callable[[int, int, FrameResult | None], None] | None = None,
              channel: int | None = None, fail_if_all_lost: bool = True,
              overlay_thread: bool = True, checkpoint_s: float = 0.0) -> RunSummary:
    """`bemtrack track`: :func:`bemtrack_cli.api.track_iter` over one sequence, into RUN_DIR.

    Stops with a BemtrackError at the first lost frame when ``track.on_lost`` is ``error`` (its
    rows are written first, so --resume continues after it), and after the run when no frame of
    it was tracked (every one lost or skipped) unless ``fail_if_all_lost`` is False (a suite
    expects some variants to fail). ``overlay_thread``: draw and write the overlays on a
    background thread (one run alone) or inline (False: a batch row, whose worker already has a
    core to itself).

    ``checkpoint_s``: how often the resume state is made durable. At a checkpoint every CSV is
    fsynced, then state.json records the frames done and the tracker's state. 0 (the default,
    `bemtrack track`): after every frame, so a kill loses nothing. Otherwise after the first
    frame that ends at least ``checkpoint_s`` seconds after the last checkpoint, and at the end
    or on an error or interrupt: a kill loses up to that much tracking, which ``--resume`` redoes
    from the last checkpoint (the rows after it are dropped) to the same numbers. The lock, the
    manifest and the sequence guard are :func:`_owning_run_dir`'s."""
    source = readers.open_sequence(seq, slice_index=slice_index, slice_location=slice_location,
                                   channel=channel)
    positions = readers.parse_frame_spec(frames, source.labels)
    model = model_for_tracking(config, model_path)
    config = with_sequence_pixel_size(config, source)   # after the model: its digest is the config's
    identity = _run_identity(config, seq, source)
    state = _resume_state(run_dir, model, identity) if resume else None
    prepare_run_dir(run_dir, force=force, resume=resume)
    manifest = rundir.Manifest(run_dir)
    manifest.record([*FRAME_CSVS, "forces.png", plots.SUMMARY_PNG, "run.json", "state.json"])
    tracker = api.new_tracker(config, model, classifier_path, model_ready=True,
                              **_resumed_tracker_state(state))
    if state is not None and "edge_offset" in state and not tracker.edge_offset_known:
        saved = state["edge_offset"]
        tracker.use_edge_offset(tuple(saved) if isinstance(saved, list) else float(saved))
    done: set[int] = set(state["done"]) if state is not None else set()
    # the frame the kept solution belongs to: the next frame's optical flow starts from it
    flow_from = state.get("flow_from") if state is not None else None
    tracker.previous_image = _resumed_previous_image(source, flow_from, tracker.settings)
    if state is not None and hasattr(tracker.edge_filter, "learn"):
        # polarity/profile gates learn on the run's first frame with the init template, as the
        # uninterrupted run did
        init = init_pose(config)
        tracker.edge_filter.learn(source.read(positions[0]), template_xy(model, init, np.zeros(model.n_modes)))
    append = state is not None
    run_info = {"status": "running", "sequence": str(seq), "source": source.describe(),
                "config": config.to_dict(), "config_file": config.source, "overrides": list(overrides),
                "model": str(model_path) if model_path else None,
                "classifier": str(classifier_path) if classifier_path else config.classifier.model,
                "versions": versions(), "n_modes": model.n_modes,
                "n_template_points": len(model.template_points), "frames": []}
    if append:
        # rows of frames state.json does not record (a kill between the two writes, a torn last
        # line) are dropped, so that every frame appears once; a recorded frame whose rows were
        # damaged since is tracked again
        done &= _complete_frames(run_dir, done, _rows_per_frame(model, config))
        _trim_to_frames(run_dir, done)
        run_info["frames"] = _resumed_records(run_dir, done)
    _record_edge_offset(run_info, tracker, config)
    files.write_json(run_dir / "run.json", run_info)

    writer = RunWriter(run_dir, model, config, append=append, manifest=manifest, pictures=overlays,
                       overlay_thread=overlay_thread)
    run_info["forces"] = writer.forces.describe()
    run_info["prior"] = build.prior_kind(config)
    files.write_json(run_dir / "run.json", run_info)
    summary = RunSummary(run_dir)
    todo = [p for p in positions if source.labels[p] not in done]

    def save_state():
        _write_state(run_dir, done, tracker.pose, tracker.coeffs, tracker.settings.edge_offset,
                     flow_from, {**identity, "frame_shape": tracker.frame_shape},
                     carried=tracker.carried())

    last_checkpoint, state_is_current = time.perf_counter(), True

    def checkpoint() -> None:
        """The resume guarantee: the rows on disk first, then state.json records their frames."""
        nonlocal last_checkpoint, state_is_current
        writer.sync()
        save_state()
        last_checkpoint, state_is_current = time.perf_counter(), True

    class RunFolder:
        """The output sink of track_iter: every frame's rows, overlay and resume state."""

        def put(self, result: FrameResult, image: np.ndarray | None) -> None:
            nonlocal flow_from, state_is_current
            if "edge_offset_px" not in run_info:
                _record_edge_offset(run_info, tracker, config)
            if result.skipped:
                summary.skipped += 1
                reason = result.message.removeprefix("skipped: ")
                run_info["frames"].append({"frame": result.label, "file": result.file,
                                           "skipped": reason})
                writer.write_skipped(result)
            else:
                writer.write(result, result.file, image if overlays else None)
                summary.frames += 1
                summary.lost += int(result.lost)
                summary.not_converged += int(not result.converged)
                summary.frame_seconds.append(result.timings.get("total", 0.0))
                done.add(result.label)
                run_info["frames"].append(_frame_record(result, result.file))
            flow_from = None if result.lost else result.label
            state_is_current = False
            if time.perf_counter() - last_checkpoint >= checkpoint_s:
                checkpoint()

    started = time.perf_counter()

    def finish(failing: bool) -> None:
        """Close the CSVs and write run.json; while another error is on its way out, a second
        one here (the same full disk) must not hide it."""
        if not state_is_current:
            with _unless(failing):
                checkpoint()
        with _unless(failing):
            writer.close()
        run_info["status"] = "complete" if len(done) + summary.skipped >= len(positions) else "interrupted"
        run_info["wall_seconds"] = time.perf_counter() - started
        run_info["summary"] = {"frames": summary.frames, "lost": summary.lost,
                               "not_converged": summary.not_converged, "skipped": summary.skipped,
                               "median_ms_per_frame": summary.median_ms}
        with _unless(failing):
            files.write_json(run_dir / "run.json", run_info)

    try:
        frames_iter = api.track_iter(source.subset(todo), config, on_bad_frame=on_bad_frame,
                                     tracker=tracker, output=RunFolder())
        for count, result in enumerate(frames_iter, start=1):
            if progress:
                progress(count, len(todo), result)
            if result.lost and not result.skipped and config.track.on_lost == "error":
                raise BemtrackError(f"{run_dir}: frame {result.label} ({result.file}) is lost "
                                    f"({result.message.removeprefix('lost: ')}) and track.on_lost "
                                    "is 'error'; its rows are written. Check the frame and init, or "
                                    "--set track.on_lost=continue, then run again with --resume")
    except BaseException:
        finish(failing=True)
        raise
    finish(failing=False)
    if overlays:   # pictures: off with --no-overlays (OpenCV charts, ~35 ms of CPU a run)
        # from the CSVs, so that a resumed run draws every frame, not only this session's
        plots.write_run_summary(run_dir, read_frame=plots.source_reader(source))
    if video is not None and overlays:
        files.write_video(video, (files.read_colour(p) for p in sorted((run_dir / "overlays").glob("*.png"))))
    if fail_if_all_lost:
        _refuse_all_lost(run_dir, run_info["frames"])
    return summary


def _refuse_all_lost(run_dir: Path, records: list[dict]) -> None:
    """A run in which no frame was tracked is a failure, not exit 0 with a summary line."""
    if not records or any(not r.get("lost", True) and "skipped" not in r for r in records):
        return
    lost = sum(1 for r in records if "skipped" not in r)
    skipped = len(records) - lost
    what = ", ".join(part for part in (f"{lost} lost" if lost else "",
                                       f"{skipped} skipped" if skipped else "") if part)
    raise BemtrackError(f"{run_dir}: no frame was tracked ({what} of {len(records)}); the rows "
                        "are written. Check init (the pose on the first frame), edges.low/high "
                        "and track.min_quality against the overlays")


class _unless:
    """Suppress bemtrack and OS errors while ``failing`` (an earlier error is the one to report)."""

    def __init__(self, failing: bool):
        self.failing = failing

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind, exc, tb) -> bool:
        if self.failing and exc is not None and isinstance(exc, (BemtrackError, OSError)):
            log.debug("while stopping: %s", exc)
            return True
        return False


def _resumed_tracker_state(state: dict | None) -> dict:
    """Tracker arguments that continue an interrupted run from its state.json."""
    if state is None:
        return {}
    shape = state.get("frame_shape")
    # what Tracker.carried() recorded, as it gave it (the Tracker converts; a key an older state
    # file lacks takes the Tracker's default, as an uninterrupted run of that version had)
    carried = {key: state[key] for key in Tracker.CARRIED if key in state}
    return {"init": Pose(*state["pose"]), "coeffs": np.asarray(state["coeffs"], float),
            "frame_shape": tuple(shape) if shape else None, **carried}


def _record_edge_offset(run_info: dict, tracker, config: Config) -> None:
    """edges.offset auto / auto-points: the measured offset in run.json, once it is known."""
    if not isinstance(config.edges.offset, str) or not tracker.edge_offset_known:
        return
    values = np.atleast_1d(np.asarray(tracker.settings.edge_offset, dtype=np.float64))
    run_info["edge_offset_px"] = float(np.median(values))
    if config.edges.offset == "auto-points":
        run_info["edge_offset_points_px"] = {"min": float(values.min()), "max": float(values.max())}


def _run_identity(config: Config, seq: Path, source) -> dict:
    """What a --resume must match: every config section that changes the track (not the overlay
    style) and the sequence (resolved path, kind, frame count, slice)."""
    sections = [name for name in SECTIONS if name != "overlay"]
    # what to do with bad or lost frames is not how frames are tracked: a run stopped by
    # on_lost: error may be resumed with on_lost: continue
    config = dataclasses.replace(config, track=dataclasses.replace(
        config.track, on_bad_frame="error", on_lost="continue"))
    described = source.describe()
    sequence = {"path": str(Path(seq).resolve()), "kind": described["kind"],
                "n_frames": described["n_frames"], "slice_index": described.get("slice_index")}
    return {"config_digest": config_digest(config, sections), "sequence": sequence}


def _rows_per_frame(model: Model, config: Config) -> dict[str, int]:
    """How many rows each per-frame CSV holds for one tracked frame."""
    return {"poses.csv": 1, "nodes.csv": len(model.mesh.nodes),
            "tractions.csv": 3 * len(model.mesh.elements), "fiducials.csv": len(config.fiducials),
            "contour.csv": len(model.template_points)}


def _complete_rows(path: Path) -> Iterator[tuple[int | None, str]]:
    """Stream a per-frame CSV as (frame, line) pairs, the header first with frame None; the frame
    is None too for a row that is not complete: not ended by a newline, not exactly the
    header's number of cells, or no integer frame (a torn last line after a kill or a full
    disk, or a damaged row). Streamed, so resuming a long run needs no memory per row."""
    try:
        with open(path, encoding="utf-8", newline="") as fh:
            header = fh.readline()
            if not header:
                return
            width = len(next(csv.reader([header])))
            yield None, header
            for line in fh:
                cells = next(csv.reader([line]), []) if line.endswith("\n") else []
                frame = _frame_of(cells[0]) if len(cells) == width else None
                yield frame, line
    except UnicodeDecodeError:
        raise InputError(f"{path}: damaged (not UTF-8 text); use --force to start the run "
                         "again") from None


def _complete_frames(run_dir: Path, done: set, rows_per_frame: dict[str, int]) -> set:
    """The frames of ``done`` that have all their rows, complete, in every per-frame CSV."""
    complete = set(done)
    for name, expected in rows_per_frame.items():
        path = run_dir / name
        if not path.is_file():
            return set()
        counts: dict[int, int] = {}
        for frame, _ in _complete_rows(path):
            if frame is not None:
                counts[frame] = counts.get(frame, 0) + 1
        complete = {frame for frame in complete if counts.get(frame, 0) == expected}
    damaged = sorted(set(done) - complete)
    if damaged:
        log.warning("%s: rows of frame(s) %s are missing or damaged; tracking them again",
                    run_dir, ", ".join(map(str, damaged[:10])))
    return complete


def _trim_to_frames(run_dir: Path, done: set) -> None:
    """Keep, in every per-frame CSV of RUN_DIR, the header and the complete rows of the frames in
    ``done`` (atomically rewritten, streaming, and only when a row goes)."""
    for name in FRAME_CSVS:
        path = run_dir / name
        if not path.is_file():
            continue
        keep = lambda frame, index: index == 0 or frame in done  # noqa: E731
        if all(keep(frame, k) for k, (frame, _) in enumerate(_complete_rows(path))):
            continue
        with files.atomic_file(path) as out:
            for k, (frame, line) in enumerate(_complete_rows(path)):
                if keep(frame, k):
                    out.write(line.encode("utf-8"))


def _frame_of(cell: str):
    try:
        return int(cell)
    except ValueError:
        return None


def _resumed_records(run_dir: Path, done: set) -> list[dict]:
    """run.json's per-frame records of the frames a resumed run keeps, in tracking order.

    A run killed outright (SIGKILL, power loss) never rewrote run.json after its start, so its
    records of finished frames are rebuilt from their poses.csv rows (everything but the
    per-stage timings, marked ``"restored": "poses.csv"``)."""
    previous = {}
    if (run_dir / "run.json").exists():
        try:
            info = files.read_json(run_dir / "run.json")
        except InputError:
            info = {}                    # a damaged run.json is rewritten below
        previous = {f.get("frame"): f for f in (info.get("frames", []) if isinstance(info, dict) else [])
                    if isinstance(f, dict)}
    records = []
    if not (run_dir / "poses.csv").is_file():
        return records
    with open(run_dir / "poses.csv", encoding="utf-8", newline="") as fh:
        for row in csv.DictReader(fh):
            frame = _frame_of(row.get("frame") or "")
            if frame in done:
                records.append(previous.get(frame) or _record_from_pose_row(frame, row))
    return records


def _record_from_pose_row(frame: int, row: dict) -> dict:
    def number(key, kind=float):
        try:
            return kind(row.get(key, ""))
        except ValueError:
            return None
    return {"frame": frame, "file": row.get("file"), "lost": row.get("lost") == "true",
            "converged": row.get("converged") == "true", "quality": number("quality"),
            "cost": number("cost"), "iterations": number("iterations", int),
            "edges": number("n_edges", int), "rejected_edges": number("n_rejected", int),
            "message": row.get("message", ""),
            "timings_ms": {"total": (number("seconds") or 0.0) * 1e3}, "restored": "poses.csv"}


def _resumed_previous_image(source, flow_from, settings: TrackSettings):
    """On --resume, the image of the frame the saved solution belongs to (state.json flow_from),
    when flow or the covered-point test (which reads the kept solution over its own image) needs
    it, so that a resumed run tracks exactly as an uninterrupted one."""
    needed = settings.flow_weight > 0 or settings.finds_cover
    if not needed or flow_from is None or flow_from not in source.labels:
        return None
    try:
        return source.read(source.labels.index(flow_from))
    except InputError:
        return None


def _resume_state(run_dir: Path, model: Model, identity: dict) -> dict | None:
    """What an interrupted run left (state.json), checked against the model, config and sequence;
    None for a new (empty) run folder."""
    state = _read_state(run_dir)
    if state is None:
        if _stopped_before_first_frame(run_dir):
            return None                  # e.g. the disk was full at the start: begin again
        if run_dir.is_dir() and any(p.name not in ("overlays", *rundir.BOOKKEEPING)
                                    for p in run_dir.iterdir()):
            raise BemtrackError(f"{run_dir}: nothing to resume (no state.json from an interrupted "
                                "run); use --force to start again or choose another -o")
        return None
    if not isinstance(state, dict) or not all(k in state for k in ("done", "pose", "coeffs")):
        raise BemtrackError(f"{run_dir / 'state.json'}: not a bemtrack resume state (missing "
                            "done, pose or coeffs); use --force to start again")
    for key, what in (("config_digest", "config"), ("sequence", "sequence")):
        if key in state and state[key] != identity[key]:
            raise BemtrackError(f"{run_dir}: cannot resume: it was tracked with another {what} "
                                f"({key} differs); use the same --config/--set and SEQ, or --force "
                                "to start again")
    if len(state["coeffs"]) != model.n_modes:
        raise BemtrackError(f"{run_dir}: cannot resume: it was tracked with {len(state['coeffs'])} "
                            f"modes, the config now keeps {model.n_modes}; use --force to start again")
    for key, size in (("trend", model.n_modes), ("interior", 2)):
        value = state.get(key)
        if value is not None and (not isinstance(value, list) or len(value) != size
                                  or not all(isinstance(v, (int, float)) for v in value)):
            raise BemtrackError(f"{run_dir / 'state.json'}: {key} is not a list of {size} numbers "
                                "(a damaged resume state); use --force to start again")
    return state


def _stopped_before_first_frame(run_dir: Path) -> bool:
    """A run bemtrack started here (the manifest says so) that stopped before state.json recorded
    its first frame, e.g. on a full disk: --resume starts it again from the beginning. A
    complete run whose state.json was removed is not one (its run.json says complete)."""
    if rundir.read_manifest(run_dir) is None or (run_dir / "state.json").exists():
        return False
    try:
        info = files.read_json(run_dir / "run.json") if (run_dir / "run.json").exists() else {}
    except InputError:
        info = {}
    return not (isinstance(info, dict) and info.get("status") == "complete")


def _write_state(run_dir: Path, done: set, pose: Pose, coeffs: np.ndarray, edge_offset,
                 flow_from=None, identity: dict | None = None, carried: dict | None = None) -> None:
    """The last good solution after every frame, so --resume continues exactly where it stopped
    (flow_from: the frame label that solution belongs to, None after a lost or skipped frame;
    identity: the config digest and sequence, which a resume must match; carried: the rest the
    next fit depends on, core/track.py ``Tracker.carried``: no frame kept yet, the modes' last
    change, the first frame's interior level, whether to look for an occluder)."""
    offset = list(edge_offset) if isinstance(edge_offset, tuple) else edge_offset
    files.write_json(run_dir / "state.json", {**(identity or {}),
                                           "done": sorted(done), "pose": list(dataclasses.astuple(pose)),
                                           "flow_from": flow_from,
                                           "coeffs": coeffs.tolist(), "edge_offset": offset,
                                           **(carried or {})})


def _frame_record(result: FrameResult, name: str) -> dict:
    return {"frame": result.label, "file": name, "lost": result.lost, "converged": result.converged,
            "quality": result.quality, "cost": result.cost, "iterations": result.iterations,
            "edges": result.n_edges, "rejected_edges": result.n_rejected, "message": result.message,
            "timings_ms": {k: v * 1e3 for k, v in result.timings.items()}}


# --- classifier training -----------------------------------------------------------------------

def boundary_polygons(solutions: Path) -> dict[int, np.ndarray]:
    """Object boundary per frame from a RUN_DIR (its deformed mesh) or a contour.csv truth file."""
    if solutions.is_dir():
        nodes_csv = solutions / "nodes.csv"
        if nodes_csv.exists():
            return _polygons_from_nodes(nodes_csv)
        solutions = solutions / "contour.csv"
    table = files.read_csv_columns(solutions, ["frame", "x", "y"])
    try:
        frames = table["frame"].astype(float).astype(int)
        xy = np.column_stack([table["x"], table["y"]]).astype(float)
    except ValueError:
        raise InputError(f"{solutions}: frame, x and y must be numbers in every row") from None
    if not np.isfinite(xy).all():
        raise InputError(f"{solutions}: x and y must be finite numbers in every row")
    return {int(f): xy[frames == f] for f in np.unique(frames)}


def _polygons_from_nodes(path: Path) -> dict[int, np.ndarray]:
    """Dense boundary of each frame's deformed mesh (quadratic elements through the nodes)."""
    table = files.read_csv_columns(path, ["frame", "node", "x", "y"])
    frames = table["frame"].astype(int)
    return {int(f): boundary_from_nodes(np.column_stack([table["x"][frames == f],
                                                         table["y"][frames == f]]).astype(float))
            for f in np.unique(frames)}


def run_train_classifier(config: Config, images: Path, solutions: Path, out_path: Path, *,
                         frames: str | None = None, seed: int = 0, slice_index: int | None = None,
                         slice_location: float | None = None, channel: int | None = None) -> dict:
    """`bemtrack train-classifier`: training pairs from tracked solutions, an MLP, clf.npz."""
    source = readers.open_sequence(images, slice_index=slice_index, slice_location=slice_location,
                                   channel=channel)
    positions = readers.parse_frame_spec(frames, source.labels)
    polygons = boundary_polygons(solutions)
    missing = [source.labels[p] for p in positions if source.labels[p] not in polygons]
    if missing:
        shown = ", ".join(str(m) for m in missing[:8])
        raise InputError(f"{solutions}: no solution for frame(s) {shown}; track them first or "
                         "choose frames with --frames")
    n = config.classifier.samples
    X_parts, y_parts, counts = [], [], {"positives": 0, "negatives": 0, "frames": 0}
    for position in positions:
        try:
            image = source.read(position)
        except BadFrameError as exc:        # training has no --on-bad-frame to offer
            raise InputError(f"{exc.reason}; {exc.fix}") from None
        edges = detect_edges(image, config.edges.low, config.edges.high, config.edges.sigma, False)
        if not len(edges):
            raise InputError(f"{source.names[position]}: no edges in frame {source.labels[position]} "
                             "(check edges.low/high)")
        X, y, c = clf.training_pairs(image, edges.pixels, edges.normals,
                                     polygons[source.labels[position]], n)
        X_parts.append(X)
        y_parts.append(y)
        counts["positives"] += int(c["positives"])
        counts["negatives"] += int(c["negatives"])
        counts["frames"] += 1
    X, y = np.vstack(X_parts), np.concatenate(y_parts)
    if counts["positives"] == 0 or counts["negatives"] == 0:
        raise InputError(f"{solutions}: the solutions give {counts['positives']} object and "
                         f"{counts['negatives']} other edge samples; both are needed")
    weights, report = clf.train_mlp(X, y, hidden=config.classifier.hidden, seed=seed)
    meta = {"kind": "classifier", "digest": config_digest(config, ("edges", "classifier")),
            "samples": n, "hidden": config.classifier.hidden, "seed": seed, "report": report,
            "images": str(images), "solutions": str(solutions), "versions": versions()}
    files.save_artifact(out_path, clf.weights_to_arrays(weights), meta,
                     format_version=CLASSIFIER_FORMAT_VERSION)
    return {**report, **counts}


# --- suite glue (used by `bemtrack evaluate --suite`) -------------------------------------------

def suite_track_fn(quiet: bool = True):
    def track_fn(seq_path: Path, config_path: Path, overrides: list[str], out_dir: Path,
                 classifier: Path | None):
        config = load_config(config_path, overrides)
        return run_track(Path(seq_path), config, Path(out_dir), classifier_path=classifier,
                         force=True, overrides=overrides, fail_if_all_lost=False)
    return track_fn


def suite_train_fn(images: Path, solutions: Path, config_path: Path, out_path: Path, frames=None):
    config = load_config(config_path)
    return run_train_classifier(config, Path(images), Path(solutions), Path(out_path), frames=frames)
