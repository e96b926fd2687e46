"""Tests for readers, files and draw: frame sources, frame specs, CSV, artifacts, overlays, DICOM."""

from __future__ import annotations

import csv
import errno
import io
import json
import os
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from bemtrack_cli import draw, files, readers
from bemtrack_cli.errors import ArtifactError, BemtrackError, InputError

# Non-square on purpose: catches row/column mix-ups.
H, W = 37, 53

SUNNYBROOK = (Path(__file__).resolve().parents[2] / "shared" / "data" / "sunnybrook"
              / "SC-HF-I-1" / "dicom")
needs_sunnybrook = pytest.mark.skipif(not SUNNYBROOK.is_dir(),
                                      reason="Sunnybrook data not beside the repo")


def gradient(value: int = 0, dtype=np.uint8) -> np.ndarray:
    """A non-square test frame whose pixel (r, c) is r + 2c + value."""
    rows, cols = np.mgrid[0:H, 0:W]
    return (rows + 2 * cols + value).astype(dtype)


# ----------------------------------------------------------------------------- folders

def test_natural_sort_and_labels(tmp_path):
    for k in (10, 2, 1):
        cv2.imwrite(str(tmp_path / f"frame{k}.png"), gradient(k))
    (tmp_path / "notes.txt").write_text("ignored")
    (tmp_path / "FRAME3.PNG").write_bytes(cv2.imencode(".png", gradient(3))[1].tobytes())
    source = readers.open_sequence(tmp_path)
    assert source.kind == "folder"
    assert source.names == ["frame1.png", "frame2.png", "FRAME3.PNG", "frame10.png"]
    assert source.labels == [0, 1, 2, 3]
    assert len(source) == 4
    frame = source.read(3)
    assert frame.shape == (H, W) and frame.dtype == np.float64
    np.testing.assert_array_equal(frame, gradient(10))


def test_natural_key_orders_numbers_numerically():
    names = ["img10.png", "img2.png", "img1.png", "img1a.png"]
    assert sorted(names, key=readers.natural_key) == ["img1.png", "img1a.png", "img2.png", "img10.png"]


def test_colour_converted_with_cv2_weights(tmp_path):
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "colour.png"), bgr)
    grey = readers.read_image(tmp_path / "colour.png")
    assert grey.shape == (H, W)
    expected = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(float)
    assert np.abs(grey - expected).max() <= 0.51  # cv2 rounds to uint8, we keep floats


def test_16bit_png_values_kept(tmp_path):
    image = (gradient(0, np.uint16) * 500).astype(np.uint16)
    assert image.max() > 255
    cv2.imwrite(str(tmp_path / "deep.png"), image)
    frame = readers.open_sequence(tmp_path).read(0)
    np.testing.assert_array_equal(frame, image.astype(float))


def test_single_image_file_is_one_frame(tmp_path):
    cv2.imwrite(str(tmp_path / "one.png"), gradient())
    source = readers.open_sequence(tmp_path / "one.png")
    assert len(source) == 1 and source.names == ["one.png"]


def test_multipage_tiff(tmp_path):
    pages = [gradient(0, np.uint16) * (k + 1) for k in range(3)]
    path = tmp_path / "stack.tif"
    assert cv2.imwritemulti(str(path), pages)
    source = readers.open_sequence(path)
    assert source.kind == "tiff"
    assert len(source) == 3
    assert source.names == ["page 0", "page 1", "page 2"]
    np.testing.assert_array_equal(source.read(2), pages[2].astype(float))


def test_video_via_available_backend(tmp_path):
    path = tmp_path / "clip.avi"
    h, w = H + 1, W + 1  # MJPEG needs even sizes (it crops odd ones)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5, (w, h))
    if not writer.isOpened():
        pytest.skip("no OpenCV video writer on this machine")
    for k in range(4):
        writer.write(np.full((h, w, 3), 40 * k + 20, np.uint8))
    writer.release()
    source = readers.open_sequence(path)
    assert source.kind == "video" and len(source) == 4
    frame = source.read(3)
    assert frame.shape == (h, w)
    assert abs(frame.mean() - 140) < 8  # lossy codec


