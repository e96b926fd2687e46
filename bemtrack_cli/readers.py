"""Frame input: image folders, multi-page TIFF, video and DICOM cine as lazy frame sources, and
frame-spec parsing.

Conventions (docs/architecture.md): images are ``frame[row, col]`` 2-D float64 grey; points are
``(n, 2)`` float64 ``(x, y)`` pixel coordinates with ``(0, 0)`` at the centre of the top-left
pixel (x = column, y = row). Every error a user can cause raises a :mod:`bemtrack_cli.errors`
exception with one line naming the file (or frame) and what to do about it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import re
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .errors import BadFrameError, BemtrackError, InputError

log = logging.getLogger(__name__)


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


TIFF_SUFFIXES = (".tif", ".tiff")


VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv")


DICOM_SUFFIXES = (".dcm",)


# cv2's BGR2GRAY weights (ITU-R BT.601), applied in float so 16-bit colour is not rounded.
_GREY_WEIGHTS_BGR = np.array([0.114, 0.587, 0.299])


def natural_key(name: str) -> list:
    """Sort key so that ``frame2`` sorts before ``frame10`` (case-insensitive)."""
    # re.split with a capturing group alternates text, number, text, ...: positions line up.
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", name)]


def to_grey(image: np.ndarray, *, channel_order: str = "bgr") -> np.ndarray:
    """Return ``image`` as 2-D float64 grey without rescaling its values.

    Colour uses cv2's BGR2GRAY weights; an alpha channel is dropped; ``channel_order='rgb'``
    for arrays from imageio/pydicom.
    """
    arr = np.asarray(image)
    if arr.ndim == 2:
        return arr.astype(np.float64, copy=False)
    if arr.ndim != 3:
        raise ValueError(f"expected a 2-D or 3-D image array, got shape {arr.shape}")
    channels = arr.shape[2]
    if channels == 1 or channels == 2:  # grey, grey + alpha
        return arr[:, :, 0].astype(np.float64)
    colour = arr[:, :, :3].astype(np.float64)
    weights = _GREY_WEIGHTS_BGR if channel_order == "bgr" else _GREY_WEIGHTS_BGR[::-1]
    return colour @ weights


def _decode_image_file(path: Path) -> np.ndarray | None:
    """Decode the first image in ``path`` with its own bit depth, or None if undecodable."""
    try:
        # imdecode on the bytes instead of imread: works for any path encoding on every OS.
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError:
        return None
    if data.size == 0:
        return None
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None and path.suffix.lower() in TIFF_SUFFIXES:
        try:  # TIFF variants OpenCV cannot decode (exotic compressions, float, OME): tifffile
            import tifffile
            return np.asarray(tifffile.imread(path, key=0))
        except Exception:  # noqa: BLE001 - any decoder failure means "not readable"
            return None
    return image


def _decoded(path: Path, what: str) -> np.ndarray:
    """The stored pixels of an image file; InputError naming it when missing or undecodable."""
    if not path.is_file():
        raise InputError(f"{path}: {what} not found")
    image = _decode_image_file(path)
    if image is None:
        raise InputError(f"{path}: cannot read {what} (not an image or corrupt)")
    return image


def read_image(path: str | Path) -> np.ndarray:
    """Read one image file as 2-D float64 grey (16-bit values kept, not rescaled)."""
    return to_grey(_decoded(Path(path), "image"))


def read_mask(path: str | Path) -> np.ndarray:
    """Read a mask or label image as a 2-D integer array of its stored values (not rescaled).

    Colour masks count a pixel as object where any colour channel is non-zero (label 1); an
    alpha channel is ignored. InputError naming the file when it is missing or undecodable.
    """
    path = Path(path)
    image = np.asarray(_decoded(path, "mask image"))
    if image.ndim == 3:
        colour = image[:, :, :3] if image.shape[2] >= 3 else image[:, :, :1]
        return (colour != 0).any(axis=2).astype(np.int64)
    if image.dtype.kind == "f":
        if not np.isfinite(image).all() or not np.array_equal(image, np.round(image)):
            raise InputError(f"{path}: a float mask must hold whole numbers (0 = background, "
                             f"labels 1, 2, ...)")
    return image.astype(np.int64)


@dataclass(frozen=True)
class SliceInfo:
    """One slice location of a DICOM series: frames ordered by TriggerTime."""

    index: int                      # numbered in the order of each slice's first InstanceNumber
    location: float | None          # SliceLocation in mm (None when the files have none)
    n_frames: int
    instance_numbers: tuple[int, ...]
    files: tuple[str, ...] = ()     # full paths, same order as instance_numbers
    trigger_times: tuple[float | None, ...] = ()   # ms (TriggerTime), None where a file has none


@dataclass
class FrameSource:
    """A sequence of 2-D float64 grey frames, opened by :func:`open_sequence`.

    ``names[i]`` says where frame ``i`` came from (file name, ``'page 3'``, ``'frame 3'``);
    ``labels[i]`` is the frame index written to outputs (position in the folder, page or
    video frame number, or the cardiac phase for DICOM).  ``read(i)`` takes a position.
    """

    path: Path
    kind: str                                   # 'folder' | 'tiff' | 'video' | 'dicom'
    names: list[str]
    labels: list[int]
    _reader: Callable[[int], np.ndarray] = field(repr=False)
    pixel_spacing_mm: float | None = None
    slice_info: SliceInfo | None = None         # DICOM only: the selected slice
    total_frames: int | None = None             # a subset's whole sequence length
    tiff_layout: TiffLayout | None = None       # TIFF only: axes, frame axis, channels
    channel: int | None = None                  # TIFF only: the channel read (multi-channel files)

    def __len__(self) -> int:
        return len(self.names)

    def __iter__(self) -> Iterator[np.ndarray]:
        return (self.read(i) for i in range(len(self)))

    def read(self, i: int) -> np.ndarray:
        """Frame at position ``i`` as 2-D float64 grey; InputError if it cannot be decoded."""
        if not 0 <= i < len(self):
            raise InputError(f"{self.path}: no frame at position {i} "
                             f"(the sequence has {len(self)} frames, 0-{len(self) - 1})")
        image = self._reader(i)
        check_frame_size(image.shape, self.names[i])
        if image.ndim != 2:
            image = to_grey(image)
        return image

    def subset(self, positions: Sequence[int]) -> FrameSource:
        """The frames at these positions, in this order (e.g. from :func:`parse_frame_spec`);
        ``describe()`` still reports the whole sequence's frame count."""
        positions = [int(p) for p in positions]
        for p in positions:
            if not 0 <= p < len(self):
                raise InputError(f"{self.path}: no frame at position {p} "
                                 f"(the sequence has {len(self)} frames, 0-{len(self) - 1})")
        return dataclasses.replace(self, names=[self.names[p] for p in positions],
                                   labels=[self.labels[p] for p in positions],
                                   _reader=lambda i, read=self._reader: read(positions[i]),
                                   total_frames=self.total_frames or len(self))

    def describe(self) -> dict[str, Any]:
        """JSON-ready summary for run.json."""
        info: dict[str, Any] = {"path": str(self.path), "kind": self.kind,
                                "n_frames": self.total_frames or len(self),
                                "pixel_spacing_mm": self.pixel_spacing_mm}
        if self.slice_info is not None:
            info["slice_index"] = self.slice_info.index
            info["slice_location_mm"] = self.slice_info.location
        if self.tiff_layout is not None:
            info["tiff_axes"] = self.tiff_layout.axes
            info["channels"] = self.tiff_layout.n_channels
            info["channel"] = self.channel
        return info


