"""A sweep planned before it is scanned (pure): θ_r's 95 % interval from the protocol, and the
smallest sweep that reaches a requested precision.

The sweep fit (eq. 17, :func:`~needlect.calibrate.fit_sweep`) gives the slope's standard error
``s / sqrt(Σ (y − ȳ)²)`` from the scans' residual SD ``s``, and θ_r = −asin(a) (eq. 18) turns it
into ``se(θ_r) = se(a) / cos θ_r``; its 95 % interval is ``± t(0.975, dof) · se(θ_r)`` with
``dof = n − 2 −`` the slice-phase harmonics fitted.  For ``n`` scans ``step`` apart,
``Σ (y − ȳ)² = step² n (n² − 1) / 12``.  So the interval is known before the scans are taken
once the per-scan z SD ``σ_z`` is: the half-width the calibration will report is on average
``t · c4(dof) · σ_z / (sqrt(Σ (y − ȳ)²) cos θ_r)`` (``c4`` the mean of ``s / σ``), and the
estimate's own 95 % error is ``1.96 σ_z / (sqrt(Σ (y − ȳ)²) cos θ_r)``.

``σ_z`` is either an earlier calibration's residual SD (with the same protocol) or the model of
the detector's z precision, :func:`detector_z_sd_mm`, measured with the real detector on
synthetic sweeps (``benchmarks/plan.py --fit-model``, docs/prediction.md):
``σ_z² = a(t)² + (k(t) · noise_HU · pixel / 0.8 mm)²``, ``a`` the part of the slices' sampling
bias the correction leaves and the needle's own irregularity (it does not fall with the
noise), ``k`` the noise's.  ``a`` and ``k`` are measured at contiguous slices (spacing =
thickness) of 1, 2.5 and 5 mm and interpolated linearly in the thickness between them; other
protocols (overlapping or gapped slices, thinner or thicker ones) are outside the model and
need an earlier calibration's residual SD.

The tip error the interval implies at a target is the half-width (rad) times the target's
horizontal distance from the vertical through the origin Σ_D and Σ_W share (the lever arm, see
:mod:`needlect.calibrate.predict`); the tip's depth along that vertical does not enter.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

from needlect.errors import InvalidInputError
from needlect.tdist import t_quantile

#: the paper's sweep step (§IV.B) and its y_W range
PAPER_STEP_MM = 20.0
PAPER_RANGE_MM = 200.0
#: the detector's z model: slice thickness (mm) -> (a, k): a in mm, k in mm per HU at 0.8 mm
#: pixels (benchmarks/plan.py --fit-model; spacing = thickness, 320 x 256 x 16, 18 G needle,
#: body and clutter, 3 sweeps of 11 scans at 20 and at 40 HU per thickness)
Z_MODEL: dict[float, tuple[float, float]] = {
    1.0: (0.0090, 0.000372),
    2.5: (0.0252, 0.000202),
    5.0: (0.0196, 0.000531),
}
#: the first slice-phase harmonic (mm) the real calibrations fitted, per thickness: the fit
#: applies its harmonics (2 from 10 scans, 1 from 6) where this stands out of the noise
PHASE_BIAS_MM: dict[float, float] = {1.0: 0.015, 2.5: 0.124, 5.0: 0.299}
#: the pixel size the model's noise term is measured at (mm); it scales with the pixel
MODEL_PIXEL_MM = 0.8
THETA_R_DEFAULT_DEG = -10.08


def _interp(table: dict[float, Any], t: float) -> Any:
    keys = sorted(table)
    if not keys[0] - 1e-9 <= t <= keys[-1] + 1e-9:
        raise InvalidInputError(
            f"slice thickness {t:g} mm: the detector's z model is measured from {keys[0]:g} to "
            f"{keys[-1]:g} mm; give an earlier calibration's residual SD instead"
        )
    for lo, hi in itertools.pairwise(keys):
        if t <= hi + 1e-9:
            w = (t - lo) / (hi - lo)
            a, b = table[lo], table[hi]
            if isinstance(a, tuple):
                return tuple((1 - w) * x + w * y for x, y in zip(a, b, strict=True))
            return (1 - w) * a + w * b
    return table[keys[-1]]


def detector_z_sd_mm(
    thickness_mm: float, spacing_mm: float, pixel_mm: float, noise_hu: float
) -> float:
    """The detector's per-scan z SD (mm) about the sweep's line, after the slice-phase
    correction, for a vertical needle along axial slices (the model of the module docstring).

    Raises
    ------
    InvalidInputError
        for a protocol outside the model: slices other than contiguous (spacing ≠ thickness),
        thinner than 1 mm or thicker than 5 mm; non-positive sizes or negative noise.
    """
    for name, v in (("thickness_mm", thickness_mm), ("spacing_mm", spacing_mm)):
        if not (math.isfinite(v) and v > 0.0):
            raise InvalidInputError(f"{name}: expected a positive value, got {v}")
    if not (math.isfinite(pixel_mm) and pixel_mm > 0.0):
        raise InvalidInputError(f"pixel_mm: expected a positive value, got {pixel_mm}")
    if not (math.isfinite(noise_hu) and noise_hu >= 0.0):
        raise InvalidInputError(f"noise_hu: expected a finite value >= 0, got {noise_hu}")
    if abs(spacing_mm - thickness_mm) > 0.02 * thickness_mm:
        raise InvalidInputError(
            f"spacing {spacing_mm:g} mm for {thickness_mm:g} mm slices: the detector's z model is "
            "measured on contiguous slices (spacing = thickness); give an earlier calibration's "
            "residual SD instead"
        )
    a, k = _interp(Z_MODEL, thickness_mm)
    return math.hypot(a, k * noise_hu * pixel_mm / MODEL_PIXEL_MM)


def expected_harmonics(n_scans: int, thickness_mm: float, z_sd_mm: float) -> int:
    """The slice-phase harmonics the fit is expected to apply: its rule (2 from 10 scans, 1
    from 6, else none) where the detector's first harmonic at this thickness
    (:data:`PHASE_BIAS_MM`) is at least twice the per-scan z SD, else none."""
    rule = 2 if n_scans >= 10 else 1 if n_scans >= 6 else 0
    try:
        bias = float(_interp(PHASE_BIAS_MM, thickness_mm))
    except InvalidInputError:
        return rule
    return rule if bias >= 2.0 * z_sd_mm else 0


def _c4(dof: int) -> float:
    """E[s] / σ for a residual SD with ``dof`` degrees of freedom."""
    return math.sqrt(2.0 / dof) * math.exp(math.lgamma((dof + 1) / 2) - math.lgamma(dof / 2))


@dataclass(frozen=True)
class SweepPlan:
    """What a planned sweep will give (:func:`plan_sweep`).

    Attributes
    ----------
    n_scans, step_mm, range_mm:
        the sweep: scans, y_W step and y_W range (mm).
    z_sd_mm:
        the per-scan z SD assumed (mm, CT z).
    dof:
        the interval's degrees of freedom (``n − 2 −`` harmonics).
    theta_r_se_deg:
        θ_r's standard error (deg).
    half_width_95_deg:
        the 95 % interval's half-width the calibration will report, on average (deg).
    error_95_deg:
        the 95 % bound of θ_r's own error, ``1.96 se`` (deg).
    lever_arm_mm:
        the target's horizontal distance from the vertical through Σ_D's origin (mm), or None.
    tip_error_95_mm:
        ``half_width_95_deg`` (rad) times the lever arm: the tip error the interval allows there
        (mm, calibration alone), or None.
    """

    n_scans: int
    step_mm: float
    range_mm: float
    z_sd_mm: float
    harmonics: int
    dof: int
    theta_r_se_deg: float
    half_width_95_deg: float
    error_95_deg: float
    lever_arm_mm: float | None
    tip_error_95_mm: float | None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (mm, deg)."""
        return dict(self.__dict__)


