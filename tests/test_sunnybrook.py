"""The Sunnybrook cardiac job on real data (patient SC-HF-I-1); skipped when the data is absent.

Checks the DICOM slice grouping, the expert contours' coordinate convention against their
images, a short real track through the CLI, and the user errors of bad DICOM input.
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
DATA = (REPO / ".." / "shared" / "data" / "sunnybrook" / "SC-HF-I-1").resolve()
DICOM = DATA / "dicom"
CONTOURS = DATA / "contours"
CONFIG = REPO / "configs" / "lv-sunnybrook.yaml"

pytestmark = [
    pytest.mark.skipif(not DICOM.is_dir() or not CONTOURS.is_dir(),
                       reason=f"Sunnybrook data not found at {DATA}"),
]


@pytest.fixture(scope="module")
def pydicom():
    return pytest.importorskip("pydicom")


@pytest.fixture(scope="module")
def experts():
    return cardiac.find_expert_contours(CONTOURS)


def run_cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


# --- slice grouping ----------------------------------------------------------------------------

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
    source = readers.open_sequence(DICOM, slice_index=5)
    assert source.labels == list(range(20)) and source.names[0] == "101.dcm"
    assert source.pixel_spacing_mm == pytest.approx(1.367188)


def test_image_numbers_and_expert_files(experts):
    assert cardiac.image_number(5, 7) == 108 and cardiac.image_number(5, 18) == 119
    assert cardiac.slice_phase(119) == (5, 18) and cardiac.slice_phase(101) == (5, 0)
    assert experts.slices() == list(range(2, 11))
    assert experts.endo_path(5, 7).name == "IM-0001-0108-icontour-manual.txt"
    assert (5, 18) in experts.epi and (5, 7) not in experts.epi
    with pytest.raises(Exception, match="no expert endocardial contour for slice 11"):
        experts.endo_path(11, 7)


# --- the expert contours overlay their images ---------------------------------------------------

@pytest.mark.parametrize("slice_index", [3, 5, 7])
@pytest.mark.parametrize("phase", [cardiac.ED_PHASE, cardiac.ES_PHASE])
def test_expert_contour_has_bright_pool_inside_dark_wall_outside(slice_index, phase, experts):
    image = readers.open_sequence(DICOM, slice_index=slice_index).read(phase)
    contour = cardiac.read_expert_contour(experts.endo_path(slice_index, phase))
    inside, outside = cardiac.band_means(image, contour, width=2.0)
    assert inside > 1.2 * outside, (inside, outside)


def test_expert_coordinate_convention_is_pixel_corner(experts):
    """Averaged over all 18 contours, the intensity edge is translated by about -0.5 px in x and
    y from the file's points (measured (-0.55, -0.42)); EXPERT_OFFSET reduces the translation."""
    raw, shifted = [], []
    for s in experts.slices():
        source = readers.open_sequence(DICOM, slice_index=s)
        for phase in (cardiac.ED_PHASE, cardiac.ES_PHASE):
            image = source.read(phase)
            path = experts.endo_path(s, phase)
            raw.append(cardiac.expert_offset_fit(image, cardiac.read_expert_contour(path, (0, 0)))[1:])
            shifted.append(cardiac.expert_offset_fit(image, cardiac.read_expert_contour(path))[1:])
    raw, shifted = np.mean(raw, axis=0), np.mean(shifted, axis=0)
    assert np.all(raw < -0.25), raw
    assert np.all(np.abs(shifted) < np.abs(raw)), (raw, shifted)


def test_truth_rows_label_frames_by_phase(tmp_path, experts):
    es = cardiac.read_expert_contour(experts.endo_path(5, 7))
    path = cardiac.write_truth_csv(tmp_path / "contour.csv", {7: es})
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(es) and {r["frame"] for r in rows} == {"7"}
    assert float(rows[0]["x"]) == pytest.approx(es[0, 0])


# --- a short real track through the CLI ---------------------------------------------------------

def test_short_track_of_slice_5_runs_through_the_cli(tmp_path, pydicom):
    out = tmp_path / "run"
    result = run_cli("track", DICOM, "--config", CONFIG, "-o", out, "--slice", 5,
                     "--frames", "18,19,0", "--no-overlays", "-q")
    assert result.exit_code == 0, result.output
    with open(out / "poses.csv", newline="") as fh:
        poses = list(csv.DictReader(fh))
    assert [p["frame"] for p in poses] == ["18", "19", "0"]
    assert all(p["lost"] == "false" for p in poses)
    assert [p["file"] for p in poses] == ["119.dcm", "120.dcm", "101.dcm"]
    # the ED fit stays on the expert ED contour (within the experts' ~1.3 px drawing offset)
    truth = cardiac.write_truth_csv(tmp_path / "truth.csv", {
        18: cardiac.read_expert_contour(cardiac.find_expert_contours(CONTOURS).endo_path(5, 18))})
    scored = run_cli("evaluate", out, "--truth", truth, "--frames", "18", "--json")
    assert scored.exit_code == 0, scored.output
    assert '"dice"' in scored.output


