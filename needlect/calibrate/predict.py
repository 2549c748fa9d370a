"""The error to expect at a commanded target after compensation (pure).

Compensation (:mod:`needlect.compensation`) turns a doctor-frame target by the *estimated*
installation rotation; the robot then stands at the *true* one, so the needle lands at
``R_true · R_est⁻¹ · p_D``: the commanded target turned by the calibration's error, a rotation
``δω`` (rotation vector, rad, in Σ_D).  Σ_D and Σ_W share their origin (eq. 20 is a pure
rotation), so that rotation turns about the origin of Σ_D, the robot base Σ_0's: with θ_r alone
``δω = δθ · Z_D`` and the tip moves by about ``|δθ|`` times its horizontal distance from the
vertical through that origin (docs/prediction.md).  The needle's direction ``n`` turns by
``δω × n``, whatever its place.

What is observed adds the CT's measurement of the needle: its tip (a per-axis standard error,
mm) and its direction (the detector's ``direction_se_deg``: the standard error of each of the
two components across the needle).  A verification (:func:`needlect.verify.verify`) measures
displacements from its reference scan, so there the lever arm is the target's offset from the
reference scan's commanded target and both tips' measurement errors count
(``reference_d_mm``).

The 95 % bounds are quantiles of ``|δω × r + m|`` and of the angle between the ideal and the
observed direction (first order in ``δω``, whose size is 1e-4 rad), with ``δω`` drawn from its
covariance (a multivariate Student t with the calibration's degrees of freedom, as its
interval is) and ``m`` from the measurement's, by a fixed-seed Monte Carlo (:data:`N_SAMPLES`
draws: the 95 % quantile to about 0.3 %).  For θ_r alone and no measurement error the position
bound is the interval's half-width times the horizontal lever arm.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from statistics import NormalDist
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlect import frames
from needlect.calibrate.fit import SweepFit
from needlect.errors import InvalidInputError
from needlect.tdist import t_quantile

FloatArray = NDArray[np.float64]

#: Monte Carlo draws per prediction, and the seed (the prediction is deterministic)
N_SAMPLES = 200_000
SEED = 20240101


@dataclass(frozen=True)
class ThetaRUncertainty:
    """θ_r's standard error and the degrees of freedom of its Student-t interval.

    ``dof`` None: the standard error is known (a normal interval).
    """

    theta_r_se_deg: float
    dof: int | None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.theta_r_se_deg) and self.theta_r_se_deg >= 0.0):
            raise InvalidInputError(
                f"theta_r_se_deg: expected a finite value >= 0, got {self.theta_r_se_deg}"
            )
        if self.dof is not None and (int(self.dof) != self.dof or self.dof < 1):
            raise InvalidInputError(f"dof: expected a whole number >= 1, got {self.dof}")

    @property
    def half_width_95_deg(self) -> float:
        """The 95 % interval's half-width, deg (``t(0.975, dof) · se``)."""
        return _crit(self.dof) * self.theta_r_se_deg

    @property
    def rotation_cov_rad2(self) -> FloatArray:
        """The rotation-vector covariance in Σ_D (rad²): θ_r turns about Z_D only."""
        cov = np.zeros((3, 3))
        cov[2, 2] = math.radians(self.theta_r_se_deg) ** 2
        return cov


def _crit(dof: int | None) -> float:
    return t_quantile(0.975, dof) if dof is not None else NormalDist().inv_cdf(0.975)


def fit_dof(n_used: int, n_harmonics: int, slice_profile: bool) -> int:
    """The degrees of freedom of θ_r's interval as :func:`~needlect.calibrate.fit_sweep` uses
    them: ``n − 4`` for the slice-profile fit, else ``n − 2 −`` the harmonics fitted."""
    return n_used - 4 if slice_profile else n_used - 2 - n_harmonics