#: Largest frame tracked, pixels (10 000 x 10 000).
MAX_FRAME_PIXELS = 100_000_000
#: Peak memory of tracking one frame per pixel, bytes: 22 measured on a 4000x4000 frame (467 MB
#: peak RSS, 110 MB of it the interpreter), ~40 with flow or the NN classifier on.
WORKING_BYTES_PER_PIXEL = 40


def available_memory() -> int | None:
    """Bytes of memory available to this process now (Linux MemAvailable), or None if unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_frame_size(shape: tuple, name: str) -> None:
    """Refuse, before tracking allocates its working set, a frame larger than
    :data:`MAX_FRAME_PIXELS` or one whose working set (:data:`WORKING_BYTES_PER_PIXEL` per
    pixel) exceeds the memory available now; a BadFrameError naming the frame and its size."""
    rows, cols = int(shape[0]), int(shape[1])
    pixels = rows * cols
    if pixels > MAX_FRAME_PIXELS:
        raise BadFrameError(f"{name}: a {cols}x{rows} px frame ({pixels / 1e6:.0f} Mpx) is larger "
                            f"than the {MAX_FRAME_PIXELS / 1e6:.0f} Mpx bemtrack tracks",
                            "crop or downsample the sequence (and scale the template with init.scale)")
    needed, free = pixels * WORKING_BYTES_PER_PIXEL, available_memory()
    if free is not None and needed > 0.8 * free:
        raise BadFrameError(f"{name}: tracking a {cols}x{rows} px frame needs about "
                            f"{needed / 2**30:.1f} GB, {free / 2**30:.1f} GB of memory is available",
                            "crop or downsample the sequence, or free memory")


def source_from_arrays(frames: Iterable) -> FrameSource:
    """A FrameSource over in-memory frames: 2-D (or colour) arrays, labelled 0, 1, ..., or
    ``(label, array)`` pairs."""
    items = list(frames)
    if items and isinstance(items[0], tuple) and len(items[0]) == 2:
        labels, images = [int(label) for label, _ in items], [image for _, image in items]
    else:
        labels, images = list(range(len(items))), items
    for label, image in zip(labels, images):
        if np.ndim(image) not in (2, 3):
            raise InputError(f"frame {label}: expected a 2-D grey or 3-D colour array, got "
                             f"{np.ndim(image)} dimensions")
    return FrameSource(Path("<arrays>"), "arrays", [f"array {label}" for label in labels], labels,
                       lambda i: np.asarray(images[i], dtype=np.float64))


def _bad_frame(file: Path | str, i: int, detail: str = "not an image or corrupt") -> BadFrameError:
    return BadFrameError(f"{file}: cannot read frame {i} ({detail})")


def open_sequence(path: str | Path, *, slice_index: int | None = None,
                  slice_location: float | None = None, channel: int | None = None) -> FrameSource:
    """Open a folder of images, a multi-page TIFF, a video file or a DICOM folder.

    ``slice_index`` / ``slice_location`` (mm, nearest wins) pick one slice of a multi-slice
    DICOM series; they are refused for other inputs. ``channel`` picks one channel of a
    multi-channel TIFF (ImageJ hyperstack, OME-TIFF); it is refused for other inputs.  Frames
    are read lazily by ``read(i)`` (videos are decoded frame by frame, see ``_VideoFrames``).
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if slice_index is not None and slice_location is not None:
        raise InputError(f"{path}: pass either --slice or --slice-location, not both")
    if channel is not None and not (path.is_file() and path.suffix.lower() in TIFF_SUFFIXES):
        raise InputError(f"{path}: --channel applies only to TIFF input (ImageJ hyperstacks, "
                         f"OME-TIFF); leave it out for this input")
    if path.is_dir():
        images, dicoms = _scan_folder(path)
        if images and dicoms:
            raise InputError(f"{path}: holds both images ({len(images)}) and DICOM files "
                             f"({len(dicoms)}); put them in separate folders")
        if dicoms:
            return _open_dicom(path, dicoms, slice_index, slice_location)
        _refuse_slice_selection(path, slice_index, slice_location)
        if not images:
            raise InputError(f"{path}: no images found (looked for "
                             f"{', '.join(IMAGE_SUFFIXES)}, and DICOM files)")
        return _open_folder(path, images)
    suffix = path.suffix.lower()
    if suffix in DICOM_SUFFIXES or (suffix not in IMAGE_SUFFIXES + VIDEO_SUFFIXES
                                    and _has_dicom_magic(path)):
        return _open_dicom(path, [path], slice_index, slice_location)
    _refuse_slice_selection(path, slice_index, slice_location)
    if suffix in TIFF_SUFFIXES:
        return _open_tiff(path, channel)
    if suffix in VIDEO_SUFFIXES:
        return _open_video(path)
    if suffix in IMAGE_SUFFIXES:
        # A single image is a one-frame sequence (handy for train-classifier and previews).
        return _open_folder(path.parent, [path], display_path=path)
    raise InputError(f"{path}: unsupported input (expected a folder of images, a multi-page "
                     f"TIFF, a video {'/'.join(VIDEO_SUFFIXES)} or a DICOM folder)")


