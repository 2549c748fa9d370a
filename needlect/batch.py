"""Reprocess a whole archive of studies: find them, run each one, write a summary table.

:func:`find_studies` finds every study (a folder holding ``study.toml``) under a root; a study's
sub-folders belong to it and are not searched further.  :func:`run_batch` runs every study on an
executor (in this process, a pool of worker processes, or a Dask distributed cluster) and
calls back as each one finishes; :func:`write_summary` writes the table (CSV and Parquet).

Layout of the output folder ``OUT`` (default ``ROOT/needlect-batch``)::

    OUT/summary.csv, OUT/summary.parquet     one row per study (see SUMMARY_COLUMNS)
    OUT/<study path under ROOT>/calibration.json   (offset-sweep: as `needlect calibrate`)
    OUT/<study path under ROOT>/verification.json  (position-/posture-check: as `needlect verify`)
    OUT/<study path under ROOT>/calibration.mrk.json  (or verification.mrk.json: 3D Slicer markups)
    OUT/<study path under ROOT>/calibration.rrd    (or verification.rrd, with --rrd)
    OUT/<study path under ROOT>/batch-state.json   fingerprint of the inputs and the summary row

A study that fails (invalid input, a needle that cannot be measured, even an unexpected error)
does not stop the batch: its row carries the error.  Every file is written atomically
(:mod:`needlect.outputs.write`) and ``batch-state.json`` last, so a batch killed half way leaves no
half-written file and the next run redoes only the studies without a complete state.

**Resuming.**  A study is skipped when ``batch-state.json`` holds the same *fingerprint* as
now: the needlect version and a hash of its source code, the options that change the result,
the manifest's SHA-256, and the size and modification time (ns) of every file under the study
folder (except the study's own ``needlect/`` output folder of ``needlect calibrate`` and the
batch output folder).  A study that crashed with an unexpected error gets no state and is
rerun.  ``force=True`` reruns all.
"""

from __future__ import annotations

import csv
import functools
import io
import os
import signal
import stat
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import (
    FIRST_COMPLETED,
    BrokenExecutor,
    Future,
    ProcessPoolExecutor,
    wait,
)
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

from needlect import __version__
from needlect.errors import (
    EXIT_INVALID_INPUT,
    EXIT_MEASUREMENT_FAILED,
    EXIT_OK,
    InvalidInputError,
    NeedlectError,
)
from needlect.io.manifest import MANIFEST_NAME
from needlect.workers import default_workers, reuse_freed_memory, single_threaded_opencv

DEFAULT_OUT_NAME = "needlect-batch"
STATE_NAME = "batch-state.json"
#: The single-study commands' default output folder inside a study; not an input.
STUDY_OUTPUT_NAME = "needlect"
#: Exit code of a study that raised an unexpected (non-needlect) error: a bug, please report it.
EXIT_INTERNAL_ERROR = 1
#: How long to try to reach a Dask scheduler before giving up (seconds).
DASK_CONNECT_TIMEOUT_S = 10.0

Status = Literal["ok", "failed", "invalid", "error"]
_STATUS_OF_EXIT = {
    EXIT_OK: "ok",
    EXIT_MEASUREMENT_FAILED: "failed",
    EXIT_INVALID_INPUT: "invalid",
}


# --------------------------------------------------------------------------- discovery


def find_studies(root: str | Path, *, exclude: Sequence[str | Path] = ()) -> list[Path]:
    """Every folder under ``root`` (``root`` included) holding a ``study.toml``, sorted.

    Parameters
    ----------
    root:
        the archive folder.
    exclude:
        folders not to search (e.g. the batch's own output folder).

    Returns
    -------
    list of Path
        study folders, sorted by their path relative to ``root``.  The folders inside a study
        are its scans, so the search does not descend into a study.

    Raises
    ------
    InvalidInputError
        when ``root`` is not a folder.
    """
    base = Path(root)
    if not base.is_dir():
        raise InvalidInputError(f"{base}: no such folder")
    skip = {Path(e).resolve() for e in exclude}
    found: list[Path] = []
    for here, dirs, files in os.walk(base, followlinks=False):
        path = Path(here)
        if MANIFEST_NAME in files:
            found.append(path)
            dirs[:] = []
            continue
        dirs[:] = sorted(
            d for d in dirs if not d.startswith(".") and (path / d).resolve() not in skip
        )
    return sorted(found, key=lambda p: p.relative_to(base).as_posix())


