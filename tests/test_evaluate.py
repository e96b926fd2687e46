"""Tests for bemtrack_cli.core.evaluate (metrics vs closed forms) and bemtrack_cli.suite
(evaluate_run on hand-made run folders, suite files, run_suite with fake tracker/trainer)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from bemtrack_cli.core.evaluate import (
    boundary_samples,
    contour_metrics,
    distance_to_polygon,
    fiducial_errors,
    overlap_areas,
    placement_error,
    polygon_area,
    shape_errors,
)
from bemtrack_cli.errors import BemtrackError, ConfigError, InputError
from bemtrack_cli.scoring import evaluate_run, format_table, write_errors
from bemtrack_cli.suite import check_thresholds, format_suite_table, load_suite, run_suite

REPO = Path(__file__).resolve().parent.parent
RTOL = 1e-3   # the brief's tolerance for metrics vs closed forms


# ============================================================================ shapes

def square(side: float, origin=(0.0, 0.0), per_edge: int = 1) -> np.ndarray:
    """Counter-clockwise square; ``per_edge`` vertices per side (to vary vertex density)."""
    corners = np.array([[0, 0], [side, 0], [side, side], [0, side]], float) + origin
    t = np.arange(per_edge)[:, None] / per_edge
    return np.vstack([a + t * (b - a) for a, b in zip(corners, np.roll(corners, -1, 0))])


def circle(radius: float, centre=(120.0, 70.0), n: int = 512) -> np.ndarray:
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([np.cos(angle), np.sin(angle)]) * radius + centre


# ============================================================================ metrics

def test_fiducial_errors_are_euclidean_and_keep_nan():
    pred = np.array([[3.0, 4.0], [1.0, 1.0], [np.nan, 0.0]])
    truth = np.array([[0.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    errors = fiducial_errors(pred, truth)
    np.testing.assert_allclose(errors[:2], [5.0, 0.0])
    assert math.isnan(errors[2])
    with pytest.raises(ValueError, match="both be"):
        fiducial_errors(pred[:2], truth)


def _similarity(points, scale, degrees, shift):
    turn = np.deg2rad(degrees)
    rotation = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
    return scale * points @ rotation.T + shift


@pytest.mark.parametrize("scale, degrees, shift", [(1.0, 0.0, (4.0, -2.0)), (1.07, 33.0, (0.0, 0.0)),
                                                   (0.5, -170.0, (-30.0, 12.0))])
def test_shape_errors_ignore_the_placement_and_keep_the_shape(scale, degrees, shift):
    # Corners q = 10(±1 ± i) about their centre, stretched along x and squeezed along y by ε:
    # p = q + ε·conj(q). With Σ q² = 0 on this square the best a in a·p ≈ q is 1 / (1 + ε²), and
    # each corner is left |a p − q| = ε |q| / √(1 + ε²) off (the diagonal corners' u² = ±i).
    corners = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * 10.0 + (50.0, 20.0)
    eps = 0.03
    local = corners - corners.mean(axis=0)
    stretched = corners.mean(axis=0) + local * [1 + eps, 1 - eps]
    moved = _similarity(stretched, scale, degrees, shift)
    expected = eps * 10.0 * np.sqrt(2) / np.sqrt(1 + eps**2)
    np.testing.assert_allclose(shape_errors(moved, corners), expected, rtol=1e-12)
    np.testing.assert_allclose(shape_errors(_similarity(corners, scale, degrees, shift), corners),
                               0.0, atol=1e-12)
    if (scale, degrees) != (1.0, 0.0):
        assert fiducial_errors(moved, corners).min() > 1.0     # placed wrong, shaped right


@pytest.mark.parametrize("scale, degrees, shift", [(1.0, 0.0, (4.0, -2.0)), (1.07, 33.0, (0.0, 0.0)),
                                                   (0.5, -170.0, (-30.0, 12.0))])
def test_the_placement_is_the_similarity_from_the_truth_onto_the_prediction(scale, degrees, shift):
    """A turn of the pose's sign (R(θ) on (x, y)) about the origin, a scale and a shift: the turn
    and scale come back exactly, the shift as the centroids' distance."""
    truth = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.0], [0.0, 5.0], [4.0, 9.0]]) + (50.0, 20.0)
    moved = _similarity(truth, scale, degrees, shift)
    turn, scale_error, moved_by = placement_error(moved, truth)
    assert turn == pytest.approx(degrees, abs=1e-9) and scale_error == pytest.approx(scale - 1.0, abs=1e-12)
    assert moved_by == pytest.approx(np.linalg.norm(moved.mean(axis=0) - truth.mean(axis=0)), rel=1e-12)
    # 0.01 px of shape error on a body ~10 px across moves the fitted turn by ~0.01 / 5 rad
    noisy = moved + np.random.default_rng(1).normal(0.0, 0.01 * scale, moved.shape)
    assert placement_error(noisy, truth)[0] == pytest.approx(degrees, abs=0.3)
    assert all(math.isnan(v) for v in placement_error(moved[:2], truth[:2]))


