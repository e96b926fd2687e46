"""A suite of image sets × tracker variants, run and tabulated like the paper's Table 1.

Public names:

* :func:`load_suite` → :class:`Suite` (validated like configs: every problem at once, as
  ``suite.dotted.key: message``, unknown keys with a did-you-mean).
* :func:`run_suite` → :class:`SuiteResult` (writes ``table.md``, ``table.csv``, ``table.png``,
  ``suite.json`` and one run folder per variant × set); :func:`format_suite_table`;
  :func:`check_thresholds`.

Each run is scored by :func:`bemtrack_cli.scoring.evaluate_run`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .batch import BatchRow, RowTask
from .config import load_config
from .errors import BemtrackError, ConfigError, InputError
from .files import CsvWriter, read_json, write_json, write_png, write_text
from .scoring import EvalResult, evaluate_run, json_safe, write_errors
from .validate import Section, did_you_mean, read_yaml, resolve, show

log = logging.getLogger(__name__)

__all__ = [
    "Suite", "SuiteSet", "SuiteTraining", "SuiteVariant", "load_suite",
    "SuiteEntry", "SuiteResult", "run_suite", "format_suite_table", "check_thresholds",
    "TrackFn", "TrainFn", "ProgressFn",
]

FIDUCIALS_FILE = "fiducials.csv"
CONTOUR_FILE = "contour.csv"
CLASSIFIER_FILE = "classifier.npz"
RUN_RECORD_FILE = "suite_run.json"   # what a suite run was made from (decides reuse)

# Long frame lists in messages are cut after this many labels.
_MAX_LISTED_FRAMES = 10


# =============================================================================================
# Suite file
# =============================================================================================

@dataclass(frozen=True)
class SuiteSet:
    """One column: an image sequence and the truth its runs are scored against."""

    name: str
    path: Path          # SEQ given to track_fn
    truth: Path         # folder holding fiducials.csv, or the file itself (default: path)
    config: Path | None = None   # this set's own tracker config (default: the suite's)

    @property
    def fiducials(self) -> Path:
        return self.truth / FIDUCIALS_FILE if self.truth.is_dir() else self.truth


@dataclass(frozen=True)
class SuiteTraining:
    """Images and solutions the nn classifier is trained on."""

    path: Path
    solutions: Path     # the training set's truth contour.csv (default: path/contour.csv)
    frames: str | None  # a --frames spec, None = all


@dataclass(frozen=True)
class SuiteVariant:
    """One row: config overrides (``dotted.key=value`` strings, as for ``--set``)."""

    name: str
    label: str
    overrides: tuple[str, ...]
    needs_classifier: bool


@dataclass(frozen=True, eq=False)
class Suite:
    source: str
    base_dir: Path
    config: Path
    sets: tuple[SuiteSet, ...]
    variants: tuple[SuiteVariant, ...]
    training: SuiteTraining | None
    paper: dict[str, dict[str, float | None]]        # variant -> set -> px
    thresholds: dict[str, dict[str, float]]          # variant -> set -> max mean error, px

    @property
    def set_names(self) -> list[str]:
        return [s.name for s in self.sets]

    @property
    def variant_names(self) -> list[str]:
        return [v.name for v in self.variants]

    @property
    def scores_beyond_fiducials(self) -> bool:
        """Whether a threshold names a metric (Hausdorff, forces, ...) beyond the mean fiducial
        error; only then are contours and loads scored too (dense contour metrics cost far more
        than the tracking of a Table 1 run)."""
        return any(isinstance(limit, Mapping) for by_set in self.thresholds.values()
                   for limit in by_set.values())


_SUITE_KEYS = ("config", "sets", "training", "variants", "paper", "thresholds")
_SET_KEYS = ("name", "path", "truth", "config")
_TRAINING_KEYS = ("path", "solutions", "frames")
_VARIANT_KEYS = ("name", "label", "set", "needs_classifier")


def load_suite(path: str | Path) -> Suite:
    """Read and validate a suite file; relative paths resolve against its folder.

    Every problem is collected and raised at once as ConfigError with ``suite.key: message``
    lines.  Each variant's overrides are also checked against the base config, so a typo in
    ``error.measure`` is found before any tracking starts.
    """
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise ConfigError(source, ["suite file not found" if not path.exists()
                                   else "is not a file"])
    data = read_yaml(path, source)
    if not isinstance(data, Mapping):
        raise ConfigError(source, ["expected a mapping with keys " + ", ".join(_SUITE_KEYS)
                                   + f", got {show(data)}"])
    base_dir = path.resolve().parent
    problems: list[str] = []
    root = Section(problems, "suite", data, _SUITE_KEYS)
    config = _existing_path(root, "config", base_dir, required="base tracker config, YAML",
                            kind="file")
    sets = _parse_sets(root, base_dir)
    indexed_variants = _parse_variants(root)
    variants = [variant for _, variant in indexed_variants]
    training = _parse_training(root, base_dir, variants)
    set_names = [s.name for s in sets]
    variant_names = [v.name for v in variants]
    paper = _parse_paper(root, set_names, variant_names)
    thresholds = _parse_thresholds(root, set_names, variant_names)
    if isinstance(config, Path):
        _check_overrides(problems, config, indexed_variants)
    if problems:
        raise ConfigError(source, problems)
    return Suite(source=source, base_dir=base_dir, config=config, sets=tuple(sets),
                 variants=tuple(variants), training=training, paper=paper,
                 thresholds=thresholds)


# ----------------------------------------------------------------------------- helpers

def _existing_path(section: Section, key: str, base_dir: Path, *, required: str | None,
                   kind: str = "any") -> Path | None:
    """A path that must exist (``kind`` 'file', 'dir' or 'any'); None when absent/invalid."""
    raw = section.raw.get(key)
    if raw is None:
        if required:
            section.problem(key, f"required ({required})")
        return None
    if not isinstance(raw, str) or not raw.strip():
        section.problem(key, f"expected a path, got {show(raw)}")
        return None
    resolved = Path(resolve(base_dir, raw))
    if not resolved.exists():
        section.problem(key, f"{resolved}: not found")
        return None
    if kind == "file" and not resolved.is_file():
        section.problem(key, f"{resolved}: is a folder, expected a file")
        return None
    if kind == "dir" and not resolved.is_dir():
        section.problem(key, f"{resolved}: expected a folder")
        return None
    return resolved


def _name(section: Section, taken: set[str], what: str) -> str | None:
    raw = section.raw.get("name")
    if raw is None:
        section.problem("name", f"required ({what} name)")
        return None
    if not isinstance(raw, str) or not raw.strip():
        section.problem("name", f"expected a non-empty string, got {show(raw)}")
        return None
    # Names become folder names under runs/.
    if any(ch in raw for ch in "/\\") or raw in (".", ".."):
        section.problem("name", f"must be usable as a folder name (no / or \\), got {show(raw)}")
        return None
    if raw in taken:
        section.problem("name", f"{raw!r} is used twice")
        return None
    taken.add(raw)
    return raw


def _items(root: Section, key: str, what: str) -> list[Any]:
    raw = root.raw.get(key)
    if raw is None:
        root.problem(key, f"required (a list of {what})")
        return []
    if not isinstance(raw, list) or not raw:
        root.problem(key, f"expected a non-empty list of {what}, got {show(raw)}")
        return []
    return raw


# ----------------------------------------------------------------------------- sections

def _parse_sets(root: Section, base_dir: Path) -> list[SuiteSet]:
    sets, taken = [], set()
    for index, raw in enumerate(_items(root, "sets", "{name, path} image sets")):
        section = Section(root.problems, f"suite.sets[{index}]", raw, _SET_KEYS)
        name = _name(section, taken, "set")
        seq = _existing_path(section, "path", base_dir, required="image sequence folder or file")
        truth = (_existing_path(section, "truth", base_dir, required=None)
                 if section.raw.get("truth") is not None else seq)
        if truth is not None and truth.is_dir() and not (truth / FIDUCIALS_FILE).is_file():
            key = "truth" if section.raw.get("truth") is not None else "path"
            section.problem(key, f"{truth}: no {FIDUCIALS_FILE} (the truth its runs are scored "
                                 f"against; give sets[{index}].truth)")
            truth = None
        config = (_existing_path(section, "config", base_dir, required=None)
                  if section.raw.get("config") is not None else None)
        if name and seq and truth:
            sets.append(SuiteSet(name=name, path=seq, truth=truth, config=config))
    return sets


def _parse_variants(root: Section) -> list[tuple[int, SuiteVariant]]:
    """The valid variants with their index in the file (for messages)."""
    variants, taken = [], set()
    for index, raw in enumerate(_items(root, "variants", "{name, set} variants")):
        section = Section(root.problems, f"suite.variants[{index}]", raw, _VARIANT_KEYS)
        name = _name(section, taken, "variant")
        label = section.raw.get("label", name)
        if not isinstance(label, str):
            section.problem("label", f"expected a string, got {show(label)}")
        overrides = _overrides(section)
        explicit = section.raw.get("needs_classifier")
        needs = section.boolean("needs_classifier", False)
        if explicit is None and overrides is not None:
            # Default: an nn classifier needs the trained model.
            needs = any(o == 'classifier.kind="nn"' for o in overrides)
        if name and isinstance(label, str) and overrides is not None and isinstance(needs, bool):
            variants.append((index, SuiteVariant(name=name, label=label, overrides=overrides,
                                                 needs_classifier=needs)))
    return variants


def _overrides(section: Section) -> tuple[str, ...] | None:
    """The ``set`` mapping as ``--set`` strings (values JSON-encoded, which YAML reads back)."""
    raw = section.raw.get("set")
    if raw is None:
        return ()
    if not isinstance(raw, Mapping):
        section.problem("set", f"expected a mapping of dotted.key: value, got {show(raw)}")
        return None
    out, valid = [], True
    for key, value in raw.items():
        parts = str(key).split(".")
        if not isinstance(key, str) or not all(p.strip() for p in parts):
            section.problem("set", f"{show(key)}: expected a dotted config key, e.g. "
                                   f"error.measure")
            valid = False
            continue
        try:
            out.append(f"{key}={json.dumps(value, allow_nan=False)}")
        except (TypeError, ValueError):
            section.problem(f"set.{key}", f"cannot use {show(value)} as a config value")
            valid = False
    return tuple(out) if valid else None


def _parse_training(root: Section, base_dir: Path,
                    variants: list[SuiteVariant]) -> SuiteTraining | None:
    raw = root.raw.get("training")
    needing = [v.name for v in variants if v.needs_classifier]
    if raw is None:
        if needing:
            root.problem("training", f"required because variant {needing[0]!r} needs a "
                                     f"classifier ({{path: IMAGES, solutions: contour.csv}})")
        return None
    section = root.sub("training", _TRAINING_KEYS)
    images = _existing_path(section, "path", base_dir, required="training image sequence")
    if section.raw.get("solutions") is not None:
        solutions = _existing_path(section, "solutions", base_dir, required=None)
    elif images is not None:
        solutions = images / CONTOUR_FILE if images.is_dir() else None
        if solutions is None or not solutions.is_file():
            section.problem("path", f"{images}: no {CONTOUR_FILE} (the training solutions); "
                                    f"give training.solutions")
            solutions = None
    else:
        solutions = None
    frames = _training_frames(section)
    if images is None or solutions is None or frames is False:
        return None
    return SuiteTraining(path=images, solutions=solutions, frames=frames)


def _training_frames(section: Section) -> str | None | bool:
    """A --frames spec string, None for all, False when invalid (problem recorded)."""
    raw = section.raw.get("frames")
    if raw is None:
        return None
    if isinstance(raw, str) and raw.strip():
        return raw.strip()
    if isinstance(raw, list) and raw and all(
            isinstance(f, int) and not isinstance(f, bool) and f >= 0 for f in raw):
        return ",".join(map(str, raw))
    section.problem("frames", f"expected null, a spec like '0-7' or a list of frame numbers, "
                              f"got {show(raw)}")
    return False


def _number_or_null(value: Any) -> bool:
    if value is None:
        return True
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value) and value >= 0)


def _variant_key(section: Section, key: Any, variant_names: list[str]) -> bool:
    if key in variant_names:
        return True
    section.problem(key, "not a variant" + did_you_mean(key, variant_names)
                    + (f" (variants: {', '.join(variant_names)})" if variant_names else ""))
    return False


def _parse_paper(root: Section, set_names: list[str], variant_names: list[str]
                 ) -> dict[str, dict[str, float | None]]:
    raw = root.raw.get("paper")
    if raw is None:
        return {}
    section = root.sub("paper", list(raw) if isinstance(raw, Mapping) else ())
    paper = {}
    for key, values in section.raw.items():
        if not _variant_key(section, key, variant_names):
            continue
        if isinstance(values, list):
            if len(values) != len(set_names):
                section.problem(key, f"expected {len(set_names)} values, one per set "
                                     f"({', '.join(set_names)}), got {len(values)}")
                continue
            values = dict(zip(set_names, values))
        if not isinstance(values, Mapping):
            section.problem(key, f"expected a list of numbers (one per set) or a mapping "
                                 f"set: number, got {show(values)}")
            continue
        entry = {}
        for set_name, value in values.items():
            if set_name not in set_names:
                section.problem(f"{key}.{set_name}", "not a set" + did_you_mean(set_name, set_names))
            elif not _number_or_null(value):
                section.problem(f"{key}.{set_name}", f"expected a number >= 0 or null, got "
                                                     f"{show(value)}")
            else:
                entry[set_name] = None if value is None else float(value)
        paper[key] = entry
    return paper


def _parse_thresholds(root: Section, set_names: list[str], variant_names: list[str]
                      ) -> dict[str, dict[str, float]]:
    raw = root.raw.get("thresholds")
    if raw is None:
        return {}
    section = root.sub("thresholds", list(raw) if isinstance(raw, Mapping) else ())
    thresholds = {}
    for key, limits in section.raw.items():
        if not _variant_key(section, key, variant_names):
            continue
        if not isinstance(limits, Mapping):
            section.problem(key, f"expected a mapping set: max mean error px, got {show(limits)}")
            continue
        entry = {}
        for set_name, limit in limits.items():
            if set_name not in set_names:
                section.problem(f"{key}.{set_name}", "not a set" + did_you_mean(set_name, set_names))
            elif isinstance(limit, Mapping):     # metric -> limit (summary keys of evaluate)
                metrics = {}
                for metric, value in limit.items():
                    if not _number_or_null(value) or value is None or value <= 0:
                        section.problem(f"{key}.{set_name}.{metric}", f"expected a number > 0, "
                                                                      f"got {show(value)}")
                    else:
                        metrics[str(metric)] = float(value)
                entry[set_name] = metrics
            elif limit is None or not _number_or_null(limit) or limit <= 0:
                section.problem(f"{key}.{set_name}", f"expected a number > 0 (px), got "
                                                     f"{show(limit)}")
            else:
                entry[set_name] = float(limit)
        thresholds[key] = entry
    return thresholds


def _check_overrides(problems: list[str], config: Path,
                     variants: list[tuple[int, SuiteVariant]]) -> None:
    """Validate the base config once, then each variant's overrides on top of it."""
    try:
        load_config(config)
    except ConfigError as exc:
        problems.append(f"suite.config: {config}: " + "; ".join(exc.problems))
        return
    for index, variant in variants:
        try:
            load_config(config, variant.overrides)
        except ConfigError as exc:
            problems.extend(f"suite.variants[{index}].set: {p}" for p in exc.problems)


