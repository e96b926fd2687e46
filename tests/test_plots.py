"""Pictures (issue 15 item 4): summary.png of a track run, evaluate's compare/NNN.png and
errors.png, and the colour legend on overlays."""

from __future__ import annotations

import json
import logging
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from bemtrack_cli import draw, plots, readers, scoring
from bemtrack_cli.cli import main
from bemtrack_cli.config import load_config
from bemtrack_cli.errors import ConfigError
from bemtrack_cli.rundir import read_manifest

REPO = Path(__file__).resolve().parents[1]
CONTROL = REPO / "sample_data" / "gripper" / "control"
GRIPPER = REPO / "configs" / "gripper.yaml"

pytest.importorskip("matplotlib")


def invoke(*args, expect=0):
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert result.exit_code == expect, result.output
    assert "Traceback" not in result.output
    return result


def track(out: Path, *extra, frames: str = "0-2") -> Path:
    invoke("track", CONTROL, "-c", GRIPPER, "-o", out, "--frames", frames, "-q", *extra)
    return out


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return track(tmp_path_factory.mktemp("plots") / "run")


def read_png(path: Path) -> np.ndarray:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None, path
    return image


def test_track_writes_a_summary_png_listed_in_the_manifest(run_dir):
    image = read_png(run_dir / "summary.png")
    height, width = image.shape[:2]
    assert 600 <= width <= 3000 and 400 <= height <= 2000
    assert image.std() > 10              # panels were drawn, not a blank canvas
    assert "summary.png" in read_manifest(run_dir)
    assert not list(run_dir.glob(".summary.png.*.tmp"))


def test_no_overlays_draws_no_summary(tmp_path):
    out = tmp_path / "bare"
    invoke("track", CONTROL, "-c", GRIPPER, "-o", out, "--frames", "0-1", "-q", "--no-overlays")
    assert (out / "poses.csv").is_file() and not (out / "summary.png").exists()


@pytest.mark.slow
def test_summary_of_a_resumed_run_draws_every_frame(tmp_path, monkeypatch):
    out = tmp_path / "resumed"
    invoke("track", CONTROL, "-c", GRIPPER, "-o", out, "--frames", "0-1", "-q")
    drawn, save = {}, plots._save

    def keep(figure, path):
        quality = figure.panels[0]        # first panel: fit quality against frame
        drawn["frames"] = quality.series[0].x.tolist()
        drawn["trajectory_points"] = sum(len(s.x) for s in figure.panels[-1].series)
        return save(figure, path)

    monkeypatch.setattr(plots, "_save", keep)
    invoke("track", CONTROL, "-c", GRIPPER, "-o", out, "--frames", "0-3", "--resume", "-q")
    assert drawn["frames"] == [0, 1, 2, 3]
    fiducials = len(scoring.read_csv_columns(out / "fiducials.csv", ["id"])["id"])
    assert fiducials == 4 * 6
    # per fiducial: its path (4 frames), a start dot and an end square; plus the closed contour
    contour = sum(scoring.read_csv_columns(out / "contour.csv", ["frame"])["frame"] == 0)
    assert drawn["trajectory_points"] == 6 * (4 + 1 + 1) + contour + 1


def test_run_pictures_need_no_matplotlib(run_dir, tmp_path, monkeypatch):
    """summary.png and forces.png are OpenCV charts: drawn with matplotlib not importable."""
    monkeypatch.setitem(sys.modules, "matplotlib", None)      # import matplotlib -> ImportError
    assert plots.write_run_summary(run_dir, out_path=tmp_path / "s.png", read_frame=None) == tmp_path / "s.png"
    assert plots.write_force_plot(run_dir / "forces.csv", tmp_path / "f.png", "N") == tmp_path / "f.png"
    assert read_png(tmp_path / "s.png").std() > 10 and read_png(tmp_path / "f.png").std() > 10


def test_error_plot_without_matplotlib_is_skipped_with_an_info_line(run_dir, tmp_path, monkeypatch,
                                                                    caplog):
    result = scoring.evaluate_run(run_dir, CONTROL / "fiducials.csv")
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with caplog.at_level(logging.INFO, logger="bemtrack_cli.plots"):
        assert plots.write_error_plot(result, tmp_path / "e.png") is None
    assert not (tmp_path / "e.png").exists()
    assert [r.getMessage() for r in caplog.records] == [
        "e.png skipped: matplotlib is not installed (pip install 'bemtrack[plot]')"]