def _refuse_slice_selection(path: Path, slice_index, slice_location) -> None:
    if slice_index is not None or slice_location is not None:
        raise InputError(f"{path}: --slice/--slice-location apply only to DICOM input")


def _file_head(path: Path, size: int) -> bytes:
    """The first ``size`` bytes of ``path`` (fewer if it is shorter; b"" if it cannot be read)."""
    try:
        with open(path, "rb") as fh:
            return fh.read(size)
    except OSError:
        return b""


def _has_dicom_magic(path: Path) -> bool:
    return _file_head(path, 132)[128:] == b"DICM"


def _scan_folder(folder: Path) -> tuple[list[Path], list[Path]]:
    """Image files and DICOM files in ``folder`` (not recursive), each naturally sorted."""
    images, dicoms = [], []
    for entry in folder.iterdir():
        if not entry.is_file() or entry.name.startswith("."):
            continue
        suffix = entry.suffix.lower()
        if suffix in IMAGE_SUFFIXES:
            images.append(entry)
        elif suffix in DICOM_SUFFIXES or (suffix not in VIDEO_SUFFIXES and _has_dicom_magic(entry)):
            dicoms.append(entry)
    by_name = lambda p: natural_key(p.name)  # noqa: E731
    return sorted(images, key=by_name), sorted(dicoms, key=by_name)


def _open_folder(folder: Path, files: list[Path], display_path: Path | None = None) -> FrameSource:
    def read_file(i: int) -> np.ndarray:
        image = _decode_image_file(files[i])
        if image is None:
            raise _bad_frame(files[i], i)
        return to_grey(image)

    return FrameSource(path=display_path or folder, kind="folder", names=[f.name for f in files],
                       labels=list(range(len(files))), _reader=read_file)


# tifffile axis letters: frames run along T (time), else Z (a focus or depth series), else the
# generic page axes I / Q; C is the channel; S holds RGB samples; Y, X the plane.
_TIFF_FRAME_AXES = ("T", "Z", "I", "Q")
_TIFF_UNIT_MM = {"mm": 1.0, "millimeter": 1.0, "um": 1e-3, "\u00b5m": 1e-3, "\u03bcm": 1e-3,
                 "micron": 1e-3, "microns": 1e-3, "micrometer": 1e-3, "nm": 1e-6,
                 "nanometer": 1e-6, "cm": 10.0, "centimeter": 10.0, "m": 1e3, "meter": 1e3}


@dataclass(frozen=True)
class TiffLayout:
    """How the planes of a TIFF series map to frames: its axes, which one the frames run along,
    and the channel count (``C``; 1 when the file has no channel axis)."""

    axes: str
    shape: tuple[int, ...]
    dtype: str
    frame_axis: str | None
    n_frames: int
    n_channels: int


def _tiff_layout(path: Path, series) -> TiffLayout:
    axes, shape = series.axes.upper(), tuple(series.shape)
    sizes = dict(zip(axes, shape))
    frame_axes = [a for a in _TIFF_FRAME_AXES if sizes.get(a, 1) > 1]
    if len(frame_axes) > 1:
        listing = ", ".join(f"{a}={sizes[a]}" for a in frame_axes)
        raise InputError(f"{path}: has more than one stack axis ({listing}, axes {axes}); save "
                         f"one time series (e.g. in Fiji: Image > Hyperstacks > Reduce Dimensionality)")
    extra = [a for a in axes if a not in "YXSC" and a not in _TIFF_FRAME_AXES and sizes[a] > 1]
    if extra:
        raise InputError(f"{path}: has axes {axes} ({', '.join(f'{a}={sizes[a]}' for a in extra)} "
                         f"not supported); save a T(C)YX time series")
    frame_axis = frame_axes[0] if frame_axes else None
    return TiffLayout(axes=axes, shape=shape, dtype=str(series.dtype), frame_axis=frame_axis,
                      n_frames=sizes[frame_axis] if frame_axis else 1,
                      n_channels=sizes.get("C", 1))


def _check_channel(path: Path, layout: TiffLayout, channel: int | None) -> int:
    if channel is None:
        if layout.n_channels > 1:
            raise InputError(f"{path}: has {layout.n_channels} channels (axes {layout.axes}); pass "
                             f"--channel K to pick one (0-{layout.n_channels - 1})")
        return 0
    if not 0 <= channel < layout.n_channels:
        valid = f"valid: 0-{layout.n_channels - 1}" if layout.n_channels > 1 else "valid: 0"
        raise InputError(f"{path}: --channel {channel} is out of range; this TIFF has "
                         f"{layout.n_channels} channel(s), {valid}")
    return channel


@dataclass(frozen=True)
class _TiffDamage:
    """What the TIFF's own structure says is missing: pages whose image data runs past the end
    of the file, and the last page after which the page chain points past the end."""

    file_size: int = 0
    bad_pages: frozenset = frozenset()
    truncated_after: int | None = None

    def reason(self, page: int) -> str:
        if page in self.bad_pages:
            return f"page {page}'s image data runs past the end of the file ({self.file_size} bytes): truncated"
        return f"the file ends before page {page} (truncated after page {self.truncated_after})"


_TIFF_DATA_TAGS = {273: 279, 324: 325}     # StripOffsets -> StripByteCounts, TileOffsets -> TileByteCounts


