"""Overlays as indexed PNGs: the palette, the quantisation, the PNG writer, and runs that
write them (decoded by OpenCV, imageio and Pillow; exported to video; a failing disk)."""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path

import cv2
import imageio.v3 as iio
import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from bemtrack_cli import batch, draw, files, pipeline
from bemtrack_cli.cli import main
from bemtrack_cli.errors import OutputError

REPO = Path(__file__).resolve().parents[1]
CONTROL = REPO / "sample_data" / "gripper" / "control"
GRIPPER_CFG = REPO / "configs" / "gripper.yaml"
PALETTE = draw.OVERLAY_PALETTE


def _is_grey(colours: np.ndarray) -> np.ndarray:
    return (colours[..., 0] == colours[..., 1]) & (colours[..., 1] == colours[..., 2])


# ----------------------------------------------------------------------------- the palette

def test_palette_is_greys_dark_to_light_then_colours_with_every_mark_colour_exact():
    assert PALETTE.shape == (256, 3) and PALETTE.dtype == np.uint8
    grey = _is_grey(PALETTE)
    n_greys = int(grey.sum())
    assert grey[:n_greys].all() and not grey[n_greys:].any()     # greys first, then colours
    levels = PALETTE[:n_greys, 0].astype(int)
    assert levels[0] == 0 and levels[-1] == 255
    assert np.diff(levels).min() >= 1 and np.diff(levels).max() <= 2   # no visible banding
    assert len(np.unique(PALETTE, axis=0)) == 256                # no entry wasted
    for name, colour in draw.COLOURS.items():
        assert (PALETTE == colour).all(axis=1).any(), name       # every mark colour exactly
    cube = np.array([[b, g, r] for b in range(4) for g in range(4) for r in range(4)]) * 85
    np.testing.assert_array_equal(PALETTE[draw._CUBE_ENTRY], cube)   # every cube cell is there


def test_grey_pixels_stay_within_a_level_and_mark_colours_are_kept_exactly():
    canvas = np.repeat(np.arange(256, dtype=np.uint8)[None, :, None], 4, axis=0).repeat(3, axis=2)
    marks = list(draw.COLOURS.values())
    for k, colour in enumerate(marks):
        canvas[k % 4, 10 * k:10 * k + 5] = colour
    back = PALETTE[draw.palette_indices(canvas)]
    grey = _is_grey(canvas)
    assert np.abs(back[grey].astype(int) - canvas[grey]).max() <= 1
    np.testing.assert_array_equal(back[~grey], canvas[~grey])    # mark pixels unchanged


def test_every_other_colour_takes_the_nearest_palette_entry():
    pixels = np.random.default_rng(5).integers(0, 256, (4000, 3)).astype(np.uint8)
    chosen = PALETTE[draw.palette_indices(pixels.reshape(40, 100, 3)).ravel()].astype(int)
    distance = ((pixels[:, None, :].astype(int) - PALETTE[None].astype(int)) ** 2).sum(axis=2)
    np.testing.assert_array_equal(((chosen - pixels) ** 2).sum(axis=1), distance.min(axis=1))


def test_palette_indices_refuses_what_is_not_a_bgr_uint8_image():
    with pytest.raises(ValueError, match="BGR uint8"):
        draw.palette_indices(np.zeros((4, 5), np.uint8))
    with pytest.raises(ValueError, match="BGR uint8"):
        draw.palette_indices(np.zeros((4, 5, 3), np.float64))


# ----------------------------------------------------------------------------- the PNG writer

def test_indexed_png_decodes_to_the_palette_colours_in_every_reader(tmp_path):
    indices = np.random.default_rng(2).integers(0, 256, (37, 53)).astype(np.uint8)
    path = tmp_path / "x.png"
    files.write_indexed_png(path, indices, PALETTE)
    expected = PALETTE[indices]
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    assert data[24:26] == bytes([8, 3])                          # 8-bit, colour type 3: palette
    np.testing.assert_array_equal(cv2.imread(str(path), cv2.IMREAD_COLOR), expected)
    np.testing.assert_array_equal(files.read_colour(path), expected)
    np.testing.assert_array_equal(iio.imread(path)[:, :, ::-1], expected)   # imageio: RGB
    with Image.open(path) as picture:
        assert picture.mode == "P" and picture.size == (53, 37)
        np.testing.assert_array_equal(np.asarray(picture), indices)


def test_indexed_png_refuses_bad_indices_or_palette(tmp_path):
    with pytest.raises(ValueError, match="uint8 indices"):
        files.indexed_png_bytes(np.zeros((3, 4), np.int32), PALETTE)
    with pytest.raises(ValueError, match="uint8 indices"):
        files.indexed_png_bytes(np.zeros((3, 4, 3), np.uint8), PALETTE)
    with pytest.raises(ValueError, match="palette"):
        files.indexed_png_bytes(np.zeros((3, 4), np.uint8), np.zeros((257, 3), np.uint8))
    assert not list(tmp_path.iterdir())


