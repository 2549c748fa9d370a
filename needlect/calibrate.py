"""The installation-offset calibrator (pure): the sweep fit of eqs. 17-18 and eq. 24.

The robot moves its needle along its own y_W axis; the CT sees the needle's z change by
``Δz_CT = a · Δy_W`` (eq. 17, least squares ``z_CT = a·y_W + b``), and the installation offset is
``θ_r = −asin(a)`` (eq. 18).

Uncertainty: the slope's standard error from the residuals, a two-sided 95 % Student-t interval
on ``a`` with ``n − 2`` degrees of freedom, mapped through ``−asin`` (monotone, so the interval's
ends map to the interval's ends).

Outliers: each scan's externally studentised residual (its residual against the line fitted
without it) is compared with the two-sided Bonferroni critical value at α = 0.05
(``t(1 − 0.025/n, n − 3)``).  A scan is flagged only when it is also off the line by more than
``min_outlier_mm`` (default 0.2 mm), so that a sweep measured to a few hundredths of a millimetre
does not flag harmless scatter.  Flagged scans are reported; they are left out of the fit only
when asked (``exclude_outliers=True``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlect.errors import FitError

FloatArray = NDArray[np.float64]
MIN_OUTLIER_MM = 0.2
ANGLE_TOLERANCE_DEG = math.degrees(math.asin(2.5 / 100.0))  # eq. 25


@dataclass(frozen=True)
class SweepFit:
    """The least-squares line z_CT = slope·y_W + intercept and θ_r from it."""

    slope: float
    intercept_mm: float
    slope_se: float
    theta_r_deg: float
    theta_r_ci95_deg: tuple[float, float]
    r2: float
    residuals_mm: tuple[float, ...]  # for every input scan (also the excluded ones)
    residual_rms_mm: float  # over the scans used in the fit
    used: tuple[bool, ...]
    outliers: tuple[int, ...]  # indices (into the input) flagged as outliers
    n_used: int


def angle_error_deg(measured: ArrayLike, ideal: ArrayLike) -> float:
    """Eq. 24: the angle between the measured and the ideal needle unit vectors, in degrees.

    ``acos(A·I)`` is evaluated as ``atan2(|A×I|, A·I)``, the same angle without acos' loss of
    precision near 0°.  Both vectors are normalised first.
    """
    a = np.asarray(measured, dtype=np.float64).reshape(3)
    b = np.asarray(ideal, dtype=np.float64).reshape(3)
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    if na == 0.0 or nb == 0.0:
        raise ValueError("angle_error_deg needs non-zero vectors")
    a, b = a / na, b / nb
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b)))


def _line(y: FloatArray, z: FloatArray) -> tuple[float, float, FloatArray]:
    ym = y.mean()
    sxx = float(np.sum((y - ym) ** 2))
    slope = float(np.sum((y - ym) * (z - z.mean())) / sxx)
    intercept = float(z.mean() - slope * ym)
    return slope, intercept, z - (slope * y + intercept)


def _check_inputs(y: FloatArray, z: FloatArray) -> None:
    if y.shape != z.shape or y.ndim != 1:
        raise FitError(f"sweep fit: y_W and z_CT differ in length ({y.size} vs {z.size})")
    if y.size < 3:
        raise FitError(f"sweep fit needs at least 3 scans with a needle, got {y.size}")
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(z))):
        raise FitError("sweep fit: y_W or z_CT holds a non-finite value")
    if float(np.ptp(y)) == 0.0:
        raise FitError(f"sweep fit: all scans have the same y_W ({y[0]:g} mm); nothing to fit")


def studentized_outliers(y: FloatArray, z: FloatArray, min_outlier_mm: float) -> list[int]:
    """Indices whose externally studentised residual exceeds the Bonferroni critical value."""
    n = y.size
    if n < 4:
        return []
    flagged: list[int] = []
    # Student-t quantile via scipy.special (already loaded by scipy.ndimage): scipy.stats
    # would cost ~0.7 s of import; stdtrit(df, p) == stats.t.ppf(p, df)
    from scipy.special import stdtrit

    crit = float(stdtrit(n - 3, 1.0 - 0.025 / n))
    for i in range(n):
        keep = np.arange(n) != i
        yk, zk = y[keep], z[keep]
        slope, intercept, res = _line(yk, zk)
        s2 = float(np.sum(res**2) / (n - 3))
        ym = yk.mean()
        sxx = float(np.sum((yk - ym) ** 2))
        pred_var = s2 * (1.0 + 1.0 / (n - 1) + (y[i] - ym) ** 2 / sxx)
        r = float(z[i] - (slope * y[i] + intercept))
        if abs(r) <= min_outlier_mm:
            continue
        if pred_var <= 0.0 or abs(r) / math.sqrt(pred_var) > crit:
            flagged.append(i)
    return flagged


def fit_sweep(
    y_w_mm: Sequence[float] | ArrayLike,
    z_ct_mm: Sequence[float] | ArrayLike,
    *,
    exclude_outliers: bool = False,
    min_outlier_mm: float = MIN_OUTLIER_MM,
) -> SweepFit:
    """Fit eq. 17 and derive θ_r by eq. 18 (see the module docstring).

    Raises
    ------
    FitError
        fewer than 3 scans, all y_W equal, non-finite values, or |slope| >= 1 (no angle).
    """
    y = np.asarray(y_w_mm, dtype=np.float64).reshape(-1)
    z = np.asarray(z_ct_mm, dtype=np.float64).reshape(-1)
    _check_inputs(y, z)
    outliers = studentized_outliers(y, z, min_outlier_mm)
    used = np.ones(y.size, dtype=bool)
    if exclude_outliers and outliers:
        used[outliers] = False
        _check_inputs(y[used], z[used])
    yu, zu = y[used], z[used]
    slope, intercept, res_used = _line(yu, zu)
    if not abs(slope) < 1.0:
        raise FitError(
            f"sweep fit: slope {slope:.4g} has |a| >= 1, so θ_r = -asin(a) does not exist "
            "(are y_W and the scans matched?)"
        )
    n = int(yu.size)
    sxx = float(np.sum((yu - yu.mean()) ** 2))
    ss_res = float(np.sum(res_used**2))
    ss_tot = float(np.sum((zu - zu.mean()) ** 2))
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else 1.0
    dof = n - 2
    slope_se = math.sqrt(ss_res / dof / sxx) if dof > 0 else float("inf")
    from scipy.special import stdtrit

    tcrit = float(stdtrit(dof, 0.975)) if dof > 0 else float("inf")
    lo_a = max(-1.0, slope - tcrit * slope_se)
    hi_a = min(1.0, slope + tcrit * slope_se)
    theta = -math.degrees(math.asin(slope))
    ci = (-math.degrees(math.asin(hi_a)), -math.degrees(math.asin(lo_a)))
    residuals = z - (slope * y + intercept)
    return SweepFit(
        slope=slope,
        intercept_mm=intercept,
        slope_se=slope_se,
        theta_r_deg=theta,
        theta_r_ci95_deg=ci,
        r2=r2,
        residuals_mm=tuple(float(r) for r in residuals),
        residual_rms_mm=math.sqrt(ss_res / n),
        used=tuple(bool(u) for u in used),
        outliers=tuple(outliers),
        n_used=n,
    )
