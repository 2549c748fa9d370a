"""Running a study: manifest -> series -> one volume at a time -> measurements -> result.

This is the seam between the file formats (manifest, DICOM) and the pure middle (detect,
calibrate).  Scans are loaded and measured one at a time, so only one volume is in memory; an
optional observer sees each volume while it is alive (the Rerun recording uses it).

A scan whose needle cannot be measured is a per-scan result carrying its error, not a crash: the
sweep is fitted from the scans that were measured (if at least three), and the command's exit code
says that a measurement failed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from needlect.calibrate import (
    METHODS,
    Calibration,
    Method,
    SweepEnds,
    angle_error_deg,
    axis_after_sweep,
    calibrate_sweep,
    length_consistency,
    sweep_ends,
)
from needlect.detect import NeedleMeasurement, measure_needle
from needlect.errors import DicomError, InvalidInputError, MeasurementError
from needlect.io.manifest import load_study, mount_problems, sweep_problems
from needlect.io.resolve import files_by_scan_folder, resolve_scans
from needlect.io.study import ResolvedScan, Scan, Study
from needlect.outputs.provenance import digest_bytes, digest_file
from needlect.results import (
    CalibrationResult,
    MountCalibrationResult,
    ScanResult,
    VerificationResult,
    scan_id,
)
from needlect.volume import CTVolume

if TYPE_CHECKING:
    from concurrent.futures import Executor, Future

    from needlect.verify import CalibrationUncertainty

#: The commanded needle of an offset sweep: vertical, root above, tip below (+y in LPS).
SWEEP_IDEAL_DIRECTION_CT = (0.0, 1.0, 0.0)
#: ... which the needle points within (deg): it hangs down the robot's vertical, which θ_r turns
#: about, so only the robot's stand (its tilt off level, a fraction of a degree on a CT room's
#: floor) turns it.  Of two needle-like objects that stand out alike (a cerclage wire or an ECG
#: lead beside the needle), the one within it is the needle where the other lies at least as
#: much further off (:func:`needlect.detect.choice.choose_needle`; 15° elsewhere, where an
#: uncompensated robot's needle may point θ_r off its command).
SWEEP_IDEAL_WITHIN_DEG = 5.0


Observer = Callable[[int, ScanResult, CTVolume | None], None]


def _ideal_direction(study: Study, scan: Scan) -> tuple[float, float, float] | None:
    if scan.ideal_direction_ct is not None:
        return scan.ideal_direction_ct
    if scan.phi_a_deg is not None and scan.phi_b_deg is not None:
        from needlect.verify import ideal_direction_ct

        d = ideal_direction_ct(scan.phi_a_deg, scan.phi_b_deg)
        return (float(d[0]), float(d[1]), float(d[2]))
    if study.kind == "offset-sweep":
        return SWEEP_IDEAL_DIRECTION_CT
    return None


def _ideal_within_deg(study: Study, ideal: tuple[float, float, float] | None) -> float | None:
    """How close to its ``ideal`` direction a scan's needle is known to point: an offset
    sweep's needle sent down the sweep's vertical, ``SWEEP_IDEAL_WITHIN_DEG``; None elsewhere."""
    if study.kind != "offset-sweep" or ideal is None:
        return None
    d = np.asarray(ideal, dtype=np.float64)
    sent_down = float(d @ SWEEP_IDEAL_DIRECTION_CT) >= (1.0 - 1e-9) * float(np.linalg.norm(d))
    return SWEEP_IDEAL_WITHIN_DEG if sent_down else None


def measure_scan(
    study: Study, resolved: ResolvedScan, loader: Callable[..., CTVolume]
) -> tuple[ScanResult, CTVolume | None]:
    """Load one scan's series and measure its needle; a failed measurement is a result."""
    scan = resolved.scan
    ideal = _ideal_direction(study, scan)
    files = tuple(getattr(resolved.series, "files", ()))
    if len(files) == 1:
        raise DicomError(
            f"{study.manifest_path}: {scan.where}: {scan.key} names series "
            f"{getattr(resolved.series, 'series_uid', '?')}, which has a single slice "
            f"({files[0]}): measuring a needle needs a stack of slices"
        )
    read: dict[str, str] = {}  # the digests of the files the loader read whole

    def record(path: str, content: bytes) -> None:
        read[path] = digest_bytes(content)

    volume = loader(resolved.series, on_whole_file=record)
    warnings = tuple(volume.warnings)
    digests = tuple((f, read.get(f) or digest_file(f)) for f in sorted(set(files)))
    try:
        m = measure_needle(
            volume,
            ideal_direction=np.asarray(ideal) if ideal is not None else None,
            bevel_face_mm=study.bevel_face_mm,
            needle_diameter_mm=study.needle_diameter_mm,
            ideal_within_deg=_ideal_within_deg(study, ideal),
        )
    except MeasurementError as exc:
        error = f"{scan.where}: {exc}"
        failed = ScanResult(
            scan, resolved.series, None, error, ideal, None, warnings, input_digests=digests
        )
        return failed, volume
    angle = angle_error_deg(m.direction, ideal) if ideal is not None else None
    result = ScanResult(
        scan, resolved.series, m, None, ideal, angle, warnings, input_digests=digests
    )
    return result, volume


