"""Command implementations between the CLI and the core: config → core calls → files.

Each public ``run_*`` function takes a validated Config plus paths and does one command's job.
Files are read and written only through :mod:`bemtrack_cli.io`; numbers come from
:mod:`bemtrack_cli.core`. No click here, so the suite runner and tests can call these directly.
"""

from __future__ import annotations

import dataclasses
import logging
import platform
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
import scipy

from . import __version__, draw, files, readers
from .config import SECTIONS, Config, config_digest, load_config
from .core import bem
from .core import classifier as clf
from .core.edges import EdgeMap, detect_edges
from .core.error import ErrorMeasure
from .core.mesh import Mesh, boundary_from_nodes, build_mesh, node_normals
from .core.model import MODEL_FORMAT_VERSION, Model, build_model, model_from_arrays, model_to_arrays
from .core.optimize import Pose
from .core.track import FrameResult, TrackSettings, calibrate_edge_offset, make_problem, track_one
from .errors import ArtifactError, BadFrameError, BemtrackError, InputError

log = logging.getLogger(__name__)

MODEL_SECTIONS = ("template", "mesh", "material", "fiducials")
CLASSIFIER_FORMAT_VERSION = 1
FRAME_CSVS = ("poses.csv", "nodes.csv", "tractions.csv", "fiducials.csv", "contour.csv")
RUN_FILES = (*FRAME_CSVS, "run.json", "state.json", "overlays")

POSE_COLUMNS = ["frame", "file", "x", "y", "rotation_deg", "scale", "cost", "iterations",
                "converged", "seconds", "lost", "quality", "n_edges", "n_rejected", "message"]


# --- mesh and model ----------------------------------------------------------------------------

def mesh_from_config(config: Config) -> Mesh:
    return build_mesh(config.template.contour, config.mesh.nodes, config.template.corner_angle_deg)


def material_from_config(config: Config) -> bem.Material:
    return bem.Material(config.material.E, config.material.nu, config.material.plane)


def model_digest(config: Config) -> str:
    return config_digest(config, MODEL_SECTIONS)


def build_model_from_config(config: Config) -> Model:
    """The full model (all 4N − 3 modes); tracking keeps the first optimizer.modes of them."""
    return build_model(mesh_from_config(config), material_from_config(config),
                       equilibrium=config.material.equilibrium, spacing=config.template.spacing,
                       match=config.template.match, fiducials=config.fiducials)


def save_model(model: Model, config: Config, path: Path) -> None:
    files.save_artifact(path, model_to_arrays(model),
                     {"kind": "model", "digest": model_digest(config), "config": config.source,
                      "n_elements": model.mesh.n_elements, "n_modes": model.n_modes},
                     format_version=MODEL_FORMAT_VERSION)


def load_model(path: Path, config: Config) -> Model:
    rerun = f"bemtrack precompute --config {config.source} -o {path}"
    arrays, _ = files.load_artifact(path, "model", digest=model_digest(config), rerun=rerun,
                                 format_version=MODEL_FORMAT_VERSION)
    try:
        model = model_from_arrays(arrays)
    except (KeyError, ValueError, TypeError) as exc:
        raise ArtifactError(f"{path}: incomplete model ({exc}); re-run `{rerun}`") from None
    problem = _model_inconsistency(model)
    if problem:
        raise ArtifactError(f"{path}: inconsistent model ({problem}); re-run `{rerun}`")
    return model


def _model_inconsistency(model: Model) -> str | None:
    """What does not fit together in a loaded model (shapes, finiteness), or None."""
    m = model.n_modes
    expected = {"modes": (2 * len(model.mesh.nodes), m),
                "mode_tractions": (6 * model.mesh.n_elements, m), "mode_energy": (m,),
                "template_map": (2 * len(model.template_points), m),
                "fiducial_map": (2 * len(model.fiducials), m)}
    for name, shape in expected.items():
        array = np.asarray(getattr(model, name))
        if name == "fiducial_map" and not len(model.fiducials):
            continue
        if array.shape != shape:
            return f"{name} has shape {array.shape}, expected {shape}"
        if not np.isfinite(array).all():
            return f"{name} holds NaN or infinite values"
    if len(model.template_element) != len(model.template_points):
        return "template_element does not match template_points"
    return None