def theta_r_uncertainty_from_fit(fit: SweepFit) -> ThetaRUncertainty:
    """θ_r's standard error (deg) and degrees of freedom from a sweep fit:
    ``se(θ_r) = se(a) / sqrt(1 − a²)`` (eq. 18's derivative), the fit's own dof."""
    dof = fit_dof(fit.n_used, len(fit.phase_harmonics_mm), fit.slice_profile_fwhm_mm is not None)
    if dof < 1:
        raise InvalidInputError(f"the sweep fit has {dof} degrees of freedom: no interval")
    se = math.degrees(fit.slope_se / math.sqrt(1.0 - fit.slope**2))
    return ThetaRUncertainty(se, dof)


def theta_r_uncertainty_from_json(calibration: Mapping[str, Any]) -> ThetaRUncertainty:
    """The same from a parsed ``calibration.json`` (its ``slope``, ``slope_se``, ``n_used`` and
    ``slice_phase_correction``; see docs/json.md)."""
    try:
        slope = float(calibration["slope"])
        slope_se = float(calibration["slope_se"])
        n_used = int(calibration["n_used"])
        spc = calibration.get("slice_phase_correction") or {}
        harmonics = len(spc.get("harmonics_mm") or ())
        profile = spc.get("profile_fwhm_mm") is not None
    except (KeyError, TypeError, ValueError) as exc:
        raise InvalidInputError(
            f"calibration: no fitted θ_r with a standard error ({exc})"
        ) from exc
    if not (math.isfinite(slope) and abs(slope) < 1.0 and math.isfinite(slope_se)):
        raise InvalidInputError("calibration: slope and slope_se must be finite, |slope| < 1")
    dof = fit_dof(n_used, harmonics, profile)
    if dof < 1:
        raise InvalidInputError(f"calibration has {dof} degrees of freedom: no interval")
    return ThetaRUncertainty(math.degrees(slope_se / math.sqrt(1.0 - slope**2)), dof)


@dataclass(frozen=True)
class TargetErrorPrediction:
    """The error to expect at one commanded doctor-frame target (:func:`predict_target_error`).

    Attributes
    ----------
    position_95_mm:
        95 % bound of the tip's position error (mm): the observed one, calibration and
        measurement together.
    angle_95_deg:
        95 % bound of eq. 24's angle between the ideal and the observed direction (deg).
    position_95_calibration_mm, angle_95_calibration_deg:
        the same from the calibration alone (no measurement error): where the needle is.
    lever_arm_d_mm:
        the vector the rotation error acts on (Σ_D, mm): the target minus ``reference_d_mm``
        (the origin of Σ_D and Σ_W by default).
    horizontal_lever_arm_mm:
        its distance from the vertical Z_D through the reference (what θ_r's error acts on).
    dof:
        the calibration's degrees of freedom (None: known covariance).
    """

    position_95_mm: float
    angle_95_deg: float
    position_95_calibration_mm: float
    angle_95_calibration_deg: float
    lever_arm_d_mm: tuple[float, float, float]
    horizontal_lever_arm_mm: float
    dof: int | None
    position_samples_mm: FloatArray = field(repr=False, compare=False)
    angle_samples_deg: FloatArray = field(repr=False, compare=False)

    def position_probability(self, error_mm: float) -> float:
        """P(position error <= ``error_mm``) under the prediction."""
        return _ecdf(self.position_samples_mm, error_mm)

    def angle_probability(self, error_deg: float) -> float:
        """P(angle error <= ``error_deg``) under the prediction."""
        return _ecdf(self.angle_samples_deg, error_deg)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (mm, deg; the lever arm in Σ_D)."""
        return {
            "position_95_mm": self.position_95_mm,
            "angle_95_deg": self.angle_95_deg,
            "position_95_calibration_mm": self.position_95_calibration_mm,
            "angle_95_calibration_deg": self.angle_95_calibration_deg,
            "lever_arm_d_mm": list(self.lever_arm_d_mm),
            "horizontal_lever_arm_mm": self.horizontal_lever_arm_mm,
            "dof": self.dof,
        }


def _ecdf(sorted_samples: FloatArray, value: float) -> float:
    n = sorted_samples.size
    k = int(np.searchsorted(sorted_samples, value, side="right"))
    # keep away from 0 and 1 by half a sample: the draws cannot tell what lies beyond
    return min(max(k, 0.5), n - 0.5) / n


def _q95(sorted_samples: FloatArray) -> float:
    """The 95 % quantile of sorted draws (linear between the two nearest)."""
    h = 0.95 * (sorted_samples.size - 1)
    lo = int(h)
    hi = min(lo + 1, sorted_samples.size - 1)
    return float(sorted_samples[lo] + (h - lo) * (sorted_samples[hi] - sorted_samples[lo]))


def _skew(v: FloatArray) -> FloatArray:
    """``[v]×``: the matrix with ``[v]× w = v × w``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _rotation_cov(
    rotation_cov_rad2: ArrayLike | None,
    theta_r_se_deg: float | None,
) -> FloatArray:
    if (rotation_cov_rad2 is None) == (theta_r_se_deg is None):
        raise InvalidInputError("give exactly one of rotation_cov_rad2 and theta_r_se_deg")
    if theta_r_se_deg is not None:
        return ThetaRUncertainty(float(theta_r_se_deg), None).rotation_cov_rad2
    cov = np.asarray(rotation_cov_rad2, dtype=np.float64)
    if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
        raise InvalidInputError(f"rotation_cov_rad2: expected a finite 3x3 matrix, got {cov.shape}")
    if not np.allclose(cov, cov.T, rtol=1e-9, atol=1e-18):
        raise InvalidInputError("rotation_cov_rad2: not symmetric")
    if float(np.linalg.eigvalsh(cov).min()) < -1e-12 * max(float(np.abs(cov).max()), 1e-300):
        raise InvalidInputError("rotation_cov_rad2: not positive semi-definite")
    return 0.5 * (cov + cov.T)


