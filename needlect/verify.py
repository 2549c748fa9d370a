"""Verification of commanded robot motions from CT measurements (paper §V.B, eqs. 24-25), pure.

Two checks, each per scan:

* **position** (``position-check``): the measured tip displacement in the doctor frame Σ_D
  relative to the reference scan (the first scan with a commanded position) against the
  commanded displacement.  ``measured_d_mm`` is the reference scan's commanded position plus the
  measured displacement, so it reads in the same coordinates as ``commanded_d_mm``; the error per
  axis is ``measured_d_mm - commanded_d_mm`` and ``position_error_mm`` its length.
* **posture** (``posture-check``): the angle between the measured needle direction and the ideal
  one by eq. 24, ``acos(A · I)`` of the unit root -> tip vectors (dot product clipped to
  [-1, 1]), in degrees.

Tolerances default to 2.5 mm (the paper's half of the smallest cancer, 5 mm) and
``asin(2.5 / 100) = 1.43°`` (eq. 25); both are configurable.  A scan is within tolerance when
every check it carries is; the study is within tolerance when every scan is.

Measured tips and directions are in CT patient coordinates (LPS mm); directions must already be
oriented root -> tip.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlect import frames
from needlect.errors import InvalidInputError

FloatArray = NDArray[np.float64]
Vec3 = tuple[float, float, float]

DEFAULT_TOLERANCE_MM = 2.5
DEFAULT_TOLERANCE_DEG = math.degrees(math.asin(2.5 / 100.0))  # eq. 25: 1.4325...
KINDS = ("position-check", "posture-check")


def _vec3(value: ArrayLike | None, where: str, *, unit: bool = False) -> Vec3 | None:
    if value is None:
        return None
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise InvalidInputError(f"{where}: expected 3 finite numbers, got {v.tolist()}")
    if unit:
        n = float(np.linalg.norm(v))
        if n == 0.0:
            raise InvalidInputError(f"{where}: zero-length direction")
        v = v / n
    return (float(v[0]), float(v[1]), float(v[2]))


def angle_error_deg(measured: ArrayLike, ideal: ArrayLike) -> float:
    """Eq. 24: ``acos`` of the clipped dot product of the two unit vectors, in degrees.

    Both vectors are normalised first; a zero or non-finite vector is an
    :class:`InvalidInputError`.
    """
    a = _vec3(measured, "measured direction", unit=True)
    b = _vec3(ideal, "ideal direction", unit=True)
    assert a is not None and b is not None
    dot = float(np.clip(np.dot(a, b), -1.0, 1.0))
    return math.degrees(math.acos(dot))


def ideal_direction_ct(phi_a_deg: float, phi_b_deg: float) -> FloatArray:
    """The ideal needle direction in CT (LPS, unit, root -> tip) for doctor-frame angles.

    The physical convention of :mod:`needlect.frames` (φ_A in the CT plane towards +x_CT, φ_B
    the gantry tilt towards +z_CT).
    """
    return frames.direction_from_angles(math.radians(phi_a_deg), math.radians(phi_b_deg), "ct")


@dataclass(frozen=True)
class ScanObservation:
    """What verification needs from one scan.

    Attributes
    ----------
    scan_id:
        a name for messages and output (manifest label or path).
    tip_ct_mm:
        measured tip (LPS mm), or ``None`` when only the direction was measured.
    direction_ct:
        measured unit needle direction (LPS, root -> tip), or ``None``.
    commanded_d_mm:
        commanded doctor-frame tip position, or ``None`` (then no position check).
    ideal_direction_ct:
        ideal needle direction (LPS, root -> tip), or ``None`` (then no angle check).
    """

    scan_id: str
    tip_ct_mm: Vec3 | None = None
    direction_ct: Vec3 | None = None
    commanded_d_mm: Vec3 | None = None
    ideal_direction_ct: Vec3 | None = None

    def __post_init__(self) -> None:
        s = self.scan_id
        object.__setattr__(self, "tip_ct_mm", _vec3(self.tip_ct_mm, f"scan {s}: tip_ct_mm"))
        object.__setattr__(
            self, "direction_ct", _vec3(self.direction_ct, f"scan {s}: direction_ct", unit=True)
        )
        object.__setattr__(
            self, "commanded_d_mm", _vec3(self.commanded_d_mm, f"scan {s}: commanded_d_mm")
        )
        object.__setattr__(
            self,
            "ideal_direction_ct",
            _vec3(self.ideal_direction_ct, f"scan {s}: ideal_direction_ct", unit=True),
        )


def observation(
    scan_id: str,
    tip_ct_mm: ArrayLike | None = None,
    direction_ct: ArrayLike | None = None,
    commanded_d_mm: ArrayLike | None = None,
    ideal_direction_ct: ArrayLike | None = None,
) -> ScanObservation:
    """Build a :class:`ScanObservation` from arrays or sequences (validated and normalised)."""
    s = scan_id
    return ScanObservation(
        scan_id,
        _vec3(tip_ct_mm, f"scan {s}: tip_ct_mm"),
        _vec3(direction_ct, f"scan {s}: direction_ct", unit=True),
        _vec3(commanded_d_mm, f"scan {s}: commanded_d_mm"),
        _vec3(ideal_direction_ct, f"scan {s}: ideal_direction_ct", unit=True),
    )


@dataclass(frozen=True)
class ScanVerification:
    """The verification of one scan (``None`` where a check does not apply)."""

    scan_id: str
    commanded_d_mm: Vec3 | None
    measured_d_mm: Vec3 | None
    position_error_d_mm: Vec3 | None
    position_error_mm: float | None
    ideal_direction_ct: Vec3 | None
    measured_direction_ct: Vec3 | None
    angle_error_deg: float | None
    within_tolerance: bool

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict, with the field names of ``verification.json`` (docs/json.md)."""
        return {
            "scan": self.scan_id,
            "commanded_d_mm": _list(self.commanded_d_mm),
            "measured_d_mm": _list(self.measured_d_mm),
            "position_error_d_mm": _list(self.position_error_d_mm),
            "position_error_mm": self.position_error_mm,
            "ideal_direction_ct": _list(self.ideal_direction_ct),
            "measured_direction_ct": _list(self.measured_direction_ct),
            "angle_error_deg": self.angle_error_deg,
            "within_tolerance": self.within_tolerance,
        }


