"""The sweep's line (eq. 17) by least squares, its outliers, and eq. 24's angle (pure)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlect.errors import FitError
from needlect.tdist import t_quantile

FloatArray = NDArray[np.float64]
MIN_OUTLIER_MM = 0.2
ANGLE_TOLERANCE_DEG = math.degrees(math.asin(2.5 / 100.0))  # eq. 25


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


def least_squares_line(y: FloatArray, z: FloatArray) -> tuple[float, float, FloatArray]:
    """The least-squares line ``z = slope y + intercept``: slope, intercept, residuals."""
    ym = y.mean()
    sxx = float(np.sum((y - ym) ** 2))
    slope = float(np.sum((y - ym) * (z - z.mean())) / sxx)
    intercept = float(z.mean() - slope * ym)
    return slope, intercept, z - (slope * y + intercept)


def check_sweep_inputs(y: FloatArray, z: FloatArray) -> None:
    """Raise :class:`~needlect.errors.FitError` where ``y`` and ``z`` cannot give a line."""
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
    crit = t_quantile(1.0 - 0.025 / n, n - 3)
    for i in range(n):
        keep = np.arange(n) != i
        yk, zk = y[keep], z[keep]
        slope, intercept, res = least_squares_line(yk, zk)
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