def test_shape_errors_never_exceed_the_raw_errors_in_mean_square():
    rng = np.random.default_rng(3)
    for _ in range(20):
        truth = rng.uniform(0, 100, (7, 2))
        pred = truth + rng.normal(0, 2, (7, 2))
        assert np.mean(shape_errors(pred, truth) ** 2) <= np.mean(fiducial_errors(pred, truth) ** 2)


def test_shape_errors_leave_out_nan_rows_and_need_three_points():
    truth = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    pred = truth + 5.0
    pred[1] = np.nan
    errors = shape_errors(pred, truth)
    assert math.isnan(errors[1])
    np.testing.assert_allclose(errors[[0, 2, 3]], 0.0, atol=1e-12)
    assert np.isnan(shape_errors(pred[:3], truth[:3])).all()   # two usable points: no measure
    with pytest.raises(ValueError, match="both be"):
        shape_errors(pred[:2], truth)


@pytest.mark.parametrize("shift", [0.5, 3.0, 7.5])
@pytest.mark.parametrize("per_edge", [1, 37])
def test_shifted_square_matches_closed_forms(shift, per_edge):
    # Side a shifted by d < a along x: Hausdorff = d, Dice = (a - d)/a, and the mean symmetric
    # distance is d/2: each directed integral is 2ad (left side a·d, top and bottom d²/2
    # each, right side ad - d²) over a perimeter of 4a.
    a = 10.0
    truth = square(a)
    pred = square(a, origin=(shift, 0.0), per_edge=per_edge)   # vertex density must not matter
    m = contour_metrics(pred, truth)
    assert m["hausdorff"] == pytest.approx(shift, rel=RTOL)
    assert m["dice"] == pytest.approx((a - shift) / a, rel=RTOL)
    assert m["mean_distance"] == pytest.approx(shift / 2, rel=RTOL)
    assert m["mean_pred_to_truth"] == pytest.approx(shift / 2, rel=RTOL)
    assert m["area_pred"] == pytest.approx(a * a) and m["area_truth"] == pytest.approx(a * a)


@pytest.mark.parametrize("s", [0.02, 0.1, 0.5])
def test_scaled_circle_matches_closed_forms(s):
    # Concentric circles R and R(1 + s): every distance is R·s; Dice = 2/(1 + (1 + s)²).
    radius = 40.0
    m = contour_metrics(circle(radius * (1 + s)), circle(radius))
    assert m["mean_distance"] == pytest.approx(radius * s, rel=RTOL)
    assert m["hausdorff"] == pytest.approx(radius * s, rel=RTOL)
    assert m["dice"] == pytest.approx(2 / (1 + (1 + s) ** 2), rel=RTOL)
    assert m["area_truth"] == pytest.approx(np.pi * radius ** 2, rel=RTOL)


def test_rotated_square_dice_is_the_octagon():
    # A square and its copy turned 45° about the centre overlap in a regular octagon of
    # inradius a/2: area 2(√2 - 1)a², so Dice = 2(√2 - 1).  Non-axis-aligned, exact.
    centred = square(10.0) - 5.0
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    turned = centred @ np.array([[c, -s], [s, c]]).T
    assert contour_metrics(turned, centred)["dice"] == pytest.approx(2 * (2 ** 0.5 - 1),
                                                                     rel=1e-9)


def test_identical_disjoint_and_orientation():
    truth = square(6.0, origin=(2.0, 3.0))
    same = contour_metrics(truth[::-1], truth)            # clockwise copy: same region
    assert same["mean_distance"] == pytest.approx(0, abs=1e-12)
    assert same["hausdorff"] == pytest.approx(0, abs=1e-12)
    assert same["dice"] == pytest.approx(1.0)
    far = contour_metrics(truth + [100.0, 0.0], truth)
    assert far["dice"] == 0.0
    assert far["hausdorff"] == pytest.approx(100.0)


def test_self_intersecting_contour_uses_even_odd_regions():
    bowtie = np.array([[0, 0], [2, 2], [2, 0], [0, 2]], float)   # two triangles of area 1
    area_a, area_b, both = overlap_areas(bowtie, square(2.0))
    assert (area_a, area_b, both) == pytest.approx((2.0, 4.0, 2.0))
    assert polygon_area(bowtie) == pytest.approx(0.0)            # shoelace cancels


def test_pixel_size_adds_mm_values():
    m = contour_metrics(square(10.0, origin=(2.0, 0.0)), square(10.0), pixel_size=0.5)
    assert m["hausdorff_mm"] == pytest.approx(1.0)
    assert m["mean_distance_mm"] == pytest.approx(0.5)
    assert m["area_truth_mm2"] == pytest.approx(25.0)
    assert "hausdorff_mm" not in contour_metrics(square(10.0), square(10.0))