def study_key(root: Path, study: Path) -> str:
    """The study's path relative to ``root`` (POSIX), or its folder name for ``root`` itself."""
    rel = study.resolve().relative_to(root.resolve()).as_posix()
    return study.resolve().name if rel == "." else rel


# --------------------------------------------------------------------------- fingerprint


@functools.cache
def code_fingerprint() -> str:
    """SHA-256 over needlect's own source files, so that an edited (unreleased) detector also
    invalidates old results, not only a new version number."""
    import hashlib

    h = hashlib.sha256()
    package = Path(__file__).resolve().parent
    for f in sorted(package.rglob("*")):
        if f.suffix in (".py", ".toml") and "__pycache__" not in f.parts:
            h.update(f.relative_to(package).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def input_fingerprint(
    study_dir: Path, *, options: dict[str, Any], exclude: Sequence[Path] = ()
) -> dict[str, Any]:
    """What a study's result depends on: version, options, manifest hash, file sizes/mtimes.

    Files are listed relative to ``study_dir``; the study's ``needlect/`` output folder and the
    folders in ``exclude`` are left out.
    """
    from needlect.outputs.provenance import sha256_file

    skip = {p.resolve() for p in exclude} | {(study_dir / STUDY_OUTPUT_NAME).resolve()}
    files: dict[str, list[int]] = {}
    for here, dirs, names in os.walk(study_dir, followlinks=False):
        path = Path(here)
        dirs[:] = sorted(d for d in dirs if (path / d).resolve() not in skip)
        for name in names:
            f = path / name
            try:
                st = f.stat()
            except OSError:
                continue
            files[f.relative_to(study_dir).as_posix()] = [st.st_size, st.st_mtime_ns]
    manifest = study_dir / MANIFEST_NAME
    return {
        "needlect_version": __version__,
        "needlect_code_sha256": code_fingerprint(),
        "options": dict(sorted(options.items())),
        "manifest_sha256": sha256_file(manifest) if _small_regular_file(manifest) else None,
        "files": dict(sorted(files.items())),
    }


def _small_regular_file(path: Path) -> bool:
    """A regular file (not a link out, a FIFO, ...) no larger than a manifest may be."""
    from needlect.limits import MAX_MANIFEST_BYTES

    try:
        st = path.lstat()
    except OSError:
        return False
    return stat.S_ISREG(st.st_mode) and st.st_size <= MAX_MANIFEST_BYTES


# --------------------------------------------------------------------------- one study


@dataclass(frozen=True)
class StudyJob:
    """One study to run: where it is, where its results go, and how to run it."""

    key: str
    study_dir: str
    out_dir: str
    method: str = "subslice"
    exclude_outliers: bool = False
    rrd: bool = False
    force: bool = False
    exclude: tuple[str, ...] = ()
    argv: tuple[str, ...] = ()

    @property
    def options(self) -> dict[str, Any]:
        """The options that change a study's result (part of its fingerprint)."""
        return {"method": self.method, "exclude_outliers": self.exclude_outliers, "rrd": self.rrd}


#: Columns of the summary table, in order.
SUMMARY_COLUMNS = (
    "path",
    "kind",
    "acquisition_date",
    "status",
    "exit_code",
    "theta_r_deg",
    "theta_r_ci95_lo_deg",
    "theta_r_ci95_hi_deg",
    "step_scale",
    "sweep_angle_error_deg",
    "max_angle_error_deg",
    "max_position_error_mm",
    "verdict",
    "n_scans",
    "n_failed_scans",
    "n_warnings",
    "error",
    "skipped",
    "seconds",
    "result",
)


@dataclass(frozen=True)
class StudyOutcome:
    """One row of the batch summary (see :data:`SUMMARY_COLUMNS`).

    ``status`` is ``ok``, ``failed`` (valid input, a measurement or the fit failed: exit 3),
    ``invalid`` (the input cannot be used: exit 2) or ``error`` (an unexpected error: exit 1).
    ``verdict`` is ``pass``/``fail`` against the study's tolerances (eq. 24/25), or empty when
    nothing could be judged.  ``result`` is the result JSON relative to the batch output folder.
    """

    path: str
    kind: str | None
    status: Status
    exit_code: int
    #: the result's ``acquisition_date`` (ISO ``YYYY-MM-DD``), None when it has none
    acquisition_date: str | None = None
    theta_r_deg: float | None = None
    theta_r_ci95_lo_deg: float | None = None
    theta_r_ci95_hi_deg: float | None = None
    #: the calibration's motion check: how far the needle moved per mm of y_W (1: exact steps)
    step_scale: float | None = None
    #: eq. 24 of the calibration's sweep direction (the mean of its scans' directions)
    sweep_angle_error_deg: float | None = None
    max_angle_error_deg: float | None = None
    max_position_error_mm: float | None = None
    verdict: str | None = None
    n_scans: int | None = None
    n_failed_scans: int | None = None
    n_warnings: int = 0
    error: str | None = None
    skipped: bool = False
    seconds: float = 0.0
    result: str | None = None

    def to_row(self) -> dict[str, Any]:
        """The summary row (plain Python values)."""
        return {name: getattr(self, name) for name in SUMMARY_COLUMNS}

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> StudyOutcome:
        """Inverse of :meth:`to_row` (unknown keys ignored)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in row.items() if k in names})


def _max(values: Sequence[Any]) -> float | None:
    vals = [float(v) for v in values if v is not None]
    return max(vals) if vals else None


def outcome_from_result(
    key: str, doc: dict[str, Any], exit_code: int, seconds: float, result: str | None
) -> StudyOutcome:
    """The summary row of a finished study from its result JSON (calibration or verification)."""
    scans = doc.get("scans") or []
    n_failed = sum(1 for s in scans if s.get("error"))
    n_warn = sum(len(s.get("warnings") or []) for s in scans) + len(doc.get("warnings") or [])
    ci = doc.get("theta_r_ci95_deg") or [None, None]
    errors = [s.get("error") for s in scans if s.get("error")]
    if doc.get("fit_error"):
        errors.append(doc["fit_error"])
    for name in ("verify_error", "error"):
        if doc.get(name):
            errors.append(doc[name])
    max_angle = doc.get("max_angle_error_deg")
    if max_angle is None:
        max_angle = _max([s.get("angle_error_deg") for s in scans])
    verdict: str | None = None
    if "within_tolerance" in doc:  # a verification
        judged_any = max_angle is not None or doc.get("max_position_error_mm") is not None
        if doc["within_tolerance"] is not None and judged_any:
            verdict = "pass" if doc["within_tolerance"] else "fail"
    else:
        judged = [s.get("within_angle_tolerance") for s in scans]
        judged = [j for j in judged if j is not None]
        if judged and exit_code == EXIT_OK:
            verdict = "pass" if all(judged) else "fail"
        elif judged and not all(judged):
            verdict = "fail"
    return StudyOutcome(
        path=key,
        kind=doc.get("kind"),
        acquisition_date=doc.get("acquisition_date"),
        status=_STATUS_OF_EXIT.get(exit_code, "error"),  # type: ignore[arg-type]
        exit_code=exit_code,
        theta_r_deg=doc.get("theta_r_deg"),
        theta_r_ci95_lo_deg=ci[0],
        theta_r_ci95_hi_deg=ci[1],
        step_scale=(doc.get("motion_check") or {}).get("step_scale"),
        sweep_angle_error_deg=(doc.get("sweep_direction") or {}).get("angle_error_deg"),
        max_angle_error_deg=max_angle,
        max_position_error_mm=doc.get("max_position_error_mm"),
        verdict=verdict,
        n_scans=len(scans) if scans else doc.get("n_scans"),
        n_failed_scans=n_failed,
        n_warnings=n_warn,
        error="; ".join(errors) if errors else None,
        seconds=round(seconds, 3),
        result=result,
    )


def _read_state(path: Path) -> dict[str, Any] | None:
    import json

    try:
        state = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return state if isinstance(state, dict) else None


def _kind_of(study_dir: Path) -> str | None:
    from needlect.io.manifest import load_study

    try:
        return load_study(study_dir).kind
    except NeedlectError:
        return None


def _run_kind(
    job: StudyJob, kind_name: str | None, out_dir: Path
) -> tuple[dict[str, Any], int, list[str]]:
    """Run one study on the run path of its kind (calibrate an offset sweep, verify the other
    kinds): its JSON, exit code and the files written."""
    from needlect.outputs.report import result_record
    from needlect.runs import calibration_kind, mount_kind, run_study, verification_kind

    kind: Any = (
        calibration_kind(job.method, job.exclude_outliers)  # type: ignore[arg-type]
        if kind_name in (None, "offset-sweep")
        else mount_kind()
        if kind_name == "mount-sweep"
        else verification_kind()
    )
    rrd_path = out_dir / f"{kind.name}.rrd" if job.rrd else None
    result, _ = run_study(kind, job.study_dir, out_dir, argv=job.argv, rrd_path=rrd_path)
    written = [kind.json_name, kind.markups_name]
    written += [rrd_path.name] if rrd_path else []
    return result_record(result), EXIT_MEASUREMENT_FAILED if result.failed else EXIT_OK, written


def _stored_outcome(state_path: Path, out_dir: Path, fingerprint: Any) -> StudyOutcome | None:
    """The row stored in ``state_path``, marked skipped, when it was written for the same
    ``fingerprint`` and every file it wrote is still there; else None."""
    state = _read_state(state_path)
    if state is None or state.get("fingerprint") != fingerprint:
        return None
    try:
        stored = StudyOutcome.from_row(dict(state.get("outcome") or {}))
    except TypeError:  # a state from another version of the row: rerun
        return None
    written_before = state.get("written") or []
    if not all((out_dir / f).is_file() for f in written_before):
        return None
    return StudyOutcome(**{**asdict(stored), "skipped": True})


def unchanged_outcome(job: StudyJob) -> StudyOutcome | None:
    """The stored row of a study whose inputs, options and needlect are unchanged since its
    last run (marked skipped), or None when it must run (``job.force``, no state, a change, or
    inputs that cannot be listed: running it says why).  Cheap (file sizes and times, the
    manifest's hash), so the batch checks every study before it starts any worker."""
    if job.force:
        return None
    try:
        fingerprint = input_fingerprint(
            Path(job.study_dir), options=job.options, exclude=[Path(e) for e in job.exclude]
        )
    except OSError:
        return None
    out_dir = Path(job.out_dir)
    return _stored_outcome(out_dir / STATE_NAME, out_dir, fingerprint)


def run_study(job: StudyJob) -> StudyOutcome:
    """Run one study (calibrate or verify by its kind), write its results, return its row.

    Never raises for a study's own failure: invalid input, a failed measurement and even an
    unexpected exception become the row's ``status``/``error``.  Skips the study (returning its
    stored row with ``skipped=True``) when its fingerprint is unchanged and ``job.force`` is off.
    """
    t0 = time.perf_counter()
    study_dir = Path(job.study_dir)
    out_dir = Path(job.out_dir)
    state_path = out_dir / STATE_NAME
    try:
        fingerprint = input_fingerprint(
            study_dir, options=job.options, exclude=[Path(e) for e in job.exclude]
        )
    except OSError as exc:
        return StudyOutcome(
            job.key, None, "invalid", EXIT_INVALID_INPUT, error=f"{study_dir}: {exc}"
        )
    if not job.force and (stored := _stored_outcome(state_path, out_dir, fingerprint)):
        return stored
    kind = _kind_of(study_dir)
    written: list[str] = []
    try:
        _check_study_outputs(job, kind)
    except InvalidInputError as exc:  # nothing is measured, nothing written (no state either)
        return StudyOutcome(job.key, kind, "invalid", EXIT_INVALID_INPUT, error=str(exc))
    try:
        doc, code, written = _run_kind(job, kind, out_dir)
        rel = (Path(job.key) / written[0]).as_posix() if written else None
        outcome = outcome_from_result(job.key, doc, code, time.perf_counter() - t0, rel)
    except NeedlectError as exc:
        outcome = StudyOutcome(
            job.key,
            kind,
            _STATUS_OF_EXIT.get(exc.exit_code, "error"),  # type: ignore[arg-type]
            exc.exit_code,
            error=str(exc),
            seconds=round(time.perf_counter() - t0, 3),
        )
    except Exception as exc:  # a bug: record it, do not store a state (rerun next time)
        tb = traceback.format_exception_only(type(exc), exc)[-1].strip()
        return StudyOutcome(
            job.key,
            kind,
            "error",
            EXIT_INTERNAL_ERROR,
            error=f"unexpected error: {tb}",
            seconds=round(time.perf_counter() - t0, 3),
        )
    from needlect.outputs.write import write_json_atomic

    try:
        write_json_atomic(
            state_path,
            {"fingerprint": fingerprint, "outcome": outcome.to_row(), "written": written},
        )
    except InvalidInputError as exc:
        outcome = StudyOutcome(**{**asdict(outcome), "error": f"{outcome.error or ''} {exc}"})
    return outcome


# --------------------------------------------------------------------------- executors


@dataclass
class BatchResult:
    """Every study's row (in the order of the studies) and the batch's exit code."""

    outcomes: list[StudyOutcome] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        """1 if any study hit an unexpected error, else 2 if any was invalid input, else 3 if
        any measurement failed, else 0."""
        codes = {o.exit_code for o in self.outcomes}
        for code in (EXIT_INTERNAL_ERROR, EXIT_INVALID_INPUT, EXIT_MEASUREMENT_FAILED):
            if code in codes:
                return code
        return EXIT_OK

    @property
    def failed(self) -> list[StudyOutcome]:
        """The rows of the studies that did not succeed."""
        return [o for o in self.outcomes if o.exit_code != EXIT_OK]


def plan_jobs(
    root: str | Path,
    out: str | Path | None = None,
    *,
    method: str = "subslice",
    exclude_outliers: bool = False,
    rrd: bool = False,
    force: bool = False,
    argv: Sequence[str] = (),
) -> tuple[Path, list[StudyJob]]:
    """The output folder (default ``ROOT/needlect-batch``) and one job per study under ``root``."""
    base = Path(root)
    out_dir = Path(out) if out is not None else base / DEFAULT_OUT_NAME
    studies = find_studies(base, exclude=[out_dir])
    jobs: list[StudyJob] = []
    for s in studies:
        key = study_key(base, s)
        jobs.append(
            StudyJob(
                key=key,
                study_dir=str(s),
                out_dir=str(out_dir / key),
                method=method,
                exclude_outliers=exclude_outliers,
                rrd=rrd,
                force=force,
                exclude=(str(out_dir),),
                argv=tuple(argv),
            )
        )
    return out_dir, jobs


#: Modules the worker processes' fork server imports once, so each worker starts warm.
_WORKER_PRELOAD = ("needlect.batch", "needlect.pipeline", "needlect.detect", "needlect.io.pixels")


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


# --------------------------------------------------------------------------- summary


def summary_csv(outcomes: Sequence[StudyOutcome]) -> str:
    """The summary table as CSV text (header row, then one row per study; empty = missing)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(SUMMARY_COLUMNS), lineterminator="\n")
    writer.writeheader()
    for o in outcomes:
        writer.writerow({k: "" if v is None else v for k, v in o.to_row().items()})
    return buf.getvalue()


def _arrow_table(outcomes: Sequence[StudyOutcome]) -> Any:
    import pyarrow as pa

    types = {
        "path": pa.string(),
        "kind": pa.string(),
        "acquisition_date": pa.string(),
        "status": pa.string(),
        "exit_code": pa.int32(),
        "verdict": pa.string(),
        "n_scans": pa.int32(),
        "n_failed_scans": pa.int32(),
        "n_warnings": pa.int32(),
        "error": pa.string(),
        "skipped": pa.bool_(),
        "result": pa.string(),
    }
    schema = pa.schema([(c, types.get(c, pa.float64())) for c in SUMMARY_COLUMNS])
    rows = [o.to_row() for o in outcomes]
    return pa.Table.from_pylist(rows, schema=schema)


#: The batch summary's files in the output folder.
SUMMARY_NAMES = ("summary.csv", "summary.parquet")


def check_outputs(out_dir: str | Path, jobs: Sequence[StudyJob]) -> None:
    """Refuse, before any study runs, a batch whose summary cannot be written: the output
    folder is not one (nor creatable), a summary's name is taken by something other than a
    regular file (:mod:`needlect.outputs`), or a study's output folder would take it (a study
    folder named ``summary.csv`` right under ROOT)."""
    from needlect.outputs import check_output_file, check_output_folder

    out = check_output_folder(out_dir, "--out")
    for job in jobs:
        top = Path(job.key).parts[0] if job.key else ""
        if top in SUMMARY_NAMES:
            raise InvalidInputError(
                f"{job.study_dir}: its results would go to {out / top}, the batch summary's "
                f"name; rename the folder or move it one level down"
            )
    for name in SUMMARY_NAMES:
        check_output_file(out / name, "--out")


def _check_study_outputs(job: StudyJob, kind: str | None) -> None:
    """The study's own outputs may be written (before it is measured)."""
    from needlect.outputs import check_output_file, check_output_folder
    from needlect.outputs.markups import markups_name

    out = check_output_folder(job.out_dir, "--out")
    base = "calibration" if kind in (None, "offset-sweep") else "verification"
    names = [f"{base}.json", markups_name(base), STATE_NAME] + ([f"{base}.rrd"] if job.rrd else [])
    for name in names:
        check_output_file(out / name, "--out")


def write_summary(out_dir: str | Path, outcomes: Sequence[StudyOutcome]) -> tuple[Path, Path]:
    """Write ``summary.csv`` and ``summary.parquet`` into ``out_dir`` (atomically)."""
    import pyarrow.parquet as pq

    from needlect.outputs.write import atomic_path, write_text_atomic

    out = Path(out_dir)
    csv_path = write_text_atomic(out / SUMMARY_NAMES[0], summary_csv(outcomes))
    pq_path = out / SUMMARY_NAMES[1]
    with atomic_path(pq_path) as tmp:
        pq.write_table(_arrow_table(outcomes), tmp)
    return csv_path, pq_path


def format_outcomes(outcomes: Sequence[StudyOutcome]) -> str:
    """A terminal table of the batch (one line per study)."""
    from needlect.summary import table

    def num(x: float | None, digits: int = 3) -> str:
        return "-" if x is None else f"{x:.{digits}f}"

    body = []
    for o in outcomes:
        ci = (
            f"[{num(o.theta_r_ci95_lo_deg)}, {num(o.theta_r_ci95_hi_deg)}]"
            if o.theta_r_ci95_lo_deg is not None
            else "-"
        )
        body.append(
            [
                o.path,
                o.kind or "-",
                o.status + (" (skipped)" if o.skipped else ""),
                num(o.theta_r_deg),
                ci,
                num(o.max_angle_error_deg),
                num(o.max_position_error_mm),
                o.verdict or "-",
                str(o.n_warnings),
                _short(o.error or ""),
            ]
        )
    text = table(
        [
            "study",
            "kind",
            "status",
            "θ_r °",
            "95% CI °",
            "max ang °",
            "max pos mm",
            "verdict",
            "warn",
            "error",
        ],
        body,
    )
    # the errors cut in the table, whole
    cut = [o for o in outcomes if o.error and _short(o.error) != o.error]
    if cut:
        text += "\n\nerrors:\n" + "\n".join(f"  {o.path}: {o.error}" for o in cut)
    return text


#: the error column's width in the batch's table; longer errors follow the table whole
ERROR_COLUMN_CHARS = 60


def _short(text: str, n: int = ERROR_COLUMN_CHARS) -> str:
    """``text`` cut to at most ``n`` characters at a word's end, with " …" where it was cut."""
    if len(text) <= n:
        return text
    head = text[: n - 2]
    cut = head.rsplit(" ", 1)[0] if " " in head else head
    return cut.rstrip(" ,;:") + " …"
