"""BLAS threads while frames are tracked and batch rows run.

The tracker's linear algebra is small (a 44×44 normal matrix from ~1000 rows, matrix-vector
products with the (2M, m) mode matrix): a second BLAS thread does not shorten it. What it does is
spin. OpenBLAS's worker threads busy-wait for the next call, so with its default two threads a
`bemtrack track` run used two cores' CPU time for one core's work (bundled gripper, least and
median of 12 passes: 8.0–8.7 ms of CPU a frame for 4.0–4.2 ms of wall; 5.5–6.0 ms of CPU with
one thread), and the spinning thread took the second core from whatever ran beside it. On a loaded machine it was
worse: a 1102×44 ``ssyrk`` took 74 µs median but 0.6–3.9 ms mean (p99 8–44 ms) with two threads
while another process ran, 78–87 µs mean with one (README "Speed", 2026-12-22). So tracking
(``api.track_iter``) and batch rows hold BLAS at one thread, through threadpoolctl.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run with a single BLAS thread (threadpoolctl), restoring the previous limit afterwards.

    Besides the speed (module docstring), results do not depend on the thread count: a
    multi-threaded BLAS sums in another order and changes the last bits. Dask workers start with
    one BLAS thread (``OMP_NUM_THREADS=1`` …), so pinning every executor and `bemtrack track`
    to one thread makes a run's CSVs byte-identical whichever way it ran.
    """
    controller = _threadpool_controller()
    if controller is None or _single_threaded(controller):
        yield
        return
    with controller.limit(limits=1, user_api="blas"):
        yield


def _single_threaded(controller) -> bool:
    """Every BLAS already at one thread (a Dask worker, a worker forked under the limit): then
    the limit is not set again, because setting OpenBLAS's thread count makes it start its
    threads, which in a freshly forked worker spin ~0.1 s of CPU each before they sleep."""
    return all(lib.num_threads == 1 for lib in controller.select(user_api="blas").lib_controllers)


@functools.lru_cache(maxsize=1)
def _threadpool_controller():
    """One threadpoolctl controller per process: building one scans the loaded libraries, ~1 ms,
    which ``threadpool_limits`` would pay on every call. Created at the first use, after numpy's,
    scipy's and OpenCV's BLAS are loaded. None if threadpoolctl is missing (a broken install: it
    is a dependency), and then BLAS keeps its own thread count."""
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:
        return None
    return ThreadpoolController()
