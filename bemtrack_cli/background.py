"""Output work (overlay PNGs) on one worker thread, off the tracking loop's critical path, or
inline.

Drawing and encoding an overlay costs a fraction of tracking the frame; OpenCV, numpy and zlib
release the GIL while they do it, so for one `bemtrack track` it overlaps the next frame's fit
on a second core (:class:`BackgroundWriter`). A batch worker already has a core per row, so
there the same jobs run inline (:class:`InlineWriter`): a second thread per row would only
compete with the other workers' rows.

Guarantees, so that a run's files are the same as when written inline:

- jobs run one at a time in submission order (one worker, FIFO queue);
- at most ``max_pending`` jobs wait: a slow disk throttles the tracker instead of piling up frames
  in memory;
- :meth:`BackgroundWriter.close` (also on leaving a ``with`` block, e.g. after Ctrl-C) waits until
  every submitted job has run, so no file is missing or half-written when the run ends;
- an exception raised by a job is raised again, as the same exception object, in the main thread:
  by the next :meth:`~BackgroundWriter.submit` or by :meth:`~BackgroundWriter.close`. After a
  failure the remaining queued jobs are skipped and new ones are refused with that error.
"""

from __future__ import annotations

import contextlib
import queue
import threading
from collections.abc import Callable
from typing import Any

_STOP = object()


class BackgroundWriter:
    """Run callables in order on one daemon thread with a bounded queue.

    Parameters
    ----------
    max_pending : int
        Jobs that may wait for the worker; :meth:`submit` blocks while the queue is full.
    name : str
        Thread name (shows in debuggers and ``py-spy``).
    """

    def __init__(self, max_pending: int = 4, name: str = "bemtrack-writer"):
        if max_pending < 1:
            raise ValueError(f"max_pending must be >= 1, got {max_pending}")
        self._jobs: queue.Queue = queue.Queue(maxsize=max_pending)
        self._error: BaseException | None = None   # the first failure, set by the worker
        self._reported = False                      # raised in the main thread already
        self._closed = False
        self._thread = threading.Thread(target=self._work, name=name, daemon=True)
        self._thread.start()

    def submit(self, job: Callable[..., Any], *args: Any, **kwargs: Any) -> None:
        """Queue ``job(*args, **kwargs)``; blocks while ``max_pending`` jobs wait.

        Raises
        ------
        BaseException
            The exception of an earlier job that failed (every later submit raises it too).
        RuntimeError
            When the writer is closed.
        """
        if self._error is not None:
            self._reported = True
            raise self._error
        if self._closed:
            raise RuntimeError("BackgroundWriter is closed")
        self._jobs.put((job, args, kwargs))

    def close(self) -> None:
        """Wait for every queued job and stop the worker; raise a job's failure not raised yet.

        Safe to call more than once.
        """
        if not self._closed:
            self._closed = True
            self._jobs.put(_STOP)
            self._thread.join()
        if self._error is not None and not self._reported:
            self._reported = True
            raise self._error

    def _work(self) -> None:
        while True:
            item = self._jobs.get()
            if item is _STOP:
                return
            if self._error is not None:
                continue              # after a failure: drain the queue without running jobs
            job, args, kwargs = item
            try:
                job(*args, **kwargs)
            except BaseException as exc:   # noqa: BLE001 - handed to the main thread as is
                self._error = exc

    def __enter__(self) -> BackgroundWriter:  # noqa: PYI034 - no subclasses, no Self on 3.10
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
            return
        # Already unwinding (e.g. KeyboardInterrupt): still finish the files, but let the
        # original exception through rather than a later write error.
        with contextlib.suppress(Exception):
            self.close()


class InlineWriter:
    """:class:`BackgroundWriter`'s interface, running each job in the calling thread at once.

    For rows of a batch, where every core already runs a row: same files, same order, and a
    job's exception is raised by the :meth:`submit` that ran it (nothing is left to raise at
    :meth:`close`). After a failure every later submit raises that error again, as a
    :class:`BackgroundWriter` does.
    """

    def __init__(self) -> None:
        self._error: BaseException | None = None
        self._closed = False

    def submit(self, job: Callable[..., Any], *args: Any, **kwargs: Any) -> None:
        """Run ``job(*args, **kwargs)`` now; raise its exception (or an earlier job's)."""
        if self._error is not None:
            raise self._error
        if self._closed:
            raise RuntimeError("InlineWriter is closed")
        try:
            job(*args, **kwargs)
        except BaseException as exc:
            self._error = exc
            raise

    def close(self) -> None:
        """Nothing waits: every job ran in :meth:`submit`. Safe to call more than once."""
        self._closed = True

    def __enter__(self) -> InlineWriter:  # noqa: PYI034 - no subclasses, no Self on 3.10
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()
