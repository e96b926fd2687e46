"""The `bemtrack` command line: each command loads a config, calls one pipeline function, reports.

Exit codes: 0 ok; 1 bad input or a failure (one `Error:` block on stderr, no traceback); 2 usage
(click's convention: a missing argument, an unknown option, -o -); 3 an `evaluate --check`
regression. With `--json` every command prints one JSON object on stdout and its human-readable
lines on stderr.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import signal
import sys
import threading
import time
from pathlib import Path

import click
import numpy as np

from . import __version__, build, draw, files, pipeline, plots, readers, scoring
from .config import load_config
from .errors import BemtrackError

log = logging.getLogger("bemtrack_cli")


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the process is, so the same clean-up runs as for Ctrl-C."""


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """While a command runs, SIGTERM unwinds like SIGINT (state saved, lock released)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def terminate(signum, frame):
        raise _Terminated()
    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def user_errors(func):
    """Turn BemtrackError (and any OSError no module named) into click's `Error: …` + exit 1;
    SIGINT exits 130 and SIGTERM 143 (128 + the signal, as shells report it), after the command
    has saved what it finished (`track --resume` continues)."""
    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        try:
            with _sigterm_as_interrupt():
                return func(*args, **kwargs)
        except BemtrackError as exc:
            raise click.ClickException(str(exc)) from None
        except OSError as exc:
            raise click.ClickException(files.describe_os_error(exc, action="failed")) from None
        except KeyboardInterrupt as exc:
            name, code = ("SIGTERM", 143) if isinstance(exc, _Terminated) else ("SIGINT", 130)
            click.echo(f"Interrupted by {name}; finished work is saved (an interrupted "
                       "`bemtrack track` continues with --resume)", err=True)
            raise click.exceptions.Exit(code) from None
    return wrapper


def _config(path: str, overrides: tuple[str, ...]):
    return load_config(path, overrides)


class _Finite(click.ParamType):
    name = "number"

    def convert(self, value, param, ctx):
        try:
            number = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number", param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return number


FINITE = _Finite()

config_option = click.option("--config", "-c", "config_path", required=True,
                             type=click.Path(dir_okay=False),
                             help="YAML config (every key: `bemtrack config --example`).")
set_option = click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                          help="Override a config key, e.g. --set error.measure=lse (repeatable).")


EXIT_REGRESSION = 3


class RegressionFailed(click.ClickException):
    """`evaluate --check`: a suite threshold failed (exit 3, so CI can tell it from bad input)."""

    exit_code = EXIT_REGRESSION


def _not_stdout(ctx, param, value):
    """-o/--output names a file or folder; '-' (stdout) is refused where it would make a file '-'."""
    if value == "-":
        raise click.BadParameter("'-' (stdout) is not supported here: this command writes files; "
                                 "give a path (use --json to get the summary on stdout)", ctx, param)
    return value


json_option = click.option("--json", "as_json", is_flag=True,
                           help="Print one JSON object on stdout (human-readable lines go to stderr).")


def _finish(as_json: bool, text: str | None, payload: dict) -> None:
    """The command's summary: text on stdout, or with --json the payload on stdout and the text
    on stderr (so `bemtrack ... --json | jq` sees only JSON)."""
    if as_json:
        if text:
            click.echo(text, err=True)
        click.echo(json.dumps(payload, default=str, allow_nan=False))
    elif text:
        click.echo(text)


def _example(*lines: str) -> str:
    """An epilog with example command lines, kept verbatim by click's help formatter."""
    return "\b\nExample:\n" + "\n".join(f"  {line}" for line in lines)


class _Commands(click.Group):
    """click's group, listing commands in the order they are used (mesh before track)."""

    def list_commands(self, ctx):
        return list(self.commands)


@click.group(cls=_Commands, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="bemtrack")
@click.option("-v", "--verbose", count=True, help="More log output on stderr (-v info, -vv debug).")
def main(verbose: int) -> None:
    """Track deformable objects in image sequences with a boundary-element elastic template
    (after Greminger & Nelson, IJCV 2008).

    Typical use: bemtrack track SEQ --config configs/gripper.yaml -o runs/demo

    \b
    Many sequences (a manifest CSV, on all cores or a Dask cluster):
      bemtrack batch study.csv -o runs/study --jobs 0
    """
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