def test_boundary_samples_and_distance_helpers():
    mids, weights, everything = boundary_samples(square(1.0), spacing=0.25)
    assert weights.sum() == pytest.approx(4.0) and len(mids) == 16 and len(everything) == 32
    np.testing.assert_allclose(distance_to_polygon([[0.5, 0.5], [3.0, 0.0]], square(1.0)),
                               [0.5, 2.0])
    with pytest.raises(ValueError, match="3 distinct"):
        contour_metrics([[0, 0], [1, 1], [0, 0]], square(1.0))


# ============================================================================ run folders

FIDUCIALS_REF = np.array([[10.0, 20.0], [30.0, 20.0], [50.0, 25.0]])


def write_csv(path: Path, columns, rows) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(columns)
        writer.writerows(rows)
    return path


def write_truth(folder: Path, frames=range(8)) -> Path:
    """Truth: fiducials drifting 1 px per frame in x; a 40×20 box contour."""
    fid_rows, contour_rows = [], []
    for f in frames:
        for i, (x, y) in enumerate(FIDUCIALS_REF):
            fid_rows.append([f, i, x + f, y])
        for p, (x, y) in enumerate(square(20.0, origin=(f, 0.0), per_edge=3)):
            contour_rows.append([f, p, x, y])
    write_csv(folder / "fiducials.csv", ["frame", "id", "x", "y"], fid_rows)
    write_csv(folder / "contour.csv", ["frame", "point", "x", "y"], contour_rows)
    return folder


def write_run(run_dir: Path, frames=range(8), offset=(0.3, 0.4), lost=(), overrides=None,
              pixel_size=None, ids=None) -> Path:
    """A RUN_DIR whose fiducials and contour are the truth moved by ``offset``."""
    ids = list(range(len(FIDUCIALS_REF))) if ids is None else ids
    poses, fid_rows, contour_rows = [], [], []
    for f in frames:
        poses.append([f, f"{f:03d}.png", 0, 0, 0, 1, 0.1, 3, "true", 0.01,
                      "true" if f in lost else "false", 0.9])
        for i in ids:
            x, y = FIDUCIALS_REF[i]
            fid_rows.append([f, i, x + f + offset[0], y + offset[1]])
        for p, (x, y) in enumerate(square(20.0, origin=(f + offset[0], offset[1]))):
            contour_rows.append([f, p, x, y])
    write_csv(run_dir / "poses.csv", ["frame", "file", "x", "y", "rotation_deg", "scale",
                                      "cost", "iterations", "converged", "seconds", "lost",
                                      "quality"], poses)
    write_csv(run_dir / "fiducials.csv", ["frame", "id", "x", "y"], fid_rows)
    write_csv(run_dir / "contour.csv", ["frame", "point", "x", "y"], contour_rows)
    info = {"config": {"material": {"pixel_size": pixel_size}}}
    if overrides is not None:
        info["overrides"] = list(overrides)
    (run_dir / "run.json").write_text(json.dumps(info))
    return run_dir


@pytest.fixture
def truth(tmp_path):
    return write_truth(tmp_path / "truth")


def test_fiducial_error_of_a_hand_made_run(tmp_path, truth):
    run = write_run(tmp_path / "run", offset=(0.3, 0.4), lost=(5,))
    result = evaluate_run(run, truth / "fiducials.csv")
    assert result.frames == list(range(8))
    assert result.summary["fiducial_mean_px"] == pytest.approx(0.5)
    assert result.summary["fiducial_shape_px"] == pytest.approx(0.0, abs=1e-9)   # a shift only
    assert result.rows[2]["fiducial_shape_px"] == pytest.approx(0.0, abs=1e-9)
    assert result.summary["lost_frames"] == 1
    assert [row["lost"] for row in result.rows] == [f == 5 for f in range(8)]
    assert "contour_mean_px" not in result.columns          # fiducials file only
    assert "fiducial_mean_mm" not in result.columns         # pixel size unknown


def test_a_shifted_run_is_placed_off_by_its_shift_only(tmp_path, truth):
    result = evaluate_run(write_run(tmp_path / "run", offset=(0.3, 0.4)), truth / "fiducials.csv")
    row = result.rows[4]
    assert row["placement_turn_deg"] == pytest.approx(0.0, abs=1e-9)
    assert row["placement_scale"] == pytest.approx(0.0, abs=1e-12)
    assert row["placement_shift_px"] == pytest.approx(0.5)
    assert result.summary["placement_shift_max_px"] == pytest.approx(0.5)
    assert result.summary["placement_turn_max_deg"] == pytest.approx(0.0, abs=1e-9)
    assert "turn deg" in format_table(result)