def test_error_plot_gains_a_placement_panel_with_fiducial_truth(run_dir, tmp_path):
    """With fiducial truth errors.png has the body's turn and scale in a panel of their own;
    with a contour truth only there is none (the same figure, one panel narrower)."""
    with_fiducials = scoring.evaluate_run(run_dir, CONTROL)          # fiducials + contours
    contour_only = scoring.evaluate_run(run_dir, CONTROL / "contour.csv")
    assert "placement_turn_deg" in with_fiducials.columns
    assert "placement_turn_deg" not in contour_only.columns
    wide = read_png(plots.write_error_plot(with_fiducials, tmp_path / "wide.png"))
    narrow = read_png(plots.write_error_plot(contour_only, tmp_path / "narrow.png"))
    assert wide.shape[0] == narrow.shape[0] and wide.shape[1] > 1.3 * narrow.shape[1]


def test_summary_without_the_sequence_still_draws(run_dir, tmp_path):
    """read_frame None and an unreadable sequence: the trajectories are drawn without the image."""
    copy = tmp_path / "copy"
    copy.mkdir()
    for name in ("poses.csv", "fiducials.csv", "contour.csv", "forces.csv"):
        (copy / name).write_bytes((run_dir / name).read_bytes())
    info = json.loads((run_dir / "run.json").read_text())
    (copy / "run.json").write_text(json.dumps({**info, "sequence": str(tmp_path / "gone")}))
    assert plots.write_run_summary(copy) == copy / "summary.png"
    read_png(copy / "summary.png")


def evaluate(run: Path, *extra, truth: Path = CONTROL / "fiducials.csv"):
    return invoke("evaluate", run, "--truth", truth, *extra)


@pytest.fixture
def fresh_run(run_dir, tmp_path) -> Path:
    """A copy of the module's tracked run, for a test that adds files to it."""
    return Path(shutil.copytree(run_dir, tmp_path / "run"))


def shifted_truth(run: Path, folder: Path, dx: float) -> Path:
    """Truth files: the run's own fiducials and contour moved dx px to the right."""
    folder.mkdir()
    for name in ("fiducials.csv", "contour.csv"):
        lines = (run / name).read_text().splitlines()
        rows = [line.split(",") for line in lines[1:]]
        moved = [",".join([*row[:2], str(float(row[2]) + dx), row[3]]) for row in rows]
        (folder / name).write_text("\n".join([lines[0], *moved]) + "\n")
    return folder


def colour_mask(image: np.ndarray, kind: str) -> np.ndarray:
    """Pixels whose hue is that of COLOURS[kind] (anti-aliased lines are never exact)."""
    b, g, r = (image[:, :, i].astype(int) for i in range(3))
    if kind == "truth":                      # cyan: blue and green well above red
        return (b - r > 60) & (g - r > 60)
    return (g - r > 60) & (g - b > 60)       # contour: green