def _measure_in_worker(job: tuple[Study, ResolvedScan]) -> ScanResult:
    """One scan measured in a worker process: only the result travels back, not the volume."""
    from needlect.io.pixels import load_series

    result, _ = measure_scan(job[0], job[1], load_series)
    return result


def apply_calibration(scans: Sequence[ScanResult], cal: Calibration) -> list[ScanResult]:
    """The study's scans with what the sweep's calibration says of each
    (:func:`needlect.calibrate.calibrate_sweep`, given the scans in this order): a
    contradicting one ``rejected``, departing ones their warnings, and the fitted ones their
    place in the fit and their ends on the sweep's lines."""
    out = list(scans)
    for i, s in enumerate(out):
        if s.measurement is None:
            continue
        reason = cal.rejected[i]
        out[i] = replace(
            s,
            rejected=None if reason is None else f"{s.scan.where}: {reason}; left out",
            consistency_warnings=cal.consistency_warnings[i],
        )
    fit = cal.fit
    if fit is None:
        return out
    for k, i in enumerate(cal.fitted):
        m = out[i].measurement
        tip_fit = root_fit = None
        if fit.phase_corrected and fit.z_fit_mm and m is not None:
            tip_fit, root_fit = axis_after_sweep(m, fit.z_fit_mm[k])
        out[i] = replace(
            out[i],
            residual_mm=fit.residuals_mm[k],
            z_fit_mm=fit.z_fit_mm[k] if fit.z_fit_mm else None,
            z_fit_se_mm=fit.z_fit_se_mm[k] if fit.z_fit_se_mm else None,
            tip_fit_mm=tip_fit,
            root_fit_mm=root_fit,
            tip_sweep_mm=cal.ends.tips_mm[k] if cal.ends is not None else None,
            root_sweep_mm=cal.ends.roots_mm[k] if cal.ends is not None else None,
            outlier=k in fit.outliers,
            used_in_fit=fit.used[k],
        )
    return out


