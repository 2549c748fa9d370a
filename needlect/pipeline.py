"""Running a study: manifest -> series -> one volume at a time -> measurements -> result.

This is the seam between the file formats (manifest, DICOM) and the pure middle (detect,
calibrate).  Scans are loaded and measured one at a time, so only one volume is in memory; an
optional observer sees each volume while it is alive (the Rerun recording uses it).

A scan whose needle cannot be measured is a per-scan result carrying its error, not a crash: the
sweep is fitted from the scans that were measured (if at least three), and the command's exit code
says that a measurement failed.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from needlect import __version__
from needlect.calibrate import (
    MotionCheck,
    SweepConsistency,
    SweepDirection,
    SweepFit,
    angle_error_deg,
    fit_sweep,
    length_consistency,
    motion_check,
    sweep_consistency,
    sweep_direction,
)
from needlect.detect import NeedleMeasurement, SliceSignal, measure_needle
from needlect.errors import DicomError, FitError, MeasurementError
from needlect.io.manifest import (
    ResolvedScan,
    Scan,
    Study,
    files_by_scan_folder,
    joined_problems,
    load_study,
    resolution_problems,
    resolve_scans,
    sweep_problems,
)
from needlect.notes import is_informational
from needlect.report import digest_bytes, digest_file
from needlect.volume import CTVolume

if TYPE_CHECKING:
    from concurrent.futures import Executor, Future

Method = Literal["subslice", "paper"]
METHODS: tuple[Method, ...] = ("subslice", "paper")
#: the paper's slice rule takes the z of one slice: a needle that rises across more slice
#: spacings than this between root and tip is not in one slice, and the rule's z is not its z
PAPER_MAX_RISE_SPACINGS = 1.0
#: The commanded needle of an offset sweep: vertical, root above, tip below (+y in LPS).
SWEEP_IDEAL_DIRECTION_CT = (0.0, 1.0, 0.0)


@dataclass(frozen=True)
class ScanResult:
    """One manifest scan: its series, its measurement (or the reason there is none)."""

    scan: Scan
    series: Any  # needlect.io.series.SeriesInfo
    measurement: NeedleMeasurement | None
    error: str | None
    ideal_direction: tuple[float, float, float] | None
    angle_error_deg: float | None
    load_warnings: tuple[str, ...] = ()
    residual_mm: float | None = None
    outlier: bool = False
    used_in_fit: bool = False
    z_fit_mm: float | None = None  # the z the sweep fit used (after any slice-phase correction)
    #: its standard error where the slice-profile fit gave it (needlect.calibrate.ProfileFit)
    z_fit_se_mm: float | None = None
    #: the needle's ends moved along z by the sweep's slice-phase correction of this scan's depth
    #: (``z_fit_mm - z_ct_mm``), where the fit applied one; else None (see axis_after_sweep)
    tip_fit_mm: tuple[float, float, float] | None = None
    root_fit_mm: tuple[float, float, float] | None = None
    #: content digest (report.digest_file) of every file the scan's series was read from, taken
    #: where it was read
    input_digests: tuple[tuple[str, str], ...] = ()
    #: why the scan's measurement contradicts the rest of its study (a needle pointing
    #: elsewhere, of another length, in another place: something else was measured), so that it
    #: is left out of the fit; None when it agrees (needlect.calibrate.sweep_consistency)
    rejected: str | None = None
    #: where the scan departs from the rest of its study by more than their scatter
    consistency_warnings: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return self.measurement is not None

    @property
    def usable(self) -> bool:
        """Measured, and not contradicting the rest of its study."""
        return self.measurement is not None and self.rejected is None

    def z_for(self, method: Method) -> float | None:
        if self.measurement is None:
            return None
        m = self.measurement
        return m.z_ct_mm if method == "subslice" else m.z_ct_slice_mm


@dataclass(frozen=True)
class CalibrationResult:
    """A whole offset-sweep calibration."""

    study: Study
    method: Method
    scans: tuple[ScanResult, ...]
    fit: SweepFit | None  # its outliers index into ``scans``; residuals/used follow measured scans
    fit_error: str | None
    exclude_outliers: bool
    provenance: dict[str, Any] = field(default_factory=dict)
    #: the sweep's motion in the CT's horizontal plane (beyond the paper; None without a fit)
    motion: MotionCheck | None = None
    #: the needle's direction over the sweep's used scans (beyond the paper; None without a fit)
    direction: SweepDirection | None = None
    #: how the scans' needles agree with each other (beyond the paper)
    consistency: SweepConsistency | None = None

    @property
    def failed(self) -> bool:
        """True when any scan could not be measured or contradicts the sweep, or the sweep could
        not be fitted."""
        return self.fit is None or any(not s.usable for s in self.scans)

    @property
    def angle_tolerance_deg(self) -> float:
        return self.study.tolerance_deg

    @property
    def warnings(self) -> tuple[str, ...]:
        """Warnings about the calibration as a whole (the scans' own are in their records)."""
        motion = self.motion.warnings if self.motion is not None else ()
        direction = self.direction.warnings if self.direction is not None else ()
        frames = frames_of_reference_warnings(self.scans, "eq. 17")
        fit = self.fit.warnings if self.fit is not None else ()
        return (*frames, *self._paper_rule_warnings(), *fit, *motion, *direction)

    def _paper_rule_warnings(self) -> tuple[str, ...]:
        """The paper's rule fitted to needles that cross the slices (``--method paper``)."""
        measured = [s.measurement for s in self.scans if s.measurement is not None]
        rises = [m.rise_spacings for m in measured if m.rise_spacings > PAPER_MAX_RISE_SPACINGS]
        if self.method != "paper" or not rises:
            return ()
        lo, hi = f"{min(rises):.1f}", f"{max(rises):.1f}"
        return (
            f"the paper's slice rule assumes a needle along the slices, but in {len(rises)} of "
            f"{len(measured)} scans the needle rises across {lo if lo == hi else f'{lo}-{hi}'} "
            "slice spacings between root and tip (a gantry-tilted stack or an oblique needle): "
            "z_ct_slice_mm is the z of the slice it is brightest in, not the needle's, and θ_r "
            "by --method paper is not meaningful here; use --method subslice",
        )

    def to_dict(self) -> dict[str, Any]:
        """The calibration JSON contract (docs/json.md)."""
        fit = self.fit
        scans = [
            {
                **scan_record(s, self.angle_tolerance_deg),
                "z_ct_fit_mm": s.z_fit_mm,
                "z_ct_fit_se_mm": s.z_fit_se_mm,
                "tip_fit_mm": s.tip_fit_mm,
                "root_fit_mm": s.root_fit_mm,
                "residual_mm": s.residual_mm,
                "outlier": s.outlier,
                "used_in_fit": s.used_in_fit,
                "rejected": s.rejected,
                "warnings": scan_warnings(s),
                "notes": scan_info_notes(s),
                "error": s.error,
            }
            for s in self.scans
        ]
        return {
            "kind": "offset-sweep",
            "method": self.method,
            "theta_r_deg": fit.theta_r_deg if fit else None,
            "theta_r_ci95_deg": list(fit.theta_r_ci95_deg) if fit else None,
            "slope": fit.slope if fit else None,
            "slope_se": fit.slope_se if fit else None,
            "intercept_mm": fit.intercept_mm if fit else None,
            "r2": fit.r2 if fit else None,
            "residual_rms_mm": fit.residual_rms_mm if fit else None,
            "slice_phase_correction": {
                "applied": fit.phase_corrected if fit else False,
                "harmonics_mm": list(fit.phase_harmonics_mm) if fit else [],
                "profile_fwhm_mm": fit.slice_profile_fwhm_mm if fit else None,
                "detail": fit.phase_correction if fit else None,
                "alias_bound_deg": fit.phase_alias_bound_deg if fit else None,
            },
            "motion_check": None if self.motion is None else asdict(self.motion),
            "sweep_direction": None if self.direction is None else asdict(self.direction),
            "sweep_consistency": consistency_record(self.consistency),
            "n_scans": len(self.scans),
            "n_used": fit.n_used if fit else 0,
            "outliers": [self.scans[i].scan.index for i in fit.outliers] if fit else [],
            "exclude_outliers": self.exclude_outliers,
            "angle_tolerance_deg": self.angle_tolerance_deg,
            "fit_error": self.fit_error,
            "warnings": list(self.warnings),
            "ok": not self.failed,
            "needlect_version": __version__,
            "study": str(self.study.root),
            "scans": scans,
            "provenance": self.provenance,
        }


def scan_list(numbers: Sequence[int]) -> str:
    """``1–5, 7, 9–11`` for the scan numbers given (ascending)."""
    runs: list[list[int]] = []
    for n in numbers:
        if runs and n == runs[-1][-1] + 1:
            runs[-1].append(n)
        else:
            runs.append([n])
    return ", ".join(f"{r[0]}–{r[-1]}" if len(r) > 2 else ", ".join(map(str, r)) for r in runs)


def frames_of_reference_warnings(scans: Sequence[ScanResult], moves: str) -> tuple[str, ...]:
    """Measured scans whose series lie in more than one frame of reference (FrameOfReferenceUID).

    DICOM relates positions only within one frame of reference; a new one (a new exam, the table
    registered again) may move the origin, and every scan's position with it, which the fit or
    the verification would take for robot motion (``moves`` says which).
    """
    groups: dict[str, list[int]] = {}
    for i, s in enumerate(scans, start=1):
        uid = getattr(s.series, "frame_of_reference_uid", None)
        if s.measurement is not None and uid:
            groups.setdefault(uid, []).append(i)
    if len(groups) < 2:
        return ()
    listing = "; ".join(
        f"scans {scan_list(n)}" if len(n) > 1 else f"scan {n[0]}" for n in groups.values()
    )
    return (
        f"the scans lie in {len(groups)} frames of reference (FrameOfReferenceUID: {listing}): "
        "DICOM relates positions only within one, and a table registered again between scans "
        f"(a new exam, a new landmark) moves the needle's coordinates by its offset, which "
        f"{moves} takes for robot motion; scan a study in one exam",
    )


def scan_warnings(s: ScanResult) -> list[str]:
    """The load and measurement warnings of one scan, and where it departs from its study."""
    m = s.measurement
    return [*s.load_warnings, *(m.warnings if m else ()), *s.consistency_warnings]


def scan_info_notes(s: ScanResult) -> list[str]:
    """The scan's warnings that are informational notes, no problem in themselves (a needle
    clipped at a 12-bit scanner's ceiling, a gantry tilt: :func:`needlect.notes.is_informational`);
    they stay in ``warnings`` too."""
    return [w for w in scan_warnings(s) if is_informational(w)]


def consistency_record(c: SweepConsistency | None) -> dict[str, Any] | None:
    """The JSON of a study's consistency check (the per-scan findings are in the scans)."""
    if c is None:
        return None
    return {"length_mm": c.length_mm, "length_spread_mm": c.length_spread_mm, "n_whole": c.n_whole}


def check_consistency(scans: list[ScanResult]) -> tuple[list[ScanResult], SweepConsistency]:
    """The measured scans checked against each other (:func:`needlect.calibrate.sweep_consistency`,
    with the commanded y_W where there is one, else the scan order): contradicting ones are
    marked ``rejected``, departing ones get their warnings."""
    measured = [i for i, s in enumerate(scans) if s.measurement is not None]
    ms = [scans[i].measurement for i in measured]
    y = [float(k) if (yw := scans[i].scan.y_w_mm) is None else yw for k, i in enumerate(measured)]
    c = sweep_consistency(
        y,
        [m.direction for m in ms if m is not None],
        [m.length_mm for m in ms if m is not None],
        [m.tip_mm for m in ms if m is not None],
        [m.root_mm for m in ms if m is not None],
        [not m.tip_at_edge for m in ms if m is not None],
        [not m.root_at_edge for m in ms if m is not None],
    )
    out = list(scans)
    for k, i in enumerate(measured):
        reason = c.contradictions[k]
        out[i] = replace(
            out[i],
            rejected=None if reason is None else f"{out[i].scan.where}: {reason}; left out",
            consistency_warnings=c.warnings[k],
        )
    return out, c


def scan_record(s: ScanResult, angle_tolerance_deg: float) -> dict[str, Any]:
    """The per-scan measurement fields shared by the calibration and verification JSON."""
    m = s.measurement
    series = s.series
    return {
        "series_uid": getattr(series, "series_uid", None),
        "series_number": getattr(series, "series_number", None),
        "patient_position": getattr(series, "patient_position", None),
        "path": s.scan.path,
        "label": s.scan.label,
        "y_w_mm": s.scan.y_w_mm,
        "slice_index": m.slice_index if m else None,
        "z_ct_slice_mm": m.z_ct_slice_mm if m else None,
        "z_ct_mm": m.z_ct_mm if m else None,
        "z_ct_se_mm": m.z_ct_se_mm if m else None,
        "n_needle_slices": m.n_needle_slices if m else None,
        "needle_slices": list(m.needle_slices) if m else None,
        "length_mm": m.length_mm if m else None,
        "tip_mm": m.tip_mm if m else None,
        "root_mm": m.root_mm if m else None,
        "direction": m.direction if m else None,
        "direction_se_deg": m.direction_se_deg if m else None,
        "direction_bias_bound_deg": m.direction_bias_bound_deg if m else None,
        "rise_spacings": m.rise_spacings if m else None,
        "tip_bevel_offset_mm": m.tip_bevel_offset_mm if m else None,
        "bow_mm": m.bow_mm if m else None,
        "bow_se_mm": m.bow_se_mm if m else None,
        "saturated_voxels": m.saturated_voxels if m else None,
        "grid_angle_deg": m.grid_angle_deg if m else None,
        "grid_phase_px": m.grid_phase_px if m else None,
        "tip_decided_by": m.tip_decided_by if m else None,
        "root_at_edge": m.root_at_edge if m else None,
        "tip_at_edge": m.tip_at_edge if m else None,
        "metal_excess_hu": m.metal_excess_hu if m else None,
        "threshold_hu": m.threshold_hu if m else None,
        "ideal_direction": s.ideal_direction,
        "angle_error_deg": s.angle_error_deg,
        "within_angle_tolerance": (
            None if s.angle_error_deg is None else bool(s.angle_error_deg <= angle_tolerance_deg)
        ),
    }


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


def axis_after_sweep(
    m: NeedleMeasurement, z_fit_mm: float
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The scan's tip and root moved along z by the sweep's correction of its depth
    (``z_fit_mm - m.z_ct_mm``).

    The slice-phase correction (harmonics or slice-profile fit) is only applied on axial stacks,
    whose slices are normal to z, and the sweep's needle is vertical, along the slices: there the
    scan's depth error is common to the whole axis (on gapped 5 mm stacks 0.66 mm RMS, which the
    detector's tip carries), so the corrected axis is the measured one shifted along z by the
    depth correction. Direction and length are unchanged.
    """
    dz = float(z_fit_mm) - float(m.z_ct_mm)
    tip = (float(m.tip_mm[0]), float(m.tip_mm[1]), float(m.tip_mm[2]) + dz)
    root = (float(m.root_mm[0]), float(m.root_mm[1]), float(m.root_mm[2]) + dz)
    return tip, root


def _with_fit(scans: list[ScanResult], fit: SweepFit, ok_index: list[int]) -> list[ScanResult]:
    out = list(scans)
    for k, i in enumerate(ok_index):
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
    (:func:`~needlect.io.manifest.resolve_scan`), which the folder alone cannot tell: the series
    may have files elsewhere too, or a file elsewhere may belong to it.  So the whole study is
    indexed and resolved as always (its errors are raised before any measurement is waited
    for), and a scan whose series differs from the one found in its folder
    (:func:`~needlect.io.series.same_series`) is measured again with the right one.  The results,
    warnings and errors are those of indexing first (tested).  None (index first) when a scan's
    path is not a folder of its own (:func:`~needlect.io.manifest.files_by_scan_folder`) or a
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


def fit_results(
    scans: list[ScanResult], method: Method, exclude_outliers: bool
) -> tuple[list[ScanResult], SweepFit | None, str | None]:
    """Fit the sweep over the measured scans; returns updated scans, the fit or its error."""
    ok_index = [i for i, s in enumerate(scans) if s.usable]
    y = np.array([scans[i].scan.y_w_mm for i in ok_index], dtype=np.float64)
    z = np.array([scans[i].z_for(method) for i in ok_index], dtype=np.float64)
    # the sub-slice z carries a small slice-phase sampling bias the sweep can model (see
    # needlect.calibrate.slice_phase_correction); the paper's slice rule is fitted as it is
    # (and on gapped thick stacks the needle's slice signals give the line through a model of
    # the slice profile: needlect.calibrate.slice_profile_fit)
    grids: list[tuple[float, float] | None] | None = None
    signals: list[tuple[SliceSignal, ...]] | None = None
    if method == "subslice":
        grids, signals = [], []
        for i in ok_index:
            m = scans[i].measurement
            grids.append(m.slice_grid_z_mm if m is not None else None)
            signals.append(m.slice_signals if m is not None else ())
    try:
        fit = fit_sweep(
            y, z, exclude_outliers=exclude_outliers, slice_grids=grids, slice_signals=signals
        )
    except FitError as exc:
        failed = len(scans) - len(ok_index)
        why = f" ({failed} of {len(scans)} scans had no measurement)" if failed else ""
        return scans, None, f"{exc}{why}"
    # map outlier indices (into the measured subset) back to the scan list
    out = _with_fit(scans, fit, ok_index)
    fit_all = replace(fit, outliers=tuple(ok_index[k] for k in fit.outliers))
    return out, fit_all, None


def calibrate_study(
    study_dir: str | Path,
    *,
    method: Method = "subslice",
    exclude_outliers: bool = False,
    observer: Observer | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    workers: int = 1,
) -> CalibrationResult:
    """Calibrate the offset sweep in ``study_dir`` (see the module docstring)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    study = load_study(study_dir)
    if study.kind != "offset-sweep":
        from needlect.errors import ManifestError

        raise ManifestError(
            f"{study.manifest_path}: kind: is {study.kind!r}; `needlect calibrate` needs an "
            "offset-sweep (use `needlect verify` for verification studies)"
        )
    if problems := sweep_problems(study):  # before any pixel is read: with the scans' own
        from needlect.errors import ManifestError
        from needlect.io.folder import index_folder

        index = index_folder(study.root)
        problems += resolution_problems(study, index.series, index.skipped)[1]
        raise ManifestError(joined_problems(study.manifest_path, problems))
    results = measure_study(
        study,
        observer=observer,
        progress=progress,
        last_step="fit",
        workers=workers,
    )
    results, consistency = check_consistency(results)
    scans, fit, fit_error = fit_results(results, method, exclude_outliers)
    motion = direction = None
    if fit is not None:  # over the scans the fit took, as the fit's ``used``
        measured = [
            (s.scan.y_w_mm, s.measurement) for s in scans if s.usable and s.measurement is not None
        ]
        motion = motion_check(
            [math.nan if y is None else y for y, _ in measured],
            [float(m.centre_mm[0]) for _, m in measured],
            fit,
            tip_y_ct_mm=[float(m.tip_mm[1]) for _, m in measured],
        )
        direction = sweep_direction(
            [m.direction for _, m in measured],
            fit.used,
            ideal_directions=[s.ideal_direction for s in scans if s.usable],
            grid_phases_px=[m.grid_phase_px for _, m in measured],
            grid_angles_deg=[m.grid_angle_deg for _, m in measured],
            clipped=[m.saturated_voxels > 0 for _, m in measured],
        )
    return CalibrationResult(
        study=study,
        method=method,
        scans=tuple(scans),
        fit=fit,
        fit_error=fit_error,
        exclude_outliers=exclude_outliers,
        motion=motion,
        direction=direction,
        consistency=consistency,
    )


def input_files(result: CalibrationResult) -> list[str]:
    """Every DICOM file the calibration read, for provenance."""
    files: set[str] = set()
    for s in result.scans:
        files.update(getattr(s.series, "files", ()))
    return sorted(files)


def input_digests(result: CalibrationResult | VerificationResult) -> dict[str, str]:
    """The content digests of the input files taken while they were read (by path)."""
    return {f: d for s in result.scans for f, d in s.input_digests}


# --------------------------------------------------------------------------- verification
@dataclass(frozen=True)
class VerificationResult:
    """A whole verification study (``position-check`` or ``posture-check``).

    ``verification`` is computed from the scans that were measured; a scan without a measurement
    carries its error and makes :attr:`failed` true (exit 3).  The position reference is the
    first *measured* scan with ``commanded_d_mm``.  ``verification`` is ``None`` (with
    ``verify_error``) when no scan could be measured.
    """

    study: Study
    scans: tuple[ScanResult, ...]
    verification: Any  # needlect.verify.Verification | None
    verify_error: str | None
    tolerance_mm: float
    tolerance_deg: float
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def failed(self) -> bool:
        """True when a scan could not be measured or nothing could be verified."""
        return self.verification is None or any(not s.ok for s in self.scans)

    @property
    def within_tolerance(self) -> bool:
        """The verdict: every measured scan within tolerance, and no scan failed."""
        return bool(
            self.verification is not None and self.verification.within_tolerance and not self.failed
        )

    @property
    def warnings(self) -> tuple[str, ...]:
        """Warnings about the study as a whole (the scans' own are in their records)."""
        return frames_of_reference_warnings(self.scans, "the position check")

    def scan_verifications(self) -> list[Any]:
        """Per manifest scan its :class:`~needlect.verify.ScanVerification`, or ``None``."""
        v = self.verification
        by_id = {sv.scan_id: sv for sv in v.scans} if v is not None else {}
        return [by_id.get(_scan_id(s.scan)) for s in self.scans]

    def to_dict(self) -> dict[str, Any]:
        """The verification JSON contract (docs/json.md)."""
        v = self.verification
        scans = []
        for s, sv in zip(self.scans, self.scan_verifications(), strict=True):
            rec = {
                **scan_record(s, self.tolerance_deg),
                "phi_a_deg": s.scan.phi_a_deg,
                "phi_b_deg": s.scan.phi_b_deg,
                "commanded_d_mm": list(s.scan.commanded_d_mm) if s.scan.commanded_d_mm else None,
                "measured_d_mm": None,
                "position_error_d_mm": None,
                "position_error_mm": None,
                "within_position_tolerance": None,
                "within_tolerance": None,
            }
            if sv is not None:
                rec["measured_d_mm"] = _opt_list(sv.measured_d_mm)
                rec["position_error_d_mm"] = _opt_list(sv.position_error_d_mm)
                rec["position_error_mm"] = sv.position_error_mm
                rec["within_position_tolerance"] = (
                    None
                    if sv.position_error_mm is None
                    else bool(sv.position_error_mm <= self.tolerance_mm)
                )
                rec["within_tolerance"] = sv.within_tolerance
            rec["warnings"] = scan_warnings(s)
            rec["notes"] = scan_info_notes(s)
            rec["error"] = s.error
            scans.append(rec)
        return {
            "kind": self.study.kind,
            "max_position_error_mm": v.max_position_error_mm if v is not None else None,
            "max_angle_error_deg": v.max_angle_error_deg if v is not None else None,
            "tolerance_mm": self.tolerance_mm,
            "tolerance_deg": self.tolerance_deg,
            "within_tolerance": self.within_tolerance,
            "reference_scan": v.reference_scan if v is not None else None,
            "n_scans": len(self.scans),
            "n_measured": sum(s.ok for s in self.scans),
            "verify_error": self.verify_error,
            "notes": list(v.notes) if v is not None else [],
            "warnings": list(self.warnings),
            "ok": not self.failed,
            "needlect_version": __version__,
            "study": str(self.study.root),
            "scans": scans,
            "provenance": self.provenance,
        }


def _opt_list(v: tuple[float, ...] | None) -> list[float] | None:
    return None if v is None else [float(x) for x in v]


def _scan_id(scan: Scan) -> str:
    return f"#{scan.index + 1} {scan.label or scan.path or scan.key}"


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
            _scan_id(s.scan),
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
) -> VerificationResult:
    """Measure every scan of a ``position-check``/``posture-check`` study and verify it.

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
    return verify_results(study, results, tolerance_mm=tolerance_mm, tolerance_deg=tolerance_deg)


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
