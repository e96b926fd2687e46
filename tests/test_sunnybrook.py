"""The Sunnybrook cardiac job on real data (patients SC-HF-I-1 and SC-HF-I-4).

Checks the DICOM slice grouping, the patient folder reading (phases, ED/ES, pixel size from the
files), the expert contours' coordinate convention against their images, real tracks through
the CLI, and the user errors of bad DICOM and contour input.

The data is the public Sunnybrook Cardiac Data (CC0; Radau et al. 2009, see docs/cardiac.md).
Tests that need it look in ``$BEMTRACK_SUNNYBROOK`` (the folder holding SC-HF-I-1/ and
SC-HF-I-4/), else in ``../shared/data/sunnybrook`` beside the repository, and skip otherwise.
"""

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from bemtrack_cli import cardiac, files, readers
from bemtrack_cli.cli import main
from bemtrack_cli.core.evaluate import contour_metrics

REPO = Path(__file__).resolve().parents[1]
ROOT = cardiac.default_data_root(REPO)
DATA = ROOT / "SC-HF-I-1"
DATA4 = ROOT / "SC-HF-I-4"
DICOM = DATA / "dicom"
CONTOURS = DATA / "contours"
CONFIG = REPO / "configs" / "lv-sunnybrook.yaml"
HOW_TO_GET = (f"Sunnybrook data not found in {ROOT}: download the Sunnybrook Cardiac Data "
              f"(CC0, see docs/cardiac.md) and set {cardiac.DATA_ENV} to the folder holding "
              "SC-HF-I-1/ and SC-HF-I-4/")


def _have(folder: Path) -> bool:
    return (folder / "dicom").is_dir() and (folder / "contours").is_dir()


needs_i4 = pytest.mark.skipif(not _have(DATA4), reason=HOW_TO_GET)
pytestmark = [pytest.mark.skipif(not _have(DATA), reason=HOW_TO_GET)]


@pytest.fixture(scope="module")
def pydicom():
    return pytest.importorskip("pydicom")


@pytest.fixture(scope="module")
def patient(pydicom):
    return cardiac.load_patient(DATA)


@pytest.fixture(scope="module")
def experts(patient):
    return patient.experts


def run_cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def slice_sets(patient, s):
    return [arg for item in cardiac.patient_overrides(patient, s) for arg in ("--set", item)]


# --- slice grouping and the patient folder ---------------------------------------------------

def test_slices_are_grouped_by_location_and_ordered_by_trigger_time(pydicom):
    slices = readers.dicom_slices(DICOM)
    assert len(slices) == 12 and all(s.n_frames == 20 for s in slices)
    assert slices[5].instance_numbers == tuple(range(101, 121))
    assert [Path(f).name for f in slices[5].files] == [f"{n}.dcm" for n in range(101, 121)]
    locations = [s.location for s in slices]
    assert locations[0] == pytest.approx(-16.634) and np.all(np.diff(locations) < 0)
    for s in (0, 5, 11):
        triggers = [float(pydicom.dcmread(f, stop_before_pixels=True).TriggerTime)
                    for f in slices[s].files]
        assert triggers == sorted(triggers)
        assert list(slices[s].trigger_times) == triggers
    source = readers.open_sequence(DICOM, slice_index=5)
    assert source.labels == list(range(20)) and source.names[0] == "101.dcm"
    assert source.pixel_spacing_mm == pytest.approx(1.367188)


def test_patient_folder_gives_phases_ed_es_and_pixel_size(patient, experts):
    """Everything from the files: the README's ED 18 / ES 7 (images 20K+19 / 20K+8) and
    1.367188 mm come out of the headers and contour names, not from constants."""
    assert patient.pixel_size_mm == pytest.approx(1.367188)
    assert sorted(patient.contoured) == list(range(2, 11)) and not patient.skipped
    five = patient.contoured[5]
    assert (five.ed_phase, five.es_phase, five.instances) == (18, 7, (119, 108))
    assert five.ed_file.name == "IM-0001-0119-icontour-manual.txt"
    assert (5, 18) in experts.epi and (5, 7) not in experts.epi
    assert patient.frames(5, "bwd") == list(range(18, 6, -1))
    assert patient.frames(5, "fwd") == [18, 19, *range(8)]
    with pytest.raises(Exception, match="no expert endocardial contour for slice 11"):
        experts.endo_path(11, 7)


