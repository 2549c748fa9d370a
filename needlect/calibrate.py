"""The installation-offset calibrator (pure): the sweep fit of eqs. 17-18 and eq. 24.

The robot moves its needle along its own y_W axis; the CT sees the needle's z change by
``Δz_CT = a · Δy_W`` (eq. 17, least squares ``z_CT = a·y_W + b``), and the installation offset is
``θ_r = −asin(a)`` (eq. 18).

Uncertainty: the slope's standard error from the residuals, a two-sided 95 % Student-t interval
on ``a`` with ``n − 2`` degrees of freedom, mapped through ``−asin`` (monotone, so the interval's
ends map to the interval's ends).

Slice-phase correction (sub-slice method): the sub-slice z of a scan carries a small sampling bias
that depends only on where the needle sits between two slices and is the same odd periodic
function of that phase for every scan of a sweep; given each scan's slice grid it is fitted
together with the line and removed (:func:`slice_phase_correction`).  On gapped thick stacks,
where a needle seen in one slice only gives that bias kinks no few harmonics follow, the line is
fitted instead to the needle's signal in every slice of every scan through one slice profile
for the whole sweep (:func:`slice_profile_fit`).  The paper's slice rule is fitted as it is.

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
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlect.detect.measure import GRID_PULL_MIN_DEG
from needlect.errors import FitError
from needlect.tdist import f_sf, t_quantile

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
    crit = t_quantile(1.0 - 0.025 / n, n - 3)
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
    if any(g is None for g in grids):
        return z, (), "not applied: a scan has no regular axial slice grid (tilt, uneven spacing)"
    z0 = np.array([g[0] for g in grids if g is not None], dtype=np.float64)
    dz = np.array([g[1] for g in grids if g is not None], dtype=np.float64)
    if np.any(dz <= 0) or float(np.ptp(dz)) > 0.01 * float(np.median(dz)):
        return z, (), "not applied: the scans' slice spacings differ"
    n = int(use.sum())
    harmonics = 2 if n >= 10 else 1 if n >= 6 else 0
    if harmonics == 0:
        return z, (), "not applied: fewer than 6 scans"
    z_corr = z.copy()
    coef = np.zeros(harmonics)
    for _ in range(20):
        phase = np.mod((z_corr - z0) / dz, 1.0)
        sines = np.stack([np.sin(2 * np.pi * (m + 1) * phase) for m in range(harmonics)], axis=1)
        if float(np.std(sines[use, 0])) < 0.3:
            return z, (), "not applied: the scans' slice phases are too alike to separate"
        design = np.column_stack([np.ones_like(y), y, sines])
        if np.linalg.cond(design[use] / np.maximum(np.abs(design[use]).max(axis=0), 1e-12)) > 1e3:
            return z, (), "not applied: the slice-phase terms are not separable from the line"
        sol, *_ = np.linalg.lstsq(design[use], z[use], rcond=None)
        new_coef = sol[2:]
        z_corr = z - sines @ new_coef
        if float(np.max(np.abs(new_coef - coef))) < 1e-7:
            coef = new_coef
            break
        coef = new_coef
    if float(np.max(np.abs(coef))) > 0.5 * float(np.median(dz)):
        return z, (), "not applied: the fitted bias is implausibly large"
    # keep the correction only when the data ask for it: a nested-model F test of the line plus
    # harmonics against the line alone (p < 0.05); otherwise the sine terms only fit noise
    _, _, res_line = _line(y[use], z[use])
    phase = np.mod((z_corr - z0) / dz, 1.0)
    sines = np.stack([np.sin(2 * np.pi * (m + 1) * phase) for m in range(harmonics)], axis=1)
    full = np.column_stack([np.ones_like(y), y, sines])[use]
    sol, *_ = np.linalg.lstsq(full, z[use], rcond=None)
    ss_line = float(np.sum(res_line**2))
    ss_full = float(np.sum((z[use] - full @ sol) ** 2))
    dof = n - 2 - harmonics
    if dof < 1:
        return z, (), "not applied: too few scans for the harmonics"
    if ss_full > 0.0:
        f_stat = ((ss_line - ss_full) / harmonics) / (ss_full / dof)
        p_value = f_sf(max(f_stat, 0.0), harmonics, dof)
        if p_value >= 0.05:
            return z, (), f"not applied: no significant slice-phase bias (F test p = {p_value:.2f})"
    return z_corr, tuple(float(c) for c in coef), f"applied ({harmonics} harmonic(s))"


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
        f"cannot be told from the slope and may move θ_r by up to {bound_deg:.3f}°, which its "
        f"95 % interval does not include{hint}"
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


def slice_profile_fit(
    y: FloatArray,
    z: FloatArray,
    signals: Sequence[Sequence[tuple[float, float, bool]]],
    use: NDArray[np.bool_],
) -> ProfileFit | None:
    """Fit the line and the slice profile together to the needle's signal in every slice of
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
    spacing = float(np.median(steps))
    from scipy.optimize import least_squares  # only here: a calibration's start-up has no scipy

    def misfit(i: int, depth: float, amp: float, scale: float) -> FloatArray:
        r = amp * np.exp(-scale * (depth - planes[i]) ** 2) - values[i]
        return np.where(bound[i], np.minimum(r, 0.0), r)

    def joint(scans: list[int], starts: list[FloatArray]) -> Any:
        def residuals(p: FloatArray) -> FloatArray:
            a, b, log_f, log_amp = p
            scale = _FOUR_LN2 / math.exp(2.0 * log_f)
            amp = math.exp(log_amp)
            return np.concatenate([misfit(i, a * y[i] + b, amp, scale) for i in scans])

        best = None
        for start in starts:
            sol = least_squares(residuals, start, x_scale="jac")
            if sol.success and (best is None or sol.cost < best.cost):
                best = sol
        return best

    slope0, intercept0, _ = _line(y[use], z[use])
    amp0 = max(float(values[i].max()) for i in idx)  # (a clipped one is at least that)
    if not amp0 > 0:
        return None
    best = joint(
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
    left_out = [joint([j for j in idx if j != i], [best.x]) for i in idx]
    if any(sol is None for sol in left_out):
        return None
    slopes = np.array([float(sol.x[0]) for sol in left_out])
    n = len(idx)
    slope_se = math.sqrt((n - 1) / n * float(np.sum((slopes - slopes.mean()) ** 2)))
    scale = _FOUR_LN2 / fwhm**2
    signal_var = 2.0 * float(best.cost) / (m - 4)
    z_fit = np.asarray(z, dtype=np.float64).copy()
    z_se = np.full(len(y), math.inf)
    for i in range(len(y)):
        if planes[i].size == 0:
            continue
        centre = a * float(y[i]) + b

        def one(q: FloatArray, i: int = i) -> FloatArray:
            return misfit(i, float(q[0]), amp, scale)

        lo, hi = centre - 0.5 * spacing, centre + 0.5 * spacing
        sol = least_squares(one, [centre], bounds=([lo], [hi]))
        z_fit[i] = float(sol.x[0])
        jtj = float(np.sum(sol.jac**2))
        if jtj > 0:
            z_se[i] = math.sqrt(signal_var / jtj)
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


def _profile_outliers(y: FloatArray, profile: ProfileFit, min_outlier_mm: float) -> list[int]:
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


def fit_sweep(
    y_w_mm: Sequence[float] | ArrayLike,
    z_ct_mm: Sequence[float] | ArrayLike,
    *,
    exclude_outliers: bool = False,
    min_outlier_mm: float = MIN_OUTLIER_MM,
    slice_grids: Sequence[tuple[float, float] | None] | None = None,
    slice_signals: Sequence[Sequence[tuple[float, float, bool]]] | None = None,
) -> SweepFit:
    """Fit eq. 17 and derive θ_r by eq. 18 (see the module docstring).

    ``slice_grids``, one ``(z of the first slice plane, slice spacing)`` per scan (or None),
    turns on :func:`slice_phase_correction`; the interval's degrees of freedom then drop by the
    number of harmonics fitted.  ``slice_signals``, the needle's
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
    _check_inputs(y, z)
    outliers = studentized_outliers(y, z, min_outlier_mm)
    used = np.ones(y.size, dtype=bool)
    if exclude_outliers and outliers:
        used[outliers] = False
        _check_inputs(y[used], z[used])
    harmonics: tuple[float, ...] = ()
    reason = "not requested"
    profile: ProfileFit | None = None
    if slice_grids is not None and len(slice_grids) != y.size:
        raise FitError(f"sweep fit: {len(slice_grids)} slice grids for {y.size} scans")
    if slice_signals is not None and len(slice_signals) != y.size:
        raise FitError(f"sweep fit: {len(slice_signals)} signal lists for {y.size} scans")
    if slice_signals is not None:
        profile = slice_profile_fit(y, z, slice_signals, used)
        if profile is not None:
            outliers = _profile_outliers(y, profile, min_outlier_mm)
            if exclude_outliers and outliers:
                used = np.ones(y.size, dtype=bool)
                used[outliers] = False
                _check_inputs(y[used], z[used])
                profile = slice_profile_fit(y, z, slice_signals, used)
    if profile is not None:
        z = np.array(profile.z_mm)
        reason = profile.detail
    elif slice_grids is not None:
        z, harmonics, reason = slice_phase_correction(y, z, slice_grids, used)
        if harmonics:
            outliers = studentized_outliers(y, z, min_outlier_mm)
            if exclude_outliers:
                used = np.ones(y.size, dtype=bool)
                used[outliers] = False
                _check_inputs(y[used], z[used])
    yu, zu = y[used], z[used]
    slope, intercept, res_used = _line(yu, zu)
    if profile is not None:
        slope, intercept = profile.slope, profile.intercept_mm
        res_used = zu - (slope * yu + intercept)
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
    dof = n - 2 - len(harmonics)
    slope_se = math.sqrt(ss_res / dof / sxx) if dof > 0 else float("inf")
    if profile is not None:
        # the jackknife's, with the fit's four parameters off the degrees of freedom
        dof, slope_se = n - 4, profile.slope_se
    tcrit = t_quantile(0.975, dof) if dof > 0 else float("inf")
    lo_a = max(-1.0, slope - tcrit * slope_se)
    hi_a = min(1.0, slope + tcrit * slope_se)
    theta = -math.degrees(math.asin(slope))
    ci = (-math.degrees(math.asin(hi_a)), -math.degrees(math.asin(lo_a)))
    residuals = z - (slope * y + intercept)
    alias = None
    fit_warnings: tuple[str, ...] = ()
    if profile is None and not harmonics and slice_grids is not None:
        alias = phase_alias_bound_deg(y, slice_grids, used, slope, intercept)
        if alias is not None:
            half = 0.5 * abs(ci[1] - ci[0])
            text = phase_alias_warning(y, z, slice_grids, used, slope, alias, half)
            fit_warnings = (text,) if text else ()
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
        phase_harmonics_mm=harmonics,
        phase_correction=reason,
        z_fit_mm=tuple(float(v) for v in z),
        slice_profile_fwhm_mm=profile.fwhm_mm if profile is not None else None,
        z_fit_se_mm=profile.z_se_mm if profile is not None else (),
        phase_alias_bound_deg=alias,
        warnings=fit_warnings,
    )


#: The motion check flags a sweep whose needle moved, per mm of y_W, more than this fraction
#: more or less than 1 mm in the CT's horizontal plane, and by more than MOTION_SIGMAS of that
#: length's standard error
STEP_SCALE_TOLERANCE = 0.005
MOTION_SIGMAS = 3.0
#: and one whose tips rose or sank, per mm of y_W, by more than this angle (and MOTION_SIGMAS
#: of its standard error): the robot's y_W axis is not level with the CT's horizontal plane
PITCH_TOLERANCE_DEG = 0.5


@dataclass(frozen=True)
class MotionCheck:
    """The sweep's motion in the CT's horizontal plane, beyond the paper (which fits z alone).

    A robot step Δy_W moves the needle by ``Δz_CT = −sin θ_r · Δy_W`` and ``Δx_CT = −cos θ_r ·
    Δy_W`` (docs/frames.md).  With ``a`` the sweep fit's z slope and ``c`` the least-squares
    slope of the needle's x_CT against y_W, the needle moves ``hypot(a, c)`` mm (the step scale,
    1 for exact steps and pixel spacings) per mm of y_W, and ``atan2(−a, −c)`` is θ_r whatever
    that scale.  Eq. 18 takes the steps as exact: a step scale of ``1 + ε`` moves its θ_r by
    about ``ε · tan θ_r`` rad (0.05° at θ_r = 10° for ε = 0.5 %).

    The paper's robot moves horizontally, so its tips stay at one depth; with ``e`` the slope of
    the tips' y_CT against y_W, ``pitch_deg = atan2(e, hypot(a, c))`` is how far its y_W axis
    dips below the CT's horizontal plane (positive: towards +y_CT, down for a supine patient),
    None without the tips.
    """

    x_slope: float  # c, mm of x_CT per mm of y_W
    x_slope_se: float
    x_residual_rms_mm: float
    step_scale: float
    step_scale_se: float
    theta_r_deg: float  # atan2(−a, −c)
    theta_r_se_deg: float
    warnings: tuple[str, ...]
    pitch_deg: float | None = None
    pitch_se_deg: float | None = None


def _slope_se(y: FloatArray, v: FloatArray) -> tuple[float, float, FloatArray]:
    """The least-squares slope of ``v`` against ``y``, its standard error and the residuals."""
    slope, _, resid = _line(y, v)
    sxx = float(np.sum((y - y.mean()) ** 2))
    se = math.sqrt(float(resid @ resid) / (y.size - 2) / sxx) if y.size > 2 else float("inf")
    return slope, se, resid


def motion_check(
    y_w_mm: Sequence[float] | ArrayLike,
    x_ct_mm: Sequence[float] | ArrayLike,
    fit: SweepFit,
    tip_y_ct_mm: Sequence[float] | ArrayLike | None = None,
) -> MotionCheck | None:
    """The :class:`MotionCheck` of a sweep from every scan's needle x_CT (and, for the pitch,
    its tip's y_CT) (the same scans as ``fit``'s, whose ``used`` scans it fits), or None when
    fewer than 3 are used."""
    y = np.asarray(y_w_mm, dtype=np.float64)
    x = np.asarray(x_ct_mm, dtype=np.float64)
    use = np.asarray(fit.used, dtype=bool)
    if y.shape != x.shape or y.shape != use.shape or int(use.sum()) < 3:
        return None
    yu, xu = y[use], x[use]
    if not (np.all(np.isfinite(yu)) and np.all(np.isfinite(xu))) or float(np.ptp(yu)) == 0.0:
        return None
    c, c_se, resid = _slope_se(yu, xu)
    n = yu.size
    a, a_se = fit.slope, fit.slope_se
    scale = math.hypot(a, c)
    scale_se = math.hypot(a * a_se, c * c_se) / scale if scale > 0 else float("inf")
    theta = math.degrees(math.atan2(-a, -c))
    theta_se = math.degrees(math.hypot(c * a_se, a * c_se) / scale**2) if scale > 0 else math.inf
    warnings: list[str] = []
    if c > 0:
        warnings.append(
            f"the needle moved towards +x_CT as y_W grew (x_CT slope {c:+.4f}), where a robot "
            "standing as docs/frames.md has it moves it towards -x_CT: check the sign of the "
            "manifest's y_W and the robot's axis (eq. 18 cannot tell; its θ_r is then off by "
            "the angle between)"
        )
    off = scale - 1.0
    if abs(off) > STEP_SCALE_TOLERANCE and abs(off) > MOTION_SIGMAS * scale_se:
        warnings.append(
            f"the needle moved {scale:.4f} ± {scale_se:.4f} mm in the CT's horizontal plane per "
            f"mm of y_W: the robot's steps or the CT's pixel spacing are {100.0 * off:+.2f} % "
            f"off nominal. Eq. 18 takes the steps as exact; from both slopes, which does not, "
            f"θ_r = {theta:+.3f}° ± {theta_se:.3f}° (eq. 18: {fit.theta_r_deg:+.3f}°)"
        )
    pitch = pitch_se = None
    tips = None if tip_y_ct_mm is None else np.asarray(tip_y_ct_mm, dtype=np.float64)
    if tips is not None and tips.shape == y.shape and np.all(np.isfinite(tips[use])):
        e, e_se, _ = _slope_se(yu, tips[use])
        pitch = math.degrees(math.atan2(e, scale))
        pitch_se = math.degrees(e_se / scale) if scale > 0 else math.inf
        if abs(pitch) > PITCH_TOLERANCE_DEG and abs(pitch) > MOTION_SIGMAS * pitch_se:
            warnings.append(
                f"the tips {'sank' if e > 0 else 'rose'} {abs(e) * float(np.ptp(yu)):.1f} mm "
                f"over the sweep's {float(np.ptp(yu)):.0f} mm of y_W: the robot's y_W axis "
                f"dips {pitch:+.2f}° ± {pitch_se:.2f}° below the CT's horizontal plane "
                "(positive: towards +y_CT), where the paper's robot moves horizontally; level "
                "the robot or the table"
            )
    return MotionCheck(
        x_slope=c,
        x_slope_se=c_se,
        x_residual_rms_mm=math.sqrt(float(resid @ resid) / n),
        step_scale=scale,
        step_scale_se=scale_se,
        theta_r_deg=theta,
        theta_r_se_deg=theta_se,
        warnings=tuple(warnings),
        pitch_deg=pitch,
        pitch_se_deg=pitch_se,
    )


#: the sweep's direction is warned of when its clipped needle sat near one place on the pixel
#: grid in every scan: SweepDirection.grid_phase_resultant (the share of the pull the mean
#: keeps: 0 for phases spread evenly, 1 for one phase) above this
GRID_PHASE_MAX_RESULTANT = 0.5


@dataclass(frozen=True)
class SweepDirection:
    """The needle's direction over the sweep, beyond the paper (which checks each scan's).

    The robot translates its needle along y_W without turning it, so every scan of a sweep sees
    the same needle direction.  ``direction`` is the normalised mean of the used scans' unit
    root->tip directions, ``direction_se_deg`` the standard error of that mean from their
    scatter about it (the root of the summed variance of its two components across it), and
    ``angle_error_deg`` eq. 24 of it against the scans' ideal direction (None unless they all
    have the same one).

    Why: a clipped needle within about a degree of a pixel axis in the image plane has its
    in-plane centroid pulled towards the boundary between its two clipped pixel columns; along
    a needle that drifts across the pixel grid that pull changes and tilts a scan's direction
    by up to a few tenths of a degree, by an amount that depends on where on the grid the
    needle sits.  The sweep moves the needle across the grid (Δx_CT = −cos θ_r · Δy_W), so the
    pull averages out of the mean where the scans' places on the grid spread.
    ``grid_phase_resultant`` says how far they do: the share of the pull the mean keeps, for a
    pull shaped as a sawtooth of the grid phase φ (it flips from one clipped pair's boundary to
    the next where the needle crosses a pixel's centre), whose k-th harmonic is 1/k of the
    first: ``sqrt(Σ (R_k / k)² / Σ 1 / k²)`` over k = 1, 2, 3, with ``R_k = |mean exp(2πi k
    φ)|`` over the scans' grid phases (NeedleMeasurement.grid_phase_px; None unless every used
    scan has one); 0 for an even spread, 1 for one place.  A clipped sweep near the
    grid with a resultant over GRID_PHASE_MAX_RESULTANT whose needle is off the pixel axis
    (needlect.detect.measure.GRID_PULL_MIN_DEG, the angle from which a scan is warned of the
    pull: one exactly along a pixel column is moved by it, not tilted) is warned of: its mean
    keeps the pull.  The phases come from the
    measured centres, which the pull moves too (towards a pixel's centre or edge), so spread
    phases can look less spread than they are: the warning may err towards warning.
    """

    direction: tuple[float, float, float]
    direction_se_deg: float
    n_scans: int
    angle_error_deg: float | None
    grid_phase_resultant: float | None
    warnings: tuple[str, ...]


def sweep_direction(
    directions: Sequence[ArrayLike],
    used: Sequence[bool],
    *,
    ideal_directions: Sequence[ArrayLike | None] | None = None,
    grid_phases_px: Sequence[float | None] | None = None,
    grid_angles_deg: Sequence[float | None] | None = None,
    clipped: Sequence[bool] | None = None,
) -> SweepDirection | None:
    """The :class:`SweepDirection` of the scans whose ``used`` is true (the sweep fit's), or
    None when fewer than 3 are used.

    ``directions`` are unit root->tip vectors, one per scan, oriented alike (by the ideal
    direction); ``ideal_directions``, ``grid_phases_px``, ``grid_angles_deg``
    (NeedleMeasurement's) and ``clipped`` (whether the scan's needle has saturated voxels) are
    per scan too."""
    use = [bool(u) for u in used]
    if len(directions) != len(use) or sum(use) < 3:
        return None
    rows = [
        np.asarray(v, dtype=np.float64).reshape(3)
        for v, u in zip(directions, use, strict=True)
        if u
    ]
    d = np.array(rows)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    mean = d.mean(axis=0)
    mean /= float(np.linalg.norm(mean))
    across = d - np.outer(d @ mean, mean)  # each scan's deviation across the mean (rad)
    n = d.shape[0]
    se_deg = math.degrees(math.sqrt(float(np.sum(across * across)) / (n * (n - 1))))
    error = None
    if ideal_directions is not None and len(ideal_directions) == len(use):
        ideals = [ideal_directions[i] for i, u in enumerate(use) if u]
        if all(v is not None for v in ideals):
            first = np.asarray(ideals[0], dtype=np.float64).reshape(3)
            first = first / float(np.linalg.norm(first))
            if all(angle_error_deg(v, first) < 1e-6 for v in ideals):  # type: ignore[arg-type]
                error = angle_error_deg(mean, first)
    resultant = None
    if grid_phases_px is not None and len(grid_phases_px) == len(use):
        phases = [grid_phases_px[i] for i, u in enumerate(use) if u]
        if all(p is not None for p in phases):
            phi = 2.0 * math.pi * np.array(phases, dtype=np.float64)
            harmonics = (1, 2, 3)
            r = [
                abs(complex(np.mean(np.cos(k * phi)), np.mean(np.sin(k * phi)))) for k in harmonics
            ]
            left = sum((rk / k) ** 2 for rk, k in zip(r, harmonics, strict=True))
            resultant = math.sqrt(left / sum(1.0 / k**2 for k in harmonics))
    warnings: list[str] = []
    pulled = (  # a used scan whose clipped needle is off its pixel axis
        clipped is not None
        and grid_angles_deg is not None
        and len(clipped) == len(grid_angles_deg) == len(use)
        and any(
            u and c and a is not None and a >= GRID_PULL_MIN_DEG
            for u, c, a in zip(use, clipped, grid_angles_deg, strict=True)
        )
    )
    if resultant is not None and resultant > GRID_PHASE_MAX_RESULTANT and pulled:
        warnings.append(
            f"the clipped needle sat at about one place on the pixel grid in every scan (grid "
            f"phase resultant {resultant:.2f}; 0 when the places spread evenly): the pull of its "
            "clipped core towards the boundary between two pixel columns, which tilts each "
            "scan's direction in the image plane by up to a few tenths of a degree and averages "
            "out over a sweep whose needle crosses the pixel grid, may remain in the sweep's "
            "direction as well (not included in its direction_se_deg)"
        )
    return SweepDirection(
        direction=(float(mean[0]), float(mean[1]), float(mean[2])),
        direction_se_deg=se_deg,
        n_scans=n,
        angle_error_deg=error,
        grid_phase_resultant=resultant,
        warnings=tuple(warnings),
    )


#: The sweep checks itself (:func:`sweep_consistency`).  One needle, translated without turning:
#: its direction and visible length are the same in every scan and its tips and roots lie on
#: lines in y_W.  A scan departing from the others by more than CONSISTENCY_SIGMAS of their
#: scatter, and at least CONSISTENCY_MIN_MM (CONSISTENCY_MIN_DEG in direction), is warned of;
#: one whose direction is more than CONTRADICT_ANGLE_DEG off the others', whose length is off
#: by more than CONTRADICT_LENGTH_MM (or that share of it), or whose needle lies more than
#: CONTRADICT_PLACE_MM off the others' line, measured something else than the sweep's needle
#: and is left out of the fit.  So is one whose direction departs from the others' beyond
#: their scatter and by more than the paper's angle tolerance (eq. 25, ANGLE_TOLERANCE_DEG):
#: its axis is measured turned, and its depth, taken on that axis, is not the needle's.
CONSISTENCY_SIGMAS = 4.0
CONSISTENCY_MIN_MM = 1.0
CONSISTENCY_MIN_DEG = 0.5
CONTRADICT_ANGLE_DEG = 5.0
CONTRADICT_LENGTH_MM = 10.0
CONTRADICT_LENGTH_SHARE = 0.2
CONTRADICT_PLACE_MM = 10.0


@dataclass(frozen=True)
class SweepConsistency:
    """How the scans of a sweep agree with each other (beyond the paper)."""

    #: the sweep's needle length: the median over the scans with both ends in view (mm), the
    #: scatter of those lengths (1.4826 MAD, mm) and how many scans gave one
    length_mm: float | None
    length_spread_mm: float | None
    n_whole: int
    #: per scan given: why it contradicts the sweep (left out of the fit), else None
    contradictions: tuple[str | None, ...]
    #: per scan given: where it departs from the sweep by more than its scatter
    warnings: tuple[tuple[str, ...], ...]


def _robust_spread(values: FloatArray) -> float:
    return float(1.4826 * np.median(np.abs(values - np.median(values))))


def _line_fit(y: FloatArray, points: FloatArray) -> FloatArray:
    design = np.stack([np.ones(len(y)), y], axis=1)
    coef, *_ = np.linalg.lstsq(design, points, rcond=None)
    return np.asarray(coef, dtype=np.float64)


def _line_residuals(y: FloatArray, points: FloatArray) -> FloatArray:
    """Each point's distance (mm) from the straight line in ``y`` (each coordinate linear in
    ``y``) through the others that lie on it: the points furthest off are trimmed one at a time
    while they lie beyond CONSISTENCY_SIGMAS of the rest's scatter (at least 3 points stay);
    a trimmed point is measured against the kept points' line, a kept one against the line
    through the other kept points (leave one out)."""
    n = len(y)
    kept = np.ones(n, dtype=bool)

    def distances(coef: FloatArray) -> FloatArray:
        fitted = np.stack([np.ones(n), y], axis=1) @ coef
        return np.asarray(np.linalg.norm(points - fitted, axis=1), dtype=np.float64)

    while kept.sum() > 3:
        r = distances(_line_fit(y[kept], points[kept]))
        idx = np.flatnonzero(kept)
        worst = int(idx[np.argmax(r[idx])])
        rest = r[kept & (np.arange(n) != worst)]
        if r[worst] <= max(CONSISTENCY_MIN_MM, CONSISTENCY_SIGMAS * _robust_spread(rest)):
            break
        kept[worst] = False
    out = distances(_line_fit(y[kept], points[kept]))
    for i in np.flatnonzero(kept):
        others = kept & (np.arange(n) != i)
        out[i] = distances(_line_fit(y[others], points[others]))[i]
    return out


def sweep_consistency(
    y_w_mm: Sequence[float],
    directions: Sequence[ArrayLike],
    lengths_mm: Sequence[float],
    tips_mm: Sequence[ArrayLike],
    roots_mm: Sequence[ArrayLike],
    tip_in_view: Sequence[bool],
    root_in_view: Sequence[bool],
) -> SweepConsistency:
    """Check a sweep's measured needles against each other (see the constants above): the
    direction against the median of the others', the length (of scans with both ends in view)
    against the sweep's median, each end (in view) against the line in ``y_w_mm`` through the
    others' ends.  Needs at least four scans; fewer are not checked."""
    n = len(y_w_mm)
    reasons: list[list[str]] = [[] for _ in range(n)]
    notes: list[list[str]] = [[] for _ in range(n)]
    empty = SweepConsistency(None, None, 0, (None,) * n, ((),) * n)
    if n < 4:
        return empty
    y = np.asarray(y_w_mm, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64).reshape(n, 3)
    for i in range(n):
        others = np.delete(d, i, axis=0)
        ref = np.median(others, axis=0)  # the needles are oriented root -> tip alike
        if float(np.linalg.norm(ref)) < 1e-9 or float(np.linalg.norm(d[i])) < 1e-9:
            continue
        off = angle_error_deg(d[i], ref)
        others_off = [angle_error_deg(o, ref) for o in others]
        limit = max(CONSISTENCY_MIN_DEG, CONSISTENCY_SIGMAS * 1.4826 * float(np.median(others_off)))
        if off > CONTRADICT_ANGLE_DEG:
            reasons[i].append(
                f"its needle points {off:.1f}° away from the sweep's other needles (the robot "
                "translates one needle without turning it): it measured something else"
            )
        elif off > max(limit, ANGLE_TOLERANCE_DEG):
            reasons[i].append(
                f"its needle points {off:.2f}° away from the sweep's other needles (they agree "
                f"within {limit:.2f}°; the paper's tolerance is {ANGLE_TOLERANCE_DEG:.2f}°): its "
                "axis is measured turned, and its depth on that axis is not the needle's"
            )
        elif off > limit:
            notes[i].append(
                f"the needle points {off:.2f}° away from the sweep's other needles (they agree "
                f"within {limit:.2f}°): its direction is off"
            )
    length, spread, n_whole, length_reasons, length_notes = length_consistency(
        lengths_mm, np.asarray(tip_in_view, dtype=bool) & np.asarray(root_in_view, dtype=bool)
    )
    for i in range(n):
        reasons[i] += length_reasons[i]
        notes[i] += length_notes[i]
    for name, points, in_view in (("tip", tips_mm, tip_in_view), ("root", roots_mm, root_in_view)):
        seen = np.flatnonzero(np.asarray(in_view, dtype=bool))
        if seen.size < 4 or np.unique(np.round(y[seen], 3)).size < 3:
            continue  # too few ends, or too few places along y_W to draw a line through
        p = np.asarray(points, dtype=np.float64).reshape(n, 3)[seen]
        res = _line_residuals(y[seen], p)
        for k, i in enumerate(seen.tolist()):
            limit = max(CONSISTENCY_MIN_MM, CONSISTENCY_SIGMAS * _robust_spread(np.delete(res, k)))
            if res[k] > CONTRADICT_PLACE_MM:
                reasons[i].append(
                    f"its needle's {name} lies {res[k]:.1f} mm off the line through the other "
                    f"scans' {name}s: it measured something else"
                )
            elif res[k] > limit:
                notes[i].append(
                    f"the needle's {name} lies {res[k]:.1f} mm off the line through the other "
                    f"scans' {name}s (they lie within {limit:.1f} mm of theirs)"
                )
    return SweepConsistency(
        length,
        spread,
        n_whole,
        tuple("; ".join(r) if r else None for r in reasons),
        tuple(tuple(x) for x in notes),
    )


def length_consistency(
    lengths_mm: Sequence[float], whole: Sequence[bool]
) -> tuple[float | None, float | None, int, list[list[str]], list[list[str]]]:
    """One needle's visible length checked across a study's scans (those ``whole``: both ends
    in view): the median length, the lengths' scatter (1.4826 MAD), how many scans gave one,
    and per scan the reasons it contradicts the others and the notes where it departs from
    them (see :func:`sweep_consistency`'s constants)."""
    n = len(lengths_mm)
    reasons: list[list[str]] = [[] for _ in range(n)]
    notes: list[list[str]] = [[] for _ in range(n)]
    lengths = np.asarray(lengths_mm, dtype=np.float64)
    seen = np.asarray(whole, dtype=bool)
    if seen.sum() < 3:
        return None, None, int(seen.sum()), reasons, notes
    for i in np.flatnonzero(seen).tolist():
        others = lengths[seen & (np.arange(n) != i)]
        ref_len = float(np.median(others))
        dev = float(lengths[i] - ref_len)
        limit = max(CONSISTENCY_MIN_MM, CONSISTENCY_SIGMAS * _robust_spread(others))
        if abs(dev) > max(CONTRADICT_LENGTH_MM, CONTRADICT_LENGTH_SHARE * ref_len):
            reasons[i].append(
                f"its needle is {lengths[i]:.1f} mm long where the other scans' needles are "
                f"{ref_len:.1f} mm (median): it measured something else or a piece"
            )
        elif abs(dev) > limit:
            notes[i].append(
                f"the needle is {lengths[i]:.1f} mm long, {abs(dev):.1f} mm "
                f"{'shorter' if dev < 0 else 'longer'} than the other scans' needles "
                f"({ref_len:.1f} mm, median; they agree within {limit:.1f} mm): one of its "
                "ends is not where the others' are"
            )
    return (
        float(np.median(lengths[seen])),
        _robust_spread(lengths[seen]),
        int(seen.sum()),
        reasons,
        notes,
    )