def keep_modes(model: Model, n_modes: int | None) -> Model:
    """The model restricted to its n lowest-energy deformation modes (None = all)."""
    if n_modes is None or n_modes >= model.n_modes:
        return model
    n_points, n_fid = len(model.template_points), len(model.fiducials)
    return dataclasses.replace(
        model, modes=model.modes[:, :n_modes], mode_tractions=model.mode_tractions[:, :n_modes],
        mode_energy=model.mode_energy[:n_modes],
        template_map=model.template_map.reshape(2 * n_points, -1)[:, :n_modes],
        fiducial_map=model.fiducial_map.reshape(2 * n_fid, -1)[:, :n_modes] if n_fid
        else np.zeros((0, n_modes)))


def model_for_tracking(config: Config, model_path: Path | None) -> Model:
    model = load_model(model_path, config) if model_path else build_model_from_config(config)
    return keep_modes(model, config.optimizer.modes)


def mesh_summary(mesh: Mesh) -> dict:
    from .core.mesh import element_lengths
    lengths = element_lengths(mesh)
    return {"nodes": mesh.nodes.tolist(), "elements": mesh.elements.tolist(),
            "corner": mesh.corner.tolist(), "contour": mesh.contour.tolist(),
            "flipped": mesh.flipped, "perimeter_px": mesh.perimeter,
            "element_length_px": {"min": float(lengths.min()), "max": float(lengths.max())},
            "n_nodes": len(mesh.nodes), "n_elements": mesh.n_elements,
            "n_corners": int(mesh.corner.sum())}


def mesh_preview_image(mesh: Mesh) -> np.ndarray:
    normals = node_normals(mesh)
    extent = float(np.ptp(mesh.nodes, axis=0).max())
    return draw.mesh_preview(mesh.contour, mesh.nodes, element_ends=np.arange(len(mesh.nodes)) % 2 == 0,
                           normals_from=mesh.nodes, normals_vec=normals * 0.04 * extent)


# --- tracking settings and edge filters ----------------------------------------------------------

def settings_from_config(config: Config, n_template_points: int) -> TrackSettings:
    return TrackSettings(
        edge_low=config.edges.low, edge_high=config.edges.high, edge_sigma=config.edges.sigma,
        subpixel=config.edges.subpixel, nearest=config.edges.nearest,
        corner_clearance=config.edges.corner_clearance,
        edge_offset=0.0 if isinstance(config.edges.offset, str) else config.edges.offset,
        measure=ErrorMeasure(config.error.measure, config.error.scale),
        distance=config.error.distance, max_angle_deg=config.error.max_angle_deg,
        gate=config.error.gate,
        flow_weight=config.error.flow_weight, flow_window=config.error.flow_window,
        method=config.optimizer.method, max_iter=config.optimizer.max_iter, tol=config.optimizer.tol,
        # per template point in the config, so the weight does not depend on the point density
        regularization=config.optimizer.regularization * n_template_points,
        quality_radius=config.track.quality_radius, min_quality=config.track.min_quality)


def with_sequence_pixel_size(config: Config, source: readers.FrameSource) -> Config:
    """The config with ``material.pixel_size`` from the sequence (TIFF tags, DICOM PixelSpacing)
    when the config leaves it unset; run.json then records it in its config."""
    if config.material.pixel_size is not None or source.pixel_spacing_mm is None:
        return config
    log.info("%s: pixel size %g mm from the file (material.pixel_size not set)", source.path,
             source.pixel_spacing_mm)
    material = dataclasses.replace(config.material, pixel_size=float(source.pixel_spacing_mm))
    return dataclasses.replace(config, material=material)


def init_pose(config: Config) -> Pose:
    return Pose(config.init.x, config.init.y, np.radians(config.init.rotation_deg), config.init.scale)


def load_classifier(path: Path, config: Config) -> clf.MlpWeights:
    rerun = f"bemtrack train-classifier --config {config.source} --images SEQ --solutions RUN_DIR -o {path}"
    arrays, _ = files.load_artifact(path, "classifier", rerun=rerun, format_version=CLASSIFIER_FORMAT_VERSION)
    try:
        weights = clf.weights_from_arrays(arrays)
    except ValueError as exc:
        raise ArtifactError(f"{path}: malformed classifier ({exc}); re-run `{rerun}`") from None
    clf.check_samples(weights, config.classifier.samples)
    return weights