def _list(v: Vec3 | None) -> list[float] | None:
    return None if v is None else [float(x) for x in v]


@dataclass(frozen=True)
class Verification:
    """A verified study: per-scan results, maxima, tolerances and the overall verdict."""

    kind: str
    tolerance_mm: float
    tolerance_deg: float
    scans: tuple[ScanVerification, ...]
    max_position_error_mm: float | None
    max_angle_error_deg: float | None
    within_tolerance: bool
    reference_scan: str | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict, with the field names of ``verification.json`` (docs/json.md)."""
        return {
            "kind": self.kind,
            "max_position_error_mm": self.max_position_error_mm,
            "max_angle_error_deg": self.max_angle_error_deg,
            "tolerance_mm": self.tolerance_mm,
            "tolerance_deg": self.tolerance_deg,
            "within_tolerance": self.within_tolerance,
            "reference_scan": self.reference_scan,
            "notes": list(self.notes),
            "scans": [s.to_dict() for s in self.scans],
        }


def _check_tolerance(value: float, name: str) -> float:
    if isinstance(value, bool) or not (math.isfinite(value) and value > 0):
        raise InvalidInputError(f"{name}: expected a positive finite number, got {value!r}")
    return float(value)


def verify(
    kind: str,
    observations: Sequence[ScanObservation],
    *,
    tolerance_mm: float = DEFAULT_TOLERANCE_MM,
    tolerance_deg: float = DEFAULT_TOLERANCE_DEG,
) -> Verification:
    """Verify commanded motions against CT measurements.

    Parameters
    ----------
    kind:
        ``"position-check"`` (every scan needs ``commanded_d_mm`` and a measured tip) or
        ``"posture-check"`` (every scan needs ``ideal_direction_ct`` and a measured direction).
        Either kind also runs the other check on the scans that carry its inputs.
    observations:
        the scans in order; the first scan with ``commanded_d_mm`` is the position reference.
    tolerance_mm, tolerance_deg:
        position and angle tolerances (defaults 2.5 mm and eq. 25's 1.43°).

    Raises
    ------
    InvalidInputError
        for an unknown kind, no scans, a bad tolerance, or a scan missing what its kind needs
        (the message names the scan and the field).
    """
    if kind not in KINDS:
        raise InvalidInputError(f"kind: expected one of {list(KINDS)}, got {kind!r}")
    tol_mm = _check_tolerance(tolerance_mm, "tolerance_mm")
    tol_deg = _check_tolerance(tolerance_deg, "tolerance_deg")
    obs = list(observations)
    if not obs:
        raise InvalidInputError(f"{kind}: no scans to verify")
    for o in obs:
        if kind == "position-check" and o.commanded_d_mm is None:
            raise InvalidInputError(f"scan {o.scan_id}: a position-check scan needs commanded_d_mm")
        if kind == "posture-check" and o.ideal_direction_ct is None:
            raise InvalidInputError(
                f"scan {o.scan_id}: a posture-check scan needs ideal_direction_ct "
                "(or phi_a_deg/phi_b_deg)"
            )
        if o.commanded_d_mm is not None and o.tip_ct_mm is None:
            raise InvalidInputError(f"scan {o.scan_id}: commanded_d_mm given but no measured tip")
        if o.ideal_direction_ct is not None and o.direction_ct is None:
            raise InvalidInputError(
                f"scan {o.scan_id}: ideal_direction_ct given but no measured needle direction"
            )

    ref = next((o for o in obs if o.commanded_d_mm is not None), None)
    d_from_ct = frames.doctor_from_ct()
    notes: list[str] = []
    n_pos = sum(o.commanded_d_mm is not None for o in obs)
    if n_pos == 1:
        notes.append("only one scan has commanded_d_mm: its position error is 0 by definition")

    results: list[ScanVerification] = []
    for o in obs:
        measured_d = err_axes = None
        err_mm: float | None = None
        if o.commanded_d_mm is not None and ref is not None:
            assert o.tip_ct_mm is not None and ref.tip_ct_mm is not None
            assert ref.commanded_d_mm is not None
            moved_d = d_from_ct @ (np.asarray(o.tip_ct_mm) - np.asarray(ref.tip_ct_mm))
            m = np.asarray(ref.commanded_d_mm) + moved_d
            e = m - np.asarray(o.commanded_d_mm)
            measured_d = _vec3(m, "measured_d_mm")
            err_axes = _vec3(e, "position_error_d_mm")
            err_mm = float(np.linalg.norm(e))
        ang: float | None = None
        if o.ideal_direction_ct is not None:
            assert o.direction_ct is not None
            ang = angle_error_deg(o.direction_ct, o.ideal_direction_ct)
        ok = (err_mm is None or err_mm <= tol_mm) and (ang is None or ang <= tol_deg)
        results.append(
            ScanVerification(
                scan_id=o.scan_id,
                commanded_d_mm=o.commanded_d_mm,
                measured_d_mm=measured_d,
                position_error_d_mm=err_axes,
                position_error_mm=err_mm,
                ideal_direction_ct=o.ideal_direction_ct,
                measured_direction_ct=o.direction_ct,
                angle_error_deg=ang,
                within_tolerance=ok,
            )
        )
    pos_errs = [r.position_error_mm for r in results if r.position_error_mm is not None]
    ang_errs = [r.angle_error_deg for r in results if r.angle_error_deg is not None]
    return Verification(
        kind=kind,
        tolerance_mm=tol_mm,
        tolerance_deg=tol_deg,
        scans=tuple(results),
        max_position_error_mm=max(pos_errs) if pos_errs else None,
        max_angle_error_deg=max(ang_errs) if ang_errs else None,
        within_tolerance=all(r.within_tolerance for r in results),
        reference_scan=None if ref is None else ref.scan_id,
        notes=tuple(notes),
    )


# --------------------------------------------------------------------------- expected errors


@dataclass(frozen=True)
class CalibrationUncertainty:
    """What a calibration says of its own error, for :func:`expected_errors`: its rotation
    vector's covariance in Σ_D (rad²; θ_r alone turns about Z_D) and its degrees of freedom,
    and where it came from (for messages)."""

    rotation_cov_rad2: Any  # 3x3
    dof: int | None
    source: str


def expected_errors(
    v: Verification,
    calibration: CalibrationUncertainty,
    *,
    tip_se_mm: float,
    direction_se_deg: Sequence[float | None],
) -> tuple[Any, ...]:
    """Per scan of ``v`` whether its observed errors are explained by the calibration's
    uncertainty and the measurement's (a :class:`~needlect.calibrate.predict.ErrorExplanation`,
    or None for a scan without a commanded position or direction).

    The position error is a displacement from the reference scan, so its lever arm is the
    commanded offset from the reference scan's command and both tips' measurement errors count
    (``tip_se_mm`` per axis); the angle error takes each scan's own ``direction_se_deg``.
    """
    from needlect.calibrate.predict import explain_observed_error, predict_target_error

    by_id = {sv.scan_id: sv for sv in v.scans}
    ref = by_id.get(v.reference_scan) if v.reference_scan is not None else None
    reference_d = None if ref is None else ref.commanded_d_mm
    out: list[Any] = []
    for sv, dir_se in zip(v.scans, direction_se_deg, strict=True):
        target = sv.commanded_d_mm if sv.commanded_d_mm is not None else reference_d
        if target is None or sv.ideal_direction_ct is None:
            out.append(None)
            continue
        phi_a, phi_b = frames.angles_from_direction(sv.ideal_direction_ct, "ct")
        prediction = predict_target_error(
            target,
            rotation_cov_rad2=calibration.rotation_cov_rad2,
            dof=calibration.dof,
            phi_a_deg=math.degrees(phi_a),
            phi_b_deg=math.degrees(phi_b),
            reference_d_mm=reference_d if sv.position_error_mm is not None else None,
            measurement_tip_se_mm=tip_se_mm if sv.position_error_mm is not None else 0.0,
            measurement_direction_se_deg=dir_se or 0.0,
        )
        out.append(
            explain_observed_error(
                prediction,
                position_error_mm=sv.position_error_mm,
                angle_error_deg=sv.angle_error_deg,
            )
        )
    return tuple(out)