def _tiff_damage(path: Path, max_pages: int = 100_000) -> _TiffDamage:
    """Walk a classic TIFF's page (IFD) chain and each page's strip/tile table, and report data or
    pages beyond the end of the file (a cut download or copy); decoders silently return the
    pages before the cut. BigTIFF and unreadable headers report no damage (the decoders judge)."""
    import struct
    try:
        data = path.read_bytes()
    except OSError:
        return _TiffDamage()
    size = len(data)
    if data[:4] not in (b"II*\0", b"MM\0*"):
        return _TiffDamage(size)
    order = "<" if data[:2] == b"II" else ">"
    type_sizes = {3: 2, 4: 4, 16: 8}
    offset, page, bad = struct.unpack_from(order + "I", data, 4)[0], 0, set()

    def values(kind: int, count: int, field: int, entry_pos: int) -> list[int] | None:
        if kind not in type_sizes or kind == 16:
            return None
        width = type_sizes[kind]
        start = field if count * width > 4 else None
        fmt = order + ("H" if width == 2 else "I") * count
        if start is None:
            return list(struct.unpack_from(fmt, data[entry_pos + 8: entry_pos + 12].ljust(4, b"\0")))
        if start + count * width > size:
            return [size + 1]            # the table itself is past the end
        return list(struct.unpack_from(fmt, data, start))

    while offset and page < max_pages:
        if offset + 2 > size:
            return _TiffDamage(size, frozenset(bad), page - 1)
        n_entries = struct.unpack_from(order + "H", data, offset)[0]
        if offset + 2 + 12 * n_entries + 4 > size:
            return _TiffDamage(size, frozenset(bad), page - 1)
        tags = {}
        for k in range(n_entries):
            entry_pos = offset + 2 + 12 * k
            tag, kind, count, field = struct.unpack_from(order + "HHII", data, entry_pos)
            if tag in _TIFF_DATA_TAGS or tag in _TIFF_DATA_TAGS.values():
                tags[tag] = values(kind, count, field, entry_pos)
        for offsets_tag, counts_tag in _TIFF_DATA_TAGS.items():
            starts, lengths = tags.get(offsets_tag), tags.get(counts_tag)
            if starts and lengths and len(starts) == len(lengths):
                if max(a + b for a, b in zip(starts, lengths)) > size:
                    bad.add(page)
            elif starts and max(starts) > size:
                bad.add(page)
        offset = struct.unpack_from(order + "I", data, offset + 2 + 12 * n_entries)[0]
        page += 1
    return _TiffDamage(size, frozenset(bad), None)


def _plane_index(layout: TiffLayout, frame: int, channel: int) -> tuple:
    """Index into the series array (all axes) of one frame of one channel (Y, X, S kept)."""
    index = []
    for axis in layout.axes:
        if axis == layout.frame_axis:
            index.append(frame)
        elif axis == "C":
            index.append(channel)
        elif axis in "YXS":
            index.append(slice(None))
        else:
            index.append(0)
    return tuple(index)


def _cv2_page(path: Path, page: int | None) -> np.ndarray | None:
    """One TIFF page decoded by OpenCV (it has LZW and JPEG built in, tifffile needs imagecodecs)."""
    if page is None:
        return None
    ok, pages = cv2.imreadmulti(str(path), start=page, count=1, flags=cv2.IMREAD_UNCHANGED)
    return pages[0] if ok and pages else None


def tiff_pixel_size_mm(tif) -> float | None:
    """Pixel size in mm from OME metadata (PhysicalSizeX), ImageJ's unit + XResolution, or the
    TIFF resolution tags (inch / cm); None when the file does not say."""
    ome = tif.ome_metadata
    if ome:
        match = re.search(r'PhysicalSizeX="([0-9.eE+-]+)"', ome)
        unit = re.search(r'PhysicalSizeXUnit="([^"]+)"', ome)
        if match:
            scale = _TIFF_UNIT_MM.get((unit.group(1) if unit else "\u00b5m").lower())
            if scale is not None:
                return float(match.group(1)) * scale
    page = tif.pages.first
    tag = page.tags.get("XResolution")
    if tag is None:
        return None
    numerator, denominator = tag.value
    if not numerator or not denominator:
        return None
    per_pixel = denominator / numerator            # units per pixel
    imagej = tif.imagej_metadata or {}
    if imagej.get("unit"):
        scale = _TIFF_UNIT_MM.get(str(imagej["unit"]).strip().lower())
        return per_pixel * scale if scale is not None else None
    unit_tag = page.tags.get("ResolutionUnit")
    unit = int(unit_tag.value) if unit_tag is not None else 2
    # resolution tags without a unit (1) say nothing about size; 2 = inch, 3 = cm. A default
    # 72 dpi from an image editor is not a microscope calibration either.
    if unit == 3:
        return per_pixel * 10.0
    if unit == 2 and numerator / denominator not in (72, 96, 300):
        return per_pixel * 25.4
    return None


def _open_tiff(path: Path, channel: int | None = None) -> FrameSource:
    """A TIFF through tifffile: multi-page, ImageJ hyperstacks and OME-TIFF (frames along T, Z or
    the pages, one channel of C), memory-mapped when the data is contiguous and uncompressed,
    else read plane by plane; pixel size from the tags."""
    import tifffile
    try:
        tif = tifffile.TiffFile(path)
        series = tif.series[0]
    except Exception as exc:  # noqa: BLE001 - tifffile raises TiffFileError, struct.error, ...
        raise InputError(f"{path}: cannot read TIFF ({exc})") from None
    layout = _tiff_layout(path, series)
    channel = _check_channel(path, layout, channel)
    # a cut file: decoders return the pages before the cut; its page chain says what is missing
    damage = _tiff_damage(path) if layout.n_channels == 1 else _TiffDamage()
    n_frames = layout.n_frames
    if damage.truncated_after is not None and damage.truncated_after >= n_frames - 1:
        n_frames = damage.truncated_after + 2      # the cut page, flagged bad, never a shorter sequence
    pixel_size = tiff_pixel_size_mm(tif)
    try:
        data = tifffile.memmap(path, series=0, mode="r") if series.dataoffset is not None else None
    except Exception:  # noqa: BLE001 - not mappable after all: fall back to per-plane reads
        data = None
    if data is not None:
        tif.close()
    planar_samples = "S" in layout.axes and layout.axes.index("S") < layout.axes.index("Y")
    planes = {}                      # frame -> page index, for per-plane reads
    if data is None:
        leading = tuple(n for a, n in zip(layout.axes, layout.shape) if a not in "YXS")
        pages = series.pages
        if len(pages) != int(np.prod(leading, dtype=np.int64)):
            leading = None           # one page holds several planes: read the series whole
        for frame in range(layout.n_frames):
            index = _plane_index(layout, frame, channel)
            if leading is not None:
                lead = tuple(i for i, a in zip(index, layout.axes) if a not in "YXS")
                planes[frame] = int(np.ravel_multi_index(lead, leading)) if lead else 0

    def read_plane(i: int) -> np.ndarray:
        if i in damage.bad_pages or (damage.truncated_after is not None and i > damage.truncated_after):
            raise _bad_frame(path, i, damage.reason(i))
        try:
            if data is not None:
                plane = np.asarray(data[_plane_index(layout, i, channel)])
            elif planes:
                plane = series.pages[planes[i]].asarray()
                if "C" in layout.axes[-3:] and plane.ndim == 3 and plane.shape[0] == layout.n_channels:
                    plane = plane[channel]    # planar channels stored in one page
            else:
                plane = series.asarray()[_plane_index(layout, i, channel)]
        except Exception as exc:  # noqa: BLE001
            plane = _cv2_page(path, planes.get(i)) if layout.n_channels == 1 else None
            if plane is None:
                raise _bad_frame(path, i, f"plane {i} undecodable: {exc}; for compressed TIFFs "
                                 f"pip install imagecodecs") from None
        if planar_samples and plane.ndim == 3:
            plane = np.moveaxis(plane, 0, -1)     # RGB stored as separate planes (S before Y)
        return to_grey(plane, channel_order="rgb")

    channel_note = f" channel {channel}" if layout.n_channels > 1 else ""
    axis_name = "page" if layout.frame_axis in (None, "I", "Q") else layout.frame_axis.lower()
    return FrameSource(path=path, kind="tiff",
                       names=[f"{axis_name} {i}{channel_note}" for i in range(n_frames)],
                       labels=list(range(n_frames)), _reader=read_plane,
                       pixel_spacing_mm=pixel_size,
                       tiff_layout=layout, channel=channel if layout.n_channels > 1 else None)


