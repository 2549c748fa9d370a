"""The slices' sampling bias of the sweep's z: the slice-phase correction, its bound where the
phases follow the line, and the slice-profile fit of gapped thick stacks (pure)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from needlect.calibrate.line import FloatArray, least_squares_line, studentized_outliers
from needlect.tdist import f_sf


def slice_phase_correction(
    y: FloatArray,
    z: FloatArray,
    grids: Sequence[tuple[float, float] | None],
    use: NDArray[np.bool_],
) -> tuple[FloatArray, tuple[float, ...], str]:
    """Estimate and remove the slice-phase sampling bias of sub-slice z across a sweep.

    The centroid of a symmetric slice profile sampled at spacing Δ is off by a bias that depends
    only on where the needle sits between slices, its phase ``φ = ((z - z_0) / Δ) mod 1``, and
    is an odd periodic function of it, ``Σ_m b_m sin(2π m φ)``, whatever the profile's shape
    (it vanishes at a slice centre and midway between two slices by symmetry).  The scans of one
    sweep share scanner, protocol and needle, so they share ``b_m``; their phases differ, so the
    ``b_m`` can be fitted together with the line, ``z = a·y + b + Σ_m b_m sin(2π m φ)``, with φ
    taken from the corrected z (a fixed-point iteration).  One harmonic below 10 scans, two from
    10.  Applied only when every scan has a regular axial slice grid of the same spacing, the
    phases are spread enough to tell the sine terms from the line, and a nested-model F test
    finds the harmonics significant (p < 0.05).

    Returns the corrected z, the coefficients (mm) and a one-line reason.
    """
    z_corr, coef, reason, _ = slice_phase_fit(y, z, grids, use)
    return z_corr, coef, reason


def slice_phase_fit(
    y: FloatArray,
    z: FloatArray,
    grids: Sequence[tuple[float, float] | None],
    use: NDArray[np.bool_],
) -> tuple[FloatArray, tuple[float, ...], str, FloatArray | None]:
    """:func:`slice_phase_correction`, and with it the sine columns ``sin(2π m φ_i)`` the
    harmonics were fitted with, one row per scan (None where no correction was applied): with
    the line's they make the fit's design, whose covariance gives the slope's standard error
    (the sines correlate with y_W through the phases)."""
    if any(g is None for g in grids):
        return (
            z,
            (),
            "not applied: a scan has no regular axial slice grid (tilt, uneven spacing)",
            None,
        )
    z0 = np.array([g[0] for g in grids if g is not None], dtype=np.float64)
    dz = np.array([g[1] for g in grids if g is not None], dtype=np.float64)
    if np.any(dz <= 0) or float(np.ptp(dz)) > 0.01 * float(np.median(dz)):
        return z, (), "not applied: the scans' slice spacings differ", None
    n = int(use.sum())
    harmonics = 2 if n >= 10 else 1 if n >= 6 else 0
    if harmonics == 0:
        return z, (), "not applied: fewer than 6 scans", None
    z_corr = z.copy()
    coef = np.zeros(harmonics)
    for _ in range(20):
        phase = np.mod((z_corr - z0) / dz, 1.0)
        sines = np.stack([np.sin(2 * np.pi * (m + 1) * phase) for m in range(harmonics)], axis=1)
        if float(np.std(sines[use, 0])) < 0.3:
            return z, (), "not applied: the scans' slice phases are too alike to separate", None
        design = np.column_stack([np.ones_like(y), y, sines])
        if np.linalg.cond(design[use] / np.maximum(np.abs(design[use]).max(axis=0), 1e-12)) > 1e3:
            return z, (), "not applied: the slice-phase terms are not separable from the line", None
        sol, *_ = np.linalg.lstsq(design[use], z[use], rcond=None)
        new_coef = sol[2:]
        z_corr = z - sines @ new_coef
        if float(np.max(np.abs(new_coef - coef))) < 1e-7:
            coef = new_coef
            break
        coef = new_coef
    if float(np.max(np.abs(coef))) > 0.5 * float(np.median(dz)):
        return z, (), "not applied: the fitted bias is implausibly large", None
    fitted_sines = sines  # the columns z_corr was corrected with
    # keep the correction only when the data ask for it: a nested-model F test of the line plus
    # harmonics against the line alone (p < 0.05); otherwise the sine terms only fit noise
    _, _, res_line = least_squares_line(y[use], z[use])
    phase = np.mod((z_corr - z0) / dz, 1.0)
    sines = np.stack([np.sin(2 * np.pi * (m + 1) * phase) for m in range(harmonics)], axis=1)
    full = np.column_stack([np.ones_like(y), y, sines])[use]
    sol, *_ = np.linalg.lstsq(full, z[use], rcond=None)
    ss_line = float(np.sum(res_line**2))
    ss_full = float(np.sum((z[use] - full @ sol) ** 2))
    dof = n - 2 - harmonics
    if dof < 1:
        return z, (), "not applied: too few scans for the harmonics", None
    if ss_full > 0.0:
        f_stat = ((ss_line - ss_full) / harmonics) / (ss_full / dof)
        p_value = f_sf(max(f_stat, 0.0), harmonics, dof)
        if p_value >= 0.05:
            return (
                z,
                (),
                f"not applied: no significant slice-phase bias (F test p = {p_value:.2f})",
                None,
            )
    return (
        z_corr,
        tuple(float(c) for c in coef),
        f"applied ({harmonics} harmonic(s))",
        fitted_sines,
    )


def phase_bias_amplitude_mm(spacing_mm: float, thickness_mm: float | None = None) -> float:
    """The first-harmonic amplitude (mm) of the slice-phase bias of a centroid, for a Gaussian
    slice profile of FWHM ``thickness_mm`` (default: the spacing) sampled every ``spacing_mm``.

    By Poisson summation the centroid of a Gaussian of standard deviation σ sampled at spacing
    Δ is off by ``(4π σ² / Δ) exp(−2π² σ² / Δ²) sin(2π φ)`` to first order, φ the phase between
    two slice planes: 0.064 Δ at contiguous slices (FWHM = Δ), less on overlapping ones.  A
    needle's own width and a column's chord widen the profile and shrink the bias, so this is
    the size to expect at most for bell-shaped profiles (a triangular one at contiguous spacing
    has none; a flat-topped one more).
    """
    fwhm = float(thickness_mm) if thickness_mm else float(spacing_mm)
    sigma2 = (fwhm / (2.0 * math.sqrt(2.0 * math.log(2.0)))) ** 2
    d = float(spacing_mm)
    return 4.0 * math.pi * sigma2 / d * math.exp(-2.0 * math.pi**2 * sigma2 / (d * d))


def phase_alias_bound_deg(
    y: FloatArray,
    grids: Sequence[tuple[float, float] | None],
    used: NDArray[np.bool_],
    slope: float,
    intercept_mm: float,
    thickness_mm: float | None = None,
) -> float | None:
    """How far θ_r could move by a slice-phase bias ``A sin(2π φ)`` with ``|A|`` up to
    :func:`phase_bias_amplitude_mm`, given the sweep's phases; None without one regular grid.

    The least-squares slope moves by ``A Σ c_i sin(2π φ_i)``, ``c_i = (y_i − ȳ) / Σ (y − ȳ)²``.
    Where the phases spread over whole cycles, or alternate (a z step of half a spacing plus
    whole ones), that sum is small; where they follow the line through less than a cycle (a z
    step near a whole number of spacings), the bias looks like a slope, no fit can tell the two
    apart (:func:`slice_phase_correction` refuses to try), and the bound is large.  The phases
    are those of the scans on the fitted line, and of the lines turned about its centre by as
    much as the bias may have turned it (a fixed point of the largest): the measured z carry
    the bias, and phases taken from them put the bound a fifth below the slope error it bounds.
    """
    if not grids or any(g is None for g in grids):
        return None
    spacing = np.array([g[1] for g in grids if g is not None], dtype=np.float64)
    if np.any(spacing <= 0) or float(np.ptp(spacing)) > 0.01 * float(np.median(spacing)):
        return None
    z0 = np.array([g[0] for g in grids if g is not None], dtype=np.float64)[used]
    yu, du = y[used], spacing[used]
    dy = yu - yu.mean()
    sxx = float(np.sum(dy * dy))
    if sxx <= 0 or not abs(slope) < 1.0:
        return None
    amplitude = phase_bias_amplitude_mm(float(np.median(spacing)), thickness_mm)
    z_centre = slope * float(yu.mean()) + intercept_mm

    def gain(a: float) -> float:
        phase = np.mod((z_centre + a * dy - z0) / du, 1.0)
        return abs(float(np.sum(dy * np.sin(2.0 * np.pi * phase)))) / sxx

    turn = 0.0
    for _ in range(8):
        new = amplitude * max(gain(slope + s * turn) for s in (-1.0, 0.0, 1.0))
        if abs(new - turn) < 1e-9:
            break
        turn = max(turn, new)
    return math.degrees(turn / math.sqrt(1.0 - slope * slope))


#: the sweep warns of its slice phases when they could move θ_r by more than this (degrees)
#: and by more than its 95 % interval's half-width
PHASE_ALIAS_WARN_DEG = 0.01


def phase_alias_warning(
    y: FloatArray,
    z: FloatArray,
    grids: Sequence[tuple[float, float] | None],
    used: NDArray[np.bool_],
    slope: float,
    bound_deg: float,
    ci_half_deg: float,
) -> str | None:
    """The warning of a sweep whose slice phases follow its line (:func:`phase_alias_bound_deg`
    over ``PHASE_ALIAS_WARN_DEG`` and over ``ci_half_deg``), with a y_W step that avoids it:
    the nearest one whose z step is half a spacing more than a whole number of spacings."""
    if bound_deg <= max(PHASE_ALIAS_WARN_DEG, ci_half_deg):
        return None
    spacing = float(np.median([g[1] for g in grids if g is not None]))
    yu = np.unique(y[used])
    step = float(np.median(np.diff(yu))) if yu.size > 1 else 0.0
    a = abs(slope)
    hint = ""
    if step > 0 and a > 0:
        k = max(0, round(a * step / spacing - 0.5))
        better = (k + 0.5) * spacing / a
        hint = (
            f"; y_W steps of {better:.1f} mm (z steps of {k + 0.5:g} spacings, so that the "
            "phases alternate) or a sweep whose phases cover whole cycles keep it out of "
            "the slope"
        )
    return (
        f"the sweep's slice phases follow its line (z steps of {a * step:.2f} mm on "
        f"{spacing:.2f} mm slices, near a whole number of spacings): the centroid's slice-phase "
        f"bias, up to {phase_bias_amplitude_mm(spacing):.3f} mm for a bell-shaped slice profile, "
        f"cannot be told from the slope and may move θ_r by up to {bound_deg:.3f}° (by more "
        f"through a flat-topped profile), which its 95 % interval does not include{hint}"
    )


PROFILE_MIN_SCANS = 6
_FOUR_LN2 = 4.0 * math.log(2.0)


@dataclass(frozen=True)
class ProfileFit:
    """The sweep's line and the slice profile, fitted together to the needle's slice signals
    (:func:`slice_profile_fit`)."""

    slope: float
    intercept_mm: float
    slope_se: float  # the jackknife's (leave one scan out)
    fwhm_mm: float
    amplitude_hu_mm: float
    z_mm: tuple[float, ...]  # every scan's depth under the fitted profile, near the line
    z_se_mm: tuple[float, ...]  # its standard error (inf where the signals do not place it)
    detail: str


@dataclass(frozen=True)
class _SliceSignals:
    """Every scan's slice signals in ascending z: each slice's plane z (mm), the needle's
    signal there and whether it is clipped (a lower bound); and the slices' spacing (mm)."""

    planes: list[FloatArray]
    values: list[FloatArray]
    bound: list[NDArray[np.bool_]]
    spacing_mm: float

    def misfit(self, i: int, depth: float, amp: float, scale: float) -> FloatArray:
        """Scan ``i``'s signals less a Gaussian profile ``amp exp(-scale (depth - z)^2)`` at
        its slices (a clipped slice's only where the model exceeds it)."""
        r = amp * np.exp(-scale * (depth - self.planes[i]) ** 2) - self.values[i]
        return np.where(self.bound[i], np.minimum(r, 0.0), r)


