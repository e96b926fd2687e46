"""The public Python API, one function per stage (re-exported flat by ``bemtrack_cli``).

    import bemtrack_cli as bt
    config = bt.load_config("configs/gripper.yaml")
    for result in bt.track_iter("sample_data/gripper/control", config):
        print(result.frame, result.pose.rotation_deg, result.quality)

:func:`track_iter` is the one frame loop: ``bemtrack track`` is this generator plus a run-folder
writer (:func:`bemtrack_cli.pipeline.run_track`), like trackpy's ``batch(..., output=...)``.
Coordinates follow one convention everywhere: points are ``(n, 2)`` arrays of ``(x, y)`` pixels,
x = column, y = row, pixel centres at integers; images are ``frame[row, col]``.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np

from . import build, readers
from .config import Config
from .config import load_config as _load_config
from .core import fastfit
from .core.classifier import MlpWeights
from .core.model import Model
from .core.track import FrameResult, Tracker, calibrate_edge_offset
from .errors import BadFrameError, InputError
from .readers import FrameSource
from .threads import one_blas_thread

log = logging.getLogger(__name__)

__all__ = ["load_config", "open_sequence", "build_model", "load_model", "track", "track_iter",
           "evaluate_run", "FrameResult", "Config", "Model"]

FrameInput = str | os.PathLike | FrameSource | Iterable


def load_config(path_or_dict: str | os.PathLike | Mapping, overrides: Sequence[str] = ()) -> Config:
    """Read and validate a config, from a YAML file or a dict with the same sections.

    Parameters
    ----------
    path_or_dict : path or mapping
        A YAML file, or its content as a dict (relative paths in it resolve against the current
        folder).
    overrides : sequence of str
        ``dotted.key=value`` strings, as ``--set`` on the command line.

    Returns
    -------
    Config
        The validated, frozen config; every problem is reported at once as a ``ConfigError``
        with ``dotted.key: message`` lines, exactly as the CLI reports them.

    Examples
    --------
    >>> import bemtrack_cli as bt
    >>> config = bt.load_config({"template": {"contour": [[0, 0], [40, 0], [40, 30], [0, 30]]},
    ...                          "mesh": {"nodes": 16}, "material": {"E": 1e4, "nu": 0.3}})
    >>> config.optimizer.method, config.error.measure
    ('gn', 'cauchy')
    """
    return _load_config(path_or_dict, overrides)


def open_sequence(path: str | os.PathLike, frames: str | None = None, slice: int | None = None,
                  slice_location: float | None = None, channel: int | None = None) -> FrameSource:
    """Open a folder of images, a multi-page TIFF, a video or a DICOM cine folder, lazily.

    Parameters
    ----------
    path : path
        The sequence.
    frames : str, optional
        Which frames, in which order: ``"0-7"``, ``"18,19,0-7"``, ``"7-0"`` (labels as written to
        outputs; for DICOM the cardiac phase).
    slice, slice_location : int or float, optional
        DICOM: the slice by index, or the one nearest this SliceLocation (mm).
    channel : int, optional
        Multi-channel TIFF (ImageJ hyperstack, OME): the channel to track (``--channel``).

    Returns
    -------
    FrameSource
        ``len(source)`` frames; ``source.read(i)`` decodes frame ``i`` as 2-D float64 grey,
        ``source.labels[i]`` / ``source.names[i]`` say which frame it is and where it came from.

    Examples
    --------
    >>> import bemtrack_cli as bt
    >>> source = bt.open_sequence("sample_data/gripper/control", frames="2-0")
    >>> source.labels, source.read(0).shape
    ([2, 1, 0], (480, 640))
    """
    source = readers.open_sequence(path, slice_index=slice, slice_location=slice_location,
                                   channel=channel)
    if frames is None:
        return source
    return source.subset(readers.parse_frame_spec(frames, source.labels))


def build_model(config: Config) -> Model:
    """The BEM model of the config's template, mesh, material and fiducials (all modes; tracking
    keeps the ``optimizer.modes`` softest). What ``bemtrack precompute`` saves."""
    return build.build_model_from_config(config)


def load_model(path: str | os.PathLike, config: Config) -> Model:
    """A model saved by ``bemtrack precompute``, refused (``ArtifactError``) when it was made from
    another template, mesh, material or fiducials than ``config``'s."""
    return build.load_model(Path(path), config)