def edge_filter_from_config(config: Config, classifier_path: Path | None):
    """The classifier hook for track_one, or None for classifier.kind: none."""
    kind = config.classifier.kind
    if kind == "none":
        return None
    weights = None
    if kind == "nn":
        path = classifier_path or (Path(config.classifier.model) if config.classifier.model else None)
        if path is None:
            raise BemtrackError("classifier.kind is 'nn' but no classifier was given: pass "
                                "--classifier clf.npz or set classifier.model (train one with "
                                "`bemtrack train-classifier`)")
        weights = load_classifier(Path(path), config)
    n_samples, C, H = config.classifier.samples, config.classifier.intensity, config.classifier.threshold

    def keep(image: np.ndarray, edges: EdgeMap) -> np.ndarray:
        return clf.classify_edges(kind, image, edges.pixels, edges.normals, n_samples=n_samples,
                                  C=C, H=H, weights=weights)
    return keep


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
    """Refuse to overwrite a non-empty RUN_DIR unless --force (or --resume to continue it)."""
    if run_dir.exists() and not run_dir.is_dir():
        raise InputError(f"{run_dir}: exists and is not a folder; choose another -o")
    existing = [p for p in run_dir.iterdir()] if run_dir.exists() else []
    if existing and not (force or resume):
        raise BemtrackError(f"{run_dir}: not empty; pass --force to overwrite it or --resume to "
                            "continue an interrupted run")
    if force and not resume:
        for name in RUN_FILES:       # remove only what bemtrack writes; leave anything else alone
            target = run_dir / name
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
    (run_dir / "overlays").mkdir(parents=True, exist_ok=True)


def versions() -> dict:
    import yaml
    return {"bemtrack": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__, "opencv": cv2.__version__, "pyyaml": yaml.__version__}


class RunWriter:
    """Writes a run's contract files frame by frame (flushed, so an interruption keeps rows)."""

    def __init__(self, run_dir: Path, model: Model, config: Config, append: bool):
        self.run_dir = run_dir
        self.model = model
        self.config = config
        force_cols = ["qx", "qy"] if config.material.thickness else []
        self.poses = files.CsvWriter(run_dir / "poses.csv", POSE_COLUMNS, append=append)
        self.nodes = files.CsvWriter(run_dir / "nodes.csv", ["frame", "node", "x", "y"], append=append)
        self.tractions = files.CsvWriter(run_dir / "tractions.csv",
                                      ["frame", "element", "local", "x", "y", "tx", "ty"] + force_cols,
                                      append=append)
        self.fiducials = files.CsvWriter(run_dir / "fiducials.csv", ["frame", "id", "x", "y"], append=append)
        self.contour = files.CsvWriter(run_dir / "contour.csv", ["frame", "point", "x", "y"], append=append)
        self.traction_scale = config.overlay.traction_scale

    def close(self) -> None:
        for writer in (self.poses, self.nodes, self.tractions, self.fiducials, self.contour):
            writer.close()

    def write(self, result: FrameResult, name: str, image: np.ndarray | None) -> None:
        label = result.label
        self.nodes.write_rows([[label, i, x, y] for i, (x, y) in enumerate(result.nodes_xy)])
        self.fiducials.write_rows([[label, i, x, y] for i, (x, y) in enumerate(result.fiducials_xy)])
        self.contour.write_rows([[label, i, x, y] for i, (x, y) in enumerate(result.template_xy)])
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
        self.tractions.write_rows(rows)
        self.poses.write_row([label, name, result.pose.x, result.pose.y, np.degrees(result.pose.theta),
                              result.pose.scale, result.cost, result.iterations, result.converged,
                              result.timings.get("total", 0.0), result.lost, result.quality,
                              result.n_edges, result.n_rejected, result.message])
        if image is not None:
            files.write_png(self.run_dir / "overlays" / f"{label:03d}.png", self.overlay(result, image))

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
            rejected_xy=result.rejected_edges if show else None, label=label, lost=result.lost)


def _read_state(run_dir: Path) -> dict | None:
    path = run_dir / "state.json"
    return files.read_json(path) if path.exists() else None


