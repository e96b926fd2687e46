"""The `bemtrack` command line: each command loads a config, calls one pipeline function, reports.

User errors (bad config, unreadable input, stale artifacts) exit 1 with one `Error:` block and no
traceback; usage errors exit 2 (click's convention).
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

from . import __version__, build, files, pipeline, scoring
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
                             type=click.Path(dir_okay=False), help="YAML config (see configs/example.yaml).")
set_option = click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                          help="Override a config key, e.g. --set error.measure=lse (repeatable).")


class _Commands(click.Group):
    """click's group, with bad usage (a missing argument, an unknown option, a path of the wrong
    kind) exiting 1 like every other bad input, instead of click's 2."""

    def make_context(self, *args, **kwargs):
        try:
            return super().make_context(*args, **kwargs)
        except click.UsageError as exc:
            exc.exit_code = 1
            raise

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except click.UsageError as exc:
            exc.exit_code = 1
            raise


@click.group(cls=_Commands, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="bemtrack")
@click.option("-v", "--verbose", count=True, help="More log output on stderr (-v info, -vv debug).")
def main(verbose: int) -> None:
    """Track deformable objects in image sequences with a boundary-element elastic template
    (after Greminger & Nelson, IJCV 2008).

    Typical use: bemtrack track SEQ --config configs/gripper.yaml -o runs/demo
    """
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


# --- mesh ----------------------------------------------------------------------------------------

@main.command()
@config_option
@set_option
@click.option("-o", "--output", default="mesh.json", show_default=True, type=click.Path(dir_okay=False),
              help="Mesh JSON; a PNG preview is written beside it (same name, .png).")
@user_errors
def mesh(config_path, overrides, output):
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
    flipped = " (contour was clockwise: reversed)" if mesh_.flipped else ""
    click.echo(f"{summary['n_elements']} elements, {summary['n_nodes']} nodes, "
               f"{summary['n_corners']} corners, perimeter {summary['perimeter_px']:.1f} px{flipped} "
               f"-> {out}, {preview}")


# --- precompute ------------------------------------------------------------------------------------

@main.command()
@config_option
@set_option
@click.option("-o", "--output", default="model.npz", show_default=True, type=click.Path(dir_okay=False),
              help="Model artifact (.npz) for `bemtrack track --model`.")
@user_errors
def precompute(config_path, overrides, output):
    """Assemble F′ and G, solve the Neumann problem by SVD, eliminate equilibrium by QR, and build
    the deformation modes and template/fiducial maps (the per-object, off-line part)."""
    config = _config(config_path, overrides)
    started = time.perf_counter()
    model = build.build_model_from_config(config)
    seconds = time.perf_counter() - started
    build.save_model(model, config, Path(output))
    click.echo(f"{model.mesh.n_elements} elements, {model.n_modes} deformation modes, "
               f"{len(model.template_points)} template points, {len(model.fiducials)} fiducials; "
               f"|F' rigid| / |F'| = {model.rigid_residual:.1e}; {seconds:.2f} s -> {output}")


# --- track -----------------------------------------------------------------------------------------

class _Progress:
    """A one-line progress bar on stderr, only when it is a terminal and not --quiet."""

    def __init__(self, enabled: bool):
        self.enabled = enabled and sys.stderr.isatty()

    def __call__(self, done: int, total: int, result) -> None:
        if not self.enabled:
            return
        width = 30
        filled = int(width * done / max(total, 1))
        ms = result.timings.get("total", 0) * 1e3 if result is not None else 0
        flag = " LOST" if result is not None and result.lost else ""
        sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} frames "
                         f"{ms:5.1f} ms{flag}   ")
        if done == total:
            sys.stderr.write("\n")
        sys.stderr.flush()


@main.command()
@click.argument("seq", type=click.Path())
@config_option
@set_option
@click.option("-o", "--output", "run_dir", type=click.Path(file_okay=False),
              help="Run folder [default: runs/<SEQ name>].")
@click.option("--model", "model_path", type=click.Path(dir_okay=False),
              help="Precomputed model.npz (default: computed on the fly).")
@click.option("--classifier", "classifier_path", type=click.Path(dir_okay=False),
              help="Trained classifier (clf.npz) for classifier.kind: nn.")
@click.option("--frames", metavar="SPEC", help="Frames to track, in order: 0-7, 18,19,0-7, 7-0.")
@click.option("--slice", "slice_index", type=int, help="DICOM: slice index (see the listing).")
@click.option("--slice-location", type=FINITE, metavar="MM", help="DICOM: nearest slice location.")
@click.option("--on-bad-frame", type=click.Choice(["error", "skip"]),
              help="Unreadable frame (corrupt file, truncated video, another size): stop (default, "
                   "or track.on_bad_frame) or skip and record it. Lost frames: track.on_lost.")
@click.option("--force", is_flag=True, help="Overwrite a non-empty run folder.")
@click.option("--resume", is_flag=True, help="Continue an interrupted run in the same folder.")
@click.option("--no-overlays", is_flag=True, help="Do not write overlays/NNN.png.")
@click.option("--video", type=click.Path(dir_okay=False), help="Also write the overlays as a video (mp4/gif).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar and no summary line.")
@user_errors
def track(seq, config_path, overrides, run_dir, model_path, classifier_path, frames, slice_index,
          slice_location, on_bad_frame, force, resume, no_overlays, video, quiet):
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
        video=Path(video) if video else None, overrides=overrides, progress=_Progress(not quiet))
    if not quiet:
        click.echo(summary.line())