def test_truth_folder_gives_fiducial_and_contour_metrics_and_mm(tmp_path, truth):
    run = write_run(tmp_path / "run", offset=(2.0, 0.0), pixel_size=0.002)
    result = evaluate_run(run, truth)
    assert result.pixel_size == 0.002                        # read from run.json
    row = result.rows[3]
    assert row["fiducial_mean_px"] == pytest.approx(2.0)
    assert row["fiducial_mean_mm"] == pytest.approx(0.004)
    assert row["hausdorff_px"] == pytest.approx(2.0, rel=RTOL)
    assert row["contour_mean_px"] == pytest.approx(1.0, rel=RTOL)
    assert row["dice"] == pytest.approx(0.9, rel=RTOL)
    assert result.summary["dice_mean"] == pytest.approx(0.9, rel=RTOL)
    only_contour = evaluate_run(run, truth / "contour.csv", pixel_size=0.01)
    assert "fiducial_mean_px" not in only_contour.columns
    assert only_contour.rows[0]["hausdorff_mm"] == pytest.approx(0.02, rel=RTOL)


def test_frame_selection(tmp_path, truth):
    run = write_run(tmp_path / "run")
    assert evaluate_run(run, truth, frames=[2, 5]).frames == [2, 5]
    assert evaluate_run(run, truth, frames="0-2,7").frames == [0, 1, 2, 7]
    with pytest.raises(InputError, match=r"frames 9, 11 not in .*poses.csv"):
        evaluate_run(run, truth, frames=[1, 9, 11])


def test_outputs_errors_csv_table_and_json(tmp_path, truth):
    result = evaluate_run(write_run(tmp_path / "run", lost=(1,)), truth)
    path = write_errors(result, tmp_path / "out" / "errors.csv")
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 8 and rows[1]["lost"] == "true"
    assert list(rows[0])[:5] == ["frame", "lost", "fiducial_mean_px", "fiducial_max_px",
                                 "fiducial_shape_px"]
    assert float(rows[0]["fiducial_mean_px"]) == pytest.approx(0.5)
    text = format_table(result)
    assert "0.500" in text and "yes" in text and text.splitlines()[-1].lstrip().startswith("all")
    data = json.loads(result.to_json())
    assert data["summary"]["fiducial_mean_px"] == pytest.approx(0.5)
    assert len(data["frames"]) == 8


def test_missing_truth_is_one_clear_error(tmp_path, truth):
    run = write_run(tmp_path / "run")
    with pytest.raises(InputError, match="truth file not found"):
        evaluate_run(run, tmp_path / "nope.csv")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no truth here"):
        evaluate_run(run, empty)


def test_run_frames_without_truth(tmp_path):
    truth = write_truth(tmp_path / "truth", frames=range(8))
    run = write_run(tmp_path / "run", frames=range(10))
    with pytest.raises(InputError) as info:
        evaluate_run(run, truth / "fiducials.csv")
    assert str(info.value) == (f"frames 8, 9 of {run} have no truth in "
                               f"{truth / 'fiducials.csv'}")
    assert "\n" not in str(info.value)
    # Scoring only frames that have truth is fine.
    assert evaluate_run(run, truth, frames=range(8)).summary["frames"] == 8


def test_mismatched_fiducial_ids(tmp_path, truth):
    run = write_run(tmp_path / "run", ids=[0, 1])
    with pytest.raises(InputError, match=r"frame 0: fiducial ids 0, 1 in .* differ from "
                                         r"0-2 in"):
        evaluate_run(run, truth)


def test_missing_columns_and_empty_runs(tmp_path, truth):
    run = write_run(tmp_path / "run")
    write_csv(run / "fiducials.csv", ["frame", "id", "x"], [[0, 0, 1.0]])
    with pytest.raises(InputError, match=r"missing column\(s\) y"):
        evaluate_run(run, truth / "fiducials.csv")
    bad_truth = write_csv(tmp_path / "bad.csv", ["frame", "x", "y"], [[0, 1, 2]])
    with pytest.raises(InputError, match="not a truth file"):
        evaluate_run(run, bad_truth)
    empty = write_run(tmp_path / "empty", frames=[])
    with pytest.raises(InputError, match="no rows"):
        evaluate_run(empty, truth)
    with pytest.raises(InputError, match="run folder not found"):
        evaluate_run(tmp_path / "missing-run", truth)


# ============================================================================ suite files

MINIMAL_CONFIG = {
    "template": {"contour": [[0, 0], [40, 0], [40, 20], [0, 20]]},
    "mesh": {"nodes": 12},
    "material": {"E": 1.0e6, "nu": 0.3},
    "classifier": {"intensity": 60, "threshold": 40},
}
SET_NAMES = ("control", "occlusion", "spurious")


def suite_dict() -> dict:
    return {
        "config": "base.yaml",
        "sets": [{"name": n, "path": f"data/{n}"} for n in SET_NAMES],
        "training": {"path": "data/training", "frames": "0-3"},
        "variants": [
            {"name": "LSE-C", "set": {"error.measure": "lse", "classifier.kind": "none"}},
            {"name": "CE-C", "set": {"error.measure": "cauchy", "classifier.kind": "none"}},
            {"name": "CE-C+NNC", "label": "CE-C + NNC",
             "set": {"error.measure": "cauchy", "classifier.kind": "nn"}},
        ],
        "paper": {"LSE-C": [1.011, 164.690, 32.965], "CE-C": [1.006, 1.067, 2.985],
                  "CE-C+NNC": {"control": 1.028, "spurious": 1.065}},
        "thresholds": {"CE-C": {"control": 1.0, "occlusion": 1.0}},
    }


