"""Eq. 17-18: the sweep fit and θ_r with its interval (pure)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlect.calibrate.line import (
    MIN_OUTLIER_MM,
    check_sweep_inputs,
    least_squares_line,
    studentized_outliers,
)
from needlect.calibrate.phase import (
    ProfileFit,
    phase_alias_bound_deg,
    phase_alias_warning,
    profile_outliers,
    slice_phase_fit,
    slice_profile_fit,
)
from needlect.errors import FitError
from needlect.tdist import t_quantile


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
    #: sine coefficients (mm) of the slice-phase sampling bias removed before the fit (empty when
    #: no correction was applied) and why / why not
    phase_harmonics_mm: tuple[float, ...] = ()
    phase_correction: str = "not requested"
    z_fit_mm: tuple[float, ...] = ()  # the z actually fitted, for every input scan
    #: the FWHM (mm) of the slice profile fitted to the needle's slice signals when the line came
    #: from :func:`slice_profile_fit` (gapped thick stacks), else None
    slice_profile_fwhm_mm: float | None = None
    #: the standard error of every input scan's fitted z, where the slice-profile fit gives one
    #: (inf: its signals do not place it), else empty
    z_fit_se_mm: tuple[float, ...] = ()
    #: how far θ_r could move (degrees) by a slice-phase bias the sweep could not correct, where
    #: its scans share one regular slice grid and no correction was applied
    #: (:func:`phase_alias_bound_deg`), else None
    phase_alias_bound_deg: float | None = None
    #: warnings about the fit as a whole (:func:`phase_alias_warning`)
    warnings: tuple[str, ...] = ()

    @property
    def phase_corrected(self) -> bool:
        """Whether the fitted z were corrected for the slices' sampling (harmonics or profile)."""
        return bool(self.phase_harmonics_mm) or self.slice_profile_fwhm_mm is not None


@dataclass(frozen=True)
class _FittedZ:
    """The z a sweep's line is fitted to (corrected for the slices' sampling where that is
    asked for and possible), which scans it is fitted over, the outliers flagged, the
    slice-phase harmonics removed and why with the sine columns they were fitted with (one row
    per scan, None without harmonics), and the slice-profile fit that gave them, if one did."""

    z: NDArray[np.float64]
    used: NDArray[np.bool_]
    outliers: list[int]
    harmonics: tuple[float, ...]
    reason: str
    profile: ProfileFit | None
    sines: NDArray[np.float64] | None = None


@dataclass(frozen=True)
class _Line:
    """The fitted line over the used scans and its statistics: the slope's standard error and
    degrees of freedom, R², the residual sum of squares and the number of scans."""

    slope: float
    intercept_mm: float
    slope_se: float
    dof: int
    r2: float
    ss_res: float
    n: int


def _fitted_z(
    y: NDArray[np.float64],
    z: NDArray[np.float64],
    *,
    exclude_outliers: bool,
    min_outlier_mm: float,
    slice_grids: Sequence[tuple[float, float] | None] | None,
    slice_signals: Sequence[Sequence[tuple[float, float, bool]]] | None,
) -> _FittedZ:
    """Flags the outliers (and leaves them out with ``exclude_outliers``), then corrects z for
    the slices' sampling: by the slice-profile fit where every scan has slice signals and it
    succeeds, else by the slice-phase harmonics where slice grids are given; the outliers are
    flagged again on the corrected z."""
    outliers = studentized_outliers(y, z, min_outlier_mm)
    used = np.ones(y.size, dtype=bool)
    if exclude_outliers and outliers:
        used[outliers] = False
        check_sweep_inputs(y[used], z[used])
    harmonics: tuple[float, ...] = ()
    reason = "not requested"
    profile: ProfileFit | None = None
    sines: NDArray[np.float64] | None = None
    if slice_grids is not None and len(slice_grids) != y.size:
        raise FitError(f"sweep fit: {len(slice_grids)} slice grids for {y.size} scans")
    if slice_signals is not None and len(slice_signals) != y.size:
        raise FitError(f"sweep fit: {len(slice_signals)} signal lists for {y.size} scans")
    if slice_signals is not None:
        profile = slice_profile_fit(y, z, slice_signals, used)
        if profile is not None:
            outliers = profile_outliers(y, profile, min_outlier_mm)
            if exclude_outliers and outliers:
                used = np.ones(y.size, dtype=bool)
                used[outliers] = False
                check_sweep_inputs(y[used], z[used])
                profile = slice_profile_fit(y, z, slice_signals, used)
    if profile is not None:
        z = np.array(profile.z_mm)
        reason = profile.detail
    elif slice_grids is not None:
        z, harmonics, reason, sines = slice_phase_fit(y, z, slice_grids, used)
        if harmonics:
            outliers = studentized_outliers(y, z, min_outlier_mm)
            if exclude_outliers:
                used = np.ones(y.size, dtype=bool)
                used[outliers] = False
                check_sweep_inputs(y[used], z[used])
    return _FittedZ(z, used, outliers, harmonics, reason, profile, sines)


