"""``bemtrack cardiac …``: the Sunnybrook cardiac job from a patient folder (docs/cardiac.md).

    bemtrack cardiac info  PATIENT_DIR
    bemtrack cardiac eval  PATIENT_DIR -o OUT [--config C] [--slices 3-7] [--direction both]
    bemtrack cardiac truth PATIENT_DIR --slice K -o truth.csv [--inward PX]
    bemtrack cardiac area  RUN_DIR PATIENT_DIR --slice K [-o RUN_DIR/area.png]
    bemtrack cardiac train-classifier PATIENT_DIR -o clf.npz [--slices ...]

PATIENT_DIR holds ``dicom/`` (one cine series) and ``contours/`` (the expert files); a bare
patient name is looked up in ``$BEMTRACK_SUNNYBROOK``. Phases, ED/ES, pixel size and the
contoured slices all come from the folder (:func:`bemtrack_cli.cardiac.load_patient`).
"""

from __future__ import annotations

import functools
from pathlib import Path

import click
import numpy as np

from . import batch, cardiac, files
from .config import load_config
from .core.evaluate import polygon_area
from .errors import BemtrackError

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "lv-sunnybrook.yaml"
_DIRECTIONS = {"backward": ("bwd",), "forward": ("fwd",), "both": ("bwd", "fwd")}


def _user_errors(func):
    """BemtrackError -> click's one ``Error:`` line and exit 1 (as in :mod:`bemtrack_cli.cli`)."""
    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        try:
            return func(*args, **kwargs)
        except BemtrackError as exc:
            raise click.ClickException(str(exc)) from None
    return wrapper


def parse_slices(spec: str | None) -> list[int] | None:
    """``'3-7'``, ``'2,4,6'`` or ``'2-4,8'`` -> slice indices; None -> None (every slice)."""
    if spec is None:
        return None
    slices = []
    try:
        for part in spec.split(","):
            first, _, last = part.strip().partition("-")
            slices += list(range(int(first), int(last or first) + 1))
    except ValueError:
        raise BemtrackError(f"--slices: {spec!r} is not a slice list like 3-7 or 2,4,6") from None
    return slices


def _config_path(config: str | None) -> Path:
    if config is not None:
        return Path(config)
    if not DEFAULT_CONFIG.is_file():
        raise BemtrackError("no --config given and configs/lv-sunnybrook.yaml not found")
    return DEFAULT_CONFIG


config_option = click.option("--config", "-c", "config", type=click.Path(dir_okay=False),
                             help="Tracker config [default: configs/lv-sunnybrook.yaml].")
set_option = click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                          help="Override a config key (repeatable).")
patient_argument = click.argument("patient_dir", type=click.Path())


@click.group()
def cardiac_group() -> None:
    """Cardiac MRI (Sunnybrook layout): track the LV endocardium from the expert ED contour to
    ES on every contoured slice of a patient folder and score it (docs/cardiac.md)."""


@cardiac_group.command()
@patient_argument
@_user_errors
def info(patient_dir):
    """List the slices, their ED/ES phases (ED = the larger expert cavity), images, pixel size."""
    patient = cardiac.load_patient(patient_dir)
    click.echo(f"{patient.name}: {len(patient.slices)} slices, pixel size "
               f"{patient.pixel_size_mm:g} mm, {len(patient.contoured)} contoured slice(s)")
    for s in patient.slices:
        c = patient.contoured.get(s.index)
        where = "no location" if s.location is None else f"{s.location:g} mm"
        text = (f"ED phase {c.ed_phase} (image {c.instances[0]}), ES phase {c.es_phase} "
                f"(image {c.instances[1]})" if c else patient.skipped.get(s.index, "no expert contours"))
        click.echo(f"  slice {s.index}: {where}, {s.n_frames} phases; {text}")


@cardiac_group.command("eval")
@patient_argument
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False),
              help="Folder for the runs, table.md, table.csv and area.png.")
