"""The results of running a study: one scan's, a calibration's, a verification's (typed records).

A :class:`ScanResult` is one manifest scan: its series, its measured needle (or why there is
none) and what its study says of it.  A :class:`CalibrationResult` is an offset sweep
calibrated, a :class:`MountCalibrationResult` a mount sweep's whole rotation fitted, a
:class:`VerificationResult` a position or posture check verified.  Their JSON is
:mod:`needlect.outputs.report`'s; the runner that makes them is :mod:`needlect.app.pipeline`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from needlect.calibrate import (
    Method,
    MotionCheck,
    SweepConsistency,
    SweepDirection,
    SweepEnds,
    SweepFit,
)
from needlect.detect import NeedleMeasurement
from needlect.io.study import Scan, Study
from needlect.notes import is_informational

if TYPE_CHECKING:
    from needlect.calibrate.mount import MountFit
    from needlect.io.series import SeriesInfo
    from needlect.verify import ScanVerification, Verification


#: the paper's slice rule takes the z of one slice: a needle that rises across more slice
#: spacings than this between root and tip is not in one slice, and the rule's z is not its z
PAPER_MAX_RISE_SPACINGS = 1.0


@dataclass(frozen=True)
class ScanResult:
    """One manifest scan: its series, its measurement (or the reason there is none)."""

    scan: Scan
    series: SeriesInfo | None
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
    #: the needle's ends where the sweep's parallel tip and root lines put them at this scan's
    #: y_W (needlect.calibrate.sweep_ends); None where the end is out of view or no line fits
    tip_sweep_mm: tuple[float, float, float] | None = None
    root_sweep_mm: tuple[float, float, float] | None = None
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
    #: the needle's ends on the sweep's tip and root lines (beyond the paper; None without a fit)
    ends: SweepEnds | None = None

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


#: a mount sweep's axis whose measured scale departs from 1 by more than this is warned of (on
#: thick slices the slices' sampling alone moves a short sweep's scale by a few tenths of a
#: percent)
SCALE_WARN = 0.01


@dataclass(frozen=True)
class MountCalibrationResult:
    """A mount sweep: the rotation CT ← robot world fitted to the scans' measured needles
    (:func:`needlect.calibrate.mount.fit_mount`).  ``fitted`` lists the scans (indices into
    ``scans``) the fit was given, in the order of the fit's per-scan residuals."""

    study: Study
    scans: tuple[ScanResult, ...]
    mount: MountFit | None
    fit_error: str | None
    fitted: tuple[int, ...] = ()
    provenance: dict[str, Any] = field(default_factory=dict)
    consistency: SweepConsistency | None = None
    #: the needle's ends on the sweep's tip and root lines in its commanded axes (beyond the
    #: paper; None where no axis changes)
    ends: SweepEnds | None = None

    @property
    def failed(self) -> bool:
        """True when any scan could not be measured or contradicts the sweep, or the mount
        could not be fitted."""
        return self.mount is None or any(not s.usable for s in self.scans)

    @property
    def angle_tolerance_deg(self) -> float:
        return self.study.tolerance_deg

    @property
    def warnings(self) -> tuple[str, ...]:
        """Warnings about the fit as a whole (the scans' own are in their records)."""
        out = list(frames_of_reference_warnings(self.scans, "the mount fit"))
        m = self.mount
        if m is not None:
            for pair in m.squareness:
                if abs(pair.deviation_deg) > 3.0 * pair.se_deg + 0.01:
                    out.append(
                        f"the robot's {pair.axes[0]} and {pair.axes[1]} axes are "
                        f"{90.0 + pair.deviation_deg:.3f}° apart (± {pair.se_deg:.3f}°), not "
                        "square: the mount is fitted as the rotation nearest to the axes, with "
                        "their squareness; a compensation by the rotation alone leaves it"
                    )
            for ax in m.axes:
                if abs(ax.scale - 1.0) > max(3.0 * ax.scale_se, SCALE_WARN):
                    out.append(
                        f"the needle moved {ax.scale:.4f} mm per commanded mm along {ax.name} "
                        f"(± {ax.scale_se:.4f}): is the robot's {ax.name} axis scaled as "
                        "commanded, and are the scans' x_w_mm/y_w_mm/z_w_mm the positions "
                        "they were taken at?"
                    )
        return tuple(out)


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


def acquisition_date(result: AnyResult) -> str | None:
    """The acquisition date (ISO ``YYYY-MM-DD``) of the study's first measured scan, in
    manifest order (:attr:`~needlect.io.series.SeriesInfo.acquisition_date`); None when no scan
    was measured or its series gives no date."""
    for s in result.scans:
        if s.measurement is not None:
            return getattr(s.series, "acquisition_date", None)
    return None


def input_files(result: AnyResult) -> list[str]:
    """Every DICOM file the study's scans read, for provenance."""
    files: set[str] = set()
    for s in result.scans:
        files.update(getattr(s.series, "files", ()))
    return sorted(files)


def input_digests(result: AnyResult) -> dict[str, str]:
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
    verification: Verification | None
    verify_error: str | None
    tolerance_mm: float
    tolerance_deg: float
    provenance: dict[str, Any] = field(default_factory=dict)
    #: with a calibration to judge against (``verify --calibration``): where it came from, and
    #: per scan of ``verification`` whether its errors are explained by the calibration's
    #: uncertainty and the measurement's (:func:`needlect.verify.expected_errors`)
    calibration_source: str | None = None
    expected: tuple[Any, ...] = ()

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

    @property
    def calibration_explains(self) -> bool | None:
        """Every verified scan's errors within what the calibration's uncertainty and the
        measurement's leave (None without a calibration)."""
        if self.calibration_source is None:
            return None
        return all(e.explained for e in self.expected if e is not None)

    def scan_expected(self) -> list[Any]:
        """Per manifest scan its expected-error explanation, or None."""
        v = self.verification
        if v is None or not self.expected:
            return [None] * len(self.scans)
        by_id = {sv.scan_id: e for sv, e in zip(v.scans, self.expected, strict=True)}
        return [by_id.get(scan_id(s.scan)) for s in self.scans]

    def scan_verifications(self) -> list[ScanVerification | None]:
        """Per manifest scan its :class:`~needlect.verify.ScanVerification`, or ``None``."""
        v = self.verification
        by_id = {sv.scan_id: sv for sv in v.scans} if v is not None else {}
        return [by_id.get(scan_id(s.scan)) for s in self.scans]


#: a result of any study kind
AnyResult = CalibrationResult | MountCalibrationResult | VerificationResult


def scan_id(scan: Scan) -> str:
    return f"#{scan.index + 1} {scan.label or scan.path or scan.key}"