def measure_study(
    study: Study,
    *,
    observer: Observer | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    last_step: str = "done",
    workers: int = 1,
) -> list[ScanResult]:
    """Index the study's series (headers only), resolve every scan, then load and measure the
    scans, showing each to ``observer``.

    With ``workers`` > 1 the headers are read and the scans measured in that many forked worker
    processes (:mod:`needlect.workers`), each holding one volume at a time: when every scan
    names a folder of its own, each worker reads a scan folder's headers and measures its
    series straight away (:func:`_measure_by_scan_folder`), else the whole study is indexed
    first.  An observer needs the volumes here (and the Rerun recording it feeds runs threads a
    fork must not copy), so with one everything runs in this process, one scan at a time.
    """
    from needlect.io.folder import index_folder
    from needlect.io.pixels import load_series
    from needlect.workers import study_pool

    with study_pool(workers if observer is None else 1) as pool:
        results = _measure_by_scan_folder(study, pool, progress) if pool is not None else None
        if results is None:
            index = index_folder(study.root, pool=pool)
            resolved = resolve_scans(study, index.series, index.skipped)
            results = []
            if pool is not None:
                futures = [pool.submit(_measure_in_worker, (study, r)) for r in resolved]
                for i, (r, fut) in enumerate(zip(resolved, futures, strict=True)):
                    if progress is not None:
                        progress(i, len(resolved), r.scan.key)
                    results.append(fut.result())
            else:
                for i, r in enumerate(resolved):
                    if progress is not None:
                        progress(i, len(resolved), r.scan.key)
                    result, volume = measure_scan(study, r, load_series)
                    results.append(result)
                    if observer is not None:
                        observer(i, result, volume)
                    del volume
    if progress is not None:
        progress(len(results), len(results), last_step)
    return results


def _index_scan_folder_in_worker(job: tuple[str, list[str]]) -> tuple[list[Any], tuple[Any, ...]]:
    """One scan folder's headers (:class:`~needlect.io.headers.FileHeader`, one per file) and the
    series they make on their own (:class:`~needlect.io.series.SeriesInfo`)."""
    from needlect.io.headers import read_headers
    from needlect.io.series import index_headers

    root, files = job
    headers = read_headers(files)
    return headers, index_headers(root, files, headers).series


def _measure_by_scan_folder(
    study: Study, pool: Executor, progress: Callable[[int, int, str], None] | None
) -> list[ScanResult] | None:
    """Measure a study whose scans each name a folder of their own without a pause for the
    whole study's index: the workers read the scan folders' headers, and each scan's
    measurement is queued as soon as its folder is read, for the one series found there, while
    this process reads the study's other files and indexes the whole study.

    A scan is the series of the *whole* study's index that has a file under its folder
    (:func:`~needlect.io.resolve.resolve_scan`), which the folder alone cannot tell: the series
    may have files elsewhere too, or a file elsewhere may belong to it.  So the whole study is
    indexed and resolved as always (its errors are raised before any measurement is waited
    for), and a scan whose series differs from the one found in its folder
    (:func:`~needlect.io.series.same_series`) is measured again with the right one.  The results,
    warnings and errors are those of indexing first (tested).  None (index first) when a scan's
    path is not a folder of its own (:func:`~needlect.io.resolve.files_by_scan_folder`) or a
    folder does not hold exactly one series.
    """
    from needlect.io.folder import list_files
    from needlect.io.headers import read_headers
    from needlect.io.series import index_headers, same_series

    listing = list_files(study.root)
    split = files_by_scan_folder(study, listing.files)
    if split is None or not all(split[0]):
        return None
    per_scan, rest = split
    folders = [
        pool.submit(_index_scan_folder_in_worker, (listing.root, files)) for files in per_scan
    ]
    measuring: list[Future[ScanResult]] = []
    try:
        header_of = dict(zip(rest, read_headers(rest), strict=True))
        found: list[Any] = []
        for scan, files, folder in zip(study.scans, per_scan, folders, strict=True):
            headers, series = folder.result()
            if len(series) != 1:
                return None
            header_of.update(zip(files, headers, strict=True))
            found.append(series[0])
            measuring.append(
                pool.submit(_measure_in_worker, (study, ResolvedScan(scan, series[0])))
            )
        index = index_headers(
            listing.root, listing.files, [header_of[f] for f in listing.files], listing.skipped
        )
        resolved = resolve_scans(study, index.series, index.skipped)
        for i, (r, series) in enumerate(zip(resolved, found, strict=True)):
            if not same_series(r.series, series):
                measuring[i].cancel()
                measuring[i] = pool.submit(_measure_in_worker, (study, r))
        results: list[ScanResult] = []
        for i, (r, measured) in enumerate(zip(resolved, measuring, strict=True)):
            if progress is not None:
                progress(i, len(resolved), r.scan.key)
            results.append(measured.result())
        return results
    finally:  # an error on its way up, or the index first: no queued work left behind
        queued: list[Future[Any]] = [*folders, *measuring]
        for fut in queued:
            fut.cancel()