def test_corrupt_image_names_file(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), gradient())
    (tmp_path / "b.png").write_bytes(b"this is not a png")
    source = readers.open_sequence(tmp_path)
    assert len(source) == 2
    with pytest.raises(InputError, match=r"b\.png: cannot read frame 1 .*--on-bad-frame skip"):
        source.read(1)


def test_empty_folder_and_missing_path(tmp_path):
    (tmp_path / "readme.txt").write_text("no images here")
    with pytest.raises(InputError, match=r"no images found \(looked for \.png"):
        readers.open_sequence(tmp_path)
    with pytest.raises(InputError, match="nowhere"):
        readers.open_sequence(tmp_path / "nowhere")
    with pytest.raises(InputError, match="missing.png: image not found"):
        readers.read_image(tmp_path / "missing.png")


def test_slice_selection_refused_for_images(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), gradient())
    with pytest.raises(InputError, match="only to DICOM"):
        readers.open_sequence(tmp_path, slice_index=0)


# ----------------------------------------------------------------------------- frame specs

LABELS = list(range(20))


@pytest.mark.parametrize("spec, expected", [
    (None, LABELS),
    ("0-7", list(range(8))),
    ("18,19,0-7", [18, 19, 0, 1, 2, 3, 4, 5, 6, 7]),
    (" 18 , 19, 0 - 7 ", [18, 19, 0, 1, 2, 3, 4, 5, 6, 7]),
    ("7-0", list(range(7, -1, -1))),
    ("18-7", list(range(18, 6, -1))),
    ("5", [5]),
])
def test_frame_specs(spec, expected):
    assert readers.parse_frame_spec(spec, LABELS) == expected


def test_frame_spec_maps_labels_to_positions():
    # Labels need not equal positions (e.g. a subset of phases).
    assert readers.parse_frame_spec("12,10", [10, 11, 12]) == [2, 0]


@pytest.mark.parametrize("spec, part", [
    ("0-20", "frame 20"), ("x", "'x'"), ("1,,2", "empty entry"), ("", "empty entry"),
    ("0-3,2", "appears twice"), ("1-2-3", "'1-2-3'"), ("-1", "'-1'"),
])
def test_bad_frame_specs(spec, part):
    with pytest.raises(BemtrackError, match="--frames: ") as info:
        readers.parse_frame_spec(spec, LABELS)
    assert part in str(info.value)
    assert "\n" not in str(info.value)


def test_bad_frame_spec_names_valid_range():
    with pytest.raises(BemtrackError, match="valid frames are 0-19"):
        readers.parse_frame_spec("25", LABELS)


# ----------------------------------------------------------------------------- CSV

def test_csv_writer_header_flush_and_append(tmp_path):
    path = tmp_path / "run" / "poses.csv"
    with files.CsvWriter(path, ["frame", "x", "converged"]) as writer:
        writer.write_rows([(0, 1.5, True)])
        # Read back while still open: the row must already be on disk.
        assert files.read_csv(path) == [{"frame": "0", "x": "1.5", "converged": "true"}]
        writer.write_rows([{"frame": 1, "x": 0.1, "converged": False}])
    with files.CsvWriter(path, ["frame", "x", "converged"], append=True) as writer:
        writer.write_rows([(2, np.float64(1 / 3), np.bool_(True))])
    lines = path.read_text().splitlines()
    assert lines[0] == "frame,x,converged" and lines.count(lines[0]) == 1
    columns = files.read_csv_columns(path, ["frame", "x"])
    np.testing.assert_array_equal(columns["frame"], [0, 1, 2])
    assert columns["x"][2] == 1 / 3  # repr precision round-trips exactly
    assert columns["converged"].dtype == bool


