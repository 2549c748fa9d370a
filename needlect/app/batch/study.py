"""One study of a batch: run on the path of its kind (calibrate an offset sweep, verify the
other kinds), its results and its state written, or its stored row returned when nothing it
depends on changed."""

from __future__ import annotations

import time
import traceback
from dataclasses import asdict
from pathlib import Path
from typing import Any

from needlect.app.batch.plan import StudyJob, input_fingerprint
from needlect.app.batch.summary import (
    EXIT_INTERNAL_ERROR,
    STATUS_OF_EXIT,
    StudyOutcome,
    outcome_from_result,
)
from needlect.errors import (
    EXIT_INVALID_INPUT,
    EXIT_MEASUREMENT_FAILED,
    EXIT_OK,
    InvalidInputError,
    NeedlectError,
)

STATE_NAME = "batch-state.json"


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
    from needlect.app.runs import calibration_kind, mount_kind, run_study, verification_kind
    from needlect.outputs.report import result_record

    kind: Any = (
        calibration_kind(job.method, job.exclude_outliers)  # type: ignore[arg-type]
        if kind_name in (None, "offset-sweep")
        else mount_kind()
        if kind_name == "mount-sweep"
        else verification_kind()
    )
    rrd_path = out_dir / f"{kind.name}.rrd" if job.rrd else None
    result, _ = run_study(kind, job.study_dir, out_dir, argv=job.argv, rrd_path=rrd_path, sr=job.sr)
    written = [kind.json_name, kind.markups_name]
    written += [rrd_path.name] if rrd_path else []
    # with --sr: the SR, unless no scan had a series to report on (then there is none)
    written += [kind.sr_name] if job.sr and (out_dir / kind.sr_name).is_file() else []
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
            STATUS_OF_EXIT.get(exc.exit_code, "error"),  # type: ignore[arg-type]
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


def _check_study_outputs(job: StudyJob, kind: str | None) -> None:
    """The study's own outputs may be written (before it is measured)."""
    from needlect.outputs import check_output_file, check_output_folder
    from needlect.outputs.markups import markups_name
    from needlect.outputs.sr import sr_name

    out = check_output_folder(job.out_dir, "--out")
    base = "calibration" if kind in (None, "offset-sweep", "mount-sweep") else "verification"
    names = [f"{base}.json", markups_name(base), STATE_NAME] + ([f"{base}.rrd"] if job.rrd else [])
    for name in names:
        check_output_file(out / name, "--out")
    if job.sr:
        check_output_file(out / sr_name(base), "--out", sr=True)