# --- mesh ----------------------------------------------------------------------------------------

@main.command(short_help="Mesh the template contour (JSON + PNG preview).",
              epilog=_example("bemtrack mesh --config configs/gripper.yaml -o runs/mesh.json",
                              "bemtrack mesh --config my.yaml --image first.tif -o runs/mesh.json"))
@config_option
@set_option
@click.option("-o", "--output", default="mesh.json", show_default=True, type=click.Path(dir_okay=False),
              callback=_not_stdout, help="Mesh JSON; a PNG preview is written beside it (same name, .png).")
@click.option("--image", "image_path", type=click.Path(),
              help="Draw the template over this image (or a sequence's first frame) in a second "
                   "preview, NAME-image.png: checks a traced mask / ROI outline.")
@json_option
@user_errors
def mesh(config_path, overrides, output, image_path, as_json):
    """Mesh the template contour: 2N nodes, N quadratic elements, corners on element ends."""
    out = Path(output)
    if out.suffix.lower() == ".png":
        raise BemtrackError(f"{out}: -o names the mesh JSON (the PNG preview goes beside it); "
                            f"use e.g. -o {out.with_suffix('.json')}")
    config = _config(config_path, overrides)
    mesh_ = build.mesh_from_config(config)
    summary = build.mesh_summary(mesh_)
    files.write_json(out, summary)
    preview = out.with_suffix(".png")
    files.write_png(preview, build.mesh_preview_image(mesh_))
    outputs = [str(out), str(preview)]
    if image_path:
        over = out.with_name(out.stem + "-image.png")
        files.write_png(over, _template_over_image(config, mesh_, Path(image_path)))
        outputs.append(str(over))
    flipped = " (contour was clockwise: reversed)" if mesh_.flipped else ""
    text = (f"{summary['n_elements']} elements, {summary['n_nodes']} nodes, "
            f"{summary['n_corners']} corners, perimeter {summary['perimeter_px']:.1f} px{flipped} "
            f"-> {', '.join(outputs)}")
    _finish(as_json, text, {"command": "mesh", "outputs": outputs,
                            **{k: summary[k] for k in ("n_nodes", "n_elements", "n_corners",
                                                       "perimeter_px", "flipped")}})


def _template_over_image(config, mesh_, image_path: Path) -> np.ndarray:
    """The (simplified) template outline, its mesh nodes and its corners (crosses) at the init
    pose over the first frame of ``image_path`` (an image or any SEQ)."""
    from .core.geometry import apply_pose, turning_angles_deg
    from .core.mesh import boundary_from_nodes
    frame = readers.open_sequence(image_path).read(0)
    pose = build.init_pose(config)
    nodes = apply_pose(mesh_.nodes, pose)
    outline = apply_pose(mesh_.contour, pose)
    corners = outline[turning_angles_deg(mesh_.contour) > config.template.corner_angle_deg]
    return draw.render_overlay(
        frame, contour_xy=outline if mesh_.has_holes else boundary_from_nodes(nodes), nodes_xy=nodes,
        element_ends=np.arange(len(nodes)) % 2 == 0, fiducials_xy=corners,
        label=f"template ({config.template.coordinates} coordinates), {len(corners)} corners (x)")


# --- precompute ------------------------------------------------------------------------------------

@main.command(short_help="Build the BEM model once (model.npz) for track --model.",
              epilog=_example("bemtrack precompute --config configs/gripper.yaml -o runs/model.npz"))
@config_option
@set_option
@click.option("-o", "--output", default="model.npz", show_default=True, type=click.Path(dir_okay=False),
              callback=_not_stdout, help="Model artifact (.npz) for `bemtrack track --model`.")