def test_csv_writer_table_rows_are_formatted_as_cell_by_cell(tmp_path):
    """A frame's rows go through the column-wise fast path; the text is fmt's, cell by cell,
    including mixed-type columns, text that needs quoting, missing values and numpy scalars."""
    rng = np.random.default_rng(5)
    xy = rng.normal(0, 300, (50, 2))
    rows = [[7, i, x, y] for i, (x, y) in enumerate(xy)]
    rows += [[np.int64(8), np.int32(1), np.float32(0.1), float("nan")],
             [True, "a,b", None, np.bool_(False)], (9, 2.0, -0.0, 1e-300)]
    path = tmp_path / "t.csv"
    with files.CsvWriter(path, ["a", "b", "c", "d"]) as writer:
        writer.write_rows(rows)
        writer.write_rows([])                        # no rows: nothing written
    expected = io.StringIO()
    csv.writer(expected, lineterminator="\n").writerows([["a", "b", "c", "d"]]
                                                         + [[files.fmt(v) for v in r] for r in rows])
    assert path.read_text() == expected.getvalue()
    assert '"a,b"' in path.read_text() and "np.float64" not in path.read_text()
    with pytest.raises(ValueError, match="row has 3 cells"):
        files.CsvWriter(tmp_path / "u.csv", ["a", "b"]).write_rows([(1, 2), (1, 2, 3)])


class _FsyncSpy:
    """os.fsync that counts its calls (and still syncs)."""

    def __init__(self):
        self.calls, self._fsync = 0, os.fsync

    def __call__(self, fd):
        self.calls += 1
        return self._fsync(fd)


def test_csv_writer_unsynced_rows_wait_for_sync(tmp_path, monkeypatch):
    path = tmp_path / "nodes.csv"
    spy = _FsyncSpy()
    monkeypatch.setattr(os, "fsync", spy)
    writer = files.CsvWriter(path, ["frame", "x"])
    assert spy.calls == 1 and path.read_text() == "frame,x\n"     # the header: synced at once
    writer.write_rows([(0, 1.5), (0, 2.5)], sync=False)
    writer.write_row((1, 3.5), sync=False)
    assert spy.calls == 1 and path.read_text() == "frame,x\n"     # buffered, not even flushed
    writer.flush()
    assert spy.calls == 1 and path.read_text() == "frame,x\n0,1.5\n0,2.5\n1,3.5\n"
    writer.sync()
    assert spy.calls == 2
    writer.sync()                                                   # nothing new: no fsync
    writer.write_rows([], sync=True)
    assert spy.calls == 2
    writer.write_rows([(2, 4.5)])                                   # the default: durable per call
    assert spy.calls == 3 and path.read_text().endswith("2,4.5\n")
    writer.close()
    assert spy.calls == 3


def test_sync_all_flushes_every_writer_then_fsyncs_each_once(tmp_path, monkeypatch):
    writers = [files.CsvWriter(tmp_path / f"{name}.csv", ["frame"]) for name in ("a", "b", "c")]
    for k, writer in enumerate(writers[:2]):
        writer.write_row((k,), sync=False)
    spy = _FsyncSpy()
    monkeypatch.setattr(os, "fsync", spy)
    files.sync_all(writers)
    assert spy.calls == 2                                           # c had nothing to sync
    assert [(tmp_path / f"{n}.csv").read_text() for n in "abc"] == ["frame\n0\n", "frame\n1\n", "frame\n"]
    for writer in writers:
        writer.close()


def test_a_failing_sync_names_the_file_and_is_retried(tmp_path, monkeypatch):
    writer = files.CsvWriter(tmp_path / "poses.csv", ["frame"])
    writer.write_row((0,), sync=False)

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(BemtrackError, match=r"poses\.csv: cannot write CSV \(the disk is full"):
        files.sync_all([writer])
    monkeypatch.undo()
    spy = _FsyncSpy()
    monkeypatch.setattr(os, "fsync", spy)
    writer.sync()                                                   # still owed: synced now
    assert spy.calls == 1
    writer.close()