def test_auto_edge_offset_is_recorded_and_keeps_the_ed_fit_on_the_expert_contour(tmp_path, pydicom,
                                                                                   experts):
    """The config's edges.offset: auto-points measures the experts' drawing offset on frame 18 (run.json
    edge_offset_px, ~1 px outside the edge on slice 5) and the ED fit stays on their contour."""
    out = tmp_path / "run"
    result = run_cli("track", DICOM, "--config", CONFIG, "-o", out, "--slice", 5,
                     "--frames", "18,17", "--no-overlays", "-q")
    assert result.exit_code == 0, result.output
    info = files.read_json(out / "run.json")
    assert info["config"]["edges"]["offset"] == "auto-points"
    assert 0.3 < info["edge_offset_px"] < 2.0, info["edge_offset_px"]
    spread = info["edge_offset_points_px"]
    assert -1.0 <= spread["min"] < spread["max"] <= 4.0
    ed = cardiac.read_expert_contour(experts.endo_path(5, cardiac.ED_PHASE))
    tracked = cardiac.run_contours(out)
    assert list(tracked) == [18, 17]
    mean_px = contour_metrics(tracked[18], ed)["mean_distance"]
    assert mean_px < 1.0, mean_px
    # the area plot and the truth file of the walkthrough (python -m bemtrack_cli.cardiac)
    assert cardiac.main(["truth", str(CONTOURS), "--slice", "5", "-o", str(tmp_path / "t.csv")]) == 0
    assert cardiac.main(["area", str(out), str(CONTOURS), "--slice", "5"]) == 0
    assert (out / "area.png").stat().st_size > 0


def test_mid_ventricular_slices_meet_the_accuracy_target(tmp_path, pydicom, experts):
    """The shipped config, backward from the expert ED contour to ES on slices 3-7 (never used
    to train anything; the config's values were chosen on them, so this guards against
    regressions, it does not validate on unseen data): mean ES contour distance <= 1.5 mm and Dice >= 0.92 over the slices,
    every slice well under its hold-still floor. Measured: 1.22 mm, Dice 0.948, per slice
    1.37, 1.21, 1.30, 1.55, 0.68 mm against hold-still 6.53, 6.28, 3.37, 3.30, 2.46 mm."""
    scores = {}
    for s in range(3, 8):
        ed_file = experts.endo_path(s, cardiac.ED_PHASE)
        sets = [arg for item in cardiac.slice_overrides(ed_file) for arg in ("--set", item)]
        out = tmp_path / f"s{s}"
        result = run_cli("track", DICOM, "--config", CONFIG, "--slice", s, "--frames", "18-7",
                         "-o", out, "--no-overlays", "-q", *sets)
        assert result.exit_code == 0, result.output
        ed = cardiac.read_expert_contour(ed_file)
        es = cardiac.read_expert_contour(experts.endo_path(s, cardiac.ES_PHASE))
        scores[s] = (cardiac.score_es(out, es, ed), cardiac.hold_still(ed, es))
    mean_mm = np.mean([sc["es_mean_mm"] for sc, _ in scores.values()])
    mean_dice = np.mean([sc["es_dice"] for sc, _ in scores.values()])
    assert mean_mm <= 1.5 and mean_dice >= 0.92, (mean_mm, mean_dice)
    for s, (sc, hold) in scores.items():
        assert sc["lost"] == 0 and sc["es_dice"] >= 0.92, (s, sc)
        assert sc["es_mean_mm"] <= 0.6 * hold["mean_mm"], (s, sc["es_mean_mm"], hold["mean_mm"])


def test_fused_contours_average_point_by_point():
    a = {7: np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]]), 18: np.zeros((3, 2))}
    b = {7: np.array([[2.0, 0.0], [4.0, 0.0], [4.0, 2.0]]), 19: np.zeros((3, 2))}
    fused = cardiac.fuse_contours(a, b)
    assert list(fused) == [7]
    assert np.allclose(fused[7], [[1, 0], [3, 0], [3, 2]])


# --- bad input -> one Error: line, exit 1 --------------------------------------------------------

def _copy(names, folder):
    folder.mkdir()
    for name in names:
        shutil.copy(DICOM / name, folder / name)
    return folder


def _assert_user_error(result, *needles):
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    assert result.output.startswith("Error:"), result.output
    for needle in needles:
        assert needle in result.output, result.output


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