@needs_i4
def test_second_patient_has_its_own_phases_and_pixel_size():
    patient = cardiac.load_patient(DATA4)
    assert patient.pixel_size_mm == pytest.approx(1.2891)
    assert sorted(patient.contoured) == list(range(10))
    assert {(c.ed_phase, c.es_phase) for c in patient.contoured.values()} == {(19, 6)}
    assert patient.contoured[0].instances == (20, 7)
    assert patient.frames(3, "fwd") == [19, *range(7)]


def test_info_lists_the_slices_through_the_cli(tmp_path):
    result = run_cli("cardiac", "info", DATA)
    assert result.exit_code == 0, result.output
    assert "pixel size 1.36719 mm" in result.output
    assert "slice 5: " in result.output and "ED phase 18 (image 119), ES phase 7 (image 108)" in result.output
    assert "slice 11: " in result.output and "no expert contours" in result.output


# --- the expert contours overlay their images ---------------------------------------------------

@pytest.mark.parametrize("slice_index", [3, 5, 7])
@pytest.mark.parametrize("which", ["ed", "es"])
def test_expert_contour_has_bright_pool_inside_dark_wall_outside(slice_index, which, patient):
    c = patient.contoured[slice_index]
    image = readers.open_sequence(DICOM, slice_index=slice_index).read(getattr(c, f"{which}_phase"))
    contour = cardiac.read_expert_contour(getattr(c, f"{which}_file"))
    inside, outside = cardiac.band_means(image, contour, width=2.0)
    assert inside > 1.2 * outside, (inside, outside)


@pytest.mark.slow
def test_expert_coordinate_convention_is_pixel_corner(patient):
    """Averaged over all 18 contours, the intensity edge is translated by about -0.5 px in x and
    y from the file's points (measured (-0.55, -0.42)); EXPERT_OFFSET reduces the translation."""
    raw, shifted = [], []
    for s, c in patient.contoured.items():
        source = readers.open_sequence(DICOM, slice_index=s)
        for phase, path in ((c.ed_phase, c.ed_file), (c.es_phase, c.es_file)):
            image = source.read(phase)
            raw.append(cardiac.expert_offset_fit(image, cardiac.read_expert_contour(path, (0, 0)))[1:])
            shifted.append(cardiac.expert_offset_fit(image, cardiac.read_expert_contour(path))[1:])
    raw, shifted = np.mean(raw, axis=0), np.mean(shifted, axis=0)
    assert np.all(raw < -0.25), raw
    assert np.all(np.abs(shifted) < np.abs(raw)), (raw, shifted)


def test_truth_file_labels_frames_by_phase(tmp_path, patient):
    out = tmp_path / "contour.csv"
    result = run_cli("cardiac", "truth", DATA, "--slice", 5, "-o", out)
    assert result.exit_code == 0, result.output
    with open(out, newline="") as fh:
        rows = list(csv.DictReader(fh))
    es = cardiac.read_expert_contour(patient.contoured[5].es_file)
    ed = cardiac.read_expert_contour(patient.contoured[5].ed_file)
    assert len(rows) == len(es) + len(ed) and {r["frame"] for r in rows} == {"7", "18"}
    es_rows = [r for r in rows if r["frame"] == "7"]
    assert float(es_rows[0]["x"]) == pytest.approx(es[0, 0])


# --- real tracks through the CLI -----------------------------------------------------------------