def test_sync_all_reports_the_failing_file_after_syncing_the_others(tmp_path, monkeypatch):
    writers = [files.CsvWriter(tmp_path / f"{name}.csv", ["frame"]) for name in ("a", "b", "c")]
    for writer in writers:
        writer.write_row((1,), sync=False)
    failing_inode = os.stat(tmp_path / "b.csv").st_ino
    real_fsync, synced = os.fsync, []

    def fsync(fd):
        if os.fstat(fd).st_ino == failing_inode:
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        real_fsync(fd)
        synced.append(os.fstat(fd).st_ino)
    monkeypatch.setattr(os, "fsync", fsync)
    with pytest.raises(BemtrackError, match=r"b\.csv: cannot write CSV"):
        files.sync_all(writers)
    assert sorted(synced) == sorted(os.stat(tmp_path / f"{n}.csv").st_ino for n in "ac")
    assert [w.unsynced for w in writers] == [False, True, False]
    monkeypatch.undo()
    for writer in writers:
        writer.close()


def test_csv_writer_append_to_new_file_writes_header(tmp_path):
    path = tmp_path / "new.csv"
    with files.CsvWriter(path, ["a"], append=True) as writer:
        writer.write_rows([(1,)])
    assert path.read_text() == "a\n1\n"


def test_csv_append_refuses_other_columns(tmp_path):
    path = tmp_path / "t.csv"
    files.CsvWriter(path, ["a", "b"]).close()
    with pytest.raises(BemtrackError, match="cannot append"):
        files.CsvWriter(path, ["a", "c"], append=True)


def test_read_csv_columns_names_missing(tmp_path):
    path = tmp_path / "contour.csv"
    path.write_text("frame,point,x\n0,0,1.0\n")
    with pytest.raises(InputError, match=r"contour\.csv: missing column\(s\) y"):
        files.read_csv_columns(path, ["frame", "x", "y"])
    with pytest.raises(InputError, match="not found"):
        files.read_csv(tmp_path / "absent.csv")


def test_fmt():
    assert files.fmt(0.1) == "0.1"
    assert files.fmt(np.float32(0.5)) == "0.5"
    assert files.fmt(3) == "3" and files.fmt(np.int64(3)) == "3"
    assert files.fmt(False) == "false" and files.fmt(None) == ""
    assert files.fmt(float("nan")) == "nan"


# ----------------------------------------------------------------------------- artifacts

RERUN = "bemtrack precompute --config c.yaml"


def save_model(path, digest="abc", kind="model", format_version=1):
    arrays = {"A": np.arange(12.0).reshape(3, 4), "elements": np.array([[0, 1, 2]])}
    files.save_artifact(path, arrays, {"kind": kind, "digest": digest, "note": "hi"},
                     format_version=format_version)
    return arrays


def test_artifact_round_trip(tmp_path):
    path = tmp_path / "model.npz"
    arrays = save_model(path)
    loaded, meta = files.load_artifact(path, "model", digest="abc", rerun=RERUN)
    assert set(loaded) == {"A", "elements"}
    np.testing.assert_array_equal(loaded["A"], arrays["A"])
    assert meta["kind"] == "model" and meta["format_version"] == 1 and meta["note"] == "hi"
    assert meta["package_version"]
    # No temporary file left beside it.
    assert [p.name for p in tmp_path.iterdir()] == ["model.npz"]


def test_artifact_missing(tmp_path):
    with pytest.raises(ArtifactError, match=r"not found; create it with `bemtrack precompute"):
        files.load_artifact(tmp_path / "model.npz", "model", rerun=RERUN)


def test_artifact_stale_digest(tmp_path):
    path = tmp_path / "model.npz"
    save_model(path, digest="old")
    with pytest.raises(ArtifactError, match=r"stale: made from a different config .*re-run `"):
        files.load_artifact(path, "model", digest="new", rerun=RERUN)
    files.load_artifact(path, "model", rerun=RERUN)  # no digest given: not checked