@pytest.fixture
def project(tmp_path):
    """A folder with base.yaml, truth sets data/<set>, data/training; returns its path."""
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(MINIMAL_CONFIG))
    for name in SET_NAMES + ("training",):
        write_truth(tmp_path / "data" / name)
    return tmp_path


def write_suite(folder: Path, data: dict) -> Path:
    path = folder / "suite.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_load_suite(project):
    suite = load_suite(write_suite(project, suite_dict()))
    assert suite.set_names == list(SET_NAMES)
    assert suite.variant_names == ["LSE-C", "CE-C", "CE-C+NNC"]
    assert suite.config == project / "base.yaml"
    assert suite.sets[1].fiducials == project / "data" / "occlusion" / "fiducials.csv"
    assert suite.variants[0].overrides == ('error.measure="lse"', 'classifier.kind="none"')
    assert [v.needs_classifier for v in suite.variants] == [False, False, True]  # nn implies it
    assert suite.variants[2].label == "CE-C + NNC" and suite.variants[0].label == "LSE-C"
    assert suite.training.solutions == project / "data" / "training" / "contour.csv"
    assert suite.training.frames == "0-3"
    assert suite.paper["LSE-C"]["occlusion"] == pytest.approx(164.690)
    assert suite.paper["CE-C+NNC"] == {"control": 1.028, "spurious": 1.065}
    assert suite.thresholds == {"CE-C": {"control": 1.0, "occlusion": 1.0}}


def test_suite_problems_are_reported_all_at_once(project):
    data = suite_dict()
    data["variant"] = data.pop("variants")                   # typo of a top-level key
    data["sets"][1]["path"] = "data/nowhere"
    data["sets"][2]["pth"] = "x"
    with pytest.raises(ConfigError) as info:
        load_suite(write_suite(project, data))
    problems = info.value.problems
    assert "suite.variant: unknown key (did you mean 'variants'?)" in problems
    assert "suite.variants: required (a list of {name, set} variants)" in problems
    assert any(p.startswith("suite.sets[1].path: ") and "nowhere: not found" in p
               for p in problems)
    assert "suite.sets[2].pth: unknown key (did you mean 'path'?)" in problems
    assert len(problems) >= 4


def test_suite_missing_sets_and_bad_entries(project):
    data = suite_dict()
    del data["sets"]
    data["paper"]["CE-X"] = [1, 2, 3]
    with pytest.raises(ConfigError) as info:
        load_suite(write_suite(project, data))
    problems = info.value.problems
    assert "suite.sets: required (a list of {name, path} image sets)" in problems
    assert any(p.startswith("suite.paper.CE-X: not a variant (did you mean 'CE-C'?)")
               for p in problems)

    data = suite_dict()
    data["paper"]["CE-C"] = [1.0, 2.0]
    data["thresholds"]["CE-C"]["occlusoin"] = 1.0
    data["variants"][0]["set"]["error.measur"] = "lse"
    data["variants"].append({"name": "CE-C", "set": {}})
    data.pop("training")
    with pytest.raises(ConfigError) as info:
        load_suite(write_suite(project, data))
    problems = info.value.problems
    assert any(p.startswith("suite.paper.CE-C: expected 3 values") for p in problems)
    assert ("suite.thresholds.CE-C.occlusoin: not a set (did you mean 'occlusion'?)"
            in problems)
    assert "suite.variants[3].name: 'CE-C' is used twice" in problems
    assert any(p.startswith("suite.training: required because variant 'CE-C+NNC'")
               for p in problems)


def test_suite_override_typos_are_checked_against_the_base_config(project):
    data = suite_dict()
    data["variants"][0]["name"] = None                       # variant 0 itself is broken
    data["variants"][1]["set"] = {"error.measur": "lse", "error.measure": "lsq"}
    data["sets"][0]["path"] = "data/gone"                    # reported together
    with pytest.raises(ConfigError) as info:
        load_suite(write_suite(project, data))
    problems = info.value.problems
    assert any(p.startswith("suite.variants[1].set: error.measur: unknown key") for p in problems)
    assert any(p.startswith("suite.variants[1].set: error.measure: must be one of")
               for p in problems)
    assert "suite.variants[0].name: required (variant name)" in problems
    assert any(p.startswith("suite.sets[0].path: ") for p in problems)


def test_suite_file_not_found(tmp_path):
    with pytest.raises(ConfigError, match="suite file not found"):
        load_suite(tmp_path / "missing.yaml")