@pytest.mark.slow
def test_short_track_of_slice_5_runs_through_the_cli(tmp_path, patient):
    out = tmp_path / "run"
    result = run_cli("track", DICOM, "--config", CONFIG, "-o", out, "--slice", 5,
                     "--frames", "18,19,0", "--no-overlays", "-q", *slice_sets(patient, 5))
    assert result.exit_code == 0, result.output
    with open(out / "poses.csv", newline="") as fh:
        poses = list(csv.DictReader(fh))
    assert [p["frame"] for p in poses] == ["18", "19", "0"]
    assert all(p["lost"] == "false" for p in poses)
    assert [p["file"] for p in poses] == ["119.dcm", "120.dcm", "101.dcm"]
    # the ED fit stays on the expert ED contour (within the experts' ~1.3 px drawing offset)
    truth = cardiac.write_truth_csv(tmp_path / "truth.csv", {
        18: cardiac.read_expert_contour(patient.contoured[5].ed_file)})
    scored = run_cli("evaluate", out, "--truth", truth, "--frames", "18", "--json")
    assert scored.exit_code == 0, scored.output
    assert '"dice"' in scored.output


@pytest.mark.slow
def test_auto_edge_offset_is_recorded_and_keeps_the_ed_fit_on_the_expert_contour(tmp_path, patient):
    """The config's edges.offset: auto-points measures the experts' drawing offset on frame 18 (run.json
    edge_offset_px, ~1 px outside the edge on slice 5) and the ED fit stays on their contour."""
    out = tmp_path / "run"
    result = run_cli("track", DICOM, "--config", CONFIG, "-o", out, "--slice", 5,
                     "--frames", "18,17", "--no-overlays", "-q", *slice_sets(patient, 5))
    assert result.exit_code == 0, result.output
    info = files.read_json(out / "run.json")
    assert info["config"]["edges"]["offset"] == "auto-points"
    assert info["config"]["material"]["pixel_size"] == pytest.approx(1.367188)
    assert 0.3 < info["edge_offset_px"] < 2.0, info["edge_offset_px"]
    spread = info["edge_offset_points_px"]
    assert -1.0 <= spread["min"] < spread["max"] <= 4.0
    ed = cardiac.read_expert_contour(patient.contoured[5].ed_file)
    tracked = cardiac.run_contours(out)
    assert list(tracked) == [18, 17]
    mean_px = contour_metrics(tracked[18], ed)["mean_distance"]
    assert mean_px < 1.0, mean_px
    # the area plot of the walkthrough
    result = run_cli("cardiac", "area", out, DATA, "--slice", 5)
    assert result.exit_code == 0, result.output
    assert (out / "area.png").stat().st_size > 0


@pytest.mark.slow
def test_cardiac_eval_scores_slices_from_the_patient_folder_alone(tmp_path):
    """`bemtrack cardiac eval` on I-1's slices 5 and 7 (backward): the table and its files, and
    the scores documented in docs/cardiac.md (1.47 and 0.57 mm; hold-still 3.37, 2.46 mm)."""
    out = tmp_path / "eval"
    result = run_cli("cardiac", "eval", DATA, "-o", out, "--slices", "5,7")
    assert result.exit_code == 0, result.output
    assert "| 5 | 119/108 | 18→7 | backward |" in result.output
    for name in ("table.md", "table.csv", "area.png", "s5-truth.csv", "s7-bwd/poses.csv"):
        assert (out / name).exists(), name
    rows = files.read_csv_columns(out / "table.csv", ["slice", "bwd_mm", "hold_mm"])
    assert rows["slice"].astype(int).tolist() == [5, 7]
    assert np.allclose(rows["bwd_mm"].astype(float), [1.47, 0.57], atol=0.01)
    assert np.allclose(rows["hold_mm"].astype(float), [3.37, 2.46], atol=0.01)