def calibrate_study(
    study_dir: str | Path,
    *,
    method: Method = "subslice",
    exclude_outliers: bool = True,
    observer: Observer | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    workers: int = 1,
) -> CalibrationResult:
    """Calibrate the offset sweep in ``study_dir`` (see the module docstring)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    # a sweep no fit can come from is refused before any pixel is read, with the scans' own
    # problems (every one of the manifest's, and the scans that match no series)
    study = load_study(study_dir, design=sweep_problems)
    if study.kind != "offset-sweep":
        from needlect.errors import ManifestError

        raise ManifestError(
            f"{study.manifest_path}: kind: is {study.kind!r}; `needlect calibrate` needs an "
            "offset-sweep (use `needlect verify` for verification studies)"
        )
    results = measure_study(
        study,
        observer=observer,
        progress=progress,
        last_step="fit",
        workers=workers,
    )
    cal = calibrate_sweep(
        [s.scan.y_w_mm for s in results],
        [s.measurement for s in results],
        method=method,
        exclude_outliers=exclude_outliers,
        ideal_directions=[s.ideal_direction for s in results],
    )
    scans = apply_calibration(results, cal)
    fit = cal.fit
    if fit is not None:  # the outliers index the scans, not the fitted ones
        fit = replace(fit, outliers=tuple(cal.fitted[k] for k in fit.outliers))
    ends = None if cal.ends is None else _ends_by_scan(cal.ends, cal.fitted)  # so do these
    return CalibrationResult(
        study=study,
        method=method,
        scans=tuple(scans),
        fit=fit,
        fit_error=cal.fit_error,
        exclude_outliers=cal.outliers_excluded,
        motion=cal.motion,
        direction=cal.direction,
        consistency=cal.consistency,
        ends=ends,
    )


def calibrate_mount_study(
    study_dir: str | Path,
    *,
    observer: Observer | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    workers: int = 1,
) -> MountCalibrationResult:
    """Fit the mount rotation to the mount sweep in ``study_dir``
    (:func:`needlect.calibrate.mount.fit_mount`): every scan measured, the needles checked
    against each other (one needle, translated: the same direction and length), and the
    rotation fitted to the scans that agree."""
    from needlect.calibrate import sweep_consistency
    from needlect.calibrate.mount import fit_mount
    from needlect.errors import ManifestError

    study = load_study(study_dir, design=mount_problems)
    if study.kind != "mount-sweep":
        raise ManifestError(f"{study.manifest_path}: kind: is {study.kind!r}, not a mount-sweep")
    results = measure_study(
        study, observer=observer, progress=progress, last_step="fit", workers=workers
    )
    measured = [i for i, s in enumerate(results) if s.measurement is not None]
    ms = [results[i].measurement for i in measured]
    consistency = sweep_consistency(
        [results[i].scan.y_w_mm or 0.0 for i in measured],
        [m.direction for m in ms if m is not None],
        [m.length_mm for m in ms if m is not None],
        [m.tip_mm for m in ms if m is not None],
        [m.root_mm for m in ms if m is not None],
        [m is not None and not m.tip_at_edge for m in ms],
        [m is not None and not m.root_at_edge for m in ms],
        check_ends=False,
    )
    scans = list(results)
    for k, i in enumerate(measured):
        reason = consistency.contradictions[k]
        scans[i] = replace(
            scans[i],
            rejected=None if reason is None else f"{scans[i].scan.where}: {reason}; left out",
            consistency_warnings=consistency.warnings[k],
        )
    fitted = tuple(i for i in measured if scans[i].rejected is None)
    mount = None
    error = None
    positions = [
        (scans[i].scan.x_w_mm or 0.0, scans[i].scan.y_w_mm or 0.0, scans[i].scan.z_w_mm or 0.0)
        for i in fitted
    ]
    fitted_ms = [scans[i].measurement for i in fitted]
    try:
        mount = fit_mount(
            positions,
            [m.tip_mm for m in fitted_ms if m is not None],
            [m.direction for m in fitted_ms if m is not None],
            axis_points_ct_mm=[
                m.axis_point_mm if m.axis_point_mm is not None else m.tip_mm
                for m in fitted_ms
                if m is not None
            ],
            slice_grids=[m.slice_grid_z_mm for m in fitted_ms if m is not None],
        )
    except InvalidInputError as exc:
        error = f"the {len(fitted)} scans measured and agreeing cannot give the mount: {exc}"
    ends = _mount_ends(positions, [m for m in fitted_ms if m is not None], fitted)
    if ends is not None:
        for k, i in enumerate(fitted):
            scans[i] = replace(
                scans[i], tip_sweep_mm=ends.tips_mm[k], root_sweep_mm=ends.roots_mm[k]
            )
        ends = _ends_by_scan(ends, fitted)
    return MountCalibrationResult(
        study=study,
        scans=tuple(scans),
        mount=mount,
        fit_error=error,
        fitted=fitted,
        consistency=consistency,
        ends=ends,
    )


def _ends_by_scan(ends: SweepEnds, fitted: Sequence[int]) -> SweepEnds:
    """``ends`` with the ends it left out indexing the study's scans, not the ``fitted`` ones."""
    return replace(
        ends,
        tips_left_out=tuple(fitted[k] for k in ends.tips_left_out),
        roots_left_out=tuple(fitted[k] for k in ends.roots_left_out),
    )


