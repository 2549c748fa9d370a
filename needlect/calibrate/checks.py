"""The sweep's own checks beyond the paper: its motion, its direction, and how its needles
agree with each other (pure)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlect.calibrate.fit import SweepFit
from needlect.calibrate.line import (
    ANGLE_TOLERANCE_DEG,
    FloatArray,
    angle_error_deg,
    least_squares_line,
)
from needlect.detect.scan_warnings import GRID_PULL_MIN_DEG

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
    slope, _, resid = least_squares_line(y, v)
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
    (needlect.detect.scan_warnings.GRID_PULL_MIN_DEG, the angle from which a scan is warned of the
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


def _design(y: FloatArray) -> FloatArray:
    """``[1, y]`` per row: ``y`` one position per point, or several (a column each)."""
    y = np.asarray(y, dtype=np.float64)
    return np.column_stack([np.ones(len(y)), y.reshape(len(y), -1)])


def _line_fit(y: FloatArray, points: FloatArray) -> FloatArray:
    coef, *_ = np.linalg.lstsq(_design(y), points, rcond=None)
    return np.asarray(coef, dtype=np.float64)


def _place_on_line(y: FloatArray, points: FloatArray, q: FloatArray) -> tuple[float, float]:
    """Where along the line in ``y`` through ``points`` the point ``q`` lies (the ``y`` of its
    foot) and how far off the line it is (mm)."""
    a, b = _line_fit(y, points)
    bb = float(b @ b)
    if bb <= 0.0:
        return math.nan, math.inf
    y_at = float((q - a) @ b) / bb
    return y_at, float(np.linalg.norm(q - (a + b * y_at)))


def _distances(y: FloatArray, points: FloatArray, coef: FloatArray) -> FloatArray:
    fitted = _design(y) @ coef
    return np.asarray(np.linalg.norm(points - fitted, axis=1), dtype=np.float64)


def _least_median_line(y: FloatArray, points: FloatArray) -> NDArray[np.bool_] | None:
    """The points near the line through a minimal subset of ``points`` (two for one position,
    one more per further position) whose residuals' median is the least: those within
    CONSISTENCY_SIGMAS of that median's scatter (1.4826 × median) and CONSISTENCY_MIN_MM.  A
    least-squares line is pulled off by every point that lies far from it, so that a third of
    the scans measuring something else moves it away from the rest; the median is not moved
    while more than half lie on the line.  None where no subset spans the positions."""
    design = _design(y)
    n, m = design.shape
    if n <= m:
        return None
    best: tuple[float, FloatArray] | None = None
    for subset in itertools.combinations(range(n), m):
        rows = list(subset)
        if np.linalg.matrix_rank(design[rows]) < m:
            continue
        coef = np.asarray(np.linalg.solve(design[rows], points[rows]), dtype=np.float64)
        r = _distances(y, points, coef)
        med = float(np.median(r))
        if best is None or med < best[0]:
            best = (med, r)
    if best is None:
        return None
    med, r = best
    return np.asarray(
        r <= max(CONSISTENCY_MIN_MM, CONSISTENCY_SIGMAS * 1.4826 * med), dtype=np.bool_
    )


#: at most this many points are started from a least-median line (its subsets grow as n^(m))
LEAST_MEDIAN_MAX_POINTS = 60


def trimmed_line(y: FloatArray, points: FloatArray) -> NDArray[np.bool_]:
    """Which ``points`` lie on one straight line in ``y`` (each coordinate linear in ``y``; with
    several positions per point, ``y`` a column each, linear in all of them): the points that
    lie on the least-median line (:func:`_least_median_line`) first, then the points furthest
    off the kept points' least-squares line trimmed one at a time while they lie beyond
    CONSISTENCY_SIGMAS of the rest's scatter and CONSISTENCY_MIN_MM (at least 3 points stay,
    one more per position beyond the first)."""
    n = len(y)
    least = _design(y).shape[1] + 1
    kept = np.ones(n, dtype=bool)
    if least < n <= LEAST_MEDIAN_MAX_POINTS:
        start = _least_median_line(y, points)
        if start is not None and start.sum() >= least:
            kept = start
    while kept.sum() > least:
        r = _distances(y, points, _line_fit(y[kept], points[kept]))
        idx = np.flatnonzero(kept)
        worst = int(idx[np.argmax(r[idx])])
        rest = r[kept & (np.arange(n) != worst)]
        if r[worst] <= max(CONSISTENCY_MIN_MM, CONSISTENCY_SIGMAS * _robust_spread(rest)):
            break
        kept[worst] = False
    return kept


def _line_residuals(y: FloatArray, points: FloatArray) -> FloatArray:
    """Each point's distance (mm) from the straight line in ``y`` through the others that lie
    on it (:func:`trimmed_line`): a trimmed point is measured against the kept points' line, a
    kept one against the line through the other kept points (leave one out)."""
    n = len(y)
    kept = trimmed_line(y, points)
    out = _distances(y, points, _line_fit(y[kept], points[kept]))
    for i in np.flatnonzero(kept):
        others = kept & (np.arange(n) != i)
        out[i] = _distances(y, points, _line_fit(y[others], points[others]))[i]
    return out


def sweep_consistency(
    y_w_mm: Sequence[float],
    directions: Sequence[ArrayLike],
    lengths_mm: Sequence[float],
    tips_mm: Sequence[ArrayLike],
    roots_mm: Sequence[ArrayLike],
    tip_in_view: Sequence[bool],
    root_in_view: Sequence[bool],
    *,
    check_ends: bool = True,
) -> SweepConsistency:
    """Check a sweep's measured needles against each other (see the constants above): the
    direction against the median of the others', the length (of scans with both ends in view)
    against the sweep's median, and with ``check_ends`` each end (in view) against the line in
    ``y_w_mm`` through the others' ends (a mount sweep, whose needle moves along several axes,
    checks direction and length only).  Needs at least four scans; fewer are not checked."""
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
    misplaced: list[list[float]] = [[] for _ in range(n)]
    ends = (("tip", tips_mm, tip_in_view), ("root", roots_mm, root_in_view)) if check_ends else ()
    for name, points, in_view in ends:
        seen = np.flatnonzero(np.asarray(in_view, dtype=bool))
        if seen.size < 4 or np.unique(np.round(y[seen], 3)).size < 3:
            continue  # too few ends, or too few places along y_W to draw a line through
        p = np.asarray(points, dtype=np.float64).reshape(n, 3)[seen]
        res = _line_residuals(y[seen], p)
        for k, i in enumerate(seen.tolist()):
            limit = max(CONSISTENCY_MIN_MM, CONSISTENCY_SIGMAS * _robust_spread(np.delete(res, k)))
            if res[k] > CONTRADICT_PLACE_MM:
                rest = np.delete(np.arange(seen.size), k)
                y_at, off_line = _place_on_line(y[seen][rest], p[rest], p[k])
                if off_line <= max(CONSISTENCY_MIN_MM, 0.2 * res[k]):
                    # on the others' line, at another y_W: the manifest's y_W is not the scan's
                    # (said once, by the tip, when the root says the same)
                    if any(abs(y_at - v) < CONSISTENCY_MIN_MM for v in misplaced[i]):
                        continue
                    misplaced[i].append(y_at)
                    reasons[i].append(
                        f"its needle's {name} lies {res[k]:.1f} mm off the line through the "
                        f"other scans' {name}s, on it where y_W = {y_at:.1f} mm puts them, not "
                        f"at {y[i]:g} mm: is its y_w_mm (or its series) this scan's?"
                    )
                else:
                    reasons[i].append(
                        f"its needle's {name} lies {res[k]:.1f} mm off the line through the "
                        f"other scans' {name}s: it measured something else"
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