def _sqrtm_psd(cov: FloatArray) -> FloatArray:
    w, v = np.linalg.eigh(cov)
    return np.asarray(v * np.sqrt(np.clip(w, 0.0, None)))


def _per_axis(se: float | ArrayLike, name: str) -> FloatArray:
    a = np.asarray(se, dtype=np.float64).reshape(-1)
    if a.size == 1:
        a = np.repeat(a, 3)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a < 0.0):
        raise InvalidInputError(f"{name}: expected a finite value >= 0 or three of them (mm)")
    return a


def predict_target_error(
    target_d_mm: ArrayLike,
    *,
    rotation_cov_rad2: ArrayLike | None = None,
    theta_r_se_deg: float | None = None,
    dof: int | None = None,
    phi_a_deg: float = 0.0,
    phi_b_deg: float = 0.0,
    reference_d_mm: ArrayLike | None = None,
    measurement_tip_se_mm: float | ArrayLike = 0.0,
    reference_tip_se_mm: float | ArrayLike | None = None,
    measurement_direction_se_deg: float = 0.0,
    n_samples: int = N_SAMPLES,
    seed: int = SEED,
) -> TargetErrorPrediction:
    """The 95 % position (mm) and angle (deg) error of the needle at a commanded target after
    compensation, from the calibration's and the measurement's uncertainty.

    Parameters
    ----------
    target_d_mm:
        the commanded tip position in Σ_D (mm), in the coordinates ``needlect compensate
        --target-d`` takes: from the origin Σ_D shares with Σ_W (the robot base).
    rotation_cov_rad2:
        the calibration's rotation-vector covariance in Σ_D (3x3, rad²), e.g. of a mount
        calibration with θ_r and two tilts; or instead
    theta_r_se_deg:
        θ_r's standard error (deg): a rotation about Z_D only
        (:func:`theta_r_uncertainty_from_fit`, :func:`theta_r_uncertainty_from_json`).
    dof:
        the calibration's degrees of freedom: the rotation error is drawn from a Student t with
        them (the interval the calibration reports); None for a known covariance (normal).
    phi_a_deg, phi_b_deg:
        the commanded physical needle angles in Σ_D (:mod:`needlect.frames`).
    reference_d_mm:
        None: the error of the tip's place itself (the rotation turns it about Σ_D's origin).
        A commanded Σ_D position: the error of the displacement from it, as a verification
        measures it against its reference scan (the lever arm is then the offset from it).
    measurement_tip_se_mm:
        the measured tip's standard error per axis (mm; one value for all three axes, or three
        along X_D, Y_D, Z_D); 0 for the needle's true place.
    reference_tip_se_mm:
        the reference scan's tip's (default: ``measurement_tip_se_mm``); only with
        ``reference_d_mm``.
    measurement_direction_se_deg:
        the measured direction's standard error per component across the needle (deg; the
        detector's ``direction_se_deg``).
    n_samples, seed:
        the Monte Carlo's draws and seed.

    Raises
    ------
    InvalidInputError
        for non-finite or inconsistent inputs (both or neither of the two covariances, a
        covariance that is not symmetric positive semi-definite, a needle that does not point
        down).
    """
    p = np.asarray(target_d_mm, dtype=np.float64).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise InvalidInputError(f"target_d_mm: expected 3 finite values (mm), got {p.tolist()}")
    cov = _rotation_cov(rotation_cov_rad2, theta_r_se_deg)
    if dof is not None and (int(dof) != dof or dof < 1):
        raise InvalidInputError(f"dof: expected a whole number >= 1 or None, got {dof}")
    if int(n_samples) < 1000:
        raise InvalidInputError(f"n_samples: expected at least 1000, got {n_samples}")
    tip_se = _per_axis(measurement_tip_se_mm, "measurement_tip_se_mm")
    if reference_d_mm is None:
        if reference_tip_se_mm is not None:
            raise InvalidInputError("reference_tip_se_mm needs reference_d_mm")
        q = np.zeros(3)
        ref_se = np.zeros(3)
    else:
        q = np.asarray(reference_d_mm, dtype=np.float64).reshape(-1)
        if q.shape != (3,) or not np.all(np.isfinite(q)):
            raise InvalidInputError("reference_d_mm: expected 3 finite values (mm)")
        ref_se = _per_axis(
            tip_se if reference_tip_se_mm is None else reference_tip_se_mm, "reference_tip_se_mm"
        )
    dir_se = float(measurement_direction_se_deg)
    if not (math.isfinite(dir_se) and dir_se >= 0.0):
        raise InvalidInputError("measurement_direction_se_deg: expected a finite value >= 0")
    if not (abs(phi_a_deg) < 90.0 and abs(phi_b_deg) < 90.0):
        raise InvalidInputError("phi_a_deg, phi_b_deg: must lie strictly inside (-90, 90) deg")
    n = frames.direction_from_angles(math.radians(phi_a_deg), math.radians(phi_b_deg), "doctor")
    r = p - q

    # first order in the rotation (its errors are 1e-4 rad: the second order is 1e-4 of it):
    # the tip moves by ω × r, the direction turns by ω × n, which lies across the needle
    sqrt_cov = _sqrtm_psd(cov)
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    to_tip = -_skew(r) @ sqrt_cov  # z -> ω × r
    to_dir = np.stack([e1, e2]) @ (-_skew(n) @ sqrt_cov)  # z -> (ω × n) along e1, e2

    rng = np.random.default_rng(seed)
    k = int(n_samples)
    z = rng.standard_normal((k, 3))
    if dof is not None:
        z *= np.sqrt(dof / rng.chisquare(dof, k))[:, None]
    moved = z @ to_tip.T
    turned = z @ to_dir.T
    position_cal = np.sqrt(np.einsum("ij,ij->i", moved, moved))
    moved += rng.standard_normal((k, 3)) * np.sqrt(tip_se**2 + ref_se**2)
    position = np.sort(np.sqrt(np.einsum("ij,ij->i", moved, moved)))
    angle_cal = np.degrees(np.sqrt(np.einsum("ij,ij->i", turned, turned)))
    # the measurement's two components across the needle, each with dir_se
    turned += rng.standard_normal((k, 2)) * math.radians(dir_se)
    angle = np.sort(np.degrees(np.sqrt(np.einsum("ij,ij->i", turned, turned))))

    return TargetErrorPrediction(
        position_95_mm=_q95(position),
        angle_95_deg=_q95(angle),
        position_95_calibration_mm=_q95(np.sort(position_cal)),
        angle_95_calibration_deg=_q95(np.sort(angle_cal)),
        lever_arm_d_mm=(float(r[0]), float(r[1]), float(r[2])),
        horizontal_lever_arm_mm=float(math.hypot(r[0], r[1])),
        dof=None if dof is None else int(dof),
        position_samples_mm=position,
        angle_samples_deg=angle,
    )