def _mount_ends(
    positions: Sequence[tuple[float, float, float]],
    ms: Sequence[NeedleMeasurement],
    fitted: Sequence[int],
) -> SweepEnds | None:
    """A mount sweep's needle ends on its parallel tip and root lines
    (:func:`needlect.calibrate.sweep_ends`), in the commanded axes that change over its scans;
    None where none does."""
    if len(fitted) != len(ms):
        raise ValueError(f"{len(ms)} measurements for {len(fitted)} scans")
    p = np.asarray(positions, dtype=np.float64).reshape(len(ms), 3)
    moving = [j for j in range(3) if len(ms) and float(np.ptp(p[:, j])) > 1e-9]
    if not moving:
        return None
    return sweep_ends(
        p[:, moving],
        [m.tip_mm for m in ms],
        [m.root_mm for m in ms],
        [not m.tip_at_edge for m in ms],
        [not m.root_at_edge for m in ms],
        axes=[("x_w_mm", "y_w_mm", "z_w_mm")[j] for j in moving],
    )


def verify_results(
    study: Study,
    results: list[ScanResult],
    *,
    tolerance_mm: float | None = None,
    tolerance_deg: float | None = None,
) -> VerificationResult:
    """Verify measured scans (pure): commanded vs measured positions and angles.

    ``tolerance_mm``/``tolerance_deg`` override the manifest's (which default to 2.5 mm and
    eq. 25's 1.43°).

    Raises
    ------
    InvalidInputError
        for a bad tolerance (the message names the option).
    """
    from needlect import verify as vf
    from needlect.errors import InvalidInputError

    tol_mm = study.tolerance_mm if tolerance_mm is None else tolerance_mm
    tol_deg = study.tolerance_deg if tolerance_deg is None else tolerance_deg
    for name, tol in (("--tolerance-mm", tol_mm), ("--tolerance-deg", tol_deg)):
        if not (np.isfinite(tol) and tol > 0):
            raise InvalidInputError(f"{name}: must be a positive number, got {tol!r}")
    observations = [
        vf.observation(
            scan_id(s.scan),
            tip_ct_mm=s.measurement.tip_mm,
            direction_ct=s.measurement.direction,
            commanded_d_mm=s.scan.commanded_d_mm,
            ideal_direction_ct=s.ideal_direction,
        )
        for s in results
        if s.measurement is not None
    ]
    verification = None
    error = None
    if observations:
        verification = vf.verify(
            study.kind, observations, tolerance_mm=tol_mm, tolerance_deg=tol_deg
        )
    else:
        error = f"none of the {len(results)} scans could be measured"
    return VerificationResult(
        study=study,
        scans=tuple(results),
        verification=verification,
        verify_error=error,
        tolerance_mm=float(tol_mm),
        tolerance_deg=float(tol_deg),
    )


