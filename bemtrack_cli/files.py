"""Result and artifact files: CSV (written durably, row by row), JSON and plain text written
atomically, ``.npz`` artifacts with format version, digest and checksum, PNG and video output,
and point-list files.

Every error a user can cause raises a :mod:`bemtrack_cli.errors` exception naming the file.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import hashlib
import json
import logging
import math
import os
import struct
import tempfile
import threading
import zipfile
import zlib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from . import __version__
from .draw import to_display
from .errors import ArtifactError, BemtrackError, InputError, OutputError
from .readers import module_available

log = logging.getLogger(__name__)


# What an OSError on output means for the user, in words (strerror alone says "Errno 28").
_ERRNO_MEANING = {
    errno.ENOSPC: "the disk is full",
    errno.EDQUOT: "the disk quota is exceeded",
    errno.EROFS: "the file system is read-only",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.ENOENT: "no such file or folder",
    errno.ENOTDIR: "a part of the path is not a folder",
    errno.EISDIR: "is a folder",
    errno.EIO: "input/output error (failing disk or lost network share)",
    errno.ENAMETOOLONG: "the name is too long",
    errno.EMFILE: "too many open files",
}


def describe_os_error(exc: OSError, path: str | Path | None = None, action: str = "cannot write") -> str:
    """One line for an OSError on a file: the path, what failed and what the errno means.

    >>> describe_os_error(OSError(errno.ENOSPC, "No space left on device"), "run/poses.csv")
    'run/poses.csv: cannot write (the disk is full; ENOSPC)'
    """
    where = path if path is not None else (exc.filename or "<unknown file>")
    meaning = _ERRNO_MEANING.get(exc.errno) or exc.strerror or str(exc) or type(exc).__name__
    code = errno.errorcode.get(exc.errno) if exc.errno is not None else None
    return f"{where}: {action} ({meaning}{'; ' + code if code else ''})"


def fmt(value: Any) -> str:
    """Format one CSV cell: floats with repr precision (round-trip exact), bools as
    ``true``/``false``, None and NaN-free text as is, ``nan`` for missing numbers."""
    exact = _CELL_FORMAT.get(type(value))
    if exact is not None:
        return exact(value)
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    return str(value)


def _bool_cell(value: Any) -> str:
    return "true" if value else "false"


# The common cell types by exact type, one dictionary lookup instead of the isinstance chain
# (a run writes thousands of cells per frame). float.__repr__ is repr(float(v)) for np.float64,
# a float subclass whose own repr would read "np.float64(...)".
_CELL_FORMAT = {float: float.__repr__, np.float64: float.__repr__, int: int.__repr__,
                bool: _bool_cell, np.bool_: _bool_cell, str: str,
                np.int64: lambda v: str(int(v)), np.int32: lambda v: str(int(v))}


def _table_cells(rows: list, n_columns: int) -> Iterable[tuple[str, ...]] | None:
    """The cells of ``rows`` formatted column by column, or None when the rows are not a plain
    table (sequences of ``n_columns`` with one exact cell type per column).

    The same text as :func:`fmt` cell by cell, with the loops in C: a column of one type is
    formatted by ``map`` with that type's formatter (a frame's contour, nodes and tractions are
    thousands of floats).
    """
    if not rows or set(map(type, rows)) - {list, tuple} or set(map(len, rows)) != {n_columns}:
        return None
    columns = list(zip(*rows))
    formatted = []
    for column in columns:
        kinds = set(map(type, column))
        exact = _CELL_FORMAT.get(kinds.pop()) if len(kinds) == 1 else None
        formatted.append(list(map(exact or fmt, column)))
    return zip(*formatted)


class CsvWriter:
    """Append rows to a CSV, durably: by default each call is flushed and fsynced, so an
    interrupted run keeps every finished row.  A writer of several files per step (a run's
    frame) passes ``sync=False`` and makes the step durable at once with :func:`sync_all`.
    The header is written (and synced) when the file is new or empty, or when not appending;
    appending to a file with a different header is refused.

    Rows are sequences in column order or mappings keyed by column name.
    """

    def __init__(self, path: str | Path, columns: Sequence[str], append: bool = False):
        self.path = Path(path)
        self.columns = list(columns)
        self._unsynced = False   # rows written since the last fsync
        has_content = append and self.path.is_file() and self.path.stat().st_size > 0
        if has_content:
            self._check_existing_header()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "a" if append else "w", newline="", encoding="utf-8")
        except OSError as exc:
            raise OutputError(describe_os_error(exc, self.path, "cannot write CSV")) from None
        self._writer = csv.writer(self._file, lineterminator="\n")
        if not has_content:
            self._unsynced = True
            self._guarded(lambda: self._writer.writerow(self.columns), sync=True)

    def _check_existing_header(self) -> None:
        with open(self.path, newline="", encoding="utf-8") as fh:
            header = next(csv.reader(fh), [])
        if header != self.columns:
            raise BemtrackError(f"{self.path}: cannot append, its columns {','.join(header)} "
                                f"differ from {','.join(self.columns)}; use a new output folder")

    def _cells(self, row: Sequence[Any] | Mapping[str, Any]) -> list[str]:
        if isinstance(row, Mapping):
            missing = [c for c in self.columns if c not in row]
            if missing:
                raise ValueError(f"{self.path}: row lacks columns {missing}")
            row = [row[c] for c in self.columns]
        if len(row) != len(self.columns):
            raise ValueError(f"{self.path}: row has {len(row)} cells, expected "
                             f"{len(self.columns)} ({','.join(self.columns)})")
        return [fmt(v) for v in row]

    def write_rows(self, rows: Iterable[Sequence[Any] | Mapping[str, Any]], sync: bool = True) -> None:
        """Append ``rows``.

        Parameters
        ----------
        rows : iterable of sequences or mappings
            In column order, or keyed by column name.
        sync : bool
            Flush and fsync before returning (the default). With False the rows may sit in the
            file's buffer, or be partly written, until :meth:`sync`: the caller owns durability.
        """
        rows = list(rows)
        cells = _table_cells(rows, len(self.columns))
        if cells is None:
            cells = [self._cells(r) for r in rows]
        if rows:
            self._unsynced = True
        self._guarded(lambda: self._writer.writerows(cells), sync=sync)

    def write_row(self, row: Sequence[Any] | Mapping[str, Any], sync: bool = True) -> None:
        """Append one row; ``sync`` as in :meth:`write_rows`."""
        self.write_rows([row], sync=sync)

    def flush(self) -> None:
        """Hand the buffered rows to the operating system (they survive the process, not a
        power cut); an OSError becomes an OutputError naming the file."""
        self._guarded(self._file.flush, sync=False)

    def sync(self) -> None:
        """Flush and fsync: every row written so far is on disk. No fsync when nothing was
        written since the last one (an empty fiducials.csv costs nothing per frame)."""
        self._guarded(lambda: None, sync=True)

    @property
    def unsynced(self) -> bool:
        """Rows were written since the last fsync."""
        return self._unsynced

    def _guarded(self, write: Any, sync: bool) -> None:
        """Write and, with ``sync``, make it durable; an OSError (disk full, read-only, I/O)
        becomes one BemtrackError naming the file. A partly written row may remain: readers
        that resume (``pipeline._trim_to_frames``) keep complete rows only."""
        try:
            write()
            if sync:
                self._sync()
        except OSError as exc:
            raise OutputError(describe_os_error(exc, self.path, "cannot write CSV")) from None

    def _sync(self) -> None:
        self._file.flush()
        if self._unsynced:
            os.fsync(self._file.fileno())
            self._unsynced = False

    def close(self) -> None:
        if self._file.closed:
            return
        try:
            self._sync()
        except OSError as exc:
            raise OutputError(describe_os_error(exc, self.path, "cannot write CSV")) from None
        finally:
            with contextlib.suppress(OSError):   # the data error above is the one to report
                self._file.close()

    def __enter__(self) -> CsvWriter:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def sync_all(writers: Iterable[CsvWriter]) -> None:
    """Make every row written so far to ``writers`` durable: all are flushed, then the files
    that have new rows are fsynced concurrently, one short-lived thread each. Call it before
    recording the step elsewhere (a run's state.json): once it returns, a kill or a power cut
    loses none of these rows.

    Concurrent, because on a busy disk one fsync after another costs a journal commit each
    (about 20 ms per frame for six CSVs measured under I/O load), while fsyncs issued together
    share commits. Threads made per call, not a pool: a pool's idle workers do not survive a
    fork, and batch and suite runs fork workers.

    Raises
    ------
    OutputError
        Naming a file that could not be written (disk full, read-only, I/O), the first in
        ``writers`` order; every fsync has ended by then.
    """
    writers = list(writers)
    for writer in writers:
        writer.flush()
    owed = [writer for writer in writers if writer.unsynced]
    errors: list[BaseException | None] = [None] * len(owed)

    def sync(k: int) -> None:
        try:
            owed[k].sync()
        except BaseException as exc:  # noqa: BLE001 - raised again in the caller's thread
            errors[k] = exc

    threads = [threading.Thread(target=sync, args=(k,), name="bemtrack-fsync") for k in range(1, len(owed))]
    for thread in threads:
        thread.start()
    if owed:
        sync(0)
    for thread in threads:
        thread.join()
    first = next((exc for exc in errors if exc is not None), None)
    if first is not None:
        raise first


def read_csv(path: str | Path) -> list[dict[str, str]]:
    """Rows of a CSV with a header line, as dicts of strings."""
    path = Path(path)
    if path.exists() and not path.is_file() and not path.is_dir():   # /dev/zero would never end
        raise InputError(f"{path}: not a regular file (a device or a pipe); give a CSV file")
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:  # -sig: Excel's BOM
            return [dict(row) for row in csv.DictReader(fh)]
    except FileNotFoundError:
        raise InputError(f"{path}: CSV file not found") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path}: cannot read CSV ({exc})") from None


def _column_array(values: list[str]) -> np.ndarray:
    """int64 if every cell is an integer, float64 if numeric, bool for true/false, else str."""
    lowered = [v.strip().lower() for v in values]
    if values and all(v in ("true", "false") for v in lowered):
        return np.array([v == "true" for v in lowered], dtype=bool)
    try:
        return np.array([int(v) for v in values], dtype=np.int64)
    except ValueError:
        pass
    try:
        return np.array([float(v) if v.strip() else math.nan for v in values], dtype=np.float64)
    except ValueError:
        return np.array(values, dtype=str)


def read_csv_columns(path: str | Path, required: Sequence[str]) -> dict[str, np.ndarray]:
    """All columns of a CSV as arrays (typed by :func:`_column_array`); InputError names any
    ``required`` column that is missing."""
    path = Path(path)
    rows = read_csv(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            header = [c for c in next(csv.reader(fh), [])]
    except OSError as exc:
        raise InputError(f"{path}: cannot read CSV ({exc})") from None
    missing = [c for c in required if c not in header]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing)} (has "
                         f"{', '.join(header) or 'no header'}; needs {', '.join(required)})")
    return {c: _column_array([row.get(c) or "" for row in rows]) for c in header}


@contextlib.contextmanager
def _atomic_target(path: Path) -> Iterator[Any]:
    """Yield a binary file in ``path``'s folder; on success it replaces ``path`` in one step,
    on failure it is removed, so a crash never leaves a half-written file (the old one, if any,
    stays whole). An OSError (disk full, read-only folder, a missing folder) becomes one
    BemtrackError naming ``path`` and what the error means."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise OutputError(describe_os_error(exc, path)) from None
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp_name, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        if isinstance(exc, OSError):
            raise OutputError(describe_os_error(exc, path)) from None
        raise


def atomic_file(path: str | Path):
    """A binary file object that replaces ``path`` in one step when the ``with`` block ends
    without an error (temporary file in the same folder, fsync, os.replace); OutputError on
    a write failure. For writers that stream, e.g. rewriting a long CSV."""
    return _atomic_target(Path(path))


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot store {type(obj).__name__} in JSON")


def json_digest(obj: Any) -> str:
    """SHA-256 hex digest of ``obj``'s canonical JSON (sorted keys): a config-part digest."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_json_default)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically (numpy scalars/arrays and Paths allowed)."""
    path = Path(path)
    text = json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n"
    with _atomic_target(path) as fh:
        fh.write(text.encode("utf-8"))


def write_text(path: str | Path, text: str) -> None:
    """Replace a text file atomically (UTF-8)."""
    with _atomic_target(Path(path)) as fh:
        fh.write(text.encode("utf-8"))


def read_json(path: str | Path) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: JSON file not found") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read JSON ({exc})") from None