def run_track(seq: Path, config: Config, run_dir: Path, *, model_path: Path | None = None,
              classifier_path: Path | None = None, frames: str | None = None, force: bool = False,
              resume: bool = False, on_bad_frame: str | None = None, slice_index: int | None = None,
              slice_location: float | None = None, overlays: bool = True,
              video: Path | None = None, overrides: Sequence[str] = (),
              progress: Callable[[int, int, FrameResult | None], None] | None = None,
              channel: int | None = None) -> RunSummary:
    """`bemtrack track`: the whole job for one sequence."""
    source = readers.open_sequence(seq, slice_index=slice_index, slice_location=slice_location,
                                   channel=channel)
    positions = readers.parse_frame_spec(frames, source.labels)
    model = model_for_tracking(config, model_path)
    config = with_sequence_pixel_size(config, source)   # after the model: its digest is the config's
    edge_filter = edge_filter_from_config(config, classifier_path)
    settings = settings_from_config(config, len(model.template_points))
    policy = on_bad_frame or config.track.on_bad_frame
    identity = _run_identity(config, seq, source)
    state = _resume_state(run_dir, model, identity) if resume else None
    prepare_run_dir(run_dir, force=force, resume=resume)
    pose, coeffs = init_pose(config), np.zeros(model.n_modes)
    done: set[int] = set()
    if state is not None:
        done, pose, coeffs = set(state["done"]), Pose(*state["pose"]), np.asarray(state["coeffs"], float)
    append = state is not None
    run_info = {"status": "running", "sequence": str(seq), "source": source.describe(),
                "config": config.to_dict(), "config_file": config.source, "overrides": list(overrides),
                "model": str(model_path) if model_path else None,
                "classifier": str(classifier_path) if classifier_path else config.classifier.model,
                "versions": versions(), "n_modes": model.n_modes,
                "n_template_points": len(model.template_points), "frames": []}
    if append:
        # rows of frames state.json does not record (a kill between the two writes, a torn last
        # line) are dropped, so that every frame appears once
        _trim_to_frames(run_dir, done)
        if (run_dir / "run.json").exists():
            previous = files.read_json(run_dir / "run.json")
            run_info["frames"] = [f for f in previous.get("frames", []) if f.get("frame") in done]
    files.write_json(run_dir / "run.json", run_info)

    if isinstance(config.edges.offset, str):
        settings = _calibrated(settings, source, positions, model, edge_filter, run_info, state,
                               per_point=config.edges.offset == "auto-points")
        files.write_json(run_dir / "run.json", run_info)
    problem = make_problem(model, settings)
    writer = RunWriter(run_dir, model, config, append=append)
    summary = RunSummary(run_dir)
    todo = [p for p in positions if source.labels[p] not in done]
    # the frame the kept solution belongs to: the next frame's optical flow starts from it
    flow_from = state.get("flow_from") if state is not None else None
    previous_image = _resumed_previous_image(source, flow_from, settings)
    # every frame must have the size of the first (kept across --resume in state.json)
    frame_shape = tuple(state["frame_shape"]) if state is not None and state.get("frame_shape") \
        else None

    def save_state():
        _write_state(run_dir, done, pose, coeffs, settings.edge_offset, flow_from,
                     {**identity, "frame_shape": frame_shape})

    started = time.perf_counter()
    try:
        for count, position in enumerate(todo, start=1):
            label, name = source.labels[position], source.names[position]
            try:
                image = source.read(position)
                frame_shape = _same_size(frame_shape, image, name, label)
            except InputError as exc:
                if policy != "skip":
                    raise
                exc = exc.reason if isinstance(exc, BadFrameError) else str(exc)
                log.warning("skipping frame %s: %s", label, exc)
                summary.skipped += 1
                run_info["frames"].append({"frame": label, "file": name, "skipped": str(exc)})
                writer.poses.write_row([label, name, "", "", "", "", "", 0, False, "", True, 0.0,
                                        0, 0, f"skipped: {exc}"])
                previous_image, flow_from = None, None
                save_state()
                continue
            result = track_one(image, label, model, problem, settings, pose, coeffs, edge_filter,
                               previous_image)
            # after a lost frame the kept solution is an older frame's: no flow from either
            previous_image, flow_from = (None, None) if result.lost else (image, label)
            writer.write(result, name, image if overlays else None)
            summary.frames += 1
            summary.lost += int(result.lost)
            summary.not_converged += int(not result.converged)
            summary.frame_seconds.append(result.timings.get("total", 0.0))
            if not result.lost:
                pose, coeffs = result.pose, result.coeffs
            done.add(label)
            run_info["frames"].append(_frame_record(result, name))
            save_state()
            if progress:
                progress(count, len(todo), result)
    finally:
        writer.close()
        run_info["status"] = "complete" if len(done) + summary.skipped >= len(positions) else "interrupted"
        run_info["wall_seconds"] = time.perf_counter() - started
        run_info["summary"] = {"frames": summary.frames, "lost": summary.lost,
                               "not_converged": summary.not_converged, "skipped": summary.skipped,
                               "median_ms_per_frame": summary.median_ms}
        files.write_json(run_dir / "run.json", run_info)
    if video is not None and overlays:
        files.write_video(video, (files.read_colour(p) for p in sorted((run_dir / "overlays").glob("*.png"))))
    return summary