def module_available(name: str) -> bool:
    import importlib.util
    return importlib.util.find_spec(name) is not None


class _VideoFrames:
    """Frames of a video decoded one at a time with OpenCV's bundled FFmpeg: memory stays flat in
    the number of frames. Forward reads continue the open decoder; a read behind it (a backwards
    frame spec such as 7-0) re-opens the file and skips forward, because codecs seek unreliably.

    ``n_frames`` is the number of frames a full decode pass delivered on open (not the container's
    CAP_PROP_FRAME_COUNT, which can be wrong); a frame that cannot be decoded later is a bad frame.
    """

    def __init__(self, path: Path):
        self.path = path
        self._capture = None
        self._next = 0                  # index of the frame the open decoder delivers next
        self.shape: tuple[int, int] | None = None
        self.problems = self._scan()
        self.n_frames = len(self.problems)

    def _open(self):
        capture = cv2.VideoCapture(str(self.path))
        if not capture.isOpened():
            raise InputError(f"{self.path}: cannot decode this video (OpenCV has no working "
                             f"backend for it); convert it to a folder of PNGs or a TIFF")
        return capture

    def _scan(self) -> list[str | None]:
        """One decode pass on open: per frame, what the decoder reported while decoding it (None
        when nothing), extended by the frames a truncated container declares but lacks."""
        capture = self._open()
        problems: list[str | None] = []
        try:
            height = int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
            width = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH))
            self.shape = (height, width) if height > 0 and width > 0 else None
            with _native_stderr() as decoder_messages:
                while capture.grab():       # decodes without converting colour: the cheap pass
                    found = _FFMPEG_MESSAGE.findall(decoder_messages())
                    problems.append(f"the decoder reported '{found[0].strip()}' on frame "
                                    f"{len(problems)}: damaged or truncated data" if found else None)
        finally:
            capture.release()
        return _truncation_problems(self.path, problems, _expected_frame_count(self.path)) \
            if problems else problems

    def read(self, i: int) -> np.ndarray:
        if self.problems[i] is not None:
            raise _bad_frame(self.path, i, self.problems[i])
        if self._capture is None or i < self._next:
            if self._capture is not None:
                self._capture.release()
            self._capture, self._next = self._open(), 0
        while self._next < i:           # skip forward to frame i
            if not self._capture.grab():
                raise _bad_frame(self.path, i, "the video ends before this frame")
            self._next += 1
        ok, frame = self._capture.read()
        self._next += 1
        if not ok or frame is None:
            raise _bad_frame(self.path, i, "the decoder returned no image")
        if self.shape and frame.shape[:2] != self.shape:
            raise _bad_frame(self.path, i, f"frame {i} decoded as {frame.shape[1]}x{frame.shape[0]} "
                             f"px, the video is {self.shape[1]}x{self.shape[0]}: a short read")
        return to_grey(frame)


# What FFmpeg writes to stderr when decoding goes wrong ("[mjpeg @ 0x55d...] overread 8",
# "[h264 @ 0x...] concealing 120 DC errors", "... Invalid data found ..."); OpenCV sets its log
# level to errors, so any such line is a decoding problem of the frame being read.
_FFMPEG_MESSAGE = re.compile(r"^\[[\w:-]+ @ 0x[0-9a-fA-F]+\]\s*(.+)$", re.MULTILINE)


def _check_video_frame(index: int, frame: np.ndarray, first_shape: tuple, messages: str) -> str | None:
    """Why decoded video frame ``index`` cannot be trusted, or None: a decoder message printed
    while it was decoded (a half-decoded frame looks like an image), or another size than the
    first frame (a short read)."""
    found = _FFMPEG_MESSAGE.findall(messages)
    if found:
        return f"the decoder reported '{found[0].strip()}' on frame {index}: damaged or truncated data"
    if frame.shape != first_shape:
        return (f"frame {index} decoded as {frame.shape[1]}x{frame.shape[0]} px, the first frame "
                f"is {first_shape[1]}x{first_shape[0]}: a short read")
    return None


def _expected_frame_count(path: Path) -> int | None:
    """The frame count the container declares (AVI header, MP4/MOV sample table), or None for
    containers whose count is only estimated from the duration (MKV) or when unknown."""
    if path.suffix.lower() not in (".avi", ".mp4", ".mov"):
        return None
    capture = cv2.VideoCapture(str(path))
    try:
        count = capture.get(cv2.CAP_PROP_FRAME_COUNT) if capture.isOpened() else 0
    finally:
        capture.release()
    return int(count) if count and count > 0 else None


def _truncation_problems(path: Path, problems: list[str | None], expected: int | None) -> list[str | None]:
    """Per-frame problems extended for a video that decodes fewer frames than its container
    declares: the last decoded frame may be cut short and the rest are missing, so all of them
    are bad frames (never a shorter sequence of good ones)."""
    decoded = len(problems)
    if expected is None or expected <= decoded:
        return problems
    cut = f"the video is truncated: its container declares {expected} frames, {decoded} decode"
    return ([*problems[:-1], problems[-1] or f"{cut}; frame {decoded - 1}, the last, may be cut short"]
            + [f"{cut}; frame {k} is missing" for k in range(decoded, expected)])