_META_KEY = "__meta__"


_REQUIRED_META = ("kind", "format_version", "package_version", "digest")


def save_artifact(path: str | Path, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any],
                  *, format_version: int = 1) -> None:
    """Save ``arrays`` plus ``meta`` (must hold ``kind`` and ``digest``) as an ``.npz``,
    atomically.  ``format_version``, ``package_version`` and ``content_sha256`` (of the arrays,
    see :func:`_content_hash`) are added to the meta, which is stored as JSON in a 0-d unicode
    array so loading never needs pickle."""
    path = Path(path)
    for key in ("kind", "digest"):
        if key not in meta:
            raise ValueError(f"artifact meta needs {key!r}")
    if _META_KEY in arrays:
        raise ValueError(f"{_META_KEY!r} is reserved in artifacts")
    stored = {}
    for name, value in arrays.items():
        array = np.asarray(value)
        if array.dtype.hasobject:  # would need pickle to load: refuse at the source
            raise ValueError(f"artifact array {name!r} has dtype object; store numbers or str")
        stored[name] = array
    full_meta = {**meta, "format_version": int(format_version), "package_version": __version__,
                 "content_sha256": _content_hash(stored)}
    stored[_META_KEY] = np.array(json.dumps(full_meta, default=_json_default))
    with _atomic_target(path) as fh:
        np.savez(fh, **stored)


