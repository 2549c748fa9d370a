"""One offset sweep calibrated from its measured needles (pure): :func:`calibrate_sweep`.

The steps, in order: the needles are checked against each other
(:func:`~needlect.calibrate.checks.sweep_consistency`), and a scan whose needle contradicts the
sweep is left out; the rest are fitted (eqs. 17-18, :func:`~needlect.calibrate.fit.fit_sweep`,
with the slices' sampling modelled for the sub-slice method); and the fit's scans are checked
for the sweep's motion in the CT's horizontal plane
(:func:`~needlect.calibrate.checks.motion_check`) and its needles' common direction
(:func:`~needlect.calibrate.checks.sweep_direction`); last, the needle's ends are placed on the
sweep's parallel tip and root lines (:func:`~needlect.calibrate.ends.sweep_ends`).
``needlect calibrate``, the benchmarks and the notebooks all calibrate through it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from needlect.calibrate.checks import (
    MotionCheck,
    SweepConsistency,
    SweepDirection,
    motion_check,
    sweep_consistency,
    sweep_direction,
)
from needlect.calibrate.ends import SweepEnds, sweep_ends
from needlect.calibrate.fit import SweepFit, fit_sweep
from needlect.calibrate.line import MIN_OUTLIER_MM
from needlect.errors import FitError

if TYPE_CHECKING:
    from needlect.detect import NeedleMeasurement

#: which z of a scan the sweep fits: the sub-slice z of the fitted axis (``z_ct_mm``) or the
#: paper's slice rule (``z_ct_slice_mm``, §V.A)
Method = Literal["subslice", "paper"]
METHODS: tuple[Method, ...] = ("subslice", "paper")
#: the fewest measured scans whose flagged outliers are left out of the fit: with fewer, the
#: line through the others (three or four scans, one or two degrees of freedom) can fit them by
#: chance to a micrometre, and the test flags a scan that is not off (the outliers are still
#: reported, and kept)
OUTLIER_EXCLUDE_MIN_SCANS = 6
#: a scan is an outlier only where it lies off the line by more than this share of the slice
#: thickness too (and MIN_OUTLIER_MM): thick slices scatter the scans' depths by a tenth of a
#: slice and more (the GE head's 5.5 mm: 0.1-0.15 mm RMS), and a scan 0.2 mm off there is
#: within that scatter, which leaving it out only moves
OUTLIER_THICKNESS_SHARE = 0.1

Vector = tuple[float, float, float]


@dataclass(frozen=True)
class Calibration:
    """A sweep calibrated (:func:`calibrate_sweep`).

    ``rejected`` and ``consistency_warnings`` have one entry per measurement given (None and
    ``()`` where none was measured); ``fitted`` lists the measurements the fit was given, in
    order, and the fit's per-scan tuples (``residuals_mm``, ``used``, ``z_fit_mm``, ...) and its
    ``outliers`` index that list.
    """

    consistency: SweepConsistency
    rejected: tuple[str | None, ...]
    consistency_warnings: tuple[tuple[str, ...], ...]
    fitted: tuple[int, ...]
    fit: SweepFit | None
    fit_error: str | None
    motion: MotionCheck | None = None
    direction: SweepDirection | None = None
    #: the needle's ends on the sweep's lines, per fitted measurement (None without a fit)
    ends: SweepEnds | None = None
    #: whether the fit left its flagged outliers out (asked, with enough scans to test them)
    outliers_excluded: bool = False


def axis_after_sweep(m: NeedleMeasurement, z_fit_mm: float) -> tuple[Vector, Vector]:
    """The scan's tip and root moved along z by the sweep's correction of its depth
    (``z_fit_mm - m.z_ct_mm``).

    The slice-phase correction (harmonics or slice-profile fit) is only applied on axial stacks,
    whose slices are normal to z, and the sweep's needle is vertical, along the slices: there the
    scan's depth error is common to the whole axis (on gapped 5 mm stacks 0.66 mm RMS, which the
    detector's tip carries), so the corrected axis is the measured one shifted along z by the
    depth correction. Direction and length are unchanged.
    """
    dz = float(z_fit_mm) - float(m.z_ct_mm)
    tip = (float(m.tip_mm[0]), float(m.tip_mm[1]), float(m.tip_mm[2]) + dz)
    root = (float(m.root_mm[0]), float(m.root_mm[1]), float(m.root_mm[2]) + dz)
    return tip, root


def check_sweep(
    y_w_mm: Sequence[float | None], measurements: Sequence[NeedleMeasurement | None]
) -> tuple[SweepConsistency, tuple[str | None, ...], tuple[tuple[str, ...], ...]]:
    """The measured needles checked against each other
    (:func:`~needlect.calibrate.checks.sweep_consistency`, with the commanded y_W where there is
    one, else the scan's place among the measured ones): the consistency, and per measurement
    why it contradicts the sweep (else None) and where it departs from it."""
    measured = [i for i, m in enumerate(measurements) if m is not None]
    ms = [m for m in measurements if m is not None]
    y = [float(k) if (yw := y_w_mm[i]) is None else yw for k, i in enumerate(measured)]
    c = sweep_consistency(
        y,
        [m.direction for m in ms],
        [m.length_mm for m in ms],
        [m.tip_mm for m in ms],
        [m.root_mm for m in ms],
        [not m.tip_at_edge for m in ms],
        [not m.root_at_edge for m in ms],
    )
    rejected: list[str | None] = [None] * len(measurements)
    departs: list[tuple[str, ...]] = [()] * len(measurements)
    for k, i in enumerate(measured):
        rejected[i] = c.contradictions[k]
        departs[i] = c.warnings[k]
    return c, tuple(rejected), tuple(departs)


def calibrate_sweep(
    y_w_mm: Sequence[float | None],
    measurements: Sequence[NeedleMeasurement | None],
    *,
    method: Method = "subslice",
    exclude_outliers: bool = True,
    ideal_directions: Sequence[Vector | None] | None = None,
) -> Calibration:
    """Calibrate one offset sweep: the commanded ``y_w_mm`` of every scan and its measured
    needle (None where none was measured), in the manifest's order (see the module docstring).

    A y_W of None cannot be fitted (a verification study's scans have none).  ``method``
    chooses the z fitted; ``exclude_outliers`` (the default) leaves the fit's flagged outliers
    out of it where OUTLIER_EXCLUDE_MIN_SCANS or more scans are measured;
    ``ideal_directions``, one per scan, the manifest's ``ideal_direction_ct`` (None where it
    gives none), gives the sweep direction its angle error.  A sweep that cannot be fitted
    (fewer than three scans left, all y_W equal, no angle) has ``fit`` None and says why in
    ``fit_error``.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if len(y_w_mm) != len(measurements):
        raise ValueError(f"{len(y_w_mm)} y_W for {len(measurements)} measurements")
    consistency, rejected, departs = check_sweep(list(y_w_mm), measurements)
    fitted = tuple(i for i, m in enumerate(measurements) if m is not None and rejected[i] is None)
    ms = [m for i in fitted if (m := measurements[i]) is not None]
    y = [math.nan if (v := y_w_mm[i]) is None else float(v) for i in fitted]
    if method == "subslice":
        z = [m.z_ct_mm for m in ms]
        grids: list[tuple[float, float] | None] | None = [m.slice_grid_z_mm for m in ms]
        signals: list[tuple[tuple[float, float, bool], ...]] | None = [m.slice_signals for m in ms]
    else:
        z = [m.z_ct_slice_mm for m in ms]
        grids = signals = None
    # too few scans leave the outlier test a line the rest fit by chance: kept, reported
    exclude = exclude_outliers and len(ms) >= OUTLIER_EXCLUDE_MIN_SCANS
    thick = [t for m in ms if (t := m.slice_thickness_mm) is not None and math.isfinite(t)]
    thick_mm = float(np.median(thick)) if thick else 0.0
    floor = max(MIN_OUTLIER_MM, OUTLIER_THICKNESS_SHARE * thick_mm)
    try:
        fit = fit_sweep(
            y,
            z,
            exclude_outliers=exclude,
            min_outlier_mm=floor,
            slice_grids=grids,
            slice_signals=signals,
        )
    except FitError as exc:
        failed = len(measurements) - len(fitted)
        why = f" ({failed} of {len(measurements)} scans had no measurement)" if failed else ""
        return Calibration(consistency, rejected, departs, fitted, None, f"{exc}{why}")
    # over the scans the fit took, as the fit's ``used``
    motion = motion_check(
        y,
        [float(m.centre_mm[0]) for m in ms],
        fit,
        tip_y_ct_mm=[float(m.tip_mm[1]) for m in ms],
    )
    direction = sweep_direction(
        [m.direction for m in ms],
        fit.used,
        ideal_directions=(
            [ideal_directions[i] for i in fitted] if ideal_directions is not None else None
        ),
        grid_phases_px=[m.grid_phase_px for m in ms],
        grid_angles_deg=[m.grid_angle_deg for m in ms],
        clipped=[m.saturated_voxels > 0 for m in ms],
    )
    # the ends as the fit's z places them (moved along z by its correction where it applied one)
    axes = [
        axis_after_sweep(m, zf) if fit.phase_corrected and fit.z_fit_mm else (m.tip_mm, m.root_mm)
        for m, zf in zip(ms, fit.z_fit_mm or [math.nan] * len(ms), strict=True)
    ]
    ends = sweep_ends(
        y,
        [a[0] for a in axes],
        [a[1] for a in axes],
        [not m.tip_at_edge for m in ms],
        [not m.root_at_edge for m in ms],
        use=fit.used,
    )
    return Calibration(
        consistency, rejected, departs, fitted, fit, None, motion, direction, ends, exclude
    )