def _ordered_signals(
    signals: Sequence[Sequence[tuple[float, float, bool]]], idx: list[int]
) -> _SliceSignals | None:
    """The scans' signals ordered by z (:class:`_SliceSignals`); None where a scan in ``idx``
    holds a non-finite value or its slice planes do not ascend."""
    # each scan's slices in ascending z (a stack whose normal points down lists them downwards)
    ordered = [sorted(sig, key=lambda t: t[0]) for sig in signals]
    planes = [np.array([p for p, _, _ in sig], dtype=np.float64) for sig in ordered]
    values = [np.array([v for _, v, _ in sig], dtype=np.float64) for sig in ordered]
    bound = [np.array([c for _, _, c in sig], dtype=bool) for sig in ordered]
    if not all(np.isfinite(planes[i]).all() and np.isfinite(values[i]).all() for i in idx):
        return None
    steps = np.concatenate([np.diff(planes[i]) for i in idx])
    if steps.size == 0 or np.any(steps <= 0):
        return None
    return _SliceSignals(planes, values, bound, float(np.median(steps)))


def _joint_fit(
    sig: _SliceSignals, y: FloatArray, scans: list[int], starts: list[FloatArray]
) -> Any:
    """Fits the line ``a y + b`` and the Gaussian profile (log FWHM, log amplitude) to the
    signals of ``scans`` from each of ``starts``; scipy's best successful solution, or None."""
    from scipy.optimize import least_squares  # only here: a calibration's start-up has no scipy

    def residuals(p: FloatArray) -> FloatArray:
        a, b, log_f, log_amp = p
        scale = _FOUR_LN2 / math.exp(2.0 * log_f)
        amp = math.exp(log_amp)
        return np.concatenate([sig.misfit(i, a * y[i] + b, amp, scale) for i in scans])

    best = None
    for start in starts:
        sol = least_squares(residuals, start, x_scale="jac")
        if sol.success and (best is None or sol.cost < best.cost):
            best = sol
    return best