def _slope_se(
    y: NDArray[np.float64], sines: NDArray[np.float64] | None, ss_res: float, dof: int
) -> float:
    """The slope's standard error from the covariance of the whole fitted design, the line's
    columns and the slice-phase sines (where harmonics were fitted): ``sqrt(s² [(XᵀX)⁻¹]_aa)``
    with ``s² = Σ r² / dof``.  The sines correlate with y_W through the scans' phases, which
    widens it over the line's own ``sqrt(s² / Σ (y − ȳ)²)``."""
    if dof <= 0:
        return float("inf")
    dy = y - y.mean()
    if sines is None:  # the line alone: [(XᵀX)⁻¹]_aa = 1 / Σ (y − ȳ)²
        return math.sqrt(ss_res / dof / float(np.sum(dy**2)))
    design = np.column_stack([np.ones_like(y), dy, sines])
    cov_unscaled = np.linalg.pinv(design.T @ design)
    return math.sqrt(ss_res / dof * float(cov_unscaled[1, 1]))


def _fit_line(y: NDArray[np.float64], fz: _FittedZ) -> _Line:
    """Fits the line over the used scans (the slice-profile fit's line, where it gave one) and
    its slope's standard error (of the whole design, :func:`_slope_se`); FitError where
    |slope| >= 1."""
    used, profile = fz.used, fz.profile
    yu, zu = y[used], fz.z[used]
    slope, intercept, res_used = least_squares_line(yu, zu)
    if profile is not None:
        slope, intercept = profile.slope, profile.intercept_mm
        res_used = zu - (slope * yu + intercept)
    if not abs(slope) < 1.0:
        raise FitError(
            f"sweep fit: slope {slope:.4g} has |a| >= 1, so θ_r = -asin(a) does not exist "
            "(are y_W and the scans matched?)"
        )
    n = int(yu.size)
    ss_res = float(np.sum(res_used**2))
    ss_tot = float(np.sum((zu - zu.mean()) ** 2))
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else 1.0
    dof = n - 2 - len(fz.harmonics)
    sines = fz.sines[used] if fz.sines is not None and fz.harmonics else None
    slope_se = _slope_se(yu, sines, ss_res, dof)
    if profile is not None:
        # the jackknife's, with the fit's four parameters off the degrees of freedom
        dof, slope_se = n - 4, profile.slope_se
    return _Line(slope, intercept, slope_se, dof, r2, ss_res, n)


def fit_sweep(
    y_w_mm: Sequence[float] | ArrayLike,
    z_ct_mm: Sequence[float] | ArrayLike,
    *,
    exclude_outliers: bool = False,
    min_outlier_mm: float = MIN_OUTLIER_MM,
    slice_grids: Sequence[tuple[float, float] | None] | None = None,
    slice_signals: Sequence[Sequence[tuple[float, float, bool]]] | None = None,
) -> SweepFit:
    """Fits eq. 17 and derives θ_r by eq. 18 (see the module docstring).

    ``slice_grids``, one ``(z of the first slice plane, slice spacing)`` per scan (or None),
    turns on :func:`slice_phase_correction`; the slope's standard error is then that of the
    whole design (line and sines) and the interval's degrees of freedom drop by the number of
    harmonics fitted.  ``slice_signals``, the needle's
    ``(slice plane z, signal, clipped)`` triples per scan (empty where the detector gives
    none), turns on :func:`slice_profile_fit` when every scan has them (gapped thick stacks):
    then the line, the slope's standard error (with ``n - 4`` degrees of freedom) and the fitted
    z are that fit's, and no harmonics are fitted.

    Raises
    ------
    FitError
        fewer than 3 scans, all y_W equal, non-finite values, or |slope| >= 1 (no angle).
    """
    y = np.asarray(y_w_mm, dtype=np.float64).reshape(-1)
    z = np.asarray(z_ct_mm, dtype=np.float64).reshape(-1)
    check_sweep_inputs(y, z)
    fz = _fitted_z(
        y,
        z,
        exclude_outliers=exclude_outliers,
        min_outlier_mm=min_outlier_mm,
        slice_grids=slice_grids,
        slice_signals=slice_signals,
    )
    line = _fit_line(y, fz)
    slope, intercept, profile = line.slope, line.intercept_mm, fz.profile
    tcrit = t_quantile(0.975, line.dof) if line.dof > 0 else float("inf")
    lo_a = max(-1.0, slope - tcrit * line.slope_se)
    hi_a = min(1.0, slope + tcrit * line.slope_se)
    theta = -math.degrees(math.asin(slope))
    ci = (-math.degrees(math.asin(hi_a)), -math.degrees(math.asin(lo_a)))
    residuals = fz.z - (slope * y + intercept)
    alias = None
    fit_warnings: tuple[str, ...] = ()
    if profile is None and not fz.harmonics and slice_grids is not None:
        alias = phase_alias_bound_deg(y, slice_grids, fz.used, slope, intercept)
        if alias is not None:
            half = 0.5 * abs(ci[1] - ci[0])
            text = phase_alias_warning(y, fz.z, slice_grids, fz.used, slope, alias, half)
            fit_warnings = (text,) if text else ()
    return SweepFit(
        slope=slope,
        intercept_mm=intercept,
        slope_se=line.slope_se,
        theta_r_deg=theta,
        theta_r_ci95_deg=ci,
        r2=line.r2,
        residuals_mm=tuple(float(r) for r in residuals),
        residual_rms_mm=math.sqrt(line.ss_res / line.n),
        used=tuple(bool(u) for u in fz.used),
        outliers=tuple(fz.outliers),
        n_used=line.n,
        phase_harmonics_mm=fz.harmonics,
        phase_correction=fz.reason,
        z_fit_mm=tuple(float(v) for v in fz.z),
        slice_profile_fwhm_mm=profile.fwhm_mm if profile is not None else None,
        z_fit_se_mm=profile.z_se_mm if profile is not None else (),
        phase_alias_bound_deg=alias,
        warnings=fit_warnings,
    )