def load_artifact(path: str | Path, kind: str, *, digest: str | None = None, rerun: str,
                  format_version: int = 1) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Load an artifact made by :func:`save_artifact` and check it is the one wanted.

    Refuses (ArtifactError naming ``rerun``, the command that re-creates it) a missing,
    corrupt or pickled file, another kind, another format version, arrays that no longer match
    their recorded checksum (an accident, not a forgery: the checksum sits in the same file), or
    a stale ``digest``.
    """
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path}: not found; create it with `{rerun}`")
    arrays, meta = _read_npz(path, rerun)
    found_kind = meta["kind"]
    if found_kind != kind:
        raise ArtifactError(f"{path}: is a {found_kind!r} artifact, expected {kind!r}")
    if meta["format_version"] != format_version:
        raise ArtifactError(f"{path}: made by an incompatible bemtrack (format "
                            f"{meta['format_version']}, need {format_version}, made by "
                            f"{meta['package_version']}); re-run `{rerun}`")
    recorded = meta.get("content_sha256")     # absent in artifacts written before it was added
    if recorded is not None and recorded != _content_hash(arrays):
        raise ArtifactError(f"{path}: its arrays were changed after bemtrack wrote it (content "
                            f"checksum mismatch); re-run `{rerun}`")
    if digest is not None and meta["digest"] != digest:
        raise ArtifactError(f"{path}: stale: made from a different config "
                            f"(template/mesh/material changed); re-run `{rerun}`")
    return arrays, meta


def _content_hash(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 over every array's name, dtype, shape and bytes (in name order).

    The zip CRC catches a damaged file, not one rewritten with other numbers (e.g. an edited
    or mixed-up model.npz whose values are finite but wrong); this does.
    """
    digest = hashlib.sha256()
    for name in sorted(arrays):
        if name == _META_KEY:
            continue
        array = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}|{array.dtype.str}|{array.shape}|".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