def _scan_depths(
    sig: _SliceSignals,
    y: FloatArray,
    z: FloatArray,
    line: tuple[float, float],
    amp: float,
    fwhm_mm: float,
    signal_var: float,
) -> tuple[FloatArray, FloatArray]:
    """Every scan's depth under the fitted profile, searched within half a spacing of the
    line's, and its standard error from ``signal_var`` and the search's Jacobian (inf where the
    signals do not place it; a scan without signals keeps its ``z``)."""
    from scipy.optimize import least_squares

    a, b = line
    scale = _FOUR_LN2 / fwhm_mm**2
    z_fit = np.asarray(z, dtype=np.float64).copy()
    z_se = np.full(len(y), math.inf)
    for i in range(len(y)):
        if sig.planes[i].size == 0:
            continue
        centre = a * float(y[i]) + b

        def one(q: FloatArray, i: int = i) -> FloatArray:
            return sig.misfit(i, float(q[0]), amp, scale)

        lo, hi = centre - 0.5 * sig.spacing_mm, centre + 0.5 * sig.spacing_mm
        sol = least_squares(one, [centre], bounds=([lo], [hi]))
        z_fit[i] = float(sol.x[0])
        jtj = float(np.sum(sol.jac**2))
        if jtj > 0:
            z_se[i] = math.sqrt(signal_var / jtj)
    return z_fit, z_se