@contextlib.contextmanager
def _native_stderr():
    """Capture what C libraries (FFmpeg, libjpeg) write to file descriptor 2 while the block
    runs; yields a function returning the text written since its last call. The text is
    passed on to the real stderr at the end, so nothing is hidden from the user."""
    import os
    import tempfile
    try:
        saved = os.dup(2)
    except OSError:                       # no stderr at all: nothing to capture
        yield lambda: ""
        return
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        position = 0

        def new_text() -> str:
            nonlocal position
            sink.seek(position)
            chunk = sink.read()
            position += len(chunk)
            return chunk.decode("utf-8", "replace")
        try:
            yield new_text
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            captured = sink.read()
            if captured:
                log.debug("decoder messages: %s", captured.decode("utf-8", "replace").strip())


_VIDEO_MAGIC = ((0, b"RIFF"), (4, b"ftyp"), (0, b"\x1a\x45\xdf\xa3"), (4, b"moov"), (4, b"mdat"),
                (4, b"free"), (4, b"wide"))


def _looks_like_video(path: Path) -> bool:
    """Whether the file starts like an AVI (RIFF), MP4/MOV (an ftyp/moov/mdat box) or MKV/WebM."""
    head = _file_head(path, 12)
    return any(head[at:at + len(magic)] == magic for at, magic in _VIDEO_MAGIC)


def _open_video(path: Path) -> FrameSource:
    if not _looks_like_video(path):
        raise InputError(f"{path}: not a video (no AVI, MP4/MOV or MKV header); check the file, "
                         "or convert it to a folder of PNGs")
    frames = _VideoFrames(path)
    if frames.n_frames == 0:
        raise InputError(f"{path}: cannot decode this video (damaged or truncated, e.g. an MP4 "
                         "cut before its index, or a codec OpenCV lacks); convert it to a folder "
                         "of PNGs or a TIFF")
    return FrameSource(path=path, kind="video", names=[f"frame {i}" for i in range(frames.n_frames)],
                       labels=list(range(frames.n_frames)), _reader=frames.read)


_DICOM_HEADER_TAGS = ["SeriesInstanceUID", "SeriesNumber", "SeriesDescription", "SliceLocation",
                      "ImagePositionPatient", "ImageOrientationPatient", "InstanceNumber",
                      "TriggerTime", "PixelSpacing", "NumberOfFrames"]


@dataclass(frozen=True)
class _DicomHeader:
    file: Path
    series_uid: str
    series_label: str
    location: float | None
    instance: int | None
    trigger_time: float | None
    pixel_spacing: tuple[float, float] | None
    n_frames: int = 1                   # NumberOfFrames of a multi-frame file


def _import_pydicom():
    try:
        import pydicom
    except ImportError:
        raise InputError("DICOM input needs pydicom: pip install 'bemtrack[dicom]'") from None
    return pydicom


@contextlib.contextmanager
def _lenient_dicom_reading(pydicom):
    """Skip value validation while reading: scanner files often carry e.g. over-long UIDs,
    and validating them costs time and floods the log with warnings the user cannot fix."""
    settings = pydicom.config.settings
    saved = settings.reading_validation_mode
    settings.reading_validation_mode = pydicom.config.IGNORE
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        settings.reading_validation_mode = saved


def _optional_float(value) -> float | None:
    try:
        return None if value is None or value == "" else float(value)
    except (TypeError, ValueError):
        return None


def _slice_position(ds) -> float | None:
    """SliceLocation, else the image position projected on the slice normal (same idea)."""
    location = _optional_float(ds.get("SliceLocation"))
    if location is not None:
        return location
    position, orientation = ds.get("ImagePositionPatient"), ds.get("ImageOrientationPatient")
    if position is None or orientation is None or len(orientation) != 6:
        return None
    normal = np.cross(np.asarray(orientation[:3], float), np.asarray(orientation[3:], float))
    return float(np.dot(normal, np.asarray(position, float)))


def _read_dicom_header(pydicom, file: Path) -> _DicomHeader:
    try:
        ds = pydicom.dcmread(file, stop_before_pixels=True, specific_tags=_DICOM_HEADER_TAGS,
                             force=file.suffix.lower() in DICOM_SUFFIXES)
    except Exception as exc:  # noqa: BLE001 - pydicom raises many types for bad files
        raise InputError(f"{file}: not a readable DICOM file ({exc}); remove it from the "
                         f"folder") from None
    if not any(tag in ds for tag in _DICOM_HEADER_TAGS):
        # pydicom reads any file named .dcm when forced; one without a single image tag is not one
        raise InputError(f"{file}: not a DICOM image (none of the series, slice or instance "
                         f"tags); remove it from the folder")
    spacing = ds.get("PixelSpacing")
    instance = ds.get("InstanceNumber")
    series_number = ds.get("SeriesNumber")
    return _DicomHeader(
        file=file,
        series_uid=str(ds.get("SeriesInstanceUID", "") or "(no SeriesInstanceUID)"),
        series_label=(f"SeriesNumber {series_number}" if series_number not in (None, "")
                      else "no SeriesNumber"),
        location=_slice_position(ds),
        instance=int(instance) if instance not in (None, "") else None,
        trigger_time=_optional_float(ds.get("TriggerTime")),
        pixel_spacing=(float(spacing[0]), float(spacing[1]))
        if spacing is not None and len(spacing) == 2 else None,
        n_frames=max(int(_optional_float(ds.get("NumberOfFrames")) or 1), 1),
    )


def _read_dicom_headers(folder: Path, files: list[Path]) -> list[_DicomHeader]:
    pydicom = _import_pydicom()
    with _lenient_dicom_reading(pydicom):
        headers = [_read_dicom_header(pydicom, f) for f in files]
    series: dict[str, list[_DicomHeader]] = {}
    for h in headers:
        series.setdefault(h.series_uid, []).append(h)
    if len(series) > 1:
        listing = "; ".join(f"{uid} ({hs[0].series_label}): {len(hs)} files"
                            for uid, hs in series.items())
        raise InputError(f"{folder}: holds {len(series)} DICOM series ({listing}); put each "
                         f"series in its own folder")
    return headers