@config_option
@set_option
@click.option("--slices", metavar="SPEC", help="e.g. 3-7 or 2,4,6 [default: every contoured slice].")
@click.option("--direction", type=click.Choice(list(_DIRECTIONS)), default="backward", show_default=True,
              help="Through the cycle from ED to ES; both also scores their point-wise mean (fused).")
@click.option("--mid", default="3-7", show_default=True, metavar="SPEC",
              help="Slices summarised separately (mid-ventricular).")
@click.option("--classifier", "classifier_path", type=click.Path(dir_okay=False),
              help="Trained clf.npz for classifier.kind: nn (see `cardiac train-classifier`).")
@click.option("--jobs", "-j", default=1, show_default=True, type=click.IntRange(min=0),
              help="Track the slices in N local processes (0 = all cores), as `bemtrack batch`.")
@click.option("--scheduler", metavar="ADDRESS",
              help="Track them on a Dask cluster (README, \"Running on a cluster\").")
@click.option("--overlays", is_flag=True, help="Also write the overlay PNGs of every run.")
@_user_errors
def eval_(patient_dir, output, config, overrides, slices, direction, mid, classifier_path, jobs,
          scheduler, overlays):
    """Track every contoured slice from its expert ED contour to ES and print the table (ES mean
    contour distance and Hausdorff in mm, Dice, ES/ED area ratio, hold-still floor, suspect
    frames) and the failure detector's flagged slices, hits and false alarms against 2.5 mm.

    The runs (one per slice and direction) are a batch manifest, OUTPUT/manifest.csv, run
    through `bemtrack batch`'s executors: --jobs N local processes or --scheduler ADDRESS."""
    patient = cardiac.load_patient(patient_dir)
    out = Path(output)
    if scheduler and jobs != 1:
        raise click.UsageError("give either --jobs or --scheduler, not both")
    executor = batch.make_executor(jobs, scheduler)
    try:
        if scheduler:
            executor.check_workers_read(str(patient.dicom))
        result = cardiac.evaluate_patient(patient, _config_path(config), out,
                                          slices=parse_slices(slices),
                                          directions=_DIRECTIONS[direction], overrides=overrides,
                                          classifier=classifier_path, overlays=overlays,
                                          executor=executor)
    finally:
        executor.close()
    rows = result["rows"]
    options = f"config: {_config_path(config)}; overrides: {list(overrides) or 'none'}"
    timing = (f"{len(rows)} slice(s) x {len(_DIRECTIONS[direction])} direction(s) in "
              f"{result['wall_s']:.1f} s; median {np.median(result['frame_ms']):.1f} ms/frame")
    table = "\n\n".join([cardiac.format_table(patient, rows, parse_slices(mid)), options, timing])
    (out / "table.md").write_text(table + "\n")
    with files.CsvWriter(out / "table.csv", list(rows[0])) as writer:
        writer.write_rows([[r[k] for k in rows[0]] for r in rows])
    first = _DIRECTIONS[direction][0]
    curves = {f"slice {r['slice']}": cardiac.run_areas(out / f"s{r['slice']}-{first}") for r in rows}
    theirs = {f"slice {s}": {p: abs(polygon_area(cardiac.read_expert_contour(f)))
                             for p, f in ((c.ed_phase, c.ed_file), (c.es_phase, c.es_file))}
              for s, c in patient.contoured.items()}
    cardiac.plot_areas(out / "area.png", curves, theirs, pixel_size=patient.pixel_size_mm,
                       title=f"{patient.name} LV cavity area, {direction} (stars: experts)")
    click.echo(table)
    click.echo(f"-> {out / 'table.md'}, {out / 'table.csv'}, {out / 'area.png'}")


