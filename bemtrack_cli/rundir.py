"""Ownership of a run folder: one run at a time (a lock file), a manifest of the files bemtrack
wrote there (``--force`` deletes those and nothing else), and the guard that keeps a run out of
its own input sequence and truth files.

The lock is ``RUN_DIR/.bemtrack.lock``, created with ``O_CREAT | O_EXCL`` (exactly one creator
wins, on every local file system and NFSv3+) and holding the owner's pid, host and start time as
JSON. While the run lives it also holds an ``flock`` on that file, which the kernel drops when
the process dies however it dies: a lock whose flock is free and whose host is this one is stale
(a ``kill -9``, a power cut) and is replaced with a warning. A lock from another host is never
broken automatically; the message says which file to remove.

The manifest is ``RUN_DIR/.bemtrack-files``: one path per line, relative to RUN_DIR, appended
(and fsynced) *before* the file it names is created, so a crash never leaves a file bemtrack wrote
that the manifest does not list.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import logging
import os
import re
import socket
import time
from pathlib import Path

from .errors import BemtrackError, OutputError
from .files import describe_os_error

try:                      # POSIX; on other systems the pid check alone detects a stale lock
    import fcntl
except ImportError:       # pragma: no cover
    fcntl = None

log = logging.getLogger(__name__)

LOCK_NAME = ".bemtrack.lock"
MANIFEST_NAME = ".bemtrack-files"
#: Files of RUN_DIR that are bemtrack's bookkeeping, not results.
BOOKKEEPING = (LOCK_NAME, MANIFEST_NAME)
#: Overlay files as :class:`bemtrack_cli.pipeline.RunWriter` names them (frame label, 3+ digits).
OVERLAY_NAME = re.compile(r"^\d{3,}\.png$")
#: Files in a folder that mark it as a sequence's truth (``bemtrack synth`` writes them beside
#: the frames); a run writing its contour.csv there would overwrite the truth it is scored on.
TRUTH_FILES = ("contour.csv", "fiducials.csv", "truth.json")
# Without flock: an empty lock file younger than this is a run between creating the lock and
# writing its holder.
_NEW_LOCK_SECONDS = 10.0


# --- the sequence guard ------------------------------------------------------------------------

def refuse_input_folder(run_dir: Path, seq: Path) -> None:
    """Refuse a RUN_DIR that is SEQ, lies inside SEQ, or is the folder holding SEQ's truth files.

    Paths are compared after resolving symbolic links, so ``-o link-to-seq`` is caught too.

    Raises
    ------
    BemtrackError
        Naming both paths.
    """
    out = Path(os.path.realpath(run_dir))
    source = Path(os.path.realpath(seq))
    if source.is_dir() and (out == source or source in out.parents):
        where = "is" if out == source else "is inside"
        raise BemtrackError(f"{run_dir}: -o {where} the input sequence {seq}; bemtrack would write "
                            "its poses.csv, contour.csv, ... among the frames and over their truth "
                            "files. Choose another -o")
    if source.is_file() and out == source.parent and read_manifest(out) is None:
        truth = [name for name in TRUTH_FILES if (out / name).exists()]
        if truth:
            raise BemtrackError(f"{run_dir}: -o is the folder of the input {seq.name}, which holds "
                                f"its truth ({', '.join(truth)}); the run would overwrite it. "
                                "Choose another -o")


# --- the lock ----------------------------------------------------------------------------------

def _process_start(pid: int) -> str | None:
    """The kernel's start time of ``pid`` (clock ticks since boot, /proc/PID/stat field 22), which
    tells a live owner from a later process that reused its pid; None where /proc is absent."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            stat = fh.read().decode("ascii", "replace")
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[-1].split()      # the command name in (...) may hold spaces
    return fields[19] if len(fields) > 19 else None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:         # exists, owned by someone else
        return True
    except OSError:
        return False
    return True


def _same_file(path: Path, fd: int) -> bool:
    """Whether ``path`` still names the file open as ``fd`` (not removed or replaced)."""
    try:
        here, there = os.stat(path), os.fstat(fd)
    except FileNotFoundError:
        return False
    return (here.st_dev, here.st_ino) == (there.st_dev, there.st_ino)