def _group_dicom_slices(headers: list[_DicomHeader]) -> list[SliceInfo]:
    """Group by slice location; number slices by their first InstanceNumber; order each
    slice's frames by TriggerTime (then InstanceNumber, then file name)."""
    # Files without InstanceNumber keep their natural file order (they arrive sorted).
    order_in_folder = {h.file: k for k, h in enumerate(headers)}
    instance_of = {h.file: h.instance if h.instance is not None else order_in_folder[h.file] + 1
                   for h in headers}
    groups: dict[float | None, list[_DicomHeader]] = {}
    for h in headers:
        # DS strings round-trip to floats exactly per file, but positions computed from
        # ImagePositionPatient can differ in the last digits: group at 1 µm.
        key = None if h.location is None else round(h.location, 3)
        groups.setdefault(key, []).append(h)

    def frame_order(h: _DicomHeader):
        trigger = h.trigger_time if h.trigger_time is not None else math.inf
        return (trigger, instance_of[h.file], natural_key(h.file.name))

    ordered = sorted(groups.items(), key=lambda kv: min(instance_of[h.file] for h in kv[1]))
    slices = []
    for index, (location, members) in enumerate(ordered):
        members = sorted(members, key=frame_order)
        slices.append(SliceInfo(index=index, location=location, n_frames=len(members),
                                instance_numbers=tuple(instance_of[h.file] for h in members),
                                files=tuple(str(h.file) for h in members),
                                trigger_times=tuple(h.trigger_time for h in members)))
    return slices


def _dicom_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    images, dicoms = _scan_folder(path)
    if not dicoms:
        raise InputError(f"{path}: no DICOM files found (looked for .dcm files and files with "
                         f"the DICM marker)")
    return dicoms