@json_option
@user_errors
def precompute(config_path, overrides, output, as_json):
    """Assemble F′ and G, solve the Neumann problem by SVD, eliminate equilibrium by QR, and build
    the deformation modes and template/fiducial maps (the per-object, off-line part)."""
    config = _config(config_path, overrides)
    started = time.perf_counter()
    model = build.build_model_from_config(config)
    seconds = time.perf_counter() - started
    build.save_model(model, config, Path(output))
    text = (f"{model.mesh.n_elements} elements, {model.n_modes} deformation modes, "
            f"{len(model.template_points)} template points, {len(model.fiducials)} fiducials; "
            f"|F' rigid| / |F'| = {model.rigid_residual:.1e}; {seconds:.2f} s -> {output}")
    _finish(as_json, text, {"command": "precompute", "output": str(output),
                            "n_elements": model.mesh.n_elements, "n_modes": model.n_modes,
                            "n_template_points": len(model.template_points),
                            "n_fiducials": len(model.fiducials), "seconds": seconds})


# --- track -----------------------------------------------------------------------------------------

class _Progress:
    """A one-line progress bar on stderr with rate and ETA: on a terminal unless --quiet, or
    anywhere with --progress (then one line per update, for logs)."""

    def __init__(self, enabled: bool, force: bool = False):
        self.enabled = enabled and (force or sys.stderr.isatty())
        self.terminal = sys.stderr.isatty()
        self.started: float | None = None

    def __call__(self, done: int, total: int, result) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if self.started is None:        # first report: the rate is measured from the first frame
            self.started = now - (result.timings.get("total", 0) if result is not None else 0)
        elapsed = max(now - self.started, 1e-9)
        rate = done / elapsed
        eta = (total - done) / rate if rate > 0 else float("nan")
        width = 30
        filled = int(width * done / max(total, 1))
        flag = " LOST" if result is not None and result.lost else ""
        line = (f"[{'#' * filled}{'.' * (width - filled)}] {done}/{total} frames "
                f"{rate:5.1f} frames/s, ETA {_duration(eta)}{flag}")
        sys.stderr.write(("\r" + line + "   ") if self.terminal else line + "\n")
        if done == total and self.terminal:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


@main.command(short_help="Track the object through an image sequence into a RUN_DIR.",
              epilog=_example("bemtrack track sample_data/gripper/control -c configs/gripper.yaml "
                              "-o runs/demo",
                              "bemtrack track movie.tif --channel 1 -c my.yaml -o runs/movie --json"))
@click.argument("seq", type=click.Path())
@config_option
@set_option
@click.option("-o", "--output", "run_dir", type=click.Path(file_okay=False), callback=_not_stdout,
              help="Run folder [default: runs/<SEQ name>].")
@click.option("--model", "model_path", type=click.Path(dir_okay=False),
              help="Precomputed model.npz (default: computed on the fly).")
@click.option("--classifier", "classifier_path", type=click.Path(dir_okay=False),
              help="Trained classifier (clf.npz) for classifier.kind: nn.")
@click.option("--frames", metavar="SPEC", help="Frames to track, in order: 0-7, 18,19,0-7, 7-0.")
@click.option("--slice", "slice_index", type=int, help="DICOM: slice index (see the listing).")
@click.option("--slice-location", type=FINITE, metavar="MM", help="DICOM: nearest slice location.")
@click.option("--channel", type=click.IntRange(0), metavar="K",
              help="Multi-channel TIFF (ImageJ hyperstack, OME): track channel K (0-based).")
@click.option("--on-bad-frame", type=click.Choice(["error", "skip"]),
              help="Unreadable frame (corrupt file, truncated video, another size): stop (default, "
                   "or track.on_bad_frame) or skip and record it. Lost frames: track.on_lost.")
@click.option("--force", is_flag=True, help="Overwrite a non-empty run folder.")
@click.option("--resume", is_flag=True, help="Continue an interrupted run in the same folder.")
@click.option("--no-overlays", is_flag=True, help="Do not write overlays/NNN.png.")
@click.option("--video", type=click.Path(dir_okay=False), callback=_not_stdout,
              help="Also write the overlays as a video (mp4/gif).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar and no summary line.")
@click.option("--progress/--no-progress", "show_progress", default=None,
              help="Progress bar with rate and ETA on stderr [default: only on a terminal].")