# =============================================================================================
# Running a suite
# =============================================================================================

#: track_fn(seq_path, config_path, overrides, out_dir, classifier) writes a RUN_DIR at out_dir.
TrackFn = Callable[[Path, Path, list, Path, "Path | None"], Any]
#: train_fn(images, solutions, config_path, out_path) writes a classifier .npz at out_path
#: (called with frames=SPEC as well when the suite's training.frames is set).
TrainFn = Callable[..., Any]
#: progress(done, total, text): before each variant × set (done = runs finished so far).
ProgressFn = Callable[[int, int, str], Any]


@dataclass
class SuiteEntry:
    variant: str
    set: str
    run_dir: Path
    result: EvalResult
    reused: bool

    @property
    def ours(self) -> float:
        return float(self.result.summary.get("fiducial_mean_px", math.nan))

    @property
    def lost_frames(self) -> int:
        return int(self.result.summary["lost_frames"])


@dataclass
class SuiteResult:
    suite: Suite
    out_dir: Path
    entries: list[SuiteEntry]
    classifier: Path | None = None
    files: dict[str, Path] = field(default_factory=dict)   # 'table.md' -> path, ...

    def entry(self, variant: str, set_name: str) -> SuiteEntry | None:
        return next((e for e in self.entries if e.variant == variant and e.set == set_name),
                    None)

    def ours(self, variant: str, set_name: str) -> float:
        found = self.entry(variant, set_name)
        return found.ours if found else math.nan

    def paper(self, variant: str, set_name: str) -> float | None:
        return self.suite.paper.get(variant, {}).get(set_name)

    def to_dict(self) -> dict[str, Any]:
        return json_safe({
            "suite": self.suite.source,
            "out_dir": self.out_dir,
            "classifier": self.classifier,
            "sets": self.suite.set_names,
            "variants": self.suite.variant_names,
            "entries": [{"variant": e.variant, "set": e.set, "run_dir": e.run_dir,
                         "reused": e.reused, "ours_px": e.ours,
                         "paper_px": self.paper(e.variant, e.set),
                         "lost_frames": e.lost_frames, "summary": e.result.summary}
                        for e in self.entries],
            "files": self.files,
        })

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, allow_nan=False)