def _z_sd(
    z_sd_mm: float | None,
    thickness_mm: float | None,
    spacing_mm: float | None,
    pixel_mm: float,
    noise_hu: float,
) -> float:
    if z_sd_mm is not None:
        if not (math.isfinite(z_sd_mm) and z_sd_mm > 0.0):
            raise InvalidInputError(f"z_sd_mm: expected a positive value, got {z_sd_mm}")
        return float(z_sd_mm)
    if thickness_mm is None:
        raise InvalidInputError("give the slice thickness (and noise) or an earlier z_sd_mm")
    return detector_z_sd_mm(
        thickness_mm, thickness_mm if spacing_mm is None else spacing_mm, pixel_mm, noise_hu
    )


def plan_sweep(
    *,
    n_scans: int = 11,
    step_mm: float = PAPER_STEP_MM,
    thickness_mm: float | None = None,
    spacing_mm: float | None = None,
    pixel_mm: float = MODEL_PIXEL_MM,
    noise_hu: float = 20.0,
    z_sd_mm: float | None = None,
    harmonics: int | None = None,
    theta_r_deg: float = THETA_R_DEFAULT_DEG,
    lever_arm_mm: float | None = None,
) -> SweepPlan:
    """θ_r's 95 % interval, and the tip error it implies, for a sweep not yet scanned.

    Parameters
    ----------
    n_scans, step_mm:
        the sweep: ``n_scans`` scans ``step_mm`` apart along y_W (the paper: 11 scans, 20 mm).
    thickness_mm, spacing_mm, pixel_mm, noise_hu:
        the CT protocol (mm, mm, mm, HU), for the detector's z model
        (:func:`detector_z_sd_mm`; the spacing defaults to the thickness); or instead
    z_sd_mm:
        an earlier calibration's per-scan residual SD (mm; ``sqrt(Σ r² / dof)``), same protocol.
    harmonics:
        the slice-phase harmonics the fit will apply (default: :func:`expected_harmonics`;
        with ``z_sd_mm`` and no thickness, the fit's rule: 2 from 10 scans, 1 from 6).
    theta_r_deg:
        the installation angle expected (deg; enters through ``cos θ_r``).
    lever_arm_mm:
        the target's horizontal distance from the vertical through Σ_D's origin (mm).

    Raises
    ------
    InvalidInputError
        for fewer than 3 scans, too few degrees of freedom, a protocol outside the model.
    """
    if int(n_scans) != n_scans or n_scans < 3:
        raise InvalidInputError(f"n_scans: expected a whole number >= 3, got {n_scans}")
    if not (math.isfinite(step_mm) and step_mm > 0.0):
        raise InvalidInputError(f"step_mm: expected a positive value, got {step_mm}")
    if not (math.isfinite(theta_r_deg) and abs(theta_r_deg) < 90.0):
        raise InvalidInputError(f"theta_r_deg: expected |θ_r| < 90°, got {theta_r_deg}")
    if lever_arm_mm is not None and not (math.isfinite(lever_arm_mm) and lever_arm_mm >= 0.0):
        raise InvalidInputError(f"lever_arm_mm: expected a value >= 0, got {lever_arm_mm}")
    n = int(n_scans)
    sd = _z_sd(z_sd_mm, thickness_mm, spacing_mm, pixel_mm, noise_hu)
    if harmonics is None:
        if thickness_mm is not None:
            harmonics = expected_harmonics(n, thickness_mm, sd)
        else:
            harmonics = 2 if n >= 10 else 1 if n >= 6 else 0
    dof = n - 2 - int(harmonics)
    if dof < 1:
        raise InvalidInputError(
            f"{n} scans with {harmonics} harmonic(s) leave no degree of freedom"
        )
    sxx = step_mm**2 * n * (n * n - 1) / 12.0
    se_rad = sd / math.sqrt(sxx) / math.cos(math.radians(theta_r_deg))
    half = t_quantile(0.975, dof) * _c4(dof) * se_rad
    tip = None if lever_arm_mm is None else half * lever_arm_mm
    return SweepPlan(
        n_scans=n,
        step_mm=float(step_mm),
        range_mm=float(step_mm * (n - 1)),
        z_sd_mm=sd,
        harmonics=int(harmonics),
        dof=dof,
        theta_r_se_deg=math.degrees(se_rad),
        half_width_95_deg=math.degrees(half),
        error_95_deg=math.degrees(1.959963984540054 * se_rad),
        lever_arm_mm=lever_arm_mm,
        tip_error_95_mm=tip,
    )