@json_option
@user_errors
def track(seq, config_path, overrides, run_dir, model_path, classifier_path, frames, slice_index,
          slice_location, channel, on_bad_frame, force, resume, no_overlays, video, quiet,
          show_progress, as_json):
    """Track the object through SEQ (a folder of images, a multi-page TIFF, a video or a DICOM
    folder), frame to frame from the config's init pose. Writes poses.csv, nodes.csv,
    tractions.csv, fiducials.csv, contour.csv, overlays/ and run.json into the run folder."""
    config = _config(config_path, overrides)
    out = Path(run_dir) if run_dir else Path("runs") / Path(seq).resolve().stem
    summary = pipeline.run_track(
        Path(seq), config, out, model_path=Path(model_path) if model_path else None,
        classifier_path=Path(classifier_path) if classifier_path else None, frames=frames,
        force=force, resume=resume, on_bad_frame=on_bad_frame, slice_index=slice_index,
        slice_location=slice_location, overlays=not no_overlays,
        video=Path(video) if video else None, overrides=overrides,
        progress=_Progress(not quiet and show_progress is not False, force=bool(show_progress)),
        channel=channel)
    _finish(as_json, None if quiet else summary.line(),
            {"command": "track", "run_dir": str(summary.run_dir), "frames": summary.frames,
             "lost": summary.lost, "not_converged": summary.not_converged,
             "skipped": summary.skipped, "median_ms": summary.median_ms})


# --- train-classifier ------------------------------------------------------------------------------

@main.command("train-classifier", short_help="Train the neural-network edge classifier (clf.npz).",
              epilog=_example("bemtrack train-classifier -c configs/gripper.yaml --images "
                              "sample_data/gripper/training \\",
                              "    --solutions sample_data/gripper/training/contour.csv -o runs/clf.npz"))
@config_option
@set_option
@click.option("--images", required=True, type=click.Path(), help="Training frames (any SEQ form).")
@click.option("--solutions", required=True, type=click.Path(),
              help="A RUN_DIR from `bemtrack track` or a contour.csv (frame,point,x,y) of the object.")
@click.option("-o", "--output", default="clf.npz", show_default=True, type=click.Path(dir_okay=False),
              callback=_not_stdout, help="Classifier artifact (.npz) for track --classifier.")
@click.option("--frames", metavar="SPEC", help="Training frames (default: all with a solution).")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(0, 2**32 - 1),
              help="Seed of the training split and weights.")
@click.option("--slice", "slice_index", type=int, help="DICOM: slice index of --images.")
@click.option("--slice-location", type=FINITE, metavar="MM", help="DICOM: nearest slice location.")
@click.option("--channel", type=click.IntRange(0), metavar="K",
              help="Multi-channel TIFF --images: use channel K (0-based).")
@json_option
@user_errors
def train_classifier(config_path, overrides, images, solutions, output, frames, seed, slice_index,
                     slice_location, channel, as_json):
    """Train the neural-network edge classifier (paper Eq. 38) from tracked solutions: edge samples
    pointing into the object are positives, all others negatives."""
    config = _config(config_path, overrides)
    report = pipeline.run_train_classifier(config, Path(images), Path(solutions), Path(output),
                                           frames=frames, seed=seed, slice_index=slice_index,
                                           slice_location=slice_location, channel=channel)
    text = (f"{report['frames']} frames: {report['positives']} positive and {report['negatives']} "
            f"negative samples; held-out accuracy {report['accuracy']:.3f}, precision "
            f"{report['precision']:.3f}, recall {report['recall']:.3f} -> {output}")
    _finish(as_json, text, {"command": "train-classifier", "output": str(output), **report})


# --- evaluate ---------------------------------------------------------------------------------------

@main.command(short_help="Score a run against truth, or run a Table 1 suite.",
              epilog=_example("bemtrack evaluate runs/demo --truth sample_data/gripper/control",
                              "bemtrack evaluate --suite configs/table1.yaml -o runs/table1 --check"))
@click.argument("run_dir", required=False, type=click.Path(file_okay=False))
@click.option("--truth", type=click.Path(), help="fiducials.csv, contour.csv or a folder with them.")
@click.option("--frames", metavar="SPEC", help="Score only these frames.")
@click.option("--suite", type=click.Path(dir_okay=False), help="A suite file (e.g. configs/table1.yaml).")
@click.option("-o", "--output", type=click.Path(), callback=_not_stdout,
              help="errors.csv for a run [default: RUN_DIR/errors.csv]; the output folder for --suite.")