def verify_study(
    study_dir: str | Path,
    *,
    tolerance_mm: float | None = None,
    tolerance_deg: float | None = None,
    observer: Observer | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    workers: int = 1,
    calibration: CalibrationUncertainty | None = None,
    tip_se_mm: float = 0.2,
) -> VerificationResult:
    """Measure every scan of a ``position-check``/``posture-check`` study and verify it.

    With a ``calibration``, every scan's errors are also judged against what its uncertainty
    and the measurement's (``tip_se_mm`` per axis of each tip) leave
    (:func:`needlect.verify.expected_errors`).

    Per scan: the measured tip displacement in Σ_D relative to the reference scan against the
    commanded one, and the eq. 24 angle between the measured and the ideal needle direction
    (``ideal_direction_ct``, or from ``phi_a_deg``/``phi_b_deg``); see :mod:`needlect.verify`.

    Raises
    ------
    ManifestError
        when the study is not a verification kind (or its manifest is invalid).
    """
    from needlect.errors import ManifestError

    study = load_study(study_dir)
    if study.kind not in ("position-check", "posture-check"):
        raise ManifestError(
            f"{study.manifest_path}: kind: is {study.kind!r}; `needlect verify` needs a "
            "position-check or posture-check (use `needlect calibrate` for an offset-sweep)"
        )
    results = measure_study(
        study, observer=observer, progress=progress, last_step="verify", workers=workers
    )
    results = check_lengths(results)
    result = verify_results(study, results, tolerance_mm=tolerance_mm, tolerance_deg=tolerance_deg)
    if calibration is None or result.verification is None:
        return result
    from needlect import verify as vf

    by_id = {scan_id(s.scan): s.measurement for s in results}
    dir_se = [
        None if (m := by_id.get(sv.scan_id)) is None else m.direction_se_deg
        for sv in result.verification.scans
    ]
    expected = vf.expected_errors(
        result.verification, calibration, tip_se_mm=tip_se_mm, direction_se_deg=dir_se
    )
    return replace(result, calibration_source=calibration.source, expected=expected)


def check_lengths(scans: list[ScanResult]) -> list[ScanResult]:
    """A verification's measured needles checked against each other by their visible length
    (:func:`needlect.calibrate.length_consistency`: one needle, moved and turned, keeps it):
    a scan whose length departs from the others' gets a warning (its tip is what the position
    check verifies)."""
    measured = [i for i, s in enumerate(scans) if s.measurement is not None]
    ms = [m for i in measured if (m := scans[i].measurement) is not None]
    *_, reasons, notes = length_consistency(
        [m.length_mm for m in ms], [not (m.tip_at_edge or m.root_at_edge) for m in ms]
    )
    out = list(scans)
    for k, i in enumerate(measured):
        found = [*notes[k], *(r.replace("its needle is", "the needle is", 1) for r in reasons[k])]
        if found:
            out[i] = replace(out[i], consistency_warnings=tuple(found))
    return out


def verification_input_files(result: VerificationResult) -> list[str]:
    """Every DICOM file the verification read, for provenance."""
    files: set[str] = set()
    for s in result.scans:
        files.update(getattr(s.series, "files", ()))
    return sorted(files)
