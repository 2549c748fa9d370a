"""Running a study end to end and writing its result: what `calibrate`, `verify` and `batch` share.

Each run measures the study (:mod:`needlect.app.pipeline`), optionally records it for Rerun
while the volumes are alive, attaches provenance (version, command, options, manifest and input
hashes), finishes the recording, and writes the JSON result atomically.  If anything fails on
the way, the recording is aborted, so neither a half-written ``.rrd`` nor a result is left
behind.  A viewer (``spawn``) that cannot be opened is not such a failure when the recording
also goes to a file: the run completes and ``on_viewer_error`` is told why.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar

from needlect.app.pipeline import Observer, calibrate_mount_study, calibrate_study, verify_study
from needlect.calibrate import Method
from needlect.outputs.markups import markups_document, markups_name
from needlect.outputs.provenance import provenance
from needlect.outputs.report import result_record
from needlect.outputs.sr import sr_name
from needlect.outputs.write import dumps, write_text_atomic
from needlect.results import (
    CalibrationResult,
    MountCalibrationResult,
    ScanResult,
    VerificationResult,
    input_digests,
    input_files,
)
from needlect.verify import CalibrationUncertainty
from needlect.volume import CTVolume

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


Result = TypeVar("Result", CalibrationResult, MountCalibrationResult, VerificationResult)


class Recording(Protocol):
    """What the run path needs of a Rerun recording (:mod:`needlect.outputs.review`)."""

    def observe(self, i: int, s: ScanResult, volume: CTVolume | None) -> None: ...
    def finish(self, result: Any) -> None: ...
    def abort(self) -> None: ...


@dataclass(frozen=True)
class StudyKind(Generic[Result]):
    """What one kind of study brings to the one run path (:func:`run_study`).

    ``measure`` runs the study (``study_dir, observer, progress, workers``) to its result;
    ``options`` gives the options its provenance records, from the result; ``recording`` makes
    its Rerun recording (``rrd_path, spawn``); ``name`` names its files (``NAME.json``,
    ``NAME.mrk.json``, ``NAME.sr.dcm``, ``NAME.rrd``).
    """

    name: str
    measure: Callable[[str | Path, Observer | None, Progress | None, int], Result]
    options: Callable[[Result], dict[str, Any]]
    recording: Callable[[Path | None, bool], Recording]

    @property
    def json_name(self) -> str:
        return f"{self.name}.json"

    @property
    def markups_name(self) -> str:
        """The 3D Slicer markups file beside the JSON (:mod:`needlect.outputs.markups`)."""
        return markups_name(self.name)

    @property
    def sr_name(self) -> str:
        """The DICOM SR beside the JSON with ``--sr`` (:mod:`needlect.outputs.sr`)."""
        return sr_name(self.name)


def calibration_kind(
    method: Method = "subslice", exclude_outliers: bool = True
) -> StudyKind[CalibrationResult]:
    """An offset sweep calibrated (:func:`needlect.app.pipeline.calibrate_study`)."""

    def measure(
        study_dir: str | Path, observer: Observer | None, progress: Progress | None, workers: int
    ) -> CalibrationResult:
        return calibrate_study(
            study_dir,
            method=method,
            exclude_outliers=exclude_outliers,
            observer=observer,
            progress=progress,
            workers=workers,
        )

    def options(result: CalibrationResult) -> dict[str, Any]:
        return {
            "method": method,
            "exclude_outliers": exclude_outliers,
            "study_root": str(result.study.root.resolve()),
        }

    def recording(rrd_path: Path | None, spawn: bool) -> Recording:
        from needlect.outputs.review.calibration import CalibrationRecording

        return CalibrationRecording(rrd_path=rrd_path, spawn=spawn)

    return StudyKind("calibration", measure, options, recording)


def mount_kind() -> StudyKind[MountCalibrationResult]:
    """A mount sweep calibrated: the whole rotation CT ← robot world
    (:func:`needlect.app.pipeline.calibrate_mount_study`); its files are ``calibration.*``."""

    def measure(
        study_dir: str | Path, observer: Observer | None, progress: Progress | None, workers: int
    ) -> MountCalibrationResult:
        return calibrate_mount_study(
            study_dir, observer=observer, progress=progress, workers=workers
        )

    def options(result: MountCalibrationResult) -> dict[str, Any]:
        return {"study_root": str(result.study.root.resolve())}

    def recording(rrd_path: Path | None, spawn: bool) -> Recording:
        from needlect.outputs.review.mount import MountRecording

        return MountRecording(rrd_path=rrd_path, spawn=spawn)

    return StudyKind("calibration", measure, options, recording)


def verification_kind(
    tolerance_mm: float | None = None,
    tolerance_deg: float | None = None,
    calibration: CalibrationUncertainty | None = None,
    tip_se_mm: float = 0.2,
) -> StudyKind[VerificationResult]:
    """A position or posture check verified (:func:`needlect.app.pipeline.verify_study`),
    with a ``calibration`` judged against its expected errors."""

    def measure(
        study_dir: str | Path, observer: Observer | None, progress: Progress | None, workers: int
    ) -> VerificationResult:
        return verify_study(
            study_dir,
            tolerance_mm=tolerance_mm,
            tolerance_deg=tolerance_deg,
            observer=observer,
            progress=progress,
            workers=workers,
            calibration=calibration,
            tip_se_mm=tip_se_mm,
        )

    def options(result: VerificationResult) -> dict[str, Any]:
        base: dict[str, Any] = {"tolerance_mm": tolerance_mm, "tolerance_deg": tolerance_deg}
        if calibration is not None:  # a plain verify's options stay as they were
            base |= {"calibration": calibration.source, "tip_se_mm": tip_se_mm}
        return base

    def recording(rrd_path: Path | None, spawn: bool) -> Recording:
        from needlect.outputs.review.verification import VerificationRecording

        return VerificationRecording(rrd_path=rrd_path, spawn=spawn)

    return StudyKind("verification", measure, options, recording)


def run_study(
    kind: StudyKind[Result],
    study_dir: str | Path,
    out_dir: Path,
    *,
    argv: Sequence[str],
    rrd_path: Path | None = None,
    spawn: bool = False,
    progress: Progress | None = None,
    workers: int = 1,
    on_viewer_error: Callable[[str], None] | None = None,
    sr: bool = False,
) -> tuple[Result, str]:
    """Run ``study_dir`` as ``kind`` and write ``out_dir/NAME.json`` and the 3D Slicer markups
    ``out_dir/NAME.mrk.json`` beside it, and with ``sr`` the DICOM SR ``out_dir/NAME.sr.dcm``
    (highdicom is needed: checked before anything is measured); the result and its JSON text
    (see the module docstring)."""
    if sr:
        from needlect.outputs.sr import require_highdicom

        require_highdicom()
    recording = kind.recording(rrd_path, spawn) if rrd_path is not None or spawn else None
    try:
        result = kind.measure(
            study_dir, recording.observe if recording is not None else None, progress, workers
        )
        options = {
            **kind.options(result),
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
    markups = dumps(markups_document(result))
    document = None
    if sr:
        from needlect.outputs.sr import sr_document

        document = sr_document(result)
    write_text_atomic(out_dir / kind.json_name, text)
    write_text_atomic(out_dir / kind.markups_name, markups)
    if sr:
        from needlect.outputs.sr import write_sr

        if document is not None:
            write_sr(out_dir / kind.sr_name, document)
        else:  # no scan has a series to report on: no earlier run's SR is left beside it
            (out_dir / kind.sr_name).unlink(missing_ok=True)
    _viewer_error(recording, on_viewer_error)
    return result, text