@click.option("--force", is_flag=True, help="--suite: re-run finished runs.")
@click.option("--check", is_flag=True, help="--suite: exit 3 when a threshold in the suite fails.")
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON instead of a table.")
@click.option("--jobs", "-j", type=click.IntRange(min=0), default=None,
              help="--suite: run the variant x set runs in N local processes (0 = all cores).")
@click.option("--scheduler", metavar="ADDRESS", help="--suite: run them on a Dask cluster.")
@click.option("--no-compare", is_flag=True,
              help="Do not draw compare/NNN.png (truth and track over each frame).")
@user_errors
def evaluate(run_dir, truth, frames, suite, output, force, check, as_json, jobs, scheduler,
             no_compare):
    """Score a run against truth (fiducial error px/mm; contour distance, Hausdorff, Dice), or run
    a suite of image sets x variants and write a table like the paper's Table 1."""
    from . import suite as suite_mod
    if suite:
        if run_dir or truth:
            raise click.UsageError("give either RUN_DIR --truth FILE or --suite FILE, not both")
        spec = suite_mod.load_suite(suite)
        out = Path(output or "runs/table1")
        def progress(done, total, text):
            click.echo(f"[{done}/{total}] {text}", err=True)
        result = _run_suite_on(jobs, scheduler, spec, out, force, progress)
        failures = suite_mod.check_thresholds(result, spec)
        click.echo(suite_mod.format_suite_table(result), err=as_json)
        for failure in failures:
            click.echo(f"threshold failed: {failure}", err=True)
        if as_json:
            click.echo(json.dumps({"command": "evaluate", "table": str(out / "table.md"),
                                   "failures": failures}))
        if check and failures:
            raise RegressionFailed(f"{len(failures)} threshold(s) failed: " + "; ".join(failures))
        return
    if not run_dir or not truth:
        raise click.UsageError("give RUN_DIR and --truth FILE (or --suite FILE)")
    if jobs is not None or scheduler:
        raise click.UsageError("--jobs and --scheduler apply to --suite runs")
    result = scoring.evaluate_run(run_dir, truth, frames=frames)
    errors_csv = scoring.write_errors(result, Path(output) if output else Path(run_dir) / "errors.csv")
    plots.write_evaluation_pictures(result, errors_csv, compare=not no_compare)
    if as_json:
        click.echo(scoring.format_table(result), err=True)
    click.echo(result.to_json() if as_json else scoring.format_table(result))


def _run_suite_on(jobs, scheduler, spec, out, force, progress):
    """run_suite, through a batch executor when --jobs or --scheduler is given."""
    from . import batch as batch_mod
    from . import suite as suite_mod
    if jobs is not None and scheduler:
        raise click.UsageError("give either --jobs or --scheduler, not both")
    executor = batch_mod.make_executor(jobs, scheduler) if jobs is not None or scheduler else None
    try:
        if scheduler:
            executor.check_workers_read(str(spec.sets[0].path))
        return suite_mod.run_suite(spec, out, track_fn=pipeline.suite_track_fn(),
                                   train_fn=pipeline.suite_train_fn, force=force,
                                   progress=progress, executor=executor)
    finally:
        if executor is not None:
            executor.close()


# --- synth -------------------------------------------------------------------------------------------

@main.command(short_help="Render a synthetic sequence with FEM ground truth.",
              epilog=_example("bemtrack synth cell control -o runs/cell-control",
                              "bemtrack synth block occlusion --seed 3 --still scale -o runs/block-still",
                              "bemtrack synth cell-push control --noise 0 -o runs/cell-push-clean"))
@click.argument("body", type=click.Choice(["gripper", "cell", "block", "cell-push",
                                                                "cell-aspiration", "beam"]))
@click.argument("set_name", metavar="SET",
                type=click.Choice(["control", "occlusion", "spurious", "training"]))
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False), callback=_not_stdout,
              help="Folder for frames + truth.")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(0, 2**32 - 1))