def test_artifact_wrong_kind(tmp_path):
    path = tmp_path / "clf.npz"
    save_model(path, kind="classifier")
    with pytest.raises(ArtifactError, match="is a 'classifier' artifact, expected 'model'"):
        files.load_artifact(path, "model", rerun=RERUN)


def test_artifact_wrong_format_version(tmp_path):
    path = tmp_path / "model.npz"
    save_model(path, format_version=1)
    with pytest.raises(ArtifactError, match=r"incompatible bemtrack \(format 1, need 2"):
        files.load_artifact(path, "model", rerun=RERUN, format_version=2)


@pytest.mark.parametrize("content", [b"", b"garbage bytes", b"PK\x03\x04 truncated zip"])
def test_artifact_corrupt(tmp_path, content):
    path = tmp_path / "model.npz"
    path.write_bytes(content)
    with pytest.raises(ArtifactError, match="not a bemtrack artifact .*re-create it with `"):
        files.load_artifact(path, "model", rerun=RERUN)


def test_artifact_foreign_npz_without_meta(tmp_path):
    path = tmp_path / "model.npz"
    np.savez(path, A=np.ones(3))
    with pytest.raises(ArtifactError, match="not a bemtrack artifact"):
        files.load_artifact(path, "model", rerun=RERUN)


def test_artifact_pickled_object_array_refused(tmp_path, monkeypatch):
    path = tmp_path / "model.npz"
    meta = json.dumps({"kind": "model", "format_version": 1, "package_version": "0",
                       "digest": "abc"})
    np.savez(path, __meta__=np.array(meta), evil=np.array([{"x": 1}], dtype=object))
    # If anything unpickled, this would trip.
    monkeypatch.setattr(pickle, "loads", lambda *a, **k: pytest.fail("unpickled"))
    with pytest.raises(ArtifactError, match="pickled"):
        files.load_artifact(path, "model", rerun=RERUN)
    plain_pickle = tmp_path / "p.npz"
    plain_pickle.write_bytes(pickle.dumps({"kind": "model"}))
    with pytest.raises(ArtifactError, match="not a bemtrack artifact"):
        files.load_artifact(plain_pickle, "model", rerun=RERUN)


def test_save_artifact_refuses_object_arrays(tmp_path):
    with pytest.raises(ValueError, match="object"):
        files.save_artifact(tmp_path / "x.npz", {"a": np.array([None], dtype=object)},
                         {"kind": "model", "digest": "d"})


def test_failed_save_keeps_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "model.npz"
    save_model(path, digest="first")

    def crash(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(np, "savez", crash)
    with pytest.raises(RuntimeError):
        save_model(path, digest="second")
    monkeypatch.undo()
    _, meta = files.load_artifact(path, "model", rerun=RERUN)
    assert meta["digest"] == "first"
    assert [p.name for p in tmp_path.iterdir()] == ["model.npz"]


def test_json_round_trip(tmp_path):
    path = tmp_path / "run.json"
    files.write_json(path, {"n": np.int64(3), "x": np.float32(0.5), "a": np.arange(2), "p": path})
    assert files.read_json(path) == {"n": 3, "x": 0.5, "a": [0, 1], "p": str(path)}
    assert [p.name for p in tmp_path.iterdir()] == ["run.json"]
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match=r"bad\.json: not valid JSON"):
        files.read_json(tmp_path / "bad.json")
    assert files.json_digest({"a": 1, "b": 2}) == files.json_digest({"b": 2, "a": 1})


# ----------------------------------------------------------------------------- overlays