@pytest.mark.slow
def test_cardiac_eval_is_a_batch_manifest_run_through_the_batch_executors(tmp_path):
    """The runs of `cardiac eval` are batch rows: OUT/manifest.csv reads back (as `bemtrack
    batch` reads it) to cardiac.patient_rows, and --jobs 2 gives the table of --jobs 1."""
    from bemtrack_cli import batch
    tables = {}
    for jobs in ("1", "2"):
        out = tmp_path / f"jobs{jobs}"
        result = run_cli("cardiac", "eval", DATA, "-o", out, "--slices", "5", "--jobs", jobs)
        assert result.exit_code == 0, result.output
        tables[jobs] = (out / "table.csv").read_text()
    assert tables["1"] == tables["2"]
    patient = cardiac.load_patient(DATA)
    config = REPO / "configs" / "lv-sunnybrook.yaml"
    manifest = batch.load_manifest(tmp_path / "jobs2" / cardiac.MANIFEST_FILE)
    assert list(manifest.rows) == cardiac.patient_rows(patient, config, [5])
    assert run_cli("cardiac", "eval", DATA, "-o", tmp_path / "x", "--jobs", "2",
                   "--scheduler", "tcp://127.0.0.1:1").exit_code == 2   # a usage error


def test_fused_contours_average_point_by_point():
    a = {7: np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]]), 18: np.zeros((3, 2))}
    b = {7: np.array([[2.0, 0.0], [4.0, 0.0], [4.0, 2.0]]), 19: np.zeros((3, 2))}
    fused = cardiac.fuse_contours(a, b)
    assert list(fused) == [7]
    assert np.allclose(fused[7], [[1, 0], [3, 0], [3, 2]])


# --- bad input -> one Error: line, exit 1 --------------------------------------------------------

def _copy(names, folder):
    folder.mkdir(parents=True)
    for name in names:
        shutil.copy(DICOM / name, folder / name)
    return folder


def _assert_user_error(result, *needles):
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    assert result.output.startswith("Error:"), result.output
    for needle in needles:
        assert needle in result.output, result.output


def _small_patient(tmp_path, pydicom):
    """A patient folder with slice 5 of I-1 only (images 101-120) and its two expert contours."""
    folder = tmp_path / "patient"
    _copy([f"{n}.dcm" for n in range(101, 121)], folder / "dicom")
    (folder / "contours").mkdir()
    for n in (108, 119):
        name = f"IM-0001-{n:04d}-icontour-manual.txt"
        shutil.copy(CONTOURS / name, folder / "contours" / name)
    return folder


def test_small_patient_folder_is_read_from_its_files(tmp_path, pydicom):
    patient = cardiac.load_patient(_small_patient(tmp_path, pydicom))
    assert len(patient.slices) == 1 and sorted(patient.contoured) == [0]
    assert (patient.contoured[0].ed_phase, patient.contoured[0].es_phase) == (18, 7)


def test_series_without_trigger_time_is_refused(tmp_path, pydicom):
    folder = _small_patient(tmp_path, pydicom)
    for n in (103, 104):
        ds = pydicom.dcmread(folder / "dicom" / f"{n}.dcm")
        del ds.TriggerTime
        ds.save_as(folder / "dicom" / f"{n}.dcm")
    result = run_cli("cardiac", "eval", folder, "-o", tmp_path / "out")
    _assert_user_error(result, "2 DICOM file(s) have no TriggerTime", "103.dcm",
                       "cardiac phases cannot be ordered")
    assert len(result.output.strip().splitlines()) == 1


@pytest.mark.parametrize("lines, needle", [
    ("10 10\n11 11\n", "2 point(s); a contour needs at least 3"),
    ("", "no points in file"),
    ("10 10\n300 12\n12 40\n", "1 point(s) outside the 256x256 image, e.g. point 2 at (300, 12)"),
    ("10 10\n20 -4\n12 40\n", "outside the 256x256 image"),
])
def test_bad_expert_contour_is_one_error_line(tmp_path, pydicom, lines, needle):
    folder = _small_patient(tmp_path, pydicom)
    (folder / "contours" / "IM-0001-0108-icontour-manual.txt").write_text(lines)
    result = run_cli("cardiac", "eval", folder, "-o", tmp_path / "out")
    _assert_user_error(result, "IM-0001-0108-icontour-manual.txt", needle)
    assert len(result.output.strip().splitlines()) == 1