@click.option("--noise", default=None, type=click.FloatRange(0, 100), metavar="GREY",
              help="Pixel noise, standard deviation in grey levels (0 = none; default 3, the "
                   "sets' own; body 60, background 200). Motion and clutter depend on --seed only.")
@click.option("--still", multiple=True, type=click.Choice(["x", "y", "rotation", "scale"]),
              help="Keep this pose parameter at frame 0's value (repeatable); the others drift "
                   "as they would without it.")
@click.option("--force", is_flag=True, help="Overwrite a non-empty output folder.")
@json_option
@user_errors
def synth(body, set_name, output, seed, noise, still, force, as_json):
    """Render a synthetic sequence with FEM ground truth (needs scikit-fem: pip install
    'bemtrack[synth]')."""
    from .synth_cmd import write_synthetic_set
    folder = Path(output)
    if folder.is_dir() and any(folder.iterdir()) and not force:
        raise BemtrackError(f"{folder}: not empty; pass --force to overwrite it or choose another -o")
    n = write_synthetic_set(body, set_name, folder, seed=seed, noise=noise, still=tuple(still))
    _finish(as_json, f"{n} frames with truth -> {output}",
            {"command": "synth", "output": str(output), "frames": n})


# --- export ------------------------------------------------------------------------------------------

@main.command(short_help="Export a RUN_DIR for napari, ImageJ/Fiji or a spreadsheet.",
              epilog=_example("bemtrack export runs/demo --to napari -o runs/demo-napari",
                              "bemtrack export runs/demo --to imagej -o runs/demo/RoiSet.zip",
                              "bemtrack export runs/demo --to csv -o - | head"))
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option("--to", "to", required=True, type=click.Choice(["napari", "imagej", "csv"]),
              help="napari: folder with tracks.csv (track_id,t,y,x) + shapes.csv; imagej: "
                   "RoiSet.zip (one polygon per frame); csv: one wide row per frame.")
@click.option("-o", "--output", required=True, type=click.Path(),
              help="Folder (napari), .zip (imagej) or .csv file; '-' = stdout for --to csv.")
@json_option
@user_errors
def export(run_dir, to, output, as_json):
    """Write a run's contour, fiducial tracks, poses and forces in the formats of napari (Tracks
    and Shapes CSV, (t, y, x) order), ImageJ/Fiji (RoiSet.zip, pixel-corner coordinates) or one
    wide CSV table. In Python, `bemtrack_cli.runs.load_run(RUN_DIR)` returns the tables."""
    from .export import export_run
    if output == "-" and to != "csv":
        raise click.BadParameter(f"'-' (stdout) works only with --to csv; --to {to} writes files",
                                 param_hint="'-o' / '--output'")
    report = export_run(run_dir, to, output)
    text = report.pop("text", None)
    if text is not None:            # -o -: the table is the output; the summary goes to stderr
        click.echo(text, nl=False)
        if as_json:
            click.echo(json.dumps({"command": "export", **report}), err=True)
        return
    _finish(as_json, f"{to}: {', '.join(report['files'])}", {"command": "export", **report})


# --- info ----------------------------------------------------------------------------------------------

@main.command(short_help="Describe a sequence: frames, size, dtype, slices, pixel size.",
              epilog=_example("bemtrack info sample_data/gripper/control",
                              "bemtrack info movie.ome.tif --json"))
@click.argument("seq", type=click.Path())
@click.option("--slice", "slice_index", type=int, help="DICOM: describe this slice.")
@click.option("--channel", type=click.IntRange(0), metavar="K", help="Multi-channel TIFF: channel K.")
@json_option
@user_errors
def info(seq, slice_index, channel, as_json):
    """What bemtrack sees in SEQ (a folder of images, a TIFF, a video, a DICOM folder or file):
    frame count and labels, frame size, stored dtype, TIFF axes and channels, DICOM slices and
    phases, and the pixel size it would put into material.pixel_size."""
    description = readers.describe_sequence(Path(seq), slice_index=slice_index, channel=channel)
    _finish(as_json, readers.format_description(description), {"command": "info", **description})


# --- config ----------------------------------------------------------------------------------------------

@main.command("config", short_help="Print the documented example config (every key).",
              epilog=_example("bemtrack config --example > my.yaml"))