@dataclass(frozen=True)
class ErrorExplanation:
    """Whether an observed verification error is explained by the prediction.

    ``*_explained``: the observed error is at most the predicted 95 % bound (None where it was
    not given).  ``*_sigmas``: how far out it lies, as the two-sided normal deviate of the same
    probability, ``Φ⁻¹((1 + P(error ≤ observed)) / 2)`` (1.96 at the 95 % bound); the draws
    place it up to about 4.6.
    """

    position_error_mm: float | None
    position_95_mm: float
    position_explained: bool | None
    position_sigmas: float | None
    angle_error_deg: float | None
    angle_95_deg: float
    angle_explained: bool | None
    angle_sigmas: float | None

    @property
    def explained(self) -> bool:
        """Every error given lies within its 95 % bound."""
        return self.position_explained is not False and self.angle_explained is not False

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (mm, deg)."""
        return {
            "position_error_mm": self.position_error_mm,
            "position_95_mm": self.position_95_mm,
            "position_explained": self.position_explained,
            "position_sigmas": self.position_sigmas,
            "angle_error_deg": self.angle_error_deg,
            "angle_95_deg": self.angle_95_deg,
            "angle_explained": self.angle_explained,
            "angle_sigmas": self.angle_sigmas,
            "explained": self.explained,
        }


def _sigmas(prob: float) -> float:
    return NormalDist().inv_cdf(0.5 * (1.0 + prob))


def explain_observed_error(
    prediction: TargetErrorPrediction,
    *,
    position_error_mm: float | None = None,
    angle_error_deg: float | None = None,
) -> ErrorExplanation:
    """Whether a verification's observed position error (mm, e.g. ``position_error_mm`` of
    ``verification.json``) and angle error (deg, ``angle_error_deg``) at the predicted target
    lie within the prediction's 95 % bounds, and how many sigmas out they are."""
    pos_ok = pos_s = ang_ok = ang_s = None
    if position_error_mm is not None:
        if not (math.isfinite(position_error_mm) and position_error_mm >= 0.0):
            raise InvalidInputError("position_error_mm: expected a finite value >= 0")
        pos_ok = position_error_mm <= prediction.position_95_mm
        pos_s = _sigmas(prediction.position_probability(position_error_mm))
    if angle_error_deg is not None:
        if not (math.isfinite(angle_error_deg) and angle_error_deg >= 0.0):
            raise InvalidInputError("angle_error_deg: expected a finite value >= 0")
        ang_ok = angle_error_deg <= prediction.angle_95_deg
        ang_s = _sigmas(prediction.angle_probability(angle_error_deg))
    return ErrorExplanation(
        position_error_mm=position_error_mm,
        position_95_mm=prediction.position_95_mm,
        position_explained=pos_ok,
        position_sigmas=pos_s,
        angle_error_deg=angle_error_deg,
        angle_95_deg=prediction.angle_95_deg,
        angle_explained=ang_ok,
        angle_sigmas=ang_s,
    )