@pytest.mark.slow
def test_evaluate_writes_compare_frames_and_an_error_plot(fresh_run, tmp_path):
    run = fresh_run
    evaluate(run, truth=shifted_truth(run, tmp_path / "truth", dx=6.0))
    assert sorted(p.name for p in (run / "compare").iterdir()) == ["000.png", "001.png", "002.png"]
    frame = readers.open_sequence(CONTROL).read(1)
    compare = read_png(run / "compare" / "001.png")
    assert compare.shape[:2] == frame.shape
    # truth (cyan contour and circles) 6 px right of the track (green), legend corner aside
    body = compare[40:frame.shape[0] * 2 // 3]
    truth, tracked = colour_mask(body, "truth"), colour_mask(body, "contour")
    assert truth.sum() > 100 and tracked.sum() > 300
    # the truth drawing moved back by the shift lands on the track's vertical edges
    overlap = {dx: (np.roll(truth, -dx, axis=1) & tracked).sum() for dx in range(-10, 11)}
    assert max(overlap, key=overlap.get) in (5, 6, 7)
    errors = read_png(run / "errors.png")
    assert errors.shape[1] >= 500 and errors.std() > 10


def test_evaluate_no_compare_writes_no_frames(fresh_run):
    run = fresh_run
    evaluate(run, "--no-compare")
    assert not (run / "compare").exists()
    assert (run / "errors.png").is_file()


def test_evaluate_skips_compare_when_the_sequence_is_unreadable(fresh_run, tmp_path, caplog):
    run = fresh_run
    info = json.loads((run / "run.json").read_text())
    (run / "run.json").write_text(json.dumps({**info, "sequence": str(tmp_path / "moved")}))
    with caplog.at_level(logging.INFO, logger="bemtrack_cli.plots"):
        evaluate(run)
    assert not (run / "compare").exists()
    assert (run / "errors.png").is_file()
    assert any("pictures over frames skipped" in r.getMessage() for r in caplog.records)


def test_evaluate_output_elsewhere_puts_the_pictures_next_to_it(fresh_run, tmp_path):
    run = fresh_run
    out = tmp_path / "scores" / "gripper.csv"
    evaluate(run, "-o", out)
    assert (out.parent / "gripper.png").is_file()
    assert len(list((out.parent / "compare").glob("*.png"))) == 3
    assert not (run / "compare").exists() and not (run / "errors.png").exists()


# ----------------------------------------------------------------------------- legend

def _overlay_arguments(n: int = 40) -> dict:
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False)
    contour = np.column_stack([160 + 60 * np.cos(angle), 120 + 40 * np.sin(angle)])
    return dict(contour_xy=contour, nodes_xy=contour[::4], fiducials_xy=contour[::10] * 0.9 + 16,
                arrows_from=contour[::4], arrows_vec=np.full((n // 4, 2), 5.0),
                edges_xy=contour + 1, rejected_xy=contour - 3, label="frame 0")


def test_legend_changes_only_the_bottom_right_corner():
    image = np.full((240, 320), 128, np.uint8)
    plain = draw.render_overlay(image, **_overlay_arguments())
    with_legend = draw.render_overlay(image, **_overlay_arguments(), legend=True)
    changed = np.argwhere(np.any(plain != with_legend, axis=2))
    assert len(changed)
    top, left = changed.min(axis=0)
    assert top > 240 / 2 and left > 320 / 2             # inside the bottom-right quarter
    # the box is dark with a swatch of each colour it lists
    corner = with_legend[top:, left:]
    for kind in ("contour", "node", "fiducial", "arrow", "edge", "rejected"):
        assert np.all(corner == draw.COLOURS[kind], axis=2).sum() >= 9, kind


def test_legend_lists_only_what_is_drawn():
    image = np.full((240, 320), 128, np.uint8)
    every = draw.render_overlay(image, **_overlay_arguments(), legend=True)
    contour_only = draw.render_overlay(image, contour_xy=_overlay_arguments()["contour_xy"],
                                       legend=True)
    dark = np.array(draw.COLOURS["label_box"])
    assert np.all(every == dark, axis=2).sum() > 3 * np.all(contour_only == dark, axis=2).sum()
    assert not np.all(contour_only == draw.COLOURS["node"], axis=2).any()


def test_legend_false_leaves_render_overlay_as_it_was():
    image = np.full((240, 320), 128, np.uint8)
    np.testing.assert_array_equal(draw.render_overlay(image, **_overlay_arguments()),
                                  draw.render_overlay(image, **_overlay_arguments(), legend=False))


def test_track_overlays_have_the_legend_unless_overlay_legend_false(tmp_path):
    with_legend = track(tmp_path / "legend", frames="0")
    without = track(tmp_path / "plain", "--set", "overlay.legend=false", frames="0")
    a = read_png(with_legend / "overlays" / "000.png")
    b = read_png(without / "overlays" / "000.png")
    label_rows = 30                   # the top-left label holds the frame's time, which differs
    changed = np.argwhere(np.any(a[label_rows:] != b[label_rows:], axis=2)) + [label_rows, 0]
    assert len(changed)
    top, left = changed.min(axis=0)
    assert top > a.shape[0] * 0.6 and left > a.shape[1] * 0.6
    # without the legend the corner is the bare frame (the gripper is far from it), in the
    # overlay palette's greys: within 0.67 of a level of the display stretch
    frame = draw.to_display(readers.open_sequence(CONTROL).read(0))
    np.testing.assert_array_equal(b[top:, left:],
                                  draw.OVERLAY_PALETTE[draw.palette_indices(frame)][top:, left:])
    assert np.abs(b[top:, left:].astype(int) - frame[top:, left:]).max() <= 1
    assert json.loads((without / "run.json").read_text())["config"]["overlay"]["legend"] is False


def test_overlay_legend_config_key():
    assert load_config(GRIPPER).overlay.legend is True
    assert load_config(GRIPPER, overrides=["overlay.legend=false"]).overlay.legend is False
    with pytest.raises(ConfigError, match="overlay.legend"):
        load_config(GRIPPER, overrides=["overlay.legend=maybe"])


def test_display_stretch_equals_the_exact_percentiles_on_small_frames():
    rng = np.random.default_rng(3)
    small = rng.normal(100.0, 20.0, (60, 80))
    small[5, 5] = np.nan
    low, high = np.percentile(small[np.isfinite(small)], [0.5, 99.5])
    expected = np.clip(np.round((np.nan_to_num(small, nan=low) - low) * (255.0 / (high - low))), 0, 255)
    np.testing.assert_array_equal(draw.to_display(small)[..., 0], expected.astype(np.uint8))


def test_display_stretch_of_a_large_frame_comes_from_a_subsample_within_two_percent():
    """A 640x480 frame's range from ~20 000 of its pixels: on a skewed (gamma) histogram the
    99.5th percentile moves by 1.5 % of the span (measured), a stretch nobody sees."""
    rng = np.random.default_rng(4)
    frame = rng.gamma(2.0, 30.0, (480, 640))
    low, high = draw._display_range(frame)
    exact_low, exact_high = np.percentile(frame, [0.5, 99.5])
    span = exact_high - exact_low
    assert abs(low - exact_low) < 0.02 * span and abs(high - exact_high) < 0.02 * span