def test_shipped_table1_suite_is_well_formed():
    path = REPO / "configs" / "table1.yaml"
    if (REPO / "sample_data" / "gripper" / "control").is_dir():
        suite = load_suite(path)
        assert suite.variant_names == ["LSE-C", "CE-C", "CE-C+IntC", "CE-C+NNC", "CE-C-Eq2", "CE-C+NNC-Eq2"]
        assert suite.paper["LSE-C"]["occlusion"] == pytest.approx(164.690)
        return
    # Without the generated sample data only missing-path problems may remain.
    with pytest.raises(ConfigError) as info:
        load_suite(path)
    assert all("not found" in p for p in info.value.problems), info.value.problems


# ============================================================================ run_suite

# Known fiducial offsets (px) per (error measure, classifier kind) and set: our "tracker".
OFFSETS = {("lse", "none"): {"control": 0.5, "occlusion": 40.0, "spurious": 8.0},
           ("cauchy", "none"): {"control": 0.3, "occlusion": 0.6, "spurious": 3.0},
           ("cauchy", "nn"): {"control": 0.4, "occlusion": 0.5, "spurious": 0.7}}


class FakeTools:
    """track_fn / train_fn stand-ins that record their calls and write synthetic outputs."""

    def __init__(self):
        self.track_calls, self.train_calls = [], []

    def track(self, seq_path, config_path, overrides, out_dir, classifier):
        self.track_calls.append((Path(seq_path).name, tuple(overrides), classifier))
        assert Path(config_path).is_file()
        values = dict(o.split("=", 1) for o in overrides)
        key = (json.loads(values["error.measure"]), json.loads(values["classifier.kind"]))
        if key[1] == "nn":
            assert classifier is not None and Path(classifier).is_file()
        offset = OFFSETS[key][Path(seq_path).name]
        lost = (7,) if offset > 10 else ()
        write_run(Path(out_dir), offset=(offset, 0.0), lost=lost, overrides=overrides)

    def train(self, images, solutions, config_path, out_path, frames=None):
        self.train_calls.append((Path(images).name, Path(solutions).name, frames))
        Path(out_path).write_bytes(b"fake classifier")


def read_table_csv(path: Path) -> dict:
    with open(path, newline="") as fh:
        return {(r["variant"], r["set"]): r for r in csv.DictReader(fh)}