def test_a_failing_write_leaves_the_old_png_whole_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "000.png"
    files.write_indexed_png(path, np.zeros((8, 8), np.uint8), PALETTE)
    before = path.read_bytes()

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OutputError, match=r"000\.png: .*the disk is full"):
        files.write_indexed_png(path, np.full((8, 8), 200, np.uint8), PALETTE)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["000.png"]


# ----------------------------------------------------------------------------- runs

@pytest.fixture(scope="module")
def control_run():
    """One tracked frame of the control set, written as `bemtrack track` does."""
    with tempfile.TemporaryDirectory() as out:
        run_dir = Path(out) / "run"
        result = CliRunner().invoke(main, ["track", str(CONTROL), "-c", str(GRIPPER_CFG),
                                           "-o", str(run_dir), "--frames", "0-1", "-q",
                                           "--video", str(Path(out) / "run.gif")])
        assert result.exit_code == 0, result.output
        yield run_dir


def test_track_overlays_are_palette_pngs_of_the_frame_size_with_the_marks(control_run):
    for png in sorted((control_run / "overlays").glob("*.png")):
        assert png.read_bytes()[25] == 3                         # colour type: palette
        image = cv2.imread(str(png), cv2.IMREAD_COLOR)
        assert image.shape == (480, 640, 3)
        assert iio.imread(png).shape == (480, 640, 3)
        for kind in ("contour", "node", "fiducial", "arrow", "label_box"):
            assert (image == draw.COLOURS[kind]).all(axis=2).sum() > 5, (png.name, kind)
        assert (~_is_grey(image)).sum() < 0.1 * image.shape[0] * image.shape[1]


def test_video_export_reads_the_overlays_back(control_run):
    frames = iio.imread(control_run.parent / "run.gif")
    assert frames.shape[0] == 2 and frames.shape[1:3] == (480, 640)


def test_batch_rows_write_overlays_inline_and_track_on_a_thread(tmp_path, monkeypatch):
    made = []

    class Recording(pipeline.BackgroundWriter):
        def __init__(self, *args, **kwargs):
            made.append(self)
            super().__init__(*args, **kwargs)
    monkeypatch.setattr(pipeline, "BackgroundWriter", Recording)
    row = batch.BatchRow("one", str(CONTROL), str(GRIPPER_CFG), frames="0")
    result = batch.execute_task(batch.RowTask(row, str(tmp_path / "row")))
    assert result["status"] == "ok" and (tmp_path / "row" / "overlays" / "000.png").is_file()
    assert made == []                                            # inline: no writer thread
    result = CliRunner().invoke(main, ["track", str(CONTROL), "-c", str(GRIPPER_CFG),
                                       "-o", str(tmp_path / "alone"), "--frames", "0", "-q"])
    assert result.exit_code == 0 and len(made) == 1
    np.testing.assert_array_equal(files.read_colour(tmp_path / "alone" / "overlays" / "000.png")[30:],
                                  files.read_colour(tmp_path / "row" / "overlays" / "000.png")[30:])


def _no_room_for_overlays(monkeypatch):
    """Temporary files in an overlays/ folder fail as on a full disk; everything else works."""
    real = tempfile.mkstemp

    def mkstemp(*args, dir=None, **kwargs):
        if dir is not None and Path(dir).name == "overlays":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(*args, dir=dir, **kwargs)
    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)


def test_a_full_disk_under_the_overlays_is_one_error_line(tmp_path, monkeypatch):
    _no_room_for_overlays(monkeypatch)
    result = CliRunner().invoke(main, ["track", str(CONTROL), "-c", str(GRIPPER_CFG),
                                       "-o", str(tmp_path / "run"), "--frames", "0-1", "-q"])
    assert result.exit_code == 1 and "Traceback" not in result.output
    lines = [line for line in result.output.splitlines() if line.startswith("Error:")]
    assert len(lines) == 1 and "000.png" in lines[0] and "the disk is full" in lines[0], \
        result.output


def test_a_full_disk_under_the_overlays_fails_that_batch_row_with_its_message(tmp_path,
                                                                               monkeypatch):
    _no_room_for_overlays(monkeypatch)
    row = batch.BatchRow("one", str(CONTROL), str(GRIPPER_CFG), frames="0-1")
    result = batch.execute_task(batch.RowTask(row, str(tmp_path / "row")))
    assert result["status"] == "failed"
    assert "000.png" in result["message"] and "the disk is full" in result["message"]
    assert "--resume" in result["message"]
