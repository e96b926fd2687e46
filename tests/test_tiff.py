"""TIFF through tifffile (multi-page, ImageJ hyperstacks with --channel, OME-TIFF, compressed,
pixel size from the tags) and multi-frame DICOM files as sequences."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import tifffile
from click.testing import CliRunner

from bemtrack_cli import readers
from bemtrack_cli.cli import main
from bemtrack_cli.errors import InputError

REPO = Path(__file__).resolve().parents[1]
CONTROL = REPO / "sample_data" / "gripper" / "control"
GRIPPER_YAML = REPO / "configs" / "gripper.yaml"


def frames(n=3, shape=(24, 31)):
    """Distinct non-square uint16 frames (values well above 255)."""
    rows, cols = np.mgrid[:shape[0], :shape[1]]
    return np.stack([(rows * 37 + cols * 11 + 1000 * k).astype(np.uint16) for k in range(n)])


def test_imagej_hyperstack_channels_and_pixel_size(tmp_path):
    data = frames(4)
    stack = np.stack([data, data[:, ::-1, :] + 7], axis=1)          # T, C, Y, X
    path = tmp_path / "hyper.tif"
    tifffile.imwrite(path, stack, imagej=True, resolution=(1 / 0.25, 1 / 0.25),
                     metadata={"axes": "TCYX", "unit": "um"})
    source = readers.open_sequence(path, channel=1)
    assert len(source) == 4 and source.names[0] == "t 0 channel 1"
    np.testing.assert_array_equal(source.read(2), stack[2, 1].astype(float))
    np.testing.assert_array_equal(readers.open_sequence(path, channel=0).read(3), data[3])
    assert source.pixel_spacing_mm == pytest.approx(0.25e-3)
    assert source.describe()["channels"] == 2 and source.describe()["channel"] == 1
    with pytest.raises(InputError, match=r"hyper.tif: --channel 2 is out of range; this TIFF has 2 "
                                         r"channel\(s\), valid: 0-1"):
        readers.open_sequence(path, channel=2)
    with pytest.raises(InputError, match=r"has 2 channels \(axes TCYX\); pass --channel K"):
        readers.open_sequence(path)


def test_ome_tiff_and_compressed_pages(tmp_path):
    data = frames(3)
    stack = np.stack([data, data + 1], axis=1)
    ome = tmp_path / "cells.ome.tif"
    tifffile.imwrite(ome, stack, ome=True, compression="zlib",
                     metadata={"axes": "TCYX", "PhysicalSizeX": 0.65, "PhysicalSizeXUnit": "µm"})
    source = readers.open_sequence(ome, channel=1)
    assert len(source) == 3 and source.pixel_spacing_mm == pytest.approx(0.65e-3)
    np.testing.assert_array_equal(source.read(1), data[1] + 1)
    plain = tmp_path / "plain.tif"
    tifffile.imwrite(plain, data, compression="zlib", photometric="minisblack")   # no C, no size
    source = readers.open_sequence(plain)
    assert len(source) == 3 and source.pixel_spacing_mm is None
    np.testing.assert_array_equal(source.read(2), data[2])


def test_uncompressed_stack_is_memory_mapped_and_z_stacks_are_frames(tmp_path):
    data = frames(5)
    path = tmp_path / "z.tif"
    tifffile.imwrite(path, data, imagej=True, metadata={"axes": "ZYX"})
    source = readers.open_sequence(path)
    assert len(source) == 5 and source.names[0] == "z 0"
    np.testing.assert_array_equal(source.read(4), data[4])
    both = tmp_path / "tz.tif"
    tifffile.imwrite(both, np.stack([data, data]), imagej=True, metadata={"axes": "TZYX"})
    with pytest.raises(InputError, match=r"more than one stack axis \(T=2, Z=5"):
        readers.open_sequence(both)


def test_channel_is_refused_for_other_inputs(tmp_path):
    with pytest.raises(InputError, match="--channel applies only to TIFF input"):
        readers.open_sequence(CONTROL, channel=0)


def test_rgb_tiff_is_grey(tmp_path):
    rgb = np.zeros((2, 10, 12, 3), np.uint8)
    rgb[..., 1] = 100
    tifffile.imwrite(tmp_path / "rgb.tif", rgb, photometric="rgb")
    source = readers.open_sequence(tmp_path / "rgb.tif")
    assert len(source) == 2
    np.testing.assert_allclose(source.read(1), 58.7)          # 0.587 * 100


def poses(run_dir: Path) -> list[list[str]]:
    with open(run_dir / "poses.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [[r[k] for k in ("frame", "x", "y", "rotation_deg", "scale", "cost", "iterations")]
            for r in rows]


@pytest.mark.slow
def test_hyperstack_channel_tracks_like_the_png_folder(tmp_path):
    pngs = [readers.read_image(p) for p in sorted(CONTROL.glob("*.png"))]
    data = np.stack(pngs).astype(np.uint8)
    noise = np.random.default_rng(0).integers(0, 255, data.shape, dtype=np.uint8)
    stack = np.stack([noise, data], axis=1)                   # channel 0 is clutter
    tiff = tmp_path / "gripper.tif"
    tifffile.imwrite(tiff, stack, imagej=True, resolution=(500.0, 500.0),   # 2 um per pixel
                     metadata={"axes": "TCYX", "unit": "mm"})
    config = tmp_path / "gripper.yaml"
    config.write_text(GRIPPER_YAML.read_text().replace("pixel_size: 0.002", "pixel_size: null"))
    runner = CliRunner()
    from_png = runner.invoke(main, ["track", str(CONTROL), "-c", str(config), "-o",
                                    str(tmp_path / "png"), "--no-overlays", "-q"])
    assert from_png.exit_code == 0, from_png.output
    from_tiff = runner.invoke(main, ["track", str(tiff), "--channel", "1", "-c", str(config), "-o",
                                     str(tmp_path / "tif"), "--no-overlays", "-q"])
    assert from_tiff.exit_code == 0, from_tiff.output
    assert poses(tmp_path / "tif") == poses(tmp_path / "png")
    run = json.loads((tmp_path / "tif" / "run.json").read_text())
    assert run["config"]["material"]["pixel_size"] == pytest.approx(0.002)
    assert run["source"]["channel"] == 1
    png_run = json.loads((tmp_path / "png" / "run.json").read_text())
    assert png_run["config"]["material"]["pixel_size"] is None
    bad = runner.invoke(main, ["track", str(tiff), "--channel", "5", "-c", str(config), "-o",
                               str(tmp_path / "bad"), "-q"])
    assert bad.exit_code == 1
    assert bad.output.strip().splitlines() == [
        f"Error: {tiff}: --channel 5 is out of range; this TIFF has 2 channel(s), valid: 0-1"]


def write_multiframe_dicom(path: Path, data: np.ndarray, spacing=(0.7, 0.7)) -> Path:
    pytest.importorskip("pydicom")
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.7.3"   # multi-frame grey
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID, ds.SOPInstanceUID = meta.MediaStorageSOPClassUID, meta.MediaStorageSOPInstanceUID
    ds.SeriesInstanceUID = "1.2.3"
    ds.InstanceNumber = 1
    ds.PixelSpacing = list(spacing)
    ds.NumberOfFrames = len(data)
    ds.Rows, ds.Columns = data.shape[1:]
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
    ds.PixelData = data.astype(np.uint16).tobytes()
    ds.save_as(path, enforce_file_format=True)
    return path


def test_multiframe_dicom_file_is_a_sequence(tmp_path):
    data = frames(4)
    path = write_multiframe_dicom(tmp_path / "cine.dcm", data)
    source = readers.open_sequence(path)
    assert source.kind == "dicom" and len(source) == 4
    assert source.names[3] == "cine.dcm frame 3"
    np.testing.assert_array_equal(source.read(3), data[3])
    assert source.pixel_spacing_mm == pytest.approx(0.7)
    folder = readers.open_sequence(tmp_path)                    # a folder holding only that file
    assert len(folder) == 4


def test_planar_rgb_tiff_is_grey(tmp_path):
    planar = np.zeros((3, 10, 12), np.uint8)
    planar[1] = 100
    tifffile.imwrite(tmp_path / "planar.tif", planar, photometric="rgb", planarconfig="separate")
    source = readers.open_sequence(tmp_path / "planar.tif")
    assert len(source) == 1
    np.testing.assert_allclose(source.read(0), 58.7)


def test_video_frames_are_decoded_one_at_a_time_in_any_order(tmp_path):
    import cv2
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5, (32, 24))
    if not writer.isOpened():
        pytest.skip("no OpenCV video writer on this machine")
    for k in range(6):
        writer.write(np.full((24, 32, 3), 30 * k + 20, np.uint8))
    writer.release()
    capture = cv2.VideoCapture(str(path))
    decoded = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        decoded.append(readers.to_grey(frame))
    source = readers.open_sequence(path)
    assert len(source) == len(decoded) == 6
    for i in (5, 1, 3, 0, 4):                                  # backwards and forwards
        np.testing.assert_array_equal(source.read(i), decoded[i])
    from bemtrack_cli import files
    files.write_video(tmp_path / "out.avi", (np.full((24, 32), 50 * k, np.uint8) for k in range(4)))
    assert len(readers.open_sequence(tmp_path / "out.avi")) == 4
