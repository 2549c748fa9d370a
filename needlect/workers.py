"""Worker processes for one study: its headers and its scans on every core.

A study's files are independent until their headers are grouped into series, and its scans are
independent until the sweep is fitted, so both steps can run in parallel.  The pool is *forked*
from the running process (numpy, OpenCV and needlect are already imported, so a worker starts in
milliseconds and holds only the scan it measures); where forking is not available (not POSIX) or
not safe (macOS; other threads are running, whose locks a fork would copy mid-flight) the work
runs in this process, one file and one scan at a time.  The results are the same either way: the
workers run the same pure functions.

``needlect batch`` runs one study per worker and so measures each study with ``workers=1``.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from typing import TypeVar

from needlect.errors import WorkerError

T = TypeVar("T")


def default_workers() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def can_fork() -> bool:
    """Whether a forked worker pool is available and safe here: a POSIX system other than macOS
    (where system frameworks, e.g. an Accelerate-backed numpy, are not safe to use after a fork
    without exec; Python itself stopped forking there by default) and no other threads."""
    return (
        sys.platform != "darwin"
        and "fork" in multiprocessing.get_all_start_methods()
        and threading.active_count() == 1
    )


@contextmanager
def study_pool(workers: int) -> Iterator[Executor | None]:
    """A forked pool of ``workers`` processes, or None when one process is asked for or a fork is
    not possible (see :func:`can_fork`)."""
    if workers <= 1 or not can_fork():
        yield None
        return
    _import_worker_modules()
    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("fork"),
        initializer=_init_worker,
        initargs=(os.getpid(),),
    )
    try:
        yield pool
    except BrokenProcessPool as exc:
        raise WorkerError(
            "a worker process died while reading or measuring the scans (killed by a signal, "
            f"e.g. by the system when out of memory); nothing was written; rerun with --jobs 1 "
            f"to measure in one process ({exc})"
        ) from exc
    finally:
        # the results are in (or an error is on its way up): do not wait for queued work
        pool.shutdown(wait=True, cancel_futures=True)


def _import_worker_modules() -> None:
    """Import what the workers use before they are forked, so that they inherit it instead of
    each importing it again.  Not pydicom: plain files are read without it
    (:mod:`needlect.dicomraw`), and a worker that meets another kind imports it then."""
    import cc3d  # noqa: F401
    import cv2  # noqa: F401
    import numpy.ma  # noqa: F401  (numpy imports it on the first np.median: 35 ms)
    import xxhash  # noqa: F401


def _init_worker(parent_pid: int) -> None:
    """Tie the worker's life to its parent's and give it one thread.

    A worker whose parent is killed outright (SIGKILL, the out-of-memory killer) must not live
    on: it holds a volume's worth of memory and the parent's output pipes.  On Linux the kernel
    kills it with the parent (PR_SET_PDEATHSIG); elsewhere a watchdog thread notices that the
    parent is gone within half a second.  OpenCV runs single-threaded: the workers already use
    every core, and its own thread pool would oversubscribe them.
    """
    single_threaded_opencv()
    if not _die_with_parent():
        threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()
    if os.getppid() != parent_pid:  # the parent died before the death signal was armed
        os._exit(1)


def single_threaded_opencv() -> None:
    """Keep OpenCV to one thread in a worker process (the workers already fill the cores)."""
    import cv2

    cv2.setNumThreads(1)


def _die_with_parent() -> bool:
    """Ask Linux to SIGKILL this process when its parent dies; False where that is not possible."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        return bool(libc.prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0) == 0)
    except (OSError, AttributeError):
        return False


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(0.5)
    os._exit(1)


def chunked(items: Sequence[T], n_chunks: int) -> list[list[T]]:
    """``items`` cut into at most ``n_chunks`` contiguous pieces of near-equal length."""
    n = max(1, min(n_chunks, len(items)))
    size, extra = divmod(len(items), n)
    out: list[list[T]] = []
    start = 0
    for i in range(n):
        stop = start + size + (1 if i < extra else 0)
        out.append(list(items[start:stop]))
        start = stop
    return [c for c in out if c]