class RunLock:
    """Exclusive ownership of a run folder for one ``bemtrack track`` (or batch entry).

    Use as a context manager; entering creates RUN_DIR (and its parents) if needed and the lock
    file, leaving removes the lock and RUN_DIR itself when this run created it and left it empty
    (a run refused before its first write leaves nothing behind).

    Raises
    ------
    BemtrackError
        When another live run holds the folder (naming its pid, host and start time), or the
        folder cannot be created (naming the path and the reason).
    """

    def __init__(self, run_dir: Path):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_NAME
        self._fd: int | None = None
        self._created_dir = False

    def __enter__(self) -> RunLock:
        self._make_folder()
        for _ in range(3):               # a stale lock is removed once, then we try again
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                self._refuse_or_break()
                continue
            except OSError as exc:
                raise OutputError(describe_os_error(exc, self.path, "cannot create the run lock")) from None
            try:
                owned = self._write_holder(fd)
            except OSError as exc:
                self._fd = fd
                self.release()
                raise OutputError(describe_os_error(exc, self.path, "cannot write the run lock")) from None
            if not owned:            # broken as stale before our flock: that file is not the lock
                os.close(fd)
                continue
            self._fd = fd
            return self
        raise BemtrackError(f"{self.path}: could not take the run lock (another run keeps "
                            "taking it); retry, or choose another -o")

    def __exit__(self, *exc_info) -> None:
        self.release()

    def _make_folder(self) -> None:
        run_dir = self.run_dir
        if run_dir.is_symlink() and not run_dir.exists():
            raise BemtrackError(f"{run_dir}: is a symbolic link to {os.readlink(run_dir)}, which "
                                "does not exist; create that folder or choose another -o")
        if run_dir.exists() and not run_dir.is_dir():
            raise BemtrackError(f"{run_dir}: exists and is not a folder; choose another -o")
        self._created_dir = not run_dir.exists()
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(describe_os_error(exc, Path(exc.filename or run_dir),
                                                  "cannot create the run folder")) from None

    def _write_holder(self, fd: int) -> bool:
        """flock ``fd`` and write this process as the holder; False when, between our create and
        our flock, another run found the file empty and unlocked and removed it as stale."""
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            if not _same_file(self.path, fd):
                return False
        holder = {"pid": os.getpid(), "host": socket.gethostname(),
                  "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
                  "process_start": _process_start(os.getpid())}
        os.write(fd, (json.dumps(holder) + "\n").encode("utf-8"))
        os.fsync(fd)
        return True

    def _read_holder(self) -> dict:
        try:
            holder = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return {}
        return holder if isinstance(holder, dict) else {}

    def _refuse_or_break(self) -> None:
        """Another lock file exists: remove it when stale, else refuse naming its holder."""
        holder = self._read_holder()
        if self._remove_if_stale(holder):
            log.warning("%s: removed a stale lock left by pid %s (%s), which is no longer running",
                        self.path, holder.get("pid", "?"), holder.get("started", "start unknown"))
            return
        who = (f"pid {holder.get('pid', '?')} on {holder.get('host', '?')}, started "
               f"{holder.get('started', '?')}") if holder else "an unreadable lock"
        raise BemtrackError(f"{self.run_dir}: in use by another bemtrack run ({who}); wait for it "
                            f"to finish or choose another -o. If no run is using it, delete "
                            f"{self.path}")

    def _remove_if_stale(self, holder: dict) -> bool:
        if holder.get("host") not in (None, socket.gethostname()):
            return False             # another machine's process: we cannot see if it is alive
        try:
            fd = os.open(self.path, os.O_RDWR)
        except FileNotFoundError:
            return True              # released meanwhile: just try again
        except OSError:
            return False
        try:
            if fcntl is not None:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    return False     # its owner is alive and holds it
            elif self._holder_alive(holder):
                return False
            # Without flock an empty young file may be a run between its create and its write.
            # With flock it cannot be: a creator checks after its flock that its file is still
            # the lock (_write_holder), so an empty unlocked file (a kill between create and
            # write) is stale at once.
            if (fcntl is None and not holder
                    and time.time() - os.fstat(fd).st_mtime < _NEW_LOCK_SECONDS):
                return False
            # remove exactly the file we examined, not one another run created since
            with contextlib.suppress(FileNotFoundError):
                if _same_file(self.path, fd):
                    os.unlink(self.path)
            return True
        finally:
            os.close(fd)

    @staticmethod
    def _holder_alive(holder: dict) -> bool:
        pid = holder.get("pid")
        if not isinstance(pid, int) or not _pid_alive(pid):
            return False
        started = holder.get("process_start")
        return started is None or _process_start(pid) in (None, started)

    def release(self) -> None:
        """Remove the lock (only ours) and RUN_DIR when this run created it and left it empty."""
        if self._fd is None:
            return
        with contextlib.suppress(OSError):
            if _same_file(self.path, self._fd):
                os.unlink(self.path)
        with contextlib.suppress(OSError):
            os.close(self._fd)
        self._fd = None
        if self._created_dir:
            with contextlib.suppress(OSError):
                self.run_dir.rmdir()            # only succeeds when empty


# --- the manifest --------------------------------------------------------------------------------

def read_manifest(run_dir: Path) -> list[str] | None:
    """The paths (relative to RUN_DIR) bemtrack recorded writing, or None without a manifest."""
    path = Path(run_dir) / MANIFEST_NAME
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as exc:
        raise BemtrackError(f"{path}: cannot read bemtrack's file list ({exc}); remove the run "
                            "folder's contents by hand or choose another -o") from None
    return [line for line in (raw.strip() for raw in text.splitlines())
            if line and not line.startswith("#")]