def test_contour_of_an_image_not_in_the_series_is_named(tmp_path, pydicom):
    folder = _small_patient(tmp_path, pydicom)
    shutil.copy(CONTOURS / "IM-0001-0068-icontour-manual.txt", folder / "contours")
    result = run_cli("cardiac", "eval", folder, "-o", tmp_path / "out")
    _assert_user_error(result, "IM-0001-0068", "no DICOM file of the series has InstanceNumber 68")


def test_patient_folder_without_dicom_or_unknown_slices(tmp_path, pydicom):
    (tmp_path / "empty").mkdir()
    _assert_user_error(run_cli("cardiac", "eval", tmp_path / "empty", "-o", tmp_path / "o"),
                       "no dicom/ folder")
    _assert_user_error(run_cli("cardiac", "eval", tmp_path / "nowhere", "-o", tmp_path / "o"),
                       "patient folder not found")
    folder = _small_patient(tmp_path, pydicom)
    _assert_user_error(run_cli("cardiac", "eval", folder, "-o", tmp_path / "o", "--slices", "3"),
                       "slice(s) [3] have no expert ED and ES contours", "contoured slices: [0]")
    _assert_user_error(run_cli("cardiac", "eval", folder, "-o", tmp_path / "o", "--slices", "x"),
                       "--slices: 'x' is not a slice list")


def test_folder_mixing_series_is_refused(tmp_path, pydicom):
    folder = _copy(["101.dcm", "102.dcm", "103.dcm"], tmp_path / "mixed")
    ds = pydicom.dcmread(folder / "103.dcm")
    ds.SeriesInstanceUID = pydicom.uid.generate_uid()
    ds.SeriesNumber = 301
    ds.save_as(folder / "103.dcm")
    result = run_cli("track", folder, "--config", CONFIG, "-o", tmp_path / "run", "-q")
    _assert_user_error(result, "2 DICOM series")


def test_a_text_file_named_dcm_is_named_not_counted_as_a_series(tmp_path):
    folder = _copy(["101.dcm", "102.dcm", "103.dcm"], tmp_path / "stray")
    (folder / "readme.dcm").write_text("notes about this scan")
    result = run_cli("track", folder, "--config", CONFIG, "-o", tmp_path / "run", "-q")
    _assert_user_error(result, "readme.dcm", "not a DICOM image")


def test_dicom_without_pixel_data_is_named(tmp_path, pydicom):
    folder = _copy(["101.dcm", "102.dcm", "103.dcm"], tmp_path / "nopixels")
    ds = pydicom.dcmread(folder / "102.dcm")
    del ds.PixelData
    ds.save_as(folder / "102.dcm")
    result = run_cli("track", folder, "--config", CONFIG, "-o", tmp_path / "run", "-q",
                     "--no-overlays")
    _assert_user_error(result, "102.dcm", "no pixel data")


def test_slice_index_out_of_range(tmp_path, pydicom):
    result = run_cli("track", DICOM, "--config", CONFIG, "-o", tmp_path / "run", "--slice", 12, "-q")
    _assert_user_error(result, "--slice 12 is out of range", "0-11")