def slice_profile_fit(
    y: FloatArray,
    z: FloatArray,
    signals: Sequence[Sequence[tuple[float, float, bool]]],
    use: NDArray[np.bool_],
) -> ProfileFit | None:
    """Fits the line and the slice profile together to the needle's signal in every slice of
    every scan, or None where that cannot be done.

    On gapped thick stacks (5 mm slices 6 mm apart, say) a needle that lies along the slices is
    seen in one slice only over part of every spacing, and there one scan's centroid cannot
    place it: it sits at that slice's plane whatever the needle's depth within 1-2 mm of it.
    The slice-phase harmonics (:func:`slice_phase_correction`) model that bias as a smooth
    function of the phase; it has kinks where a second slice starts to see the needle, and the
    sweep's θ_r stayed 0.04-0.15° off on triangular profiles.  The signals hold what the
    centroid throws away: how strongly the one slice sees the needle.  The scans of a sweep
    share the needle, the scanner and the protocol, so the signal of scan ``i`` in the slice at
    ``z_k`` is ``A P(a y_i + b - z_k)`` with one amplitude ``A`` and one profile ``P`` for
    all; fitted together with the line ``a y + b``.

    ``P`` is a Gaussian whose FWHM is fitted (the needle's width and the reconstruction add to
    the nominal thickness).  The shape is assumed, as in the detector's slice-profile model; on
    gapped 4-5 mm sweeps with *triangular* profiles the line came out within 0.03° of the truth
    (``benchmarks/accuracy.py``: its two gapped 5 mm sweeps and the 12 of ``--gapped``, against
    up to 0.15° with the harmonics; a fitted shape exponent only added noise).
    ``signals[i]`` holds scan ``i``'s ``(slice plane z, signal, clipped)`` triples
    (:class:`needlect.detect.SliceSignal`; empty: the scan has none, and then the whole fit is
    not done); ``use`` marks the scans fitted.  A clipped slice's signal is a lower bound: it
    counts only where the model falls below it (a needle at the centre of its slice, clipped
    there, is placed by its neighbours and by how strongly it must at least be seen).

    The slope's standard error is the jackknife's: the fit repeated with each scan left out.
    The fit's own Jacobian is too small (the profile's misfit is shared by a scan's slices, so
    its signals are not independent: on the benchmark's noisy gapped sweep its interval was
    ±0.008° for an error of 0.013°), and the scatter of the scans' own depths
    about the line gave intervals up to nine times wider than the jackknife's on clipped
    triangular sweeps, where a scan seen in one clipped slice cannot be placed.  Each scan's
    own depth under the fitted profile is found by a search from the line's depth, within half
    a spacing of it, with its standard error from the signals' residual scatter and the
    search's Jacobian: a scan seen in one clipped slice, or on the flat top of the profile, is
    placed only loosely (0.2-0.4 mm against 0.04-0.06 mm on the validation sweeps).
    """
    idx = [int(i) for i in np.flatnonzero(use)]
    if len(idx) < PROFILE_MIN_SCANS or any(not signals[i] for i in idx):
        return None
    sig = _ordered_signals(signals, idx)
    if sig is None:
        return None
    spacing = sig.spacing_mm
    slope0, intercept0, _ = least_squares_line(y[use], z[use])
    amp0 = max(float(sig.values[i].max()) for i in idx)  # (a clipped one is at least that)
    if not amp0 > 0:
        return None
    best = _joint_fit(
        sig,
        y,
        idx,
        [
            np.array([slope0, intercept0, math.log(fwhm0), math.log(amp0)])
            for fwhm0 in (0.8 * spacing, 1.5 * spacing)
        ],
    )
    if best is None:
        return None
    a, b, log_f, log_amp = (float(v) for v in best.x)
    fwhm, amp = math.exp(log_f), math.exp(log_amp)
    m = int(best.fun.size)
    if m <= 4 or not abs(a) < 1.0 or not 0.25 * spacing <= fwhm <= 4.0 * spacing:
        return None
    left_out = [_joint_fit(sig, y, [j for j in idx if j != i], [best.x]) for i in idx]
    if any(sol is None for sol in left_out):
        return None
    slopes = np.array([float(sol.x[0]) for sol in left_out])
    n = len(idx)
    slope_se = math.sqrt((n - 1) / n * float(np.sum((slopes - slopes.mean()) ** 2)))
    signal_var = 2.0 * float(best.cost) / (m - 4)
    z_fit, z_se = _scan_depths(sig, y, z, (a, b), amp, fwhm, signal_var)
    detail = (
        f"applied (slice-profile model: a Gaussian of FWHM {fwhm:.2f} mm fitted with the line "
        f"to the needle's signal in {m} slices of {len(idx)} scans)"
    )
    return ProfileFit(
        a,
        b,
        slope_se,
        fwhm,
        amp,
        tuple(float(v) for v in z_fit),
        tuple(float(v) for v in z_se),
        detail,
    )


def profile_outliers(y: FloatArray, profile: ProfileFit, min_outlier_mm: float) -> list[int]:
    """The outliers among the scans' depths under the profile: studentised as any sweep's
    (:func:`studentized_outliers`), and also more than three of their own standard errors off
    the line.  A scan the signals place only loosely (seen in one clipped slice of a triangular
    profile, whose tails the Gaussian gets wrong) was 0.6-0.7 mm off the line in 3 of the 12
    validation sweeps, at about two of its standard errors, while the line was right; such a
    scan is not flagged."""
    z = np.array(profile.z_mm)
    off = np.abs(z - (profile.slope * y + profile.intercept_mm))
    se = np.array(profile.z_se_mm)
    return [i for i in studentized_outliers(y, z, min_outlier_mm) if off[i] > 3.0 * se[i]]
