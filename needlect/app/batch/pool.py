"""A batch's studies run: in this process, in a pool of worker processes started from a fork
server, or on a Dask distributed cluster, the rows called back as the studies finish."""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import (
    FIRST_COMPLETED,
    BrokenExecutor,
    Future,
    ProcessPoolExecutor,
    wait,
)
from contextlib import contextmanager
from typing import Any

from needlect.app.batch.plan import StudyJob
from needlect.app.batch.study import run_study, unchanged_outcome
from needlect.app.batch.summary import EXIT_INTERNAL_ERROR, BatchResult, StudyOutcome
from needlect.errors import InvalidInputError
from needlect.workers import default_workers, reuse_freed_memory, single_threaded_opencv

#: How long to try to reach a Dask scheduler before giving up (seconds).
DASK_CONNECT_TIMEOUT_S = 10.0


#: Modules the worker processes' fork server imports once, so each worker starts warm.
_WORKER_PRELOAD = (
    "needlect.app.batch.study",
    "needlect.app.pipeline",
    "needlect.detect",
    "needlect.io.pixels",
)


def _worker_init() -> None:
    """One thread per worker process: the workers already fill the cores, and OpenCV's own
    thread pool (the detector's per-slice morphology) would oversubscribe them.

    Ctrl-C is the parent's: a terminal sends SIGINT to the whole job, workers included, and a
    worker interrupted between a study's result and its batch state (or idle, waiting for work,
    where multiprocessing prints the interrupt's traceback) would leave a result the next run
    does not recognise as done.  The workers ignore it; the parent cancels the studies not
    started and waits for the ones being measured, which finish and are recorded whole.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    single_threaded_opencv()
    reuse_freed_memory()


def _worker_context() -> Any:
    """The multiprocessing context the batch's workers start from, or None to run the studies
    in this process.

    The workers fork from a fork server, a clean process that has imported the pipeline once
    (not from this process and its threads, e.g. a progress bar's).  multiprocessing starts
    that server, and its resource tracker, as ``python -c ...``, and Python puts the working
    folder first on the import path of a ``-c`` command: a ``needlect/`` (or ``multiprocessing/``)
    folder there, e.g. a study's own ``needlect/`` output folder, would be imported instead of
    the installed code.  So they are started here, at once, with ``PYTHONSAFEPATH=1`` (Python's
    ``-P``: nothing is put before the installed paths); the workers then take this process's
    import path.  Where the environment is ignored (``python -E`` without ``-P``) the workers
    are forked from this process when that is safe (:func:`needlect.workers.can_fork`), else
    the studies run here.
    """
    import multiprocessing as mp
    import sys

    from needlect.workers import can_fork

    if "forkserver" not in mp.get_all_start_methods():  # pragma: no cover  (Windows)
        return mp.get_context("spawn") if sys.flags.safe_path else None
    if sys.flags.ignore_environment and not sys.flags.safe_path:
        return mp.get_context("fork") if can_fork() else None
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(list(_WORKER_PRELOAD))
    _start_forkserver_safely()
    return ctx


def _start_forkserver_safely() -> None:
    """Start multiprocessing's fork server (and resource tracker) now, with the working folder
    off their import path (``PYTHONSAFEPATH=1`` in the environment they start with); a server
    already running is kept.  See :func:`_worker_context`."""
    from multiprocessing import forkserver

    before = os.environ.get("PYTHONSAFEPATH")
    os.environ["PYTHONSAFEPATH"] = "1"
    try:
        forkserver.ensure_running()
    finally:
        if before is None:
            del os.environ["PYTHONSAFEPATH"]
        else:
            os.environ["PYTHONSAFEPATH"] = before


def _iter_local(jobs: Sequence[StudyJob], n_jobs: int) -> Iterator[tuple[int, StudyOutcome]]:
    if n_jobs <= 1 or len(jobs) <= 1:
        for i, job in enumerate(jobs):
            yield i, run_study(job)
        return
    ctx = _worker_context()
    if ctx is None:  # no start method here keeps the working folder off the import path
        for i, job in enumerate(jobs):
            yield i, run_study(job)
        return
    n_workers = min(n_jobs, len(jobs))
    with ProcessPoolExecutor(
        max_workers=n_workers, mp_context=ctx, initializer=_worker_init
    ) as pool:
        # At most one study per worker is handed over at a time: a study given to the pool is
        # queued for a worker and can no longer be cancelled, so Ctrl-C stops the batch after
        # the studies being measured, not after a queue of others as well.
        futures: dict[Future[StudyOutcome], int] = {}
        waiting = iter(enumerate(jobs))
        with _sigint_as_flag() as interrupted:
            pending: set[Future[StudyOutcome]] = set()
            while True:
                while len(pending) < n_workers and not interrupted():
                    nxt = next(waiting, None)
                    if nxt is None:
                        break
                    i, job = nxt
                    try:
                        fut = pool.submit(run_study, job)
                    except BrokenExecutor as exc:  # a worker died: the rest cannot start
                        yield i, _worker_failed(job, exc)
                        continue
                    futures[fut] = i
                    pending.add(fut)
                if not pending:
                    break
                done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                for fut in sorted(done, key=futures.__getitem__):
                    yield futures[fut], _outcome_of(fut, jobs[futures[fut]])
            if interrupted():
                raise KeyboardInterrupt


@contextmanager
def _sigint_as_flag() -> Iterator[Callable[[], bool]]:
    """While waiting for the workers, Ctrl-C only sets a flag that the loop checks.

    A KeyboardInterrupt raised at an arbitrary point of a ``Condition.wait`` (what waiting for
    futures does) can leave the condition's lock released twice, and the batch then dies with
    "RuntimeError: release unlocked lock" instead of stopping cleanly.  Outside the main thread
    (where no signal handler can be set) the interrupt is left as it is.
    """
    hits: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return
    previous = signal.signal(signal.SIGINT, lambda signum, frame: hits.append(signum))
    try:
        yield lambda: bool(hits)
    finally:
        signal.signal(signal.SIGINT, previous)


def _outcome_of(fut: Any, job: StudyJob) -> StudyOutcome:
    """A finished future's row; a worker that died (or a lost Dask task) is an error row."""
    try:
        result: StudyOutcome = fut.result()
    except Exception as exc:
        return _worker_failed(job, exc)
    return result


def _worker_failed(job: StudyJob, exc: BaseException) -> StudyOutcome:
    return StudyOutcome(
        job.key,
        None,
        "error",
        EXIT_INTERNAL_ERROR,
        error=f"worker failed: {type(exc).__name__}: {exc}",
    )


def _iter_dask(jobs: Sequence[StudyJob], scheduler: str) -> Iterator[tuple[int, StudyOutcome]]:
    try:
        from distributed import Client
        from distributed import as_completed as dask_as_completed
    except ImportError as exc:  # pragma: no cover  (dask is an optional extra)
        raise InvalidInputError(
            "--scheduler needs Dask distributed: pip install 'needlect[dask]'"
        ) from exc
    try:
        client = Client(scheduler, timeout=DASK_CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise InvalidInputError(
            f"{scheduler}: cannot connect to the Dask scheduler: {exc}"
        ) from None
    with client:
        futures = {
            client.submit(run_study, job, key=f"needlect-{i}-{job.key}", pure=False): i
            for i, job in enumerate(jobs)
        }
        by_key = {f.key: i for f, i in futures.items()}
        for fut in dask_as_completed(list(futures), loop=client.loop):
            i = by_key[fut.key]
            yield i, _outcome_of(fut, jobs[i])


def run_batch(
    jobs: Sequence[StudyJob],
    *,
    n_jobs: int | None = None,
    scheduler: str | None = None,
    on_done: Callable[[StudyOutcome], None] | None = None,
) -> BatchResult:
    """Run every job and return the rows in the jobs' order.

    Parameters
    ----------
    jobs:
        from :func:`plan_jobs`.
    n_jobs:
        worker processes (default: the machine's cores); 1 runs the studies in this process.
    scheduler:
        a Dask distributed scheduler address (``tcp://HOST:PORT``): the studies run as Dask
        futures on its workers (which need needlect installed and the files visible at the same
        paths) instead of local processes.
    on_done:
        called with every row as its study finishes (in completion order), e.g. a progress bar.
    """
    n = default_workers() if n_jobs is None else max(1, int(n_jobs))
    rows: dict[int, StudyOutcome] = {}
    # the unchanged studies are skipped here, before any worker starts (a worker pool takes
    # longer to start than all the checks of an unchanged archive take)
    todo: list[int] = []
    for i, job in enumerate(jobs):
        stored = unchanged_outcome(job)
        if stored is None:
            todo.append(i)
            continue
        rows[i] = stored
        if on_done is not None:
            on_done(stored)
    pending = [jobs[i] for i in todo]
    if pending:
        it = _iter_dask(pending, scheduler) if scheduler else _iter_local(pending, n)
        for k, outcome in it:
            rows[todo[k]] = outcome
            if on_done is not None:
                on_done(outcome)
    return BatchResult([rows[i] for i in range(len(jobs))])