def track_iter(frames: FrameInput, config: Config | Mapping | str | os.PathLike,
               model: Model | str | os.PathLike | None = None,
               classifier: MlpWeights | str | os.PathLike | None = None, *,
               on_bad_frame: str | None = None, tracker: Tracker | None = None,
               output=None) -> Iterator[FrameResult]:
    """Track a sequence frame by frame, yielding one :class:`FrameResult` per frame.

    Frame 0 starts from the config's ``init`` pose with the undeformed template; every later frame
    from the previous good solution. A frame whose fit leaves too few template points on an edge
    is ``lost`` (the next frame restarts from the last good solution); an unreadable frame stops
    the loop with ``BadFrameError`` unless ``on_bad_frame="skip"`` (then its result has
    ``skipped=True``).

    Parameters
    ----------
    frames : path, FrameSource or iterable
        A sequence path (see :func:`open_sequence`), an opened source, or an iterable of 2-D
        arrays (frames 0, 1, ...) or of ``(frame, array)`` pairs.
    config : Config, dict or path
    model : Model or path, optional
        Default: built from the config (as ``bemtrack precompute`` would).
    classifier : MlpWeights or path, optional
        The NN edge classifier for ``classifier.kind: nn`` (default: ``classifier.model``).
    on_bad_frame : {'error', 'skip'}, optional
        Default: the config's ``track.on_bad_frame``.
    tracker : Tracker, optional
        Continue from this tracker's state (``bemtrack track --resume``); default: a new one.
    output : object with ``put(result, image)``, optional
        A sink called with every result and its image (``None`` for a skipped frame) before it
        is yielded, e.g. the run-folder writer of ``bemtrack track``.

    Yields
    ------
    FrameResult
        ``frame``, ``pose`` (a :class:`~bemtrack_cli.core.geometry.Pose`; ``pose.rotation_deg`` in
        degrees), ``contour`` (M, 2), ``nodes`` (2N, 2), ``fiducials`` (F, 2) in image px,
        ``tractions`` (N, 3, 2) in units of E, ``lost``, ``quality``, ``converged``, ``timings``.

    Notes
    -----
    Until the iteration ends, BLAS (numpy's, scipy's) runs on one thread, also in the caller's
    code between frames: the fit's products are small and a second BLAS thread only spins
    (``bemtrack_cli/threads.py``). Results do not depend on the machine's core count.

    Examples
    --------
    >>> import bemtrack_cli as bt
    >>> config = bt.load_config("configs/gripper.yaml")
    >>> results = list(bt.track_iter(bt.open_sequence("sample_data/gripper/control", frames="0-1"),
    ...                              config))
    >>> [r.frame for r in results], any(r.lost for r in results)
    ([0, 1], False)
    """
    config = config if isinstance(config, Config) else load_config(config)
    source = _as_source(frames)
    policy = on_bad_frame or config.track.on_bad_frame
    if tracker is None:
        tracker = new_tracker(config, model, classifier)
    if config.optimizer.compiled == "auto":
        tracker.use_compiled(fastfit.worth_compiling(len(source), len(tracker.model.template_points)))
    edges_checked = False
    # one BLAS thread while tracking: its products here are small, and a second thread only
    # spins (bemtrack_cli/threads.py); the caller's code between frames runs under it too
    with one_blas_thread():
        for position in range(len(source)):
            label, name = source.labels[position], source.names[position]
            image = None
            try:
                image = source.read(position)
            except InputError as exc:
                if policy != "skip":
                    raise
                result = _skipped(tracker, label, exc.reason if isinstance(exc, BadFrameError) else str(exc))
            else:
                try:
                    if hasattr(tracker.edge_filter, "learn") and tracker.edge_filter.contour is None:
                        # polarity/profile gates learn on the frame the template was drawn on
                        tracker.edge_filter.learn(image, tracker.template())
                    if not tracker.edge_offset_known:
                        _measure_edge_offset(tracker, image, label, config.edges.offset == "auto-points")
                    result = tracker.step(label, image)
                except BadFrameError as exc:         # e.g. a frame of another size than the first
                    if policy != "skip":
                        raise BadFrameError(f"{name}: {exc.reason}", exc.fix) from None
                    image, result = None, _skipped(tracker, label, f"{name}: {exc.reason}")
            result = dataclasses.replace(result, file=name)
            if not edges_checked and image is not None:
                edges_checked = True
                _warn_on_edge_flood(result, len(tracker.model.template_points), image, config)
            if output is not None:
                output.put(result, image)
            yield result