def _same_size(shape, image: np.ndarray, name: str, label) -> tuple:
    """The sequence's frame size; a frame of another size is a bad frame (the pose is in pixels)."""
    if shape is not None and np.shape(image)[:2] != tuple(shape):
        rows, cols = np.shape(image)[:2]
        raise BadFrameError(f"{name}: frame {label} is {cols}x{rows} px, the sequence's frames are "
                            f"{shape[1]}x{shape[0]}", "resize it or remove it")
    return tuple(np.shape(image)[:2]) if shape is None else tuple(shape)


def _run_identity(config: Config, seq: Path, source) -> dict:
    """What a --resume must match: every config section that changes the track (not the overlay
    style) and the sequence (resolved path, kind, frame count, slice)."""
    sections = [name for name in SECTIONS if name != "overlay"]
    described = source.describe()
    sequence = {"path": str(Path(seq).resolve()), "kind": described["kind"],
                "n_frames": described["n_frames"], "slice_index": described.get("slice_index")}
    return {"config_digest": config_digest(config, sections), "sequence": sequence}


def _trim_to_frames(run_dir: Path, done: set) -> None:
    """Keep, in every per-frame CSV of RUN_DIR, the header and the complete rows of the frames in
    ``done`` (atomically rewritten)."""
    for name in FRAME_CSVS:
        path = run_dir / name
        if not path.is_file():
            continue
        lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
        if not lines:
            continue
        width = lines[0].count(",")
        kept = [lines[0]] + [line for line in lines[1:]
                             if line.endswith("\n") and _frame_of(line) in done
                             and line.count(",") >= width]
        if len(kept) != len(lines):
            files.write_text(path, "".join(kept))


def _frame_of(line: str):
    head = line.split(",", 1)[0]
    try:
        return int(head)
    except ValueError:
        return None


def _resumed_previous_image(source, flow_from, settings: TrackSettings):
    """On --resume, the image of the frame the saved solution belongs to (state.json flow_from),
    when flow needs it, so that a resumed run tracks exactly as an uninterrupted one."""
    if settings.flow_weight <= 0 or flow_from is None or flow_from not in source.labels:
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
        if run_dir.is_dir() and any(p.name != "overlays" for p in run_dir.iterdir()):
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
    return state


def _write_state(run_dir: Path, done: set, pose: Pose, coeffs: np.ndarray, edge_offset,
                 flow_from=None, identity: dict | None = None) -> None:
    """The last good solution after every frame, so --resume continues exactly where it stopped
    (flow_from: the frame label that solution belongs to, None after a lost or skipped frame;
    identity: the config digest and sequence, which a resume must match)."""
    offset = list(edge_offset) if isinstance(edge_offset, tuple) else edge_offset
    files.write_json(run_dir / "state.json", {**(identity or {}),
                                           "done": sorted(done), "pose": list(dataclasses.astuple(pose)),
                                           "flow_from": flow_from,
                                           "coeffs": coeffs.tolist(), "edge_offset": offset})


def _calibrated(settings, source, positions, model, edge_filter, run_info, state, per_point=False):
    """edges.offset: auto / auto-points — measured on the first frame against the init template."""
    if state is not None and "edge_offset" in state:
        saved = state["edge_offset"]
        offset = tuple(saved) if isinstance(saved, list) else float(saved)
    else:
        first = source.read(positions[0])
        offset = calibrate_edge_offset(first, model, settings, _pose_from_info(run_info), edge_filter,
                                       per_point=per_point)
    values = np.atleast_1d(np.asarray(offset, dtype=np.float64))
    log.info("edge offset calibrated on frame %s: median %.3f px", source.labels[positions[0]],
             float(np.median(values)))
    run_info["edge_offset_px"] = float(np.median(values))
    if per_point:
        run_info["edge_offset_points_px"] = {"min": float(values.min()), "max": float(values.max())}
    return dataclasses.replace(settings, edge_offset=offset)


def _pose_from_info(run_info) -> Pose:
    init = run_info["config"]["init"]
    return Pose(init["x"], init["y"], np.radians(init["rotation_deg"]), init["scale"])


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
                         force=True, overrides=overrides)
    return track_fn


def suite_train_fn(images: Path, solutions: Path, config_path: Path, out_path: Path, frames=None):
    config = load_config(config_path)
    return run_train_classifier(config, Path(images), Path(solutions), Path(out_path), frames=frames)