def run_suite(suite: Suite, out_dir: str | Path, *, track_fn: TrackFn, train_fn: TrainFn,
              force: bool = False, progress: ProgressFn | None = None,
              executor: Any = None) -> SuiteResult:
    """Track every variant × set into ``out_dir/runs/<variant>/<set>/``, score and tabulate.

    A finished run (run.json present, made from the same overrides, config file and
    classifier) is reused unless ``force``.  The classifier is trained once, into
    ``out_dir/classifier.npz``, before the first variant that needs it (reused unless
    ``force``).  Writes table.md, table.csv, table.png (when matplotlib is installed) and
    suite.json in ``out_dir``, and errors.csv in each run folder.

    ``executor`` (from :func:`bemtrack_cli.batch.make_executor`, for ``--jobs N`` or
    ``--scheduler ADDRESS``): the runs to do go through it, as batch rows, instead of one
    after another through ``track_fn``; a failed run is an error once all have finished.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise BemtrackError(f"{out_dir}: exists and is not a folder; give the suite's output "
                            "folder with -o")
    jobs = [(variant, seq) for variant in suite.variants for seq in suite.sets]
    classifier: Path | None = None
    planned, deferred = [], []
    for done, (variant, seq) in enumerate(jobs):
        if progress is not None and executor is None:
            progress(done, len(jobs), f"{variant.name} / {seq.name}")
        if variant.needs_classifier and classifier is None:
            classifier = _ensure_classifier(suite, out_dir, train_fn, force)
        run_dir = out_dir / "runs" / variant.name / seq.name
        used_classifier = classifier if variant.needs_classifier else None
        record = _run_record(suite, variant, seq, used_classifier)
        reused = not force and _is_finished(run_dir, record)
        if reused:
            log.info("%s / %s: reusing the finished run in %s", variant.name, seq.name, run_dir)
        else:
            _clear_run(run_dir)
            if executor is None:
                track_fn(seq.path, seq.config or suite.config, list(variant.overrides), run_dir,
                         used_classifier)
                write_json(run_dir / RUN_RECORD_FILE, record)
            else:
                deferred.append((variant, seq, run_dir, used_classifier, record))
        planned.append((variant, seq, run_dir, reused))
    scored: dict[Path, EvalResult] = {}
    if deferred:
        scored = _run_deferred(suite, deferred, executor, progress, len(jobs) - len(deferred),
                               len(jobs))
    entries = []
    for variant, seq, run_dir, reused in planned:
        result = scored.get(run_dir)
        if result is None:
            result = evaluate_run(run_dir, _truth_of(suite, seq))
            write_errors(result, run_dir / "errors.csv")
        entries.append(SuiteEntry(variant.name, seq.name, run_dir, result, reused))
    if progress is not None:
        progress(len(jobs), len(jobs), "done")
    outcome = SuiteResult(suite=suite, out_dir=out_dir, entries=entries, classifier=classifier)
    _write_tables(outcome)
    return outcome


@dataclass(frozen=True)
class ScoredRowTask(RowTask):
    """A suite run as a batch row that is also scored where it ran (errors.csv and the
    EvalResult, returned as ``evaluation``), so that --jobs N and --scheduler score in parallel
    too. A scoring error leaves ``evaluation`` out: the suite then scores that run itself and
    reports the error as a sequential suite would."""

    truth: str = ""

    def run(self) -> dict:
        result = super().run()
        if result["status"] == "ok":
            try:
                evaluation = evaluate_run(self.run_dir, self.truth)
                write_errors(evaluation, Path(self.run_dir) / "errors.csv")
            except Exception:  # noqa: BLE001 - scored again, and reported, by run_suite
                log.debug("%s: scoring in the worker failed", self.row.name, exc_info=True)
            else:
                result["evaluation"] = evaluation
        return result


def _truth_of(suite: Suite, seq) -> Path:
    """What a set's runs are scored against: a truth folder also scores contours (Hausdorff)
    and, with truth loads, forces, when a threshold asks for them; else the fiducials."""
    return seq.truth if suite.scores_beyond_fiducials and seq.truth.is_dir() else seq.fiducials


def _run_deferred(suite: Suite, deferred: list, executor: Any, progress: ProgressFn | None,
                  done: int, total: int) -> dict[Path, EvalResult]:
    """Run the suite's variant × set runs through a batch executor, as batch rows, each scored
    where it ran (:class:`ScoredRowTask`); the scores by run folder."""
    tasks, records = [], {}
    for variant, seq, run_dir, classifier, record in deferred:
        row = BatchRow(name=f"{variant.name} / {seq.name}", sequence=str(Path(seq.path).resolve()),
                       config=str(Path(seq.config or suite.config).resolve()),
                       overrides=tuple(variant.overrides),
                       classifier=str(Path(classifier).resolve()) if classifier else None)
        tasks.append(ScoredRowTask(row, str(Path(run_dir).resolve()), fresh=True,
                                   truth=str(Path(_truth_of(suite, seq)).resolve())))
        records[row.name] = (run_dir, record)
    failures, scored = [], {}

    def on_result(task, result, attempts) -> None:
        nonlocal done
        done += 1
        run_dir, record = records[task.row.name]
        if result["status"] == "ok":
            write_json(run_dir / RUN_RECORD_FILE, record)
            if result.get("evaluation") is not None:
                scored[run_dir] = result["evaluation"]
        else:
            failures.append(f"{task.row.name}: {result['message']}")
        if progress is not None:
            progress(done, total, f"{task.row.name} {result['status']}")

    executor.run(tasks, on_result)
    if failures:
        raise BemtrackError(f"{len(failures)} suite run(s) failed:\n  " + "\n  ".join(failures))
    return scored


def _ensure_classifier(suite: Suite, out_dir: Path, train_fn: TrainFn, force: bool) -> Path:
    path = out_dir / CLASSIFIER_FILE
    if path.is_file() and not force:
        log.info("reusing the classifier %s", path)
        return path
    training = suite.training
    if training is None:  # load_suite refuses this; a hand-built Suite might not
        raise BemtrackError(f"{suite.source}: a variant needs a classifier but the suite has no "
                            f"training section")
    out_dir.mkdir(parents=True, exist_ok=True)
    extra = {"frames": training.frames} if training.frames is not None else {}
    train_fn(training.path, training.solutions, suite.config, path, **extra)
    if not path.is_file():
        raise BemtrackError(f"{path}: classifier training finished but wrote no file")
    return path


def _file_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _run_record(suite: Suite, variant: SuiteVariant, seq: SuiteSet,
                classifier: Path | None) -> dict[str, Any]:
    """What a run is made from; a stored record equal to this one means 'reuse'."""
    config = seq.config or suite.config
    return {"variant": variant.name, "set": seq.name, "seq": str(seq.path),
            "config": str(config), "config_sha256": _file_digest(config),
            "overrides": list(variant.overrides),
            "classifier_sha256": _file_digest(classifier) if classifier else None}


def _is_finished(run_dir: Path, record: Mapping[str, Any]) -> bool:
    if not (run_dir / "run.json").is_file():
        return False
    try:
        if (run_dir / RUN_RECORD_FILE).is_file():
            return read_json(run_dir / RUN_RECORD_FILE) == dict(record)
        # A run made outside run_suite counts when its run.json records the same overrides.
        info = read_json(run_dir / "run.json")
    except InputError:
        return False
    return isinstance(info, dict) and info.get("overrides") == record["overrides"]


def _clear_run(run_dir: Path) -> None:
    """Remove a stale or partial run so no file of it outlives the re-run (ours: under runs/)."""
    if run_dir.is_dir():
        shutil.rmtree(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)


# ----------------------------------------------------------------------------- tables

def _fmt_px(value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value:.3f}"


def format_suite_table(result: SuiteResult) -> str:
    """Markdown: rows = variants, columns = sets, 'ours (paper)' mean fiducial error, px."""
    suite = result.suite
    header = "| Variant | " + " | ".join(suite.set_names) + " |"
    rule = "|---|" + "---:|" * len(suite.sets)
    has_paper = any(result.paper(v.name, s.name) is not None for v in suite.variants for s in suite.sets)
    title = "Mean fiducial error, px: ours (paper's Table 1 in parentheses)." if has_paper else \
        "Mean fiducial error, px."
    lines = [title, "", header, rule]
    any_lost = False
    for variant in suite.variants:
        cells = []
        for seq in suite.sets:
            entry = result.entry(variant.name, seq.name)
            text = _fmt_px(entry.ours if entry else None)
            paper = result.paper(variant.name, seq.name)
            if paper is not None:
                text += f" ({paper:.3f})"
            if entry and entry.lost_frames:
                text += f" †{entry.lost_frames}"
                any_lost = True
            cells.append(text)
        lines.append(f"| {variant.label} | " + " | ".join(cells) + " |")
    if any_lost:
        lines += ["", "†n: n frames flagged lost (still scored)."]
    return "\n".join(lines) + "\n"


def _write_tables(result: SuiteResult) -> None:
    out_dir = result.out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    md_path = out_dir / "table.md"
    write_text(md_path, format_suite_table(result))
    csv_path = out_dir / "table.csv"
    with CsvWriter(csv_path, ["variant", "set", "ours", "paper", "lost_frames"]) as writer:
        writer.write_rows([[e.variant, e.set, e.ours, result.paper(e.variant, e.set),
                            e.lost_frames] for e in result.entries])
    result.files.update({"table.md": md_path, "table.csv": csv_path})
    png_path = out_dir / "table.png"
    image = _bar_chart(result)
    if image is not None:
        write_png(png_path, image)
        result.files["table.png"] = png_path
    json_path = out_dir / "suite.json"
    result.files["suite.json"] = json_path
    write_json(json_path, result.to_dict())


def _bar_chart(result: SuiteResult) -> np.ndarray | None:
    """Grouped bars (sets on x, one ours + one paper bar per variant), log y; BGR uint8.

    matplotlib is imported here (optional, slow to import); without it the plot is skipped.
    The figure is drawn with the Agg canvas directly so no pyplot backend state is touched.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import Patch
    except ImportError:
        log.warning("matplotlib is not installed: table.png skipped (pip install matplotlib)")
        return None
    suite = result.suite
    n_sets, n_variants = len(suite.sets), len(suite.variants)
    figure = Figure(figsize=(2.2 + 1.6 * n_sets, 4.2), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot(1, 1, 1)
    width = 0.8 / max(n_variants, 1)
    colours = [f"C{i % 10}" for i in range(n_variants)]
    plotted = []
    for v_index, variant in enumerate(suite.variants):
        x = np.arange(n_sets) + (v_index - (n_variants - 1) / 2) * width
        ours = np.array([result.ours(variant.name, s.name) for s in suite.sets], float)
        paper = np.array([_nan_if_none(result.paper(variant.name, s.name))
                          for s in suite.sets], float)
        # Non-positive or missing values cannot sit on a log axis: leave those bars out.
        for values, offset, style in ((ours, -width / 4, {}),
                                      (paper, width / 4, {"alpha": 0.45, "hatch": "//"})):
            ok = np.isfinite(values) & (values > 0)
            axes.bar(x[ok] + offset, values[ok], width / 2, color=colours[v_index],
                     edgecolor="black", linewidth=0.5, **style)
            plotted.append(values[ok])
    handles = [Patch(facecolor=colour, label=variant.label)
               for colour, variant in zip(colours, suite.variants)]
    handles += [Patch(facecolor="white", edgecolor="black", label="ours (solid)"),
                Patch(facecolor="white", edgecolor="black", hatch="//", label="paper (hatched)")]
    if any(len(p) for p in plotted):
        axes.set_yscale("log")
    axes.set_xticks(np.arange(n_sets), [s.name for s in suite.sets])
    axes.set_ylabel("mean fiducial error, px")
    axes.set_title("Fiducial error by image set (cf. the paper's Table 1)")
    axes.legend(handles=handles, fontsize=8, ncol=2)
    axes.grid(axis="y", which="both", alpha=0.3)
    figure.tight_layout()
    figure.canvas.draw()
    rgba = np.asarray(figure.canvas.buffer_rgba())
    return np.ascontiguousarray(rgba[:, :, 2::-1])   # RGBA -> BGR for write_png


def _nan_if_none(value: float | None) -> float:
    return math.nan if value is None else value


def check_thresholds(result: SuiteResult, suite: Suite | None = None) -> list[str]:
    """Failures of the suite's regression limits, e.g. 'CE-C on occlusion: 1.23 px > 1.00 px'."""
    suite = suite or result.suite
    failures = []
    for variant, limits in suite.thresholds.items():
        for set_name, limit in limits.items():
            if isinstance(limit, Mapping):
                failures += _metric_failures(result, variant, set_name, limit)
                continue
            ours = result.ours(variant, set_name)
            if result.entry(variant, set_name) is None:
                failures.append(f"{variant} on {set_name}: not run (limit {_fmt_px(limit)} px)")
            elif not math.isfinite(ours):
                failures.append(f"{variant} on {set_name}: no score (no finite fiducial error) "
                                f"> {_fmt_px(limit)} px")
            elif ours > limit:
                failures.append(f"{variant} on {set_name}: {_fmt_px(ours)} px > {_fmt_px(limit)} px")
    return failures


def _metric_failures(result: SuiteResult, variant: str, set_name: str,
                     limits: Mapping[str, float]) -> list[str]:
    """Failures of metric limits (evaluate summary keys, e.g. hausdorff_max_px) of one run."""
    found = result.entry(variant, set_name)
    if found is None:
        return [f"{variant} on {set_name}: not run"]
    failures = []
    for metric, limit in limits.items():
        value = found.result.summary.get(metric)
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            failures.append(f"{variant} on {set_name}: no {metric} (limit {limit:g})")
        elif value > limit:
            failures.append(f"{variant} on {set_name}: {metric} {value:.4g} > {limit:g}")
    return failures
