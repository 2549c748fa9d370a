"""Worker processes for one study: its headers and its scans on every core.

A study's files are independent until their headers are grouped into series, and its scans are
independent until the sweep is fitted, so both steps can run in parallel.  The pool is *forked*
from the running process (numpy, OpenCV and needlect are already imported, so a worker starts in
milliseconds and holds only the scan it measures); where forking is not available (not POSIX) or
not safe (macOS; other threads are running, whose locks a fork would copy mid-flight) the work
runs in this process, one file and one scan at a time.  The results are the same either way: the
workers run the same pure functions.

``needlect batch`` runs one study per worker and so measures each study with ``workers=1``.

Ctrl-C is the parent's: a terminal sends SIGINT to the whole job, workers included, and a
worker interrupted while it holds the pool's queue (waiting for work, or handing a result
back) leaves the other workers, and the parent that waits for them, blocked for ever.  So the
workers ignore it from the moment they are forked; the parent stops, cancels the scans not
started and waits for the ones being measured.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from typing import Any, TypeVar

from needlect.errors import WorkerError

T = TypeVar("T")


#: The environment variables that set how many threads a BLAS library starts when it is loaded
#: (numpy's and SciPy's OpenBLAS, Intel MKL).
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread() -> None:
    """Have the BLAS libraries loaded from now on run in the calling thread alone, unless the
    environment already says otherwise; call it before numpy is imported (it reads these
    variables once, when it loads its OpenBLAS).

    numpy's OpenBLAS starts a thread per core and keeps them spinning for a while after every
    call.  needlect's linear algebra is small (3x3 systems, SVDs of a few columns, N x 3
    products), so those threads do no useful work, and they take the cores from the scan
    workers: on this 2-core machine a calibration of 11 scans of 512x512x40 used 2.9 CPU
    seconds in 1.8 s with them and 1.5 CPU seconds in 1.1 s with one BLAS thread (2 workers;
    one process, ``--jobs 1``: 1.5 s against 1.2 s).  Parallelism comes from the workers
    (:func:`study_pool`); OpenCV's own pool is kept to one thread there as well
    (:func:`single_threaded_opencv`).  The ``needlect`` command calls this first
    (:func:`needlect.app.cli.run`); a notebook or a program that imports needlect decides for
    itself.
    """
    for name in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(name, "1")


def default_workers() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def available_memory_bytes() -> int | None:
    """The memory the system can give without swapping (Linux: MemAvailable), else None."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:  # noqa: PTH123
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def capped_workers(requested: int | None) -> tuple[int, str | None]:
    """How many worker processes to start for ``requested`` (None: as many as fit), and a note
    when fewer than requested: at most the cores this process may run on, and as many as
    :data:`~needlect.limits.WORKER_MEMORY_BYTES` each fit in the available memory."""
    from needlect.limits import WORKER_MEMORY_BYTES

    cores = default_workers()
    cap, why = cores, f"{cores} core(s) here"
    memory = available_memory_bytes()
    if memory is not None:
        by_memory = max(1, memory // WORKER_MEMORY_BYTES)
        if by_memory < cap:
            cap = by_memory
            why = (
                f"{memory / 2**30:.1f} GiB of memory available, "
                f"{WORKER_MEMORY_BYTES / 2**20:.0f} MiB per worker"
            )
    if requested is None:
        return cap, None
    if requested <= cap:
        return requested, None
    return cap, f"--jobs {requested}: capped at {cap} worker(s) ({why})"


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
    with _no_opencv_threads():
        pool = _StudyPool(
            max_workers=workers,
            mp_context=multiprocessing.get_context("fork"),
            initializer=_init_worker,
            initargs=(os.getpid(),),
        )
        try:
            yield pool
        except BrokenProcessPool as exc:
            raise WorkerError(
                "a worker process died while reading or measuring the scans (killed by a "
                "signal, e.g. by the system when out of memory); nothing was written; rerun "
                f"with --jobs 1 to measure in one process ({exc})"
            ) from exc
        finally:
            # the results are in (or an error is on its way up): do not wait for queued work
            pool.cancel_queued()
            pool.shutdown(wait=True)


class _StudyPool(ProcessPoolExecutor):
    """A process pool that cancels its queued work itself before it shuts down.

    ``shutdown(cancel_futures=True)`` would do that, but on Python 3.11 it hangs for ever after
    a job failed to pickle (CPython issue 116685): a needlect bug that put something unpicklable
    into a job would freeze the command instead of ending it with the error."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._submitted: list[Future[Any]] = []

    def submit(self, fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> Future[T]:
        with _sigint_deferred():  # the first submit forks the workers
            future = super().submit(fn, *args, **kwargs)
        self._submitted.append(future)
        return future

    def cancel_queued(self) -> None:
        """Cancel every job not yet started (the ones already handed to a worker run out)."""
        for future in self._submitted:
            future.cancel()
        self._submitted.clear()


@contextmanager
def _sigint_deferred() -> Iterator[None]:
    """Hold Ctrl-C back until the block is done, then raise it (in the main thread; elsewhere
    nothing changes).

    A pool forks its workers as work is submitted: a KeyboardInterrupt raised there, in the
    parent (inside multiprocessing's or logging's fork hooks, which swallow it, so the command
    runs on) or in a worker before it ignores the signal (:func:`_init_worker`; a worker
    inherits the handler of the moment), is lost or traces back.  While the block runs, the
    handler only notes the signal."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    hits: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: hits.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if hits and callable(previous):
        previous(signal.SIGINT, None)


@contextmanager
def _no_opencv_threads() -> Iterator[None]:
    """Stop OpenCV's thread pool in this process while workers may be forked from it.

    OpenCV starts its own threads (not Python's: :func:`can_fork` cannot see them) the first
    time a call here runs in parallel, e.g. a volume loaded or measured in this process before.
    A fork copies the pool's state but not its threads, and the worker then waits forever for
    them on its first OpenCV call.  One thread stops the pool; the previous number is restored
    when the workers are gone (the pool forks them as work arrives, not all at the start)."""
    import cv2

    n = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(n)


def _import_worker_modules() -> None:
    """Import what the workers use before they are forked, so that they inherit it instead of
    each importing it again.  Not pydicom: plain files are read without it
    (:mod:`needlect.io.dicomraw`), and a worker that meets another kind imports it then."""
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
    every core, and its own thread pool would oversubscribe them.  Ctrl-C is the parent's (see
    the module's docstring): the worker ignores it.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    single_threaded_opencv()
    if not _die_with_parent():
        threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()
    if os.getppid() != parent_pid:  # the parent died before the death signal was armed
        os._exit(1)


def single_threaded_opencv() -> None:
    """Keep OpenCV to one thread in a worker process (the workers already fill the cores)."""
    import cv2

    cv2.setNumThreads(1)


def reuse_freed_memory() -> bool:
    """Let this process reuse the memory of the arrays it frees instead of handing it back to
    the system; True where that was set (glibc, i.e. Linux), False elsewhere (nothing changes).

    glibc's malloc serves a block over its threshold (128 kB to 32 MB, adjusted as it goes) with
    fresh pages from the kernel and unmaps them when the block is freed.  A calibration
    allocates one volume after another (42 MB for 512x512x40 in float32, and the detector's
    full-volume arrays), so every scan starts on untouched pages that the kernel must fault in
    and zero: 14 ms for 42 MB on this machine, a tenth of a scan's time.  With the thresholds
    raised to 1 GiB a freed volume stays in the heap and the next scan's volume reuses its
    pages.  The peak memory is the same (one scan at a time); the process just keeps it until
    it exits.  Set by needlect's own processes (the CLI and its workers), never on import.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        m_trim_threshold, m_mmap_threshold = -1, -3
        limit = 1 << 30
        return bool(libc.mallopt(m_mmap_threshold, limit) == 1) and bool(
            libc.mallopt(m_trim_threshold, limit) == 1
        )
    except (OSError, AttributeError):  # not glibc (e.g. musl has no mallopt)
        return False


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