# --- train-classifier ------------------------------------------------------------------------------

@main.command("train-classifier")
@config_option
@set_option
@click.option("--images", required=True, type=click.Path(), help="Training frames (any SEQ form).")
@click.option("--solutions", required=True, type=click.Path(),
              help="A RUN_DIR from `bemtrack track` or a contour.csv (frame,point,x,y) of the object.")
@click.option("-o", "--output", default="clf.npz", show_default=True, type=click.Path(dir_okay=False))
@click.option("--frames", metavar="SPEC", help="Training frames (default: all with a solution).")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(0, 2**32 - 1),
              help="Seed of the training split and weights.")
@click.option("--slice", "slice_index", type=int, help="DICOM: slice index of --images.")
@click.option("--slice-location", type=FINITE, metavar="MM", help="DICOM: nearest slice location.")
@user_errors
def train_classifier(config_path, overrides, images, solutions, output, frames, seed, slice_index,
                     slice_location):
    """Train the neural-network edge classifier (paper Eq. 38) from tracked solutions: edge samples
    pointing into the object are positives, all others negatives."""
    config = _config(config_path, overrides)
    report = pipeline.run_train_classifier(config, Path(images), Path(solutions), Path(output),
                                           frames=frames, seed=seed, slice_index=slice_index,
                                           slice_location=slice_location)
    click.echo(f"{report['frames']} frames: {report['positives']} positive and {report['negatives']} "
               f"negative samples; held-out accuracy {report['accuracy']:.3f}, precision "
               f"{report['precision']:.3f}, recall {report['recall']:.3f} -> {output}")


# --- evaluate ---------------------------------------------------------------------------------------

@main.command()
@click.argument("run_dir", required=False, type=click.Path(file_okay=False))
@click.option("--truth", type=click.Path(), help="fiducials.csv, contour.csv or a folder with them.")
@click.option("--frames", metavar="SPEC", help="Score only these frames.")
@click.option("--suite", type=click.Path(dir_okay=False), help="A suite file (e.g. configs/table1.yaml).")
@click.option("-o", "--output", type=click.Path(),
              help="errors.csv for a run [default: RUN_DIR/errors.csv]; the output folder for --suite.")
@click.option("--force", is_flag=True, help="--suite: re-run finished runs.")
@click.option("--check", is_flag=True, help="--suite: exit 1 when a threshold in the suite fails.")
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON instead of a table.")
@user_errors
def evaluate(run_dir, truth, frames, suite, output, force, check, as_json):
    """Score a run against truth (fiducial error px/mm; contour distance, Hausdorff, Dice), or run
    a suite of image sets x variants and write a table like the paper's Table 1."""
    from . import suite as suite_mod
    if suite:
        if run_dir or truth:
            raise click.UsageError("give either RUN_DIR --truth FILE or --suite FILE, not both")
        spec = suite_mod.load_suite(suite)
        out = Path(output or "runs/table1")
        progress = None if as_json else (lambda done, total, text: click.echo(f"[{done}/{total}] {text}", err=True))
        result = suite_mod.run_suite(spec, out, track_fn=pipeline.suite_track_fn(),
                                     train_fn=pipeline.suite_train_fn, force=force, progress=progress)
        failures = suite_mod.check_thresholds(result, spec)
        if as_json:
            click.echo(json.dumps({"table": str(out / "table.md"), "failures": failures}))
        else:
            click.echo(suite_mod.format_suite_table(result))
            for failure in failures:
                click.echo(f"threshold failed: {failure}", err=True)
        if check and failures:
            raise click.ClickException(f"{len(failures)} threshold(s) failed: " + "; ".join(failures))
        return
    if not run_dir or not truth:
        raise click.UsageError("give RUN_DIR and --truth FILE (or --suite FILE)")
    result = scoring.evaluate_run(run_dir, truth, frames=frames)
    scoring.write_errors(result, Path(output) if output else Path(run_dir) / "errors.csv")
    click.echo(result.to_json() if as_json else scoring.format_table(result))


# --- synth -------------------------------------------------------------------------------------------

@main.command()
@click.argument("body", type=click.Choice(["gripper", "cell"]))
@click.argument("set_name", metavar="SET", type=click.Choice(["control", "occlusion", "spurious", "training"]))
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False), help="Folder for frames + truth.")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(0, 2**32 - 1))
@click.option("--force", is_flag=True, help="Overwrite a non-empty output folder.")
@user_errors
def synth(body, set_name, output, seed, force):
    """Render a synthetic sequence with FEM ground truth (needs scikit-fem: pip install 'bemtrack[test]')."""
    from .synth_cmd import write_synthetic_set
    folder = Path(output)
    if folder.is_dir() and any(folder.iterdir()) and not force:
        raise BemtrackError(f"{folder}: not empty; pass --force to overwrite it or choose another -o")
    n = write_synthetic_set(body, set_name, folder, seed=seed)
    click.echo(f"{n} frames with truth -> {output}")


if __name__ == "__main__":  # pragma: no cover
    main()