#: Most bytes an artifact may hold once decompressed (a 512-element model is ~200 MB).
MAX_ARTIFACT_BYTES = 512 * 2**20


def _oversized_members(path: Path, limit: int = MAX_ARTIFACT_BYTES) -> str | None:
    """Why an .npz is too large to load, judged from its zip directory and each member's .npy
    header (declared sizes, read without decompressing the data), or None when it is fine.

    A zip bomb declares its true size (zipfile never inflates a member past its declared
    size), and numpy allocates a member's array from its header's shape, so both are checked
    before ``np.load`` touches the data."""
    try:
        with zipfile.ZipFile(path) as archive:
            members = archive.infolist()
            declared = sum(member.file_size for member in members)
            if declared > limit:
                return (f"its members unpack to {declared / 2**20:,.0f} MB, more than the "
                        f"{limit // 2**20} MB an artifact may hold")
            for member in members:
                if not member.filename.endswith(".npy"):
                    continue
                with archive.open(member) as stream:
                    array_bytes = _npy_declared_bytes(stream)
                if array_bytes is not None and array_bytes > limit:
                    return (f"member {member.filename} declares a {array_bytes / 2**20:,.0f} MB "
                            f"array, more than the {limit // 2**20} MB an artifact may hold")
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        return f"corrupt or not an .npz: {type(exc).__name__}"
    return None


def _npy_declared_bytes(stream) -> int | None:
    """Bytes of the array an .npy stream's header declares (shape x itemsize), None if unreadable
    (np.load then reports it)."""
    try:
        version = np.lib.format.read_magic(stream)
        reader = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                  else np.lib.format.read_array_header_2_0)
        shape, _, dtype = reader(stream)
    except (ValueError, OSError, EOFError):
        return None
    return int(np.prod(shape, dtype=object)) * dtype.itemsize