@cardiac_group.command()
@patient_argument
@click.option("--slice", "slice_index", type=int, required=True)
@click.option("--inward", type=float, default=0.0, show_default=True, metavar="PX",
              help="Move the contours PX px inwards (e.g. onto the image edge the tracker uses).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False))
@_user_errors
def truth(patient_dir, slice_index, inward, output):
    """The slice's expert ED and ES endocardial contours as a truth contour.csv (frame = phase,
    image coordinates) for `bemtrack evaluate --truth`."""
    patient = cardiac.load_patient(patient_dir)
    c = _contoured(patient, slice_index)
    contours = {p: cardiac.offset_contour(cardiac.read_expert_contour(f), -inward)
                for p, f in ((c.ed_phase, c.ed_file), (c.es_phase, c.es_file))}
    click.echo(cardiac.write_truth_csv(output, contours))


@cardiac_group.command()
@click.argument("run_dir", type=click.Path(file_okay=False))
@patient_argument
@click.option("--slice", "slice_index", type=int, required=True)
@click.option("-o", "--output", type=click.Path(dir_okay=False), help="[default: RUN_DIR/area.png]")
@_user_errors
def area(run_dir, patient_dir, slice_index, output):
    """RUN_DIR/area.png: the tracked cavity area over the cycle, the experts' ED/ES areas as
    stars, and the ES/ED area ratio (the 2D analogue of the ejection fraction)."""
    patient = cardiac.load_patient(patient_dir)
    c = _contoured(patient, slice_index)
    areas = cardiac.run_areas(run_dir)
    theirs = {p: abs(polygon_area(cardiac.read_expert_contour(f)))
              for p, f in ((c.ed_phase, c.ed_file), (c.es_phase, c.es_file))}
    name = f"slice {slice_index}"
    out = cardiac.plot_areas(output or Path(run_dir) / "area.png", {name: areas}, {name: theirs},
                             pixel_size=patient.pixel_size_mm,
                             title=f"{Path(run_dir).name}: LV cavity area (stars: experts)")
    if c.ed_phase in areas and c.es_phase in areas:
        click.echo(f"ES/ED area ratio: ours {areas[c.es_phase] / areas[c.ed_phase]:.3f}, experts "
                   f"{theirs[c.es_phase] / theirs[c.ed_phase]:.3f}")
    click.echo(out)


@cardiac_group.command("train-classifier")
@patient_argument
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False))
@config_option
@set_option
@click.option("--slices", metavar="SPEC", help="Training slices [default: every contoured slice].")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(0, 2**32 - 1))
@_user_errors
def train_classifier(patient_dir, output, config, overrides, slices, seed):
    """Train the NN edge classifier on the expert ED and ES contours of a patient's slices,
    each moved inwards by its slice's measured edge offset (onto the edge the tracker uses)."""
    patient = cardiac.load_patient(patient_dir)
    chosen = parse_slices(slices) or sorted(patient.contoured)
    items = []
    for s in chosen:
        c = _contoured(patient, s)
        cfg = load_config(_config_path(config), cardiac.patient_overrides(patient, s) + list(overrides))
        inward = cardiac.measure_edge_offset(cfg, patient.dicom, s, c.ed_phase)
        items += [(s, p, cardiac.offset_contour(cardiac.read_expert_contour(f), -inward))
                  for p, f in ((c.ed_phase, c.ed_file), (c.es_phase, c.es_file))]
    cfg = load_config(_config_path(config), cardiac.patient_overrides(patient, chosen[0]) + list(overrides))
    report = cardiac.train_classifier_on_slices(cfg, patient.dicom, items, output, seed=seed)
    click.echo(f"{report['frames']} frames of slices {chosen}: {report['positives']} positive and "
               f"{report['negatives']} negative samples; held-out precision {report['precision']:.3f}, "
               f"recall {report['recall']:.3f} -> {output}")


def _contoured(patient: cardiac.Patient, slice_index: int) -> cardiac.SliceContours:
    if slice_index not in patient.contoured:
        raise BemtrackError(f"{patient.folder}: slice {slice_index} has no expert ED and ES "
                            f"contours; contoured slices: {sorted(patient.contoured)}")
    return patient.contoured[slice_index]
