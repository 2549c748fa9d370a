"""Running a study end to end and writing its result: what `calibrate`, `verify` and `batch` share.

Each run measures the study (needlect.pipeline), optionally records it for Rerun while the volumes
are alive, attaches provenance (version, command, options, manifest and input hashes), finishes
the recording, and writes the JSON result atomically.  If anything fails on the way, the
recording is aborted, so neither a half-written ``.rrd`` nor a result is left behind.  A viewer
(``spawn``) that cannot be opened is not such a failure when the recording also goes to a file:
the run completes and ``on_viewer_error`` is told why.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from needlect.calibrate import Method
from needlect.outputs.provenance import provenance
from needlect.outputs.report import result_record
from needlect.outputs.write import dumps, write_text_atomic
from needlect.pipeline import calibrate_study, verify_study
from needlect.results import CalibrationResult, VerificationResult, input_digests, input_files

Progress = Callable[[int, int, str], None]


def _provenance(argv: Sequence[str], options: dict[str, Any], result: Any, files: list[str]) -> Any:
    return provenance(
        argv=argv,
        options=options,
        manifest_path=result.study.manifest_path,
        manifest_sha256=result.study.manifest_sha256,
        input_files=files,
        root=result.study.root,
        known_digests=input_digests(result),
    )


def _viewer_error(recording: Any, on_viewer_error: Callable[[str], None] | None) -> None:
    """Tell ``on_viewer_error`` why the recording's viewer could not be opened, if it could not."""
    error = getattr(recording, "viewer_error", None)
    if error is not None and on_viewer_error is not None:
        on_viewer_error(error)


def run_calibration(
    study_dir: str | Path,
    out_dir: Path,
    *,
    argv: Sequence[str],
    method: Method = "subslice",
    exclude_outliers: bool = False,
    rrd_path: Path | None = None,
    spawn: bool = False,
    progress: Progress | None = None,
    workers: int = 1,
    on_viewer_error: Callable[[str], None] | None = None,
) -> tuple[CalibrationResult, str]:
    """Calibrate ``study_dir``, write ``out_dir/calibration.json``; the result and its JSON text."""
    recording = None
    if rrd_path is not None or spawn:
        from needlect.review import CalibrationRecording

        recording = CalibrationRecording(rrd_path=rrd_path, spawn=spawn)
    try:
        result = calibrate_study(
            study_dir,
            method=method,
            exclude_outliers=exclude_outliers,
            observer=recording.observe if recording is not None else None,
            progress=progress,
            workers=workers,
        )
        options = {
            "method": method,
            "exclude_outliers": exclude_outliers,
            "study_root": str(result.study.root.resolve()),
            "out": str(out_dir),
            "rrd": str(rrd_path) if rrd_path else None,
        }
        result = replace(result, provenance=_provenance(argv, options, result, input_files(result)))
        if recording is not None:
            recording.finish(result)
    except BaseException:
        if recording is not None:
            recording.abort()  # no half-written recording is left behind
        raise
    text = dumps(result_record(result))
    write_text_atomic(out_dir / "calibration.json", text)
    _viewer_error(recording, on_viewer_error)
    return result, text


def run_verification(
    study_dir: str | Path,
    out_dir: Path,
    *,
    argv: Sequence[str],
    tolerance_mm: float | None = None,
    tolerance_deg: float | None = None,
    rrd_path: Path | None = None,
    spawn: bool = False,
    progress: Progress | None = None,
    workers: int = 1,
    on_viewer_error: Callable[[str], None] | None = None,
) -> tuple[VerificationResult, str]:
    """Verify ``study_dir``, write ``out_dir/verification.json``; the result and its JSON text."""
    recording = None
    if rrd_path is not None or spawn:
        from needlect.review_verify import VerificationRecording

        recording = VerificationRecording(rrd_path=rrd_path, spawn=spawn)
    try:
        result = verify_study(
            study_dir,
            tolerance_mm=tolerance_mm,
            tolerance_deg=tolerance_deg,
            observer=recording.observe if recording is not None else None,
            progress=progress,
            workers=workers,
        )
        options = {
            "tolerance_mm": tolerance_mm,
            "tolerance_deg": tolerance_deg,
            "out": str(out_dir),
            "rrd": str(rrd_path) if rrd_path else None,
        }
        result = replace(
            result,
            provenance=_provenance(argv, options, result, input_files(result)),
        )
        if recording is not None:
            recording.finish(result)
    except BaseException:
        if recording is not None:
            recording.abort()
        raise
    text = dumps(result_record(result))
    write_text_atomic(out_dir / "verification.json", text)
    _viewer_error(recording, on_viewer_error)
    return result, text