def test_overlay_draws_contour(tmp_path):
    frame = np.full((H, W), 1000.0)  # float, constant: normalisation must not blow up
    contour = np.array([[10.0, 12.0], [40.0, 12.0], [40.0, 30.0], [10.0, 30.0]])
    plain = draw.render_overlay(frame)
    drawn = draw.render_overlay(frame, contour_xy=contour, label="f0")
    assert drawn.shape == (H, W, 3) and drawn.dtype == np.uint8
    # The bottom edge of the contour (row 30, columns 10..40) is coloured green.
    row = drawn[30, 15:35].astype(int)
    assert (row[:, 1] - row[:, 0] > 100).all()
    assert (drawn != plain).any(axis=2)[20, 25] == np.False_  # interior untouched
    files.write_png(tmp_path / "overlays" / "0.png", drawn)
    assert readers.read_image(tmp_path / "overlays" / "0.png").shape == (H, W)


def test_overlay_all_layers_and_scale():
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 4000, size=(H, W)).astype(np.uint16)
    nodes = np.array([[10.0, 10.0], [20.0, 10.0], [np.nan, np.nan]])
    out = draw.render_overlay(frame, contour_xy=nodes[:2], nodes_xy=nodes,
                            element_ends=[True, False, True], fiducials_xy=[[30, 20]],
                            truth_xy=[[31, 21]], arrows_from=[[25, 25]], arrows_vec=[[5, 0]],
                            edges_xy=[[2, 3]], rejected_xy=[[4, 5]], lost=True, scale=3)
    assert out.shape == (3 * H, 3 * W, 3) and out.dtype == np.uint8
    # Edge pixel (x=2, y=3) becomes a 3x3 block of the edge colour.
    assert tuple(out[3 * 3 + 1, 3 * 2 + 1]) == draw.COLOURS["edge"]
    # LOST tag in the top-right corner is red.
    assert tuple(out[1, 3 * W - 2]) == draw.COLOURS["lost"]


def test_mesh_preview():
    angle = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    contour = np.c_[100 + 40 * np.cos(angle), 50 + 20 * np.sin(angle)]
    nodes = contour[::2]
    image = draw.mesh_preview(contour, nodes, np.arange(8) % 2 == 0, nodes,
                            nodes - [100, 50], size=(200, 120))
    assert image.shape == (120, 200, 3) and image.dtype == np.uint8
    assert (image < 250).any() and (image[0, 0] == 255).all()


def test_write_video_gif(tmp_path):
    frames = [draw.render_overlay(gradient(k)) for k in range(3)]
    files.write_video(tmp_path / "run.gif", frames, fps=5)
    assert (tmp_path / "run.gif").stat().st_size > 0


# ----------------------------------------------------------------------------- DICOM (real)

@needs_sunnybrook
def test_sunnybrook_slices():
    slices = readers.dicom_slices(SUNNYBROOK)
    assert len(slices) == 12
    assert all(s.n_frames == 20 for s in slices)
    assert slices[0].location == pytest.approx(-16.634)
    assert slices[5].instance_numbers == tuple(range(101, 121))


@needs_sunnybrook
def test_sunnybrook_slice_5_in_trigger_time_order():
    source = readers.open_sequence(SUNNYBROOK, slice_index=5)
    assert source.kind == "dicom"
    assert source.names == [f"{n}.dcm" for n in range(101, 121)]
    assert source.labels == list(range(20))
    assert source.pixel_spacing_mm == pytest.approx(1.367188)
    frame = source.read(7)  # ES, image 108
    assert frame.shape == (256, 256) and frame.dtype == np.float64 and frame.max() > 255


@needs_sunnybrook
def test_sunnybrook_slice_location_picks_nearest():
    assert readers.open_sequence(SUNNYBROOK, slice_location=-49.0).slice_info.index == 5
    assert readers.open_sequence(SUNNYBROOK, slice_location=-1000).slice_info.index == 11


@needs_sunnybrook
def test_sunnybrook_needs_a_slice():
    with pytest.raises(InputError, match="12 slices; pass --slice K or --slice-location MM") as e:
        readers.open_sequence(SUNNYBROOK)
    assert "slice 5: -50.23 mm, 20 frames" in str(e.value)
    with pytest.raises(InputError, match="valid: 0-11"):
        readers.open_sequence(SUNNYBROOK, slice_index=12)