def smallest_sweep(
    *,
    half_width_95_deg: float | None = None,
    tip_error_95_mm: float | None = None,
    lever_arm_mm: float | None = None,
    n_scans: int | None = None,
    step_mm: float = PAPER_STEP_MM,
    max_scans: int = 101,
    **protocol: Any,
) -> SweepPlan:
    """The smallest sweep whose interval reaches a requested precision.

    The precision is θ_r's 95 % half-width (``half_width_95_deg``) or the tip error it implies
    at a lever arm (``tip_error_95_mm`` with ``lever_arm_mm``, see :func:`plan_sweep`).  Without
    ``n_scans``: the fewest scans ``step_mm`` apart (the paper's 20 mm by default), up to
    ``max_scans``.  With ``n_scans``: the smallest step (so range ``(n − 1) · step``) for that
    many scans, rounded up to 0.1 mm.  ``protocol`` is :func:`plan_sweep`'s other keywords
    (``thickness_mm``, ``noise_hu``, ``z_sd_mm``, ...).

    Raises
    ------
    InvalidInputError
        for no or both precisions, or one no sweep up to ``max_scans`` scans reaches.
    """
    if (half_width_95_deg is None) == (tip_error_95_mm is None):
        raise InvalidInputError("give exactly one of half_width_95_deg and tip_error_95_mm")
    if tip_error_95_mm is not None:
        if lever_arm_mm is None or not lever_arm_mm > 0.0:
            raise InvalidInputError("tip_error_95_mm needs a lever_arm_mm > 0")
        if not (math.isfinite(tip_error_95_mm) and tip_error_95_mm > 0.0):
            raise InvalidInputError("tip_error_95_mm: expected a positive value")
        wanted = math.degrees(tip_error_95_mm / lever_arm_mm)
    else:
        assert half_width_95_deg is not None
        if not (math.isfinite(half_width_95_deg) and half_width_95_deg > 0.0):
            raise InvalidInputError("half_width_95_deg: expected a positive value")
        wanted = half_width_95_deg
    if n_scans is not None:
        at_one = plan_sweep(n_scans=n_scans, step_mm=1.0, lever_arm_mm=lever_arm_mm, **protocol)
        step = math.ceil(10.0 * at_one.half_width_95_deg / wanted - 1e-9) / 10.0
        return plan_sweep(
            n_scans=n_scans, step_mm=max(step, 0.1), lever_arm_mm=lever_arm_mm, **protocol
        )
    for n in range(3, int(max_scans) + 1):
        try:
            p = plan_sweep(n_scans=n, step_mm=step_mm, lever_arm_mm=lever_arm_mm, **protocol)
        except InvalidInputError as exc:
            if "degree of freedom" in str(exc):
                continue
            raise
        if p.half_width_95_deg <= wanted:
            return p
    raise InvalidInputError(
        f"no sweep of up to {max_scans} scans {step_mm:g} mm apart reaches ±{wanted:.4g}°"
    )