def dicom_slices(path: str | Path) -> list[SliceInfo]:
    """List the slices of a DICOM folder (header-only reads), numbered as ``--slice`` takes them."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    return _group_dicom_slices(_read_dicom_headers(path, _dicom_files(path)))


def _format_location(location: float | None) -> str:
    return "no location" if location is None else f"{location:g} mm"


def _select_slice(path: Path, slices: list[SliceInfo], slice_index: int | None,
                  slice_location: float | None) -> SliceInfo:
    if slice_location is not None:
        located = [s for s in slices if s.location is not None]
        if not located:
            raise InputError(f"{path}: the DICOM files have no SliceLocation; pass --slice K")
        return min(located, key=lambda s: abs(s.location - slice_location))
    if slice_index is not None:
        if not 0 <= slice_index < len(slices):
            raise InputError(f"{path}: --slice {slice_index} is out of range; this series has "
                             f"{len(slices)} slice(s), valid: 0-{len(slices) - 1}")
        return slices[slice_index]
    if len(slices) > 1:
        listing = "\n".join(f"  slice {s.index}: {_format_location(s.location)}, "
                            f"{s.n_frames} frames" for s in slices)
        raise InputError(f"{path}: this DICOM series has {len(slices)} slices; pass --slice K "
                         f"or --slice-location MM to pick one:\n{listing}")
    return slices[0]


def _pixel_spacing_mm(header: _DicomHeader) -> float | None:
    if header.pixel_spacing is None:
        return None
    row_mm, col_mm = header.pixel_spacing
    if math.isclose(row_mm, col_mm, rel_tol=1e-6):
        return row_mm
    log.warning("%s: PixelSpacing %g x %g mm is not square; using the mean %g mm",
                header.file, row_mm, col_mm, (row_mm + col_mm) / 2)
    return (row_mm + col_mm) / 2


def _read_dicom_pixels(pydicom, file: Path, i: int) -> np.ndarray:
    try:
        with _lenient_dicom_reading(pydicom):
            ds = pydicom.dcmread(file, force=file.suffix.lower() in DICOM_SUFFIXES)
    except Exception as exc:  # noqa: BLE001
        raise _bad_frame(file, i, f"unreadable DICOM: {exc}") from None
    if "PixelData" not in ds:
        raise BadFrameError(f"{file}: DICOM file has no pixel data (frame {i})",
                            "remove it from the folder")
    try:
        pixels = np.asarray(ds.pixel_array)
    except Exception as exc:  # noqa: BLE001 - e.g. a compressed syntax without its decoder
        raise _bad_frame(file, i, f"cannot decode DICOM pixels: {exc}") from None
    if pixels.ndim == 3 and ds.get("SamplesPerPixel", 1) == 1:
        log.warning("%s: multi-frame DICOM in a series folder; using its first frame", file)
        pixels = pixels[0]
    image = to_grey(pixels, channel_order="rgb")
    slope = _optional_float(ds.get("RescaleSlope"))
    intercept = _optional_float(ds.get("RescaleIntercept"))
    if slope is not None and slope != 1.0:
        image = image * slope
    if intercept:
        image = image + intercept
    return image


def _open_dicom(path: Path, files: list[Path], slice_index: int | None,
                slice_location: float | None) -> FrameSource:
    pydicom = _import_pydicom()
    headers = _read_dicom_headers(path, files)
    slices = _group_dicom_slices(headers)
    chosen = _select_slice(path, slices, slice_index, slice_location)
    header_of = {str(h.file): h for h in headers}
    chosen_files = [Path(f) for f in chosen.files]
    if len(chosen_files) == 1 and header_of[chosen.files[0]].n_frames > 1:
        return _open_multiframe_dicom(pydicom, header_of[chosen.files[0]])
    if len(slices) > 1:
        log.info("%s: using slice %d at %s (%d frames)", path, chosen.index,
                 _format_location(chosen.location), chosen.n_frames)
    return FrameSource(path=path, kind="dicom", names=[f.name for f in chosen_files],
                       labels=list(range(chosen.n_frames)),  # the cardiac phase
                       _reader=lambda i: _read_dicom_pixels(pydicom, chosen_files[i], i),
                       pixel_spacing_mm=_pixel_spacing_mm(header_of[chosen.files[0]]),
                       slice_info=chosen)


def _open_multiframe_dicom(pydicom, header: _DicomHeader) -> FrameSource:
    """One multi-frame DICOM file (cine, ultrasound, enhanced MR): its frames are the sequence,
    each decoded on its own (pydicom.pixels.pixel_array with index)."""
    from pydicom.pixels import pixel_array
    file, count = header.file, header.n_frames
    with _lenient_dicom_reading(pydicom):
        meta = pydicom.dcmread(file, stop_before_pixels=True,
                               force=file.suffix.lower() in DICOM_SUFFIXES)
    slope = _optional_float(meta.get("RescaleSlope"))
    intercept = _optional_float(meta.get("RescaleIntercept"))

    def read_frame(i: int) -> np.ndarray:
        try:
            with _lenient_dicom_reading(pydicom):
                pixels = np.asarray(pixel_array(str(file), index=i))
        except Exception as exc:  # noqa: BLE001 - e.g. a compressed syntax without its decoder
            raise _bad_frame(file, i, f"cannot decode DICOM frame {i}: {exc}; for compressed "
                             f"files pip install 'bemtrack[dicom]'") from None
        image = to_grey(pixels, channel_order="rgb")
        if slope is not None and slope != 1.0:
            image = image * slope
        return image + intercept if intercept else image

    return FrameSource(path=file, kind="dicom", names=[f"{file.name} frame {i}" for i in range(count)],
                       labels=list(range(count)), _reader=read_frame,
                       pixel_spacing_mm=_pixel_spacing_mm(header))


def _describe_labels(labels: Sequence[int]) -> str:
    if not labels:
        return "the sequence has no frames"
    ordered = sorted(labels)
    if ordered == list(range(ordered[0], ordered[-1] + 1)):
        return f"valid frames are {ordered[0]}-{ordered[-1]}"
    return f"valid frames are {', '.join(map(str, ordered))}"


def _expand_spec_part(part: str, spec: str) -> range:
    match = re.fullmatch(r"(\d+)(?:\s*-\s*(\d+))?", part)
    if match is None:
        raise BemtrackError(f"--frames: cannot read {part!r} in {spec!r} (write frames like "
                            f"'0-7', '18,19,0-7' or '7-0')")
    first = int(match.group(1))
    last = int(match.group(2)) if match.group(2) is not None else first
    step = 1 if last >= first else -1  # '7-0' runs backwards
    return range(first, last + step, step)   # lazy: '0-99999999999' fails at its first bad label


def parse_frame_spec(spec: str | None, labels: Sequence[int]) -> list[int]:
    """Positions into a FrameSource for a ``--frames`` spec written in frame labels.

    ``'0-7'``, ``'18,19,0-7'`` (wrap around a cardiac cycle), ``'7-0'`` (backwards); spaces
    are ignored; ``None`` means every frame in order.  A label may appear only once, because
    outputs are keyed by frame.
    """
    labels = list(labels)
    if spec is None:
        return list(range(len(labels)))
    position_of = {label: pos for pos, label in enumerate(labels)}
    parts = [p.strip() for p in spec.split(",")]
    if not spec.strip() or any(not p for p in parts):
        raise BemtrackError(f"--frames: empty entry in {spec!r}; {_describe_labels(labels)}")
    positions: list[int] = []
    seen: set[int] = set()
    for part in parts:
        for label in _expand_spec_part(part, spec):
            if label not in position_of:
                raise BemtrackError(f"--frames: frame {label} (in {part!r}) does not exist; "
                                    f"{_describe_labels(labels)}")
            if label in seen:
                raise BemtrackError(f"--frames: frame {label} appears twice in {spec!r}; each "
                                    f"frame can be tracked once per run")
            seen.add(label)
            positions.append(position_of[label])
    return positions


def _stored_dtype(source: FrameSource) -> str | None:
    """The dtype the frames are stored in (frames are read as float64 grey)."""
    if source.tiff_layout is not None:
        return source.tiff_layout.dtype
    if source.kind == "video":
        return "uint8"
    if source.kind == "folder":
        folder = source.path if source.path.is_dir() else source.path.parent
        image = _decode_image_file(folder / source.names[0])
        return None if image is None else str(image.dtype)
    return None


def describe_sequence(path: str | Path, *, slice_index: int | None = None,
                      channel: int | None = None) -> dict[str, Any]:
    """What ``bemtrack info`` reports about SEQ: kind, frames and labels, frame size (rows,
    cols), stored dtype, pixel size (mm), TIFF axes/channels, DICOM slices and phases.

    A multi-slice DICOM series without ``slice_index`` lists its slices and describes slice 0.
    """
    path = Path(path)
    slices = None
    if path.exists() and path.is_dir() and _scan_folder(path)[1] or (
            path.is_file() and (path.suffix.lower() in DICOM_SUFFIXES or _has_dicom_magic(path))):
        slices = dicom_slices(path)
        if slice_index is None and len(slices) > 1:
            slice_index = 0
    source = open_sequence(path, slice_index=slice_index, channel=channel)
    first = source.read(0)
    info = {**source.describe(), "frame_labels": [source.labels[0], source.labels[-1]],
            "frame_size_rows_cols": list(first.shape), "dtype": _stored_dtype(source),
            "first_frame_range": [float(first.min()), float(first.max())]}
    if slices is not None:
        info["dicom_slices"] = [{"slice": s.index, "location_mm": s.location, "phases": s.n_frames}
                                for s in slices]
    return info


def format_description(info: dict[str, Any]) -> str:
    """``describe_sequence`` as the lines ``bemtrack info`` prints."""
    rows, cols = info["frame_size_rows_cols"]
    lines = [f"{info['path']}: {info['kind']}, {info['n_frames']} frames "
             f"(labels {info['frame_labels'][0]}-{info['frame_labels'][1]}), {cols}x{rows} px, "
             f"stored as {info['dtype'] or 'unknown dtype'}, first frame values "
             f"{info['first_frame_range'][0]:g}..{info['first_frame_range'][1]:g}"]
    size = info.get("pixel_spacing_mm")
    lines.append(f"pixel size: {size:g} mm (used as material.pixel_size when the config has none)"
                 if size else "pixel size: not in the file (set material.pixel_size for mm and N)")
    if "tiff_axes" in info:
        lines.append(f"TIFF axes {info['tiff_axes']}, {info['channels']} channel(s)"
                     + (f", reading channel {info['channel']}" if info.get("channel") is not None
                        else ""))
    for entry in info.get("dicom_slices", []):
        location = "no location" if entry["location_mm"] is None else f"{entry['location_mm']:g} mm"
        chosen = " (described)" if entry["slice"] == info.get("slice_index") else ""
        lines.append(f"  slice {entry['slice']}: {location}, {entry['phases']} phases{chosen}")
    return "\n".join(lines)