@click.option("--example", is_flag=True, required=True,
              help="Print the example config that documents every key, units and defaults.")
@json_option
def config_command(example, as_json):
    """Print the example configuration shipped with bemtrack: every key with its units and
    default. Save it, edit the template and material, and pass it to --config."""
    from importlib.resources import files as package_files
    text = package_files("bemtrack_cli").joinpath("data/example.yaml").read_text(encoding="utf-8")
    if as_json:
        click.echo(json.dumps({"command": "config", "example": text}))
    else:
        click.echo(text, nl=False)


# --- batch -------------------------------------------------------------------------------------------

class _RowProgress:
    """A one-line bar over batch rows on stderr (done, failed, ETA); only on a terminal."""

    def __init__(self, enabled: bool):
        self.enabled = enabled and sys.stderr.isatty()
        self.started = time.perf_counter()
        self.first_done: int | None = None

    def __call__(self, done: int, failed: int, total: int) -> None:
        if not self.enabled:
            return
        if self.first_done is None:          # rows skipped by --resume do not count for the ETA
            self.first_done, self.started = done, time.perf_counter()
        width, ran = 30, done - self.first_done
        filled = int(width * done / max(total, 1))
        elapsed = time.perf_counter() - self.started
        eta = f"ETA {elapsed / ran * (total - done):.0f} s" if ran and done < total else ""
        sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} rows, "
                         f"{failed} failed {eta}    ")
        if done == total:
            sys.stderr.write("\n")
        sys.stderr.flush()


@main.command()
@click.argument("manifest", type=click.Path(dir_okay=False))
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Batch folder: OUT/<name>/ per row, summary.csv, batch.json.")
@click.option("--jobs", "-j", type=click.IntRange(min=0), default=None,
              help="Local worker processes [default: 1, in this process; 0 = all cores].")
@click.option("--scheduler", metavar="ADDRESS",
              help="Run on an existing Dask cluster, e.g. tcp://10.0.0.5:8786 (shared filesystem).")
@click.option("--resume", is_flag=True, help="Skip finished rows, continue interrupted ones.")
@click.option("--force", is_flag=True, help="Overwrite the run folders of an earlier batch.")
@click.option("--no-overlays", is_flag=True, help="Do not write OUT/<name>/overlays/NNN.png.")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar and no summary line.")
@user_errors
def batch(manifest, out_dir, jobs, scheduler, resume, force, no_overlays, quiet):
    """Track many sequences: one `bemtrack track` run per row of MANIFEST (CSV or YAML list) with
    columns name, sequence, config and optional frames, slice, slice_location, model, classifier,
    set (overrides key=value;key=value); paths relative to the manifest. Every row is checked
    before anything runs. OUT/<name>/ is that row's RUN_DIR; OUT/summary.csv and OUT/batch.json
    record each row (ok, failed, skipped). A failed row does not stop the others; the exit code is
    1 when any row failed.

    \b
    Example:
      bemtrack batch study.csv -o runs/study --jobs 0
      bemtrack batch study.csv -o runs/study --scheduler tcp://10.0.0.5:8786
    """
    from . import batch as batch_mod
    if jobs is not None and scheduler:
        raise click.UsageError("give either --jobs or --scheduler, not both")
    rows = batch_mod.load_manifest(manifest)
    executor = batch_mod.make_executor(jobs, scheduler)
    try:
        if scheduler:
            executor.check_workers_read(rows.rows[0].sequence)
        outcome = batch_mod.run_batch(rows, Path(out_dir), executor, resume=resume, force=force,
                                      overlays=not no_overlays, progress=_RowProgress(not quiet))
    finally:
        executor.close()
    if not quiet:
        click.echo(outcome.line())
    if outcome.failed:
        raise click.ClickException(f"{len(outcome.failed)} row(s) failed: "
                                   f"{', '.join(outcome.failed[:10])} (messages in "
                                   f"{Path(out_dir) / batch_mod.SUMMARY_FILE})")


from .cardiac_cli import cardiac_group  # noqa: E402 - after main, so the group can join it

main.add_command(cardiac_group, name="cardiac")


if __name__ == "__main__":  # pragma: no cover
    main()
