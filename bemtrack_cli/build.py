"""From a validated Config to the core's objects: the mesh, the BEM model (built or loaded and
checked), the tracking settings, the init pose and the edge classifier hook. No click, no run
folders; the artifacts are read and written through :mod:`bemtrack_cli.files`.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import platform
from pathlib import Path

import cv2
import numpy as np
import scipy

from . import __version__, draw, files
from .config import Config, config_digest
from .core import bem, forces, prior
from .core import classifier as clf
from .core.edges import EdgeMap, detect_edges, window_pad
from .core.error import ErrorMeasure
from .core.mesh import Mesh, build_mesh, node_normals
from .core.model import MODEL_FORMAT_VERSION, Model, build_model, model_from_arrays, model_to_arrays
from .core.optimize import Pose
from .core.polarity import PROFILE_KINDS, ProfileGate
from .core.track import TrackSettings, template_normals
from .errors import ArtifactError, BemtrackError

log = logging.getLogger(__name__)

MODEL_SECTIONS = ("template", "mesh", "material", "fiducials")


CLASSIFIER_FORMAT_VERSION = 1


def mesh_from_config(config: Config) -> Mesh:
    return build_mesh(config.template.contour, config.mesh.nodes, config.template.corner_angle_deg)


def material_from_config(config: Config) -> bem.Material:
    return bem.Material(config.material.E, config.material.nu, config.material.plane)


def model_digest(config: Config) -> str:
    # declared loads change the modes; undeclared, the digest stays that of earlier versions
    return config_digest(config, MODEL_SECTIONS + (("loads",) if config.loads.declared else ()))


def build_model_from_config(config: Config) -> Model:
    """The full model (all its modes); tracking keeps the first optimizer.modes of them.

    With ``loads.contact``/``loads.support`` the tractions are restricted to those ranges, and
    with ``loads.clamp`` (the default) the support moves only rigidly."""
    mesh = mesh_from_config(config)
    load_mask = forces.traction_dof_mask(mesh, config.loads.ranges) if config.loads.declared else None
    model = build_model(mesh, material_from_config(config),
                        equilibrium=config.material.equilibrium, spacing=config.template.spacing,
                        match=config.template.match, fiducials=config.fiducials, load_mask=load_mask)
    if config.loads.clamped:
        model = forces.clamp_modes(model, config.loads.support)
    return model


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
    # contiguous copies, not column slices: every frame multiplies each of these by the
    # coefficients (core/track.py frame_geometry), and a strided matrix-vector product costs
    # ~1.5× a contiguous one
    def kept(matrix):
        return np.ascontiguousarray(matrix[:, :n_modes])

    return dataclasses.replace(
        model, modes=kept(model.modes), mode_tractions=kept(model.mode_tractions),
        mode_energy=model.mode_energy[:n_modes].copy(),
        template_map=kept(model.template_map.reshape(2 * n_points, -1)),
        fiducial_map=kept(model.fiducial_map.reshape(2 * n_fid, -1)) if n_fid
        else np.zeros((0, n_modes)))


def prior_kind(config: Config) -> str:
    """The deformation prior in effect: optimizer.prior, with 'auto' resolved."""
    if config.optimizer.prior != "auto":
        return config.optimizer.prior
    return "unobserved" if config.loads.declared else "energy"


def model_for_tracking(config: Config, model_path: Path | None) -> Model:
    """The model as the tracker uses it: the kept modes, in the basis of the configured prior."""
    model = load_model(model_path, config) if model_path else build_model_from_config(config)
    return prepare_for_tracking(model, config)


def prepare_for_tracking(model: Model, config: Config) -> Model:
    """A full model (built or loaded) restricted to the kept modes, in the prior's basis."""
    model = keep_modes(model, config.optimizer.modes)
    if prior_kind(config) == "unobserved":
        model, n_unobserved = prior.unobserved_prior(model, template_normals(model),
                                                     config.optimizer.prior_threshold)
        log.info("prior on %d poorly observed of %d modes", n_unobserved, model.n_modes)
    return model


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


def settings_from_config(config: Config) -> TrackSettings:
    # where loads act, on the mesh (built once here; only declared loads need it)
    mesh = mesh_from_config(config) if config.loads.declared else None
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
        regularization=config.optimizer.regularization,   # per template point, as in the config
        hold=config.optimizer.hold if prior_kind(config) == "unobserved" else 0.0,
        occlusion=config.optimizer.occlusion, contact_elements=_contact_elements(config, mesh),
        load_prior=config.optimizer.load_prior, load_elements=_load_elements(config, mesh),
        support_nodes=_support_nodes(config, mesh),
        quality_radius=config.track.quality_radius, min_quality=config.track.min_quality,
        # the classifier samples up to `samples` px along each edge normal inside the edge window;
        # None: the blur's own support (core/edges.py window_pad) is the larger
        band_pad=_band_pad(config),
        # 'auto' is decided per run, from its length (api.track_iter)
        compiled=config.optimizer.compiled != "never")


def _covered_elements(mesh: Mesh, ranges) -> tuple:
    """The elements the vertex ranges cover, as the modes' traction mask counts them."""
    return tuple(int(e) for e in np.flatnonzero(forces.element_coverage(mesh, ranges) > 0.5))


def _contact_elements(config: Config, mesh: Mesh | None) -> tuple | None:
    """The elements loads.contact covers, for the hold's choice of how to predict a covered
    part; None = no loads declared, they may act anywhere."""
    if not config.loads.declared or prior_kind(config) != "unobserved":
        return None
    return _covered_elements(mesh, config.loads.contact) if config.loads.contact else ()


def _load_elements(config: Config, mesh: Mesh | None) -> tuple | None:
    """The elements loads.contact covers, for the contact-traction prior (optimizer.load_prior;
    with either prior), or None when it is off."""
    if not config.optimizer.load_prior or not config.loads.contact:
        return None
    return _covered_elements(mesh, config.loads.contact)


def _support_nodes(config: Config, mesh: Mesh | None) -> tuple | None:
    """The mesh nodes of a clamped loads.support, whose axes the loads are reported in
    (core/forces.py support_rotation), or None without a clamp."""
    if not config.loads.clamped:
        return None
    return tuple(int(n) for n in forces.region_nodes(mesh, config.loads.support))


def _band_pad(config: Config) -> float | None:
    reach = config.classifier.samples + 3.0
    return None if reach <= window_pad(config.edges.sigma) else reach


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


def edge_filter_from_config(config: Config, classifier: clf.MlpWeights | str | os.PathLike | None):
    """The classifier hook for track_one, or None for classifier.kind: none. ``classifier``: the
    NN's weights or a clf.npz path (default: classifier.model) for classifier.kind: nn."""
    kind = config.classifier.kind
    if kind == "none":
        return None
    if kind in PROFILE_KINDS:       # stateful: the tracker tells it the current contour (follow)
        e = config.edges
        return ProfileGate(kind, config.classifier.samples, config.classifier.threshold,
                           edges=lambda image: detect_edges(image, e.low, e.high, e.sigma, e.subpixel))
    weights = None
    if kind == "nn" and isinstance(classifier, clf.MlpWeights):
        clf.check_samples(classifier, config.classifier.samples)
        weights = classifier
    elif kind == "nn":
        path = classifier or config.classifier.model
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


def versions() -> dict:
    import yaml
    return {"bemtrack": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__, "opencv": cv2.__version__, "pyyaml": yaml.__version__}