# ----------------------------------------------------------------------------- DICOM (synthetic)

def write_dicom(path, *, series_uid="1.2.3.4", instance=1, location=0.0, trigger=0.0,
                pixels=True, slope=None, intercept=None, spacing=(0.5, 0.5)):
    pytest.importorskip("pydicom")
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.4"  # MR Image Storage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = meta.MediaStorageSOPClassUID
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.SeriesInstanceUID = series_uid
    ds.InstanceNumber = instance
    ds.SliceLocation = location
    ds.TriggerTime = trigger
    ds.PixelSpacing = list(spacing)
    if slope is not None:
        ds.RescaleSlope, ds.RescaleIntercept = slope, intercept
    if pixels:
        data = gradient(instance, np.int16)
        ds.Rows, ds.Columns = data.shape
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
        ds.PixelData = data.tobytes()
    ds.save_as(path, enforce_file_format=True)
    return path


def test_dicom_two_series_refused(tmp_path):
    write_dicom(tmp_path / "a.dcm", series_uid="1.2.3.1")
    write_dicom(tmp_path / "b.dcm", series_uid="1.2.3.2", instance=2)
    write_dicom(tmp_path / "c.dcm", series_uid="1.2.3.2", instance=3)
    with pytest.raises(InputError, match=r"2 DICOM series .*1\.2\.3\.2 .*: 2 files.*own folder"):
        readers.open_sequence(tmp_path)


def test_dicom_without_pixels_names_file(tmp_path):
    write_dicom(tmp_path / "1.dcm", instance=1, trigger=0)
    write_dicom(tmp_path / "2.dcm", instance=2, trigger=10, pixels=False)
    source = readers.open_sequence(tmp_path)
    assert source.read(0).shape == (H, W)
    with pytest.raises(InputError, match=r"2\.dcm: DICOM file has no pixel data"):
        source.read(1)


def test_dicom_order_rescale_and_magic_detection(tmp_path):
    # No .dcm suffix: found by the DICM marker.  Trigger times reverse the instance order.
    write_dicom(tmp_path / "IM1", instance=1, trigger=50, slope=2.0, intercept=-10.0)
    write_dicom(tmp_path / "IM2", instance=2, trigger=5, slope=2.0, intercept=-10.0,
                spacing=(0.5, 0.7))
    source = readers.open_sequence(tmp_path)
    assert source.kind == "dicom" and source.names == ["IM2", "IM1"]
    np.testing.assert_array_equal(source.read(1), gradient(1, np.int16) * 2.0 - 10.0)
    # Spacing comes from the first frame in order (IM2: not square → mean).
    assert source.pixel_spacing_mm == pytest.approx(0.6)


def test_dicom_without_pydicom_says_what_to_install(tmp_path, monkeypatch):
    write_dicom(tmp_path / "1.dcm")
    monkeypatch.setitem(__import__("sys").modules, "pydicom", None)  # import now fails
    with pytest.raises(InputError, match=r"pip install 'bemtrack\[dicom\]'"):
        readers.open_sequence(tmp_path)


def test_artifact_with_changed_numbers_is_refused(tmp_path):
    path = tmp_path / "model.npz"
    save_model(path)
    arrays = dict(np.load(path, allow_pickle=False))
    np.savez(path, **{**arrays, "A": arrays["A"] + 1e-12})       # finite, plausible, wrong
    with pytest.raises(ArtifactError, match=r"changed after bemtrack wrote it .*re-run `bemtrack precompute"):
        files.load_artifact(path, "model", rerun=RERUN)
    np.savez(path, **{**arrays, "extra": np.zeros(2)})              # an array added
    with pytest.raises(ArtifactError, match="checksum mismatch"):
        files.load_artifact(path, "model", rerun=RERUN)