class Manifest:
    """Appends the names of files before bemtrack creates them in RUN_DIR (see the module doc)."""

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / MANIFEST_NAME
        self._known = set(read_manifest(run_dir) or [])

    def record(self, names) -> None:
        """Add these RUN_DIR-relative paths (once each), durably, before they are written."""
        new = [name for name in dict.fromkeys(names) if name not in self._known]
        if not new:
            return
        header = "" if self.path.exists() else ("# files written by bemtrack track; "
                                                 "--force deletes these and nothing else\n")
        try:
            with open(self.path, "a", encoding="utf-8") as fh:
                fh.write(header + "".join(f"{name}\n" for name in new))
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:
            raise OutputError(describe_os_error(exc, self.path, "cannot write")) from None
        self._known.update(new)


def _legacy_run(run_dir: Path) -> bool:
    """A run folder of a bemtrack from before the manifest: its run.json says so."""
    try:
        info = json.loads((run_dir / "run.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(info, dict) and {"versions", "config", "sequence"} <= set(info)


def clear_run_files(run_dir: Path, result_names) -> None:
    """``--force``: delete what bemtrack wrote in RUN_DIR and nothing else.

    With a manifest, exactly the files it lists (plus the temporary files of an interrupted
    atomic write of those names); for a run folder of an older bemtrack (a run.json of ours, no
    manifest), ``result_names`` and the ``overlays/NNN.png`` files. A folder holding files with
    those names that bemtrack did not record writing is refused: they are someone else's.
    Foreign files are never touched; ``overlays/`` is removed only when it ends up empty.
    """
    run_dir = Path(run_dir)
    listed = read_manifest(run_dir)
    if listed is None:
        present = [name for name in result_names if (run_dir / name).exists() or (run_dir / name).is_symlink()]
        if not present:
            return
        if not _legacy_run(run_dir):
            raise BemtrackError(f"{run_dir}: holds {', '.join(present)} that bemtrack did not write "
                                f"(no {MANIFEST_NAME} and no run.json of a bemtrack run); --force only "
                                "replaces bemtrack's own files. Move them away or choose another -o")
        overlays = run_dir / "overlays"
        listed = [name for name in result_names if name != "overlays"]
        if overlays.is_dir() and not overlays.is_symlink():
            listed += [f"overlays/{p.name}" for p in overlays.iterdir() if OVERLAY_NAME.match(p.name)]
    for relative in listed:
        target = _inside(run_dir, relative)
        if target is None:
            continue
        for path in [target, *target.parent.glob(f".{glob_escape(target.name)}.*.tmp")]:
            if path.is_symlink() or path.is_file():
                _unlink(path)
    overlays = run_dir / "overlays"
    if overlays.is_dir() and not overlays.is_symlink():
        with contextlib.suppress(OSError):
            overlays.rmdir()                    # only when nothing foreign is left in it
    _unlink(run_dir / MANIFEST_NAME)


def remove_stale_temporaries(run_dir: Path, result_names) -> None:
    """Delete the temporary files of atomic writes (``.NAME.*.tmp``) that a killed run left
    beside ``result_names`` and the overlays. Only called while holding the lock, so no live
    writer owns them."""
    run_dir = Path(run_dir)
    candidates = [p for name in result_names for p in run_dir.glob(f".{glob_escape(name)}.*.tmp")]
    overlays = run_dir / "overlays"
    if overlays.is_dir() and not overlays.is_symlink():
        temporary = re.compile(r"^\.\d{3,}\.png\..*\.tmp$")       # .NNN.png.<random>.tmp of write_png
        candidates += [p for p in overlays.iterdir() if temporary.match(p.name)]
    for path in candidates:
        if path.is_file() and not path.is_symlink():
            _unlink(path)


def glob_escape(name: str) -> str:
    return re.sub(r"([*?\[])", r"[\1]", name)


def _inside(run_dir: Path, relative: str) -> Path | None:
    """RUN_DIR/relative when it stays inside RUN_DIR (a manifest is a file a user can edit)."""
    parts = Path(relative).parts
    if not parts or Path(relative).is_absolute() or ".." in parts:
        log.warning("%s: ignoring %r (not a path inside the run folder)", run_dir / MANIFEST_NAME, relative)
        return None
    return run_dir.joinpath(*parts)


def _unlink(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass
    except OSError as exc:
        raise OutputError(describe_os_error(exc, path, "cannot delete")) from None


def refuse_symlinks(run_dir: Path, names) -> None:
    """bemtrack writes its own files; a symbolic link in their place would redirect a write (or an
    overlay folder) somewhere else, e.g. over another run's or the sequence's files."""
    for name in names:
        path = Path(run_dir) / name
        if path.is_symlink():
            raise BemtrackError(f"{path}: is a symbolic link (to {os.readlink(path)}); bemtrack "
                                f"writes {name} itself. Remove the link or choose another -o")