@pytest.mark.slow
def test_run_suite_tables_reuse_force_and_training(project):
    suite = load_suite(write_suite(project, suite_dict()))
    out = project / "results"
    tools = FakeTools()
    seen = []
    result = run_suite(suite, out, track_fn=tools.track, train_fn=tools.train,
                       progress=lambda done, total, text: seen.append((done, total, text)))
    assert len(tools.track_calls) == 9
    assert tools.train_calls == [("training", "contour.csv", "0-3")]
    assert seen[0] == (0, 9, "LSE-C / control") and seen[-1] == (9, 9, "done")
    assert (out / "runs" / "CE-C+NNC" / "spurious" / "poses.csv").is_file()
    assert (out / "runs" / "CE-C" / "control" / "errors.csv").is_file()
    assert result.ours("LSE-C", "occlusion") == pytest.approx(40.0)
    assert result.ours("CE-C+NNC", "spurious") == pytest.approx(0.7)

    table = read_table_csv(out / "table.csv")
    assert len(table) == 9
    row = table[("LSE-C", "occlusion")]
    assert float(row["ours"]) == pytest.approx(40.0)
    assert float(row["paper"]) == pytest.approx(164.690)
    assert row["lost_frames"] == "1"
    assert table[("CE-C+NNC", "occlusion")]["paper"] == ""          # no paper value given

    markdown = (out / "table.md").read_text()
    assert "| Variant | control | occlusion | spurious |" in markdown
    assert "| LSE-C | 0.500 (1.011) | 40.000 (164.690) †1 | 8.000 (32.965) |" in markdown
    assert "| CE-C + NNC | 0.400 (1.028) | 0.500 | 0.700 (1.065) |" in markdown
    assert markdown == format_suite_table(result)
    assert (out / "table.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "suite.json").read_text())["entries"][0]["ours_px"] == 0.5

    # Second call: everything reused, no tracking, no training.
    again = run_suite(suite, out, track_fn=tools.track, train_fn=tools.train)
    assert len(tools.track_calls) == 9 and len(tools.train_calls) == 1
    assert all(e.reused for e in again.entries)
    assert again.ours("LSE-C", "occlusion") == pytest.approx(40.0)

    # A changed override re-runs only that variant.
    data = suite_dict()
    data["variants"][1]["set"]["error.scale"] = 2.0
    changed = load_suite(write_suite(project, data))
    run_suite(changed, out, track_fn=tools.track, train_fn=tools.train)
    assert len(tools.track_calls) == 12
    assert {c[0] for c in tools.track_calls[9:]} == set(SET_NAMES)

    # force: every run and the classifier again.
    run_suite(changed, out, track_fn=tools.track, train_fn=tools.train, force=True)
    assert len(tools.track_calls) == 21 and len(tools.train_calls) == 2


@pytest.mark.slow
def test_run_suite_without_classifier_variants_never_trains(project):
    data = suite_dict()
    data["variants"] = data["variants"][:2]
    del data["paper"]["CE-C+NNC"]
    del data["training"]
    suite = load_suite(write_suite(project, data))
    tools = FakeTools()
    result = run_suite(suite, project / "out", track_fn=tools.track, train_fn=tools.train)
    assert tools.train_calls == [] and result.classifier is None
    assert all(call[2] is None for call in tools.track_calls)


def test_run_suite_reuses_runs_whose_run_json_records_the_overrides(project):
    data = suite_dict()
    data["variants"] = data["variants"][:1]
    data["paper"] = {}
    data["thresholds"] = {}
    del data["training"]
    suite = load_suite(write_suite(project, data))
    out = project / "out"
    for name in SET_NAMES:   # made by hand, e.g. with `bemtrack track`, before the suite
        write_run(out / "runs" / "LSE-C" / name, overrides=suite.variants[0].overrides)
    tools = FakeTools()
    result = run_suite(suite, out, track_fn=tools.track, train_fn=tools.train)
    assert tools.track_calls == [] and all(e.reused for e in result.entries)
    # no paper figures in this suite: the table does not promise them in parentheses
    assert format_suite_table(result).splitlines()[0] == "Mean fiducial error, px."


def test_check_thresholds(project):
    suite = load_suite(write_suite(project, suite_dict()))
    tools = FakeTools()
    result = run_suite(suite, project / "out", track_fn=tools.track, train_fn=tools.train)
    assert check_thresholds(result, suite) == []            # CE-C: 0.3 and 0.6 px
    data = suite_dict()
    data["thresholds"] = {"CE-C": {"control": 1.0, "spurious": 1.0},
                          "LSE-C": {"occlusion": 35.5}}
    strict = load_suite(write_suite(project, data))
    assert check_thresholds(result, strict) == ["CE-C on spurious: 3.000 px > 1.000 px",
                                                "LSE-C on occlusion: 40.000 px > 35.500 px"]


def test_run_suite_needs_training_for_a_hand_built_suite(project):
    import dataclasses
    suite = load_suite(write_suite(project, suite_dict()))
    broken = dataclasses.replace(suite, training=None)
    with pytest.raises(BemtrackError, match="no training section"):
        run_suite(broken, project / "out", track_fn=FakeTools().track,
                  train_fn=FakeTools().train)


def test_run_suite_skips_the_png_without_matplotlib(project, monkeypatch, caplog):
    import sys
    data = suite_dict()
    data["variants"] = data["variants"][:1]
    data["paper"], data["thresholds"] = {}, {}
    del data["training"]
    suite = load_suite(write_suite(project, data))
    monkeypatch.setitem(sys.modules, "matplotlib.backends.backend_agg", None)  # import fails
    with caplog.at_level("WARNING", logger="bemtrack_cli.suite"):
        result = run_suite(suite, project / "out", track_fn=FakeTools().track,
                           train_fn=FakeTools().train)
    assert not (project / "out" / "table.png").exists() and "table.png" not in result.files
    assert "table.png skipped" in caplog.text


def test_physical_lengths_read_in_micrometres_or_millimetres():
    from bemtrack_cli.scoring import _physical_length
    assert _physical_length(0.000104) == "0.104 µm"      # gripper: 0.052 px at 2 µm/px
    assert _physical_length(1.3) == "1.3 mm"             # MRI
    assert _physical_length(float("nan")) == "- mm"


@pytest.mark.slow
def test_a_non_finite_truth_value_is_an_error_not_a_dropped_point(tmp_path):
    from click.testing import CliRunner

    from bemtrack_cli.cli import main
    repo = Path(__file__).resolve().parents[1]
    control = repo / "sample_data" / "gripper" / "control"
    run_dir = tmp_path / "run"
    CliRunner().invoke(main, ["track", str(control), "--config", str(repo / "configs" / "gripper.yaml"),
                              "-o", str(run_dir), "-q", "--frames", "0-1"])
    lines = (control / "fiducials.csv").read_text().splitlines()
    lines[4] = "0,3,nan,240.0"
    truth = tmp_path / "fiducials.csv"
    truth.write_text("\n".join(lines) + "\n")
    result = CliRunner().invoke(main, ["evaluate", str(run_dir), "--truth", str(truth)])
    assert result.exit_code == 1 and "frame 0 id 3 has a non-finite x or y" in result.output


def test_self_crossing_names_the_crossing_edges():
    from bemtrack_cli.core.evaluate import self_crossing
    assert self_crossing(square(20.0, per_edge=3)) is None
    bowtie = np.array([[0.0, 0.0], [10.0, 10.0], [10.0, 0.0], [0.0, 10.0]])
    assert self_crossing(bowtie) == "edge 0-1 crosses edge 2-3"
    # a closing copy of the first point and a repeated point are not crossings ...
    box = square(5.0)
    assert self_crossing(np.vstack([box[:2], box[1:2], box[2:], box[:1]])) is None
    # ... and do not shift the names: labels name the input points
    closed = np.vstack([bowtie[:1], bowtie, bowtie[:1]])   # point 0 twice, and a closing copy
    # the kept points are ids 12, 13, 14 and 15 (the closing copy of point 0)
    assert self_crossing(closed, labels=[10, 11, 12, 13, 14, 15]) == "edge 13-14 crosses edge 15-12"
    with pytest.raises(ValueError, match="at least 3 distinct"):
        self_crossing(np.array([[0.0, 0.0], [1.0, 1.0], [0.0, 0.0]]))


def test_a_self_intersecting_truth_contour_is_refused_not_scored(tmp_path, truth):
    run = write_run(tmp_path / "run")
    path = truth / "contour.csv"
    rows = [line.split(",") for line in path.read_text().splitlines()]
    frame3 = [i for i, r in enumerate(rows) if r[0] == "3"]
    # swap two vertices of frame 3: the box outline becomes a figure-eight
    a, b = frame3[1], frame3[4]
    rows[a][2:], rows[b][2:] = rows[b][2:], rows[a][2:]
    path.write_text("\n".join(",".join(r) for r in rows) + "\n")
    with pytest.raises(InputError, match=r"contour.csv: frame 3: truth contour intersects itself: "
                                         r"edge 0-1 crosses edge 4-5 \(and 1 more\), by point id; fix"):
        evaluate_run(run, path)
    assert evaluate_run(run, path, frames=[0, 1]).summary["frames"] == 2   # other frames still score


def test_a_truth_contour_of_fewer_than_three_distinct_points_is_refused(tmp_path, truth):
    run = write_run(tmp_path / "run")
    path = truth / "contour.csv"
    lines = path.read_text().splitlines()
    rows = [lines[0]] + [ln for ln in lines[1:] if not ln.startswith("2,")]
    rows += ["2,0,1.0,1.0", "2,1,1.0,1.0", "2,2,3.0,3.0"]
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(InputError, match=r"frame 2: truth contour unusable \(polygon needs at least 3 distinct"):
        evaluate_run(run, path)


@pytest.mark.parametrize("closed", [True, False])
def test_distance_to_polyline_pruned_by_midpoints_is_every_pair_exactly(closed):
    """The k-d tree shortcut gives the very numbers of measuring every segment: points near a
    dense contour (settled by the nearest midpoints), far ones (the wider and the full fall-back)
    and a polygon with one long segment (a loose bound)."""
    from bemtrack_cli.core import geometry
    rng = np.random.default_rng(7)
    theta = np.linspace(0, 2 * np.pi, 1500, endpoint=False)
    dense = np.c_[200 + (100 + 5 * np.sin(5 * theta)) * np.cos(theta), 200 + 100 * np.sin(theta)]
    long_side = np.vstack([dense[:1200], [[320.0, 420.0]]])
    near = dense[rng.integers(0, len(dense), 3000)] + rng.normal(0, 1.5, (3000, 2))
    far = rng.random((2000, 2)) * 800 - 200
    for polyline in (dense, long_side):
        a = polyline if closed else polyline[:-1]
        seg = (np.roll(polyline, -1, axis=0) if closed else polyline[1:]) - a
        for points in (near, far):
            every_pair = geometry._distance_to_segments(points, a, seg, np.einsum("ij,ij->i", seg, seg))
            assert np.array_equal(geometry.distance_to_polyline(points, polyline, closed), every_pair)


def test_crossings_of_nearby_segments_are_those_of_every_pair():
    """overlap_areas' slab boundaries: the crossings the k-d tree's nearby pairs find are
    exactly those of every pair, for two dense contours, one with a long chord, and a
    scribble where every segment is long (all pairs then)."""
    from bemtrack_cli.core import evaluate
    rng = np.random.default_rng(3)
    theta = np.linspace(0, 2 * np.pi, 800, endpoint=False)
    a = np.c_[200 + (100 + 5 * np.sin(5 * theta)) * np.cos(theta), 200 + 100 * np.sin(theta)]
    b = np.c_[203 + (98 + 6 * np.sin(5 * theta + 0.4)) * np.cos(theta), 199 + 101 * np.sin(theta)]
    for first, second in ((a, b), (a, np.vstack([b[:400], [[500.0, 500.0]]])), (rng.random((300, 2)) * 100, b)):
        starts = np.vstack([first, second])
        vectors = np.vstack([evaluate._edges(first)[1], evaluate._edges(second)[1]])
        expected = np.unique(evaluate._all_crossing_xs(starts, vectors))
        assert len(expected) >= 5
        assert np.array_equal(np.unique(evaluate._crossing_xs(starts, vectors)), expected)