def track(frames: FrameInput, config: Config | Mapping | str | os.PathLike,
          model: Model | str | os.PathLike | None = None,
          classifier: MlpWeights | str | os.PathLike | None = None, *,
          on_bad_frame: str | None = None) -> list[FrameResult]:
    """Track a whole sequence: ``list(track_iter(...))`` (see :func:`track_iter`)."""
    return list(track_iter(frames, config, model, classifier, on_bad_frame=on_bad_frame))


def new_tracker(config: Config, model: Model | str | os.PathLike | None = None,
                classifier: MlpWeights | str | os.PathLike | None = None, *,
                model_ready: bool = False, **state) -> Tracker:
    """A :class:`Tracker` set up from the config (model, settings, init pose, classifier hook).

    ``model``: a full model (as :func:`build_model` returns), a model.npz path, or None to build
    one; ``model_ready``: it is already restricted to the kept modes in the prior's basis
    (``build.model_for_tracking``). ``state`` (``init``, ``coeffs``, ``previous_image``,
    ``frame_shape`` and ``Tracker.carried``'s keys) resumes a run."""
    if model is None or isinstance(model, (str, os.PathLike)):
        model = build.model_for_tracking(config, Path(model) if model is not None else None)
    elif not model_ready:
        model = build.prepare_for_tracking(model, config)
    edge_filter = build.edge_filter_from_config(config, classifier)
    init = state.pop("init", None) or build.init_pose(config)
    tracker = Tracker(model, build.settings_from_config(config), init, edge_filter, **state)
    # edges.offset auto / auto-points: measured on the first frame track_iter reads
    tracker.edge_offset_known = not isinstance(config.edges.offset, str)
    return tracker


#: Edge pixels per template point on the first frame beyond which the thresholds look wrong.
EDGE_FLOOD_RATIO = 10


def _warn_on_edge_flood(result: FrameResult, n_points: int, image: np.ndarray, config: Config) -> None:
    """edges.low/high are in Sobel-gradient units of the frame's raw grey levels, so the same
    picture stored in 16 bits has 256x the gradient of its 8-bit version and floods with edges
    at 8-bit thresholds; say so once, on the first frame, for frames beyond the 8-bit range."""
    if float(np.max(image)) <= 255 or result.n_edges < EDGE_FLOOD_RATIO * max(n_points, 1):
        return
    log.warning("frame %s: %d edge pixels for %d template points with edges.low/high = %g/%g; the "
                "thresholds are in raw grey-level units and this frame's values reach %.0f (16-bit?): "
                "scale them with the grey range (x257 for 8-bit data stored in 16 bits: --set "
                "edges.low=%g --set edges.high=%g)", result.label, result.n_edges, n_points,
                config.edges.low, config.edges.high, float(np.max(image)), config.edges.low * 257,
                config.edges.high * 257)


def _skipped(tracker: Tracker, label: int, reason: str) -> FrameResult:
    log.warning("skipping frame %s: %s", label, reason)
    return tracker.skip(label, reason)


def _measure_edge_offset(tracker: Tracker, image: np.ndarray, label: int, per_point: bool) -> None:
    """edges.offset: auto / auto-points — measured once, on the first frame, at the start pose."""
    offset = calibrate_edge_offset(image, tracker.model, tracker.settings, tracker.pose,
                                   tracker.edge_filter, per_point=per_point)
    tracker.use_edge_offset(offset)
    log.info("edge offset calibrated on frame %s: median %.3f px", label,
             float(np.median(np.atleast_1d(offset))))


def _as_source(frames: FrameInput) -> FrameSource:
    if isinstance(frames, FrameSource):
        return frames
    if isinstance(frames, (str, os.PathLike)):
        return open_sequence(frames)
    return readers.source_from_arrays(frames)


def evaluate_run(run_dir: str | os.PathLike, truth: str | os.PathLike, frames: str | None = None):
    """Score a run folder against truth ``fiducials.csv`` / ``contour.csv`` (or a folder holding
    them): per-frame fiducial error, contour distance, Hausdorff and Dice (see
    :class:`bemtrack_cli.scoring.EvalResult`)."""
    from .scoring import evaluate_run as _evaluate
    return _evaluate(run_dir, truth, frames=frames)