def _read_npz(path: Path, rerun: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    def foreign(reason: str) -> ArtifactError:
        if path.suffix.lower() != ".npz":        # e.g. an image given by mistake: do not advise
            return ArtifactError(f"{path}: not a bemtrack artifact ({reason}); artifacts are "
                                 ".npz files written by bemtrack precompute / train-classifier")
        return ArtifactError(f"{path}: not a bemtrack artifact ({reason}); re-create it "
                             f"with `{rerun}`")

    try:
        with open(path, "rb") as fh:
            magic = fh.read(6)
    except OSError as exc:
        raise foreign(f"unreadable: {exc.strerror or exc}") from None
    if not magic.startswith(b"PK") and not magic.startswith(b"\x93NUMPY"):
        raise foreign("holds pickled data" if magic[:1] == b"\x80" else "not an .npz archive")
    if magic.startswith(b"PK"):
        too_large = _oversized_members(path)
        if too_large:
            raise foreign(too_large)
    try:
        loaded = np.load(path, allow_pickle=False)
    except ValueError as exc:  # a plain pickle file is refused here, before any unpickling
        reason = "holds pickled data" if "pickle" in str(exc) else f"unreadable: {exc}"
        raise foreign(reason) from None
    except Exception as exc:  # noqa: BLE001 - zipfile/zlib/OSError on corrupt files
        raise foreign(f"corrupt or not an .npz: {type(exc).__name__}") from None
    if not isinstance(loaded, np.lib.npyio.NpzFile):
        raise foreign("a single .npy array, not an .npz archive")
    try:
        arrays = {name: loaded[name] for name in loaded.files}  # read all now: fail here
    except ValueError as exc:  # object arrays need pickle: refused, never unpickled
        reason = "holds pickled objects" if "pickle" in str(exc) else f"unreadable: {exc}"
        raise foreign(reason) from None
    except Exception as exc:  # noqa: BLE001
        raise foreign(f"corrupt member: {type(exc).__name__}") from None
    finally:
        loaded.close()
    meta_array = arrays.pop(_META_KEY, None)
    if meta_array is None or meta_array.dtype.kind != "U" or meta_array.ndim != 0:
        raise foreign("no metadata")
    try:
        meta = json.loads(str(meta_array[()]))
    except json.JSONDecodeError:
        raise foreign("unreadable metadata") from None
    if not isinstance(meta, dict) or any(k not in meta for k in _REQUIRED_META):
        raise foreign("metadata lacks " + ", ".join(k for k in _REQUIRED_META
                                                     if not isinstance(meta, dict) or k not in meta))
    return arrays, meta


def read_colour(path: str | Path) -> np.ndarray:
    """A BGR uint8 image as written by write_png or write_indexed_png (the overlays, read back
    for write_video)."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"{path}: cannot read image")
    return image


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Write a uint8/uint16 grey or BGR image as PNG (other dtypes are display-normalised)."""
    path = Path(path)
    arr = np.asarray(image)
    if arr.dtype not in (np.uint8, np.uint16):
        arr = to_display(arr)
    ok, encoded = cv2.imencode(".png", arr)
    if not ok:
        raise BemtrackError(f"{path}: cannot encode PNG (image shape {arr.shape})")
    with _atomic_target(path) as fh:       # a full disk leaves the old PNG or none, never half
        fh.write(encoded.tobytes())


#: zlib settings of indexed PNGs: run-length matching only, which on noisy 640×480 frames
#: deflates as small as level 1's full search (~180 kB) in ~2.6 ms instead of ~4 ms (level 6:
#: ~14 ms); PNG filter "None" on every row (a Sub/Up filter costs ~1.5 ms in numpy, and the
#: palette's grey ranks are already what a smooth frame compresses well from).
_PNG_ZLIB = {"level": 1, "strategy": zlib.Z_RLE}
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def indexed_png_bytes(indices: np.ndarray, palette_bgr: np.ndarray) -> bytes:
    """An 8-bit palette PNG (colour type 3) of ``indices`` (H, W) uint8 into ``palette_bgr``
    (N ≤ 256, 3) BGR uint8: IHDR, PLTE, one IDAT, IEND, written with zlib and struct."""
    indices = np.asarray(indices)
    palette = np.asarray(palette_bgr, np.uint8)
    if indices.ndim != 2 or indices.dtype != np.uint8 or not indices.size:
        raise ValueError(f"indexed PNG needs (H, W) uint8 indices, got {indices.dtype} "
                         f"{indices.shape}")
    if palette.ndim != 2 or palette.shape[1] != 3 or not 1 <= len(palette) <= 256:
        raise ValueError(f"indexed PNG needs a (N <= 256, 3) palette, got {palette.shape}")
    height, width = indices.shape
    rows = np.empty((height, width + 1), np.uint8)
    rows[:, 0] = 0                                # filter type None on every scanline
    rows[:, 1:] = indices
    deflate = zlib.compressobj(_PNG_ZLIB["level"], zlib.DEFLATED, 15, 8, _PNG_ZLIB["strategy"])
    data = deflate.compress(rows) + deflate.flush()
    header = struct.pack(">IIBBBBB", width, height, 8, 3, 0, 0, 0)   # 8-bit, palette, no interlace
    return b"".join([_PNG_SIGNATURE, _png_chunk(b"IHDR", header),
                     _png_chunk(b"PLTE", palette[:, ::-1].tobytes()),    # PNG stores RGB
                     _png_chunk(b"IDAT", data), _png_chunk(b"IEND", b"")])


def write_indexed_png(path: str | Path, indices: np.ndarray, palette_bgr: np.ndarray) -> None:
    """Write a palette PNG (:func:`indexed_png_bytes`) atomically, like :func:`write_png`: the
    overlays' format (draw.palette_indices), ~3 ms for 640×480 against ~9 ms for a BGR PNG.
    Every PNG reader (OpenCV, imageio, Pillow, browsers) shows it as colour; OpenCV's
    ``imread(IMREAD_COLOR)`` gives the palette's BGR values."""
    path = Path(path)
    encoded = indexed_png_bytes(indices, palette_bgr)
    with _atomic_target(path) as fh:       # a full disk leaves the old PNG or none, never half
        fh.write(encoded)


def write_video(path: str | Path, frames: Iterable[np.ndarray], fps: float = 5) -> None:
    """Write BGR (or grey) uint8 frames as a video (.mp4/.avi/.mov/.mkv) or animated .gif.

    Video is encoded frame by frame (OpenCV's bundled FFmpeg: mp4v, MJPG for .avi), so memory
    does not grow with the number of frames; only when OpenCV cannot write the format are the
    frames collected for imageio (pyav/ffmpeg plugins). A .gif is collected for pillow.
    InputError when no backend can write the format. Written to a temporary file beside
    ``path`` and renamed, so an interrupted write never leaves a truncated video.
    """
    path = Path(path)
    partial = path.with_name(f".{path.stem}.partial{path.suffix}")
    try:
        _write_video_to(partial, frames, fps, shown=path)
        os.replace(partial, path)
    except OSError as exc:
        raise OutputError(describe_os_error(exc, path)) from None
    finally:
        with contextlib.suppress(OSError):
            partial.unlink()


def _write_video_to(path: Path, frames: Iterable[np.ndarray], fps: float, shown: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix.lower()
    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise ValueError("write_video needs at least one frame")
    first = to_display(first)
    if suffix != ".gif":
        streamed = _write_video_cv2(path, first, frames, fps)
        if streamed is True:
            return
        frames = streamed               # OpenCV could not open a writer: frames not consumed
    bgr = [first] + [to_display(f) for f in frames]
    if any(f.shape != bgr[0].shape for f in bgr):
        raise ValueError("write_video frames must all have the same size")
    rgb = np.stack([_as_colour(f)[:, :, ::-1] for f in bgr])
    import imageio.v3 as iio
    if suffix == ".gif":
        iio.imwrite(path, rgb, plugin="pillow", duration=1000.0 / fps, loop=0)
        return
    for plugin, module in (("pyav", "av"), ("FFMPEG", "imageio_ffmpeg")):
        if module_available(module):
            try:
                if plugin == "pyav":
                    iio.imwrite(path, rgb, plugin=plugin, fps=fps, codec="libx264"
                                if suffix in (".mp4", ".mov", ".mkv") else "mjpeg")
                else:
                    iio.imwrite(path, rgb, plugin=plugin, fps=fps)
                return
            except Exception as exc:  # noqa: BLE001 - try the next backend
                log.debug("imageio %s could not write %s: %s", plugin, path, exc)
    raise InputError(f"{shown}: no video backend can write {suffix or 'this format'}; "
                     f"pip install 'bemtrack[video]', or write a .gif")


def _as_colour(frame: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR) if frame.ndim == 2 else frame


def _write_video_cv2(path: Path, first: np.ndarray, rest: Iterator[np.ndarray], fps: float):
    """Encode ``first`` then every frame of ``rest`` as they come; True when written, else the
    untouched ``rest`` (the writer did not open)."""
    fourcc = cv2.VideoWriter_fourcc(*("MJPG" if path.suffix.lower() == ".avi" else "mp4v"))
    height, width = first.shape[:2]
    writer = cv2.VideoWriter(str(path), fourcc, float(fps), (width, height))
    if not writer.isOpened():
        return rest
    try:
        writer.write(_as_colour(first))
        for frame in rest:
            frame = _as_colour(to_display(frame))
            if frame.shape[:2] != (height, width):
                raise ValueError("write_video frames must all have the same size")
            writer.write(frame)
    finally:
        writer.release()
    return True


#: Largest point-list file read (a 100 000-vertex contour is about 3 MB of text).
MAX_POINT_FILE_BYTES = 50 * 2**20


def read_bounded_text(path: Path, limit: int, what: str) -> str:
    """The UTF-8 text of a regular file of at most ``limit`` bytes, read with a bounded read.

    Devices and pipes (``/dev/zero``, ``/dev/stdin``) are refused before reading, a larger file
    after reading ``limit + 1`` bytes at most, binary or non-UTF-8 content with the byte where it
    stops being text; each as one InputError naming the file.
    """
    try:
        if path.exists() and not path.is_file() and not path.is_dir():
            raise InputError(f"{path}: not a regular file (a device or a pipe); give a {what} on disk")
        with open(path, "rb") as fh:
            data = fh.read(limit + 1)
    except InputError:
        raise
    except OSError as exc:
        raise InputError(describe_os_error(exc, path, f"cannot read {what}")) from None
    if len(data) > limit:
        raise InputError(f"{path}: larger than {limit // 2**20} MB; not a {what} (or far more "
                         "points than a template can use)")
    zero = data.find(b"\0")
    try:
        if zero >= 0:
            raise UnicodeDecodeError("utf-8", data, zero, zero + 1, "NUL byte")
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not a text {what} (binary data at byte {exc.start}); expected "
                         "lines of 'x,y' or 'x y'") from None


def read_points_file(path: str | Path) -> np.ndarray:
    """Read a point list as an ``(n, 2)`` float array of ``(x, y)``.

    Accepts CSV with an optional ``x,y`` header (extra columns ignored when a header names
    ``x`` and ``y``) and whitespace-separated ``x y`` lines (the Sunnybrook expert contours).
    """
    path = Path(path)
    text = read_bounded_text(path, MAX_POINT_FILE_BYTES, "point file")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise InputError(f"{path}: no points in file (expected lines of 'x,y' or 'x y')")
    if "," in lines[0]:
        rows = list(csv.reader(lines))
        header = [c.strip().lower() for c in rows[0]]
        if "x" in header and "y" in header:
            ix, iy = header.index("x"), header.index("y")
            rows = rows[1:]
        else:
            ix, iy = 0, 1
        fields = [(r[ix], r[iy]) if len(r) > max(ix, iy) else None for r in rows]
    else:
        fields = [tuple(ln.split()[:2]) if len(ln.split()) >= 2 else None for ln in lines]
    points = []
    for lineno, pair in enumerate(fields, start=1):
        try:
            if pair is None:
                raise ValueError
            points.append((float(pair[0]), float(pair[1])))
        except ValueError:
            raise InputError(f"{path}: point {lineno} is not two numbers "
                             f"(expected 'x,y' or 'x y')") from None
    return np.asarray(points, dtype=np.float64).reshape(-1, 2)


# --- template outlines from other tools ---------------------------------------------------------

#: ImageJ puts integer coordinates on pixel corners (pixel (0, 0) spans 0..1, its centre at 0.5);
#: bemtrack puts pixel centres at integers, so bemtrack = ImageJ - 0.5.
IMAGEJ_PIXEL_OFFSET = 0.5

#: ImageJ ROI types that are closed outlines: drawn polygons, and traced/freehand outlines.
_IMAGEJ_OUTLINE_TYPES = ("POLYGON", "FREEHAND", "TRACED")

_NAPARI_SHAPE_COLUMNS = ("index", "shape-type", "vertex-index")
_NAPARI_OUTLINE_TYPES = ("polygon", "rectangle")


def _pick(path: Path, items: list, names: list[str], index: int | str | None, what: str,
          key: str):
    """One of several ROIs/shapes by 0-based index or name; InputError listing them otherwise."""
    listing = ", ".join(f"{i}: {n}" for i, n in enumerate(names[:12]))
    more = f", ... ({len(names)} in all)" if len(names) > 12 else ""
    if index is None:
        if len(items) == 1:
            return items[0]
        raise InputError(f"{path}: holds {len(items)} {what}s ({listing}{more}); set {key} to the "
                         f"index or name of the one to use")
    if isinstance(index, str):
        if index in names:
            return items[names.index(index)]
        raise InputError(f"{path}: no {what} named {index!r} (has {listing}{more})")
    if not 0 <= index < len(items):
        raise InputError(f"{path}: {key} {index} is out of range; it holds {len(items)} {what}(s), "
                         f"valid: 0-{len(items) - 1}")
    return items[index]


def read_imagej_roi(path: str | Path, index: int | str | None = None) -> tuple[np.ndarray, str]:
    """A closed outline from an ImageJ ``.roi`` file or ``RoiSet.zip`` (via ``roifile``).

    Parameters
    ----------
    path : path
        ``.roi`` or ``.zip``.
    index : int or str, optional
        Which ROI of a set (0-based position or ROI name); required when the set holds several.

    Returns
    -------
    points : (n, 2) float64
        (x, y) in bemtrack's pixel convention (centres at integers: ImageJ's value - 0.5).
    kind : str
        The ROI type, ``'polygon'``, ``'freehand'`` or ``'traced'``.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: ImageJ ROI file not found")
    try:
        import roifile
    except ImportError:
        raise InputError("ImageJ ROIs need roifile: pip install roifile") from None
    try:
        rois = roifile.roiread(str(path))
    except Exception as exc:  # noqa: BLE001 - roifile raises ValueError/struct/zip errors
        raise InputError(f"{path}: not a readable ImageJ ROI (.roi or RoiSet.zip): {exc}") from None
    rois = rois if isinstance(rois, list) else [rois]
    if not rois:
        raise InputError(f"{path}: holds no ROIs")
    names = [roi.name or f"roi {i}" for i, roi in enumerate(rois)]
    roi = _pick(path, rois, names, index, "ROI", "template.roi_index")
    kind = roi.roitype.name
    if kind not in _IMAGEJ_OUTLINE_TYPES or roi.composite:
        shown = "composite shape" if roi.composite else kind.lower()
        raise InputError(f"{path}: ROI {roi.name or ''!r} is a {shown}, not a polygon; convert it "
                         f"in Fiji (Edit > Selection > Interpolate, or draw it with the polygon, "
                         f"freehand or wand tool) and save it again")
    points = np.asarray(roi.coordinates(), dtype=np.float64).reshape(-1, 2) - IMAGEJ_PIXEL_OFFSET
    return points, kind.lower()


def is_napari_shapes_csv(path: str | Path) -> bool:
    """Whether a CSV's header is napari's Shapes layout (index, shape-type, vertex-index, axis-*)."""
    path = Path(path)
    try:
        if not path.is_file():           # a device or pipe (/dev/zero) has no header to read
            return False
        with open(path, "rb") as fh:
            head = fh.read(65536)        # a header line, bounded: never the whole file
        first_line = head.decode("utf-8-sig", errors="replace").splitlines()[0] if head else ""
        header = [c.strip() for c in next(csv.reader([first_line]), [])]
    except (OSError, UnicodeDecodeError, csv.Error, IndexError):
        return False
    return all(c in header for c in _NAPARI_SHAPE_COLUMNS) and "axis-1" in header


def read_napari_shapes(path: str | Path, index: int | None = None) -> np.ndarray:
    """A polygon from a napari Shapes layer saved as CSV (``layer.save('shapes.csv')``).

    napari stores vertices as (..., row, col) in ``axis-0``, ``axis-1``, ...; the last two axes
    are y and x, with pixel centres at integers as in bemtrack. ``index`` picks the shape
    (``index`` column) when the file holds several. Returns ``(n, 2)`` float64 (x, y).
    """
    path = Path(path)
    table = read_csv_columns(path, [*_NAPARI_SHAPE_COLUMNS, "axis-0", "axis-1"])
    axes = sorted((c for c in table if c.startswith("axis-")), key=lambda c: int(c.split("-")[1]))
    try:
        ids = table["index"].astype(np.int64)
        coords = np.column_stack([table[c].astype(np.float64) for c in axes[-2:]])
    except ValueError:
        raise InputError(f"{path}: index and axis-* must be numbers in every row") from None
    shape_ids = list(dict.fromkeys(ids.tolist()))
    chosen = _pick(path, shape_ids, [f"shape {i}" for i in shape_ids],
                   None if index is None else int(index), "shape", "template.roi_index")
    rows = ids == chosen
    kind = str(table["shape-type"][rows][0]).strip().lower()
    if kind not in _NAPARI_OUTLINE_TYPES:
        raise InputError(f"{path}: shape {chosen} is a napari {kind}, not a polygon; draw the "
                         f"outline with the polygon tool (or convert the layer to polygons) and "
                         f"save it again")
    order = np.argsort(table["vertex-index"][rows], kind="stable")
    yx = coords[rows][order]
    if not np.isfinite(yx).all():
        raise InputError(f"{path}: shape {chosen} has non-finite coordinates")
    return yx[:, ::-1].copy()