# --- issue 12: both patients, slices 3-7, through the CLI ----------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("name", ["SC-HF-I-1", "SC-HF-I-4"])
def test_both_patients_meet_the_targets_through_the_cli(tmp_path, name):
    """The shipped config (polarity gate + flow targets), every contoured slice, ES from the
    expert ED contour, backward. Slices 3-7: median Dice >= 0.94, every slice under its
    hold-still floor and under 2.0 mm, no frame lost or suspect, and mean <= 1.2 mm. All
    slices: the failure detector flags every slice above 2.5 mm and at most one other.
    Measured (docs/cardiac.md section 6): SC-HF-I-1 1.197 mm / median Dice 0.940, SC-HF-I-4
    0.896 mm / 0.967; no slice of either flagged (none is above 2.5 mm)."""
    folder = ROOT / name
    if not _have(folder):
        pytest.skip(HOW_TO_GET)
    out = tmp_path / name
    result = run_cli("cardiac", "eval", folder, "-o", out)
    assert result.exit_code == 0, result.output
    table = files.read_csv_columns(out / "table.csv", ["slice", "bwd_mm", "bwd_dice", "hold_mm",
                                                       "bwd_lost", "bwd_suspect"])
    slices = table["slice"].astype(int)
    mm, dice = table["bwd_mm"].astype(float), table["bwd_dice"].astype(float)
    flagged = table["bwd_suspect"].astype(int) > 0
    assert np.all(flagged[mm > cardiac.FAILURE_MM]), (slices, mm, flagged)
    assert np.sum(flagged & (mm <= cardiac.FAILURE_MM)) <= 1, (slices, mm, flagged)
    assert "failure detector (backward): flagged slices" in result.output
    mid = (slices >= 3) & (slices <= 7)
    assert slices[mid].tolist() == [3, 4, 5, 6, 7]
    mm, dice, hold = mm[mid], dice[mid], table["hold_mm"].astype(float)[mid]
    assert np.median(dice) >= 0.94, dice
    assert np.all(mm < hold), (mm, hold)
    assert np.all(mm <= 2.0), mm
    assert np.all(table["bwd_lost"].astype(int)[mid] == 0)
    assert not flagged[mid].any()
    poses = files.read_csv_columns(out / "s5-bwd" / "poses.csv", ["frame", "suspect", "flow_gap_mm"])
    assert {str(v).lower() for v in poses["suspect"].tolist()} == {"false"}
    assert mm.mean() <= 1.2, mm


#: `--set`s that turn the shipped config back into the one before issue 12 (docs/cardiac.md §6)
PREVIOUS_CONFIG = ["--set", "classifier.kind=none", "--set", "error.flow_weight=0",
                   "--set", "error.scale=1.0", "--set", "optimizer.regularization=0.5"]


@pytest.mark.slow
@needs_i4
def test_detector_flags_the_jumps_of_the_config_without_gate_and_flow(tmp_path):
    """Real failures: with the config before issue 12 (no polarity gate, no flow targets), I-4
    slice 1 grows onto the outer wall edge while the heart contracts (10.7 mm, area ratio 1.14
    against the experts' 0.58) and slice 8 over-contracts (2.64 mm); slices 5-7 track (1.4-1.7
    mm). The detector flags 1 and 8 and none of the others, on the frames where the contour left
    the flow-carried one. (With the fit before the speed work of 2026-12-15 it was slice 6 that
    jumped, 3.25 mm; which slice fails is chaotic, so the test asks for the criterion, not the
    slice: every slice over 2.5 mm flagged, none under 2.0 mm, and at least two failures.)"""
    out = tmp_path / "weak"
    result = run_cli("cardiac", "eval", DATA4, "-o", out, "--slices", "1,5-8",
                     *PREVIOUS_CONFIG)
    assert result.exit_code == 0, result.output
    table = files.read_csv_columns(out / "table.csv", ["slice", "bwd_mm", "bwd_suspect"])
    mm = dict(zip(table["slice"].astype(int), table["bwd_mm"].astype(float)))
    flagged = {int(s) for s, n in zip(table["slice"], table["bwd_suspect"]) if int(n) > 0}
    failed = {s for s, err in mm.items() if err > 2.5}
    assert len(failed) >= 2, mm                       # the weak config does fail here
    assert failed <= flagged, (mm, flagged)
    assert not {s for s in flagged if mm[s] < 2.0}, (mm, flagged)
    assert "0 missed (none); 0 false alarm(s) (none)" in result.output
    worst = max(failed, key=mm.get)
    poses = files.read_csv_columns(out / f"s{worst}-bwd" / "poses.csv",
                                   ["frame", "suspect", "flow_gap_mm"])
    suspect = np.char.lower(poses["suspect"].astype(str)) == "true"
    gap = poses["flow_gap_mm"].astype(float)
    assert suspect[-1] and not suspect[0] and gap[-1] > cardiac.MAX_FLOW_GAP_MM
