"""Where a verification study's needles go in a real CT series
(:class:`BackgroundCheck` -> :class:`~needlect.synth.background_sweep.BackgroundPlan`).

The commanded motions and the truth are the phantom's check of the same kind
(:mod:`needlect.synth.checks`, :mod:`needlect.synth.twin`): the doctor-frame commands are
compensated with the estimated θ_r (or not at all), turned into joints by the IK, and the FK of
those joints is placed in the CT by the *true* mount.  The twin is the same up to a translation
in the CT (where ``home_d_mm`` lies), so the poses are planned once with the start tip at the
origin, and the placement picks the translation and one needle length, as the offset sweep on a
real background does (:mod:`needlect.synth.background_sweep`):

* the tips' middle (x and z) lies at ``center_x_mm, center_z_mm`` (default: the body's centre on
  the middle slice; where the needles do not fit the stack there, the middle moves along z,
  nearest first);
* along the vertical line through each tip the skin is the first point above
  :data:`~needlect.synth.background_sweep.SKIN_HU` below at least 5 mm of air; the tips keep
  their relative heights and the deepest-lying one (relative to its skin) is ``tip_depth_mm``
  below it, so every tip is at least that deep inside;
* every needle enters from the air: along its own line, from the root side, it crosses at least
  5 mm of air in view before the skin, and its root lies in the air at least 1 mm before the
  skin;
* every needle lies whole inside the image (3 mm to spare) and the stack (1.5 slice thicknesses
  to spare); one length for all (the twin's render length), ``needle_length_mm`` or shorter
  where the field of view ends.

``stop`` None takes the paper's range (Figs. 13-17: Y_D 0..200 mm, X_D 0..100 mm, φ_A ±80°,
φ_B ±10°) and shrinks it, 10 % at a time down to 10 %, until the motion fits the series, with the
paper's number of scans (the step shrinks with it; a given ``step`` is kept and the range is a
whole number of steps); the tips move in x over at most 70 % of the body's width (they cross the
body's top, not its flanks).  A given ``stop`` is kept or refused.  The range used, the paper's
and why it was shrunk are in the plan's truth (``range``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from needlect.errors import InvalidInputError
from needlect.synth.background import FloatArray
from needlect.synth.background_sweep import (
    BONE_HU,
    EDGE_MARGIN_MM,
    MAX_TRAVEL_OF_WIDTH,
    MIN_NEEDLE_MM,
    BackgroundPlan,
    BackgroundScan,
    _sample_line,
    inside_many,
    needle_checks,
    placement_centre_mm,
    raise_if_invalid,
    skin_entry_index,
)
from needlect.synth.checks import (
    CHECK_AXES,
    check_scan_fields,
    exact_errors,
    setup_truth,
    twin_scans,
)
from needlect.synth.phantom import METAL_HU, Needle, gauge_diameter_mm
from needlect.synth.study import needle_manifest_keys
from needlect.synth.twin import POSITION_DEFAULTS, POSTURE_DEFAULTS, TwinScan, TwinSetup
from needlect.volume import CTVolume

#: The root lies at least this far (mm) before the skin along its line: in the air.
ROOT_AIR_MM = 1.0
#: Range fractions of the paper's tried, largest first.
RANGE_TENTHS = tuple(range(10, 0, -1))


@dataclass(frozen=True)
class BackgroundCheck:
    """A verification study on a real background (see the module docstring)."""

    kind: str = "position-check"
    #: ``y_d``/``x_d`` (position-check) or ``phi_a``/``phi_b`` (posture-check); None: the first
    axis: str | None = None
    #: distance in mm (position) or ± limit in deg (posture); None: the paper's, shrunk to fit
    stop: float | None = None
    #: step in mm or deg; None: the paper's number of scans over the range
    step: float | None = None
    center_x_mm: float | None = None
    center_z_mm: float | None = None
    tip_depth_mm: float = 30.0
    needle_length_mm: float = 120.0
    gauge: int = 18
    bevel_deg: float = 90.0
    #: keep ``commanded_d_mm`` in posture-check scans (see :mod:`needlect.synth.checks`)
    posture_positions: bool = False

    def __post_init__(self) -> None:
        if self.kind not in CHECK_AXES:
            raise ValueError(f"kind {self.kind!r} (one of {', '.join(CHECK_AXES)})")
        if self.axis is not None and self.axis not in CHECK_AXES[self.kind]:
            raise ValueError(
                f"axis {self.axis!r}: a {self.kind} moves {' or '.join(CHECK_AXES[self.kind])}"
            )
        checks = [
            (
                self.stop is None or (math.isfinite(self.stop) and self.stop > 0),
                f"stop {self.stop} (> 0)",
            ),
            (
                self.step is None or (math.isfinite(self.step) and self.step > 0),
                f"step {self.step} (> 0)",
            ),
        ]
        raise_if_invalid("background check", checks + needle_checks(self))

    @property
    def motion_axis(self) -> str:
        return self.axis or CHECK_AXES[self.kind][0]

    @property
    def unit(self) -> str:
        return "mm" if self.kind == "position-check" else "deg"


def _ranges(check: BackgroundCheck) -> list[tuple[float, float]]:
    """The ``(stop, step)`` tried, largest first."""
    defaults = POSITION_DEFAULTS if check.kind == "position-check" else POSTURE_DEFAULTS
    paper_stop, paper_step = defaults[check.motion_axis]
    if check.stop is not None:
        return [(float(check.stop), float(check.step if check.step is not None else paper_step))]
    n_steps = round(paper_stop / paper_step)
    out: list[tuple[float, float]] = []
    for tenths in RANGE_TENTHS:
        stop = paper_stop * tenths / 10
        if check.step is None:
            out.append((stop, stop / n_steps))
            continue
        stop = math.floor(stop / check.step + 1e-9) * check.step
        if stop >= check.step and all(abs(stop - s) > 1e-9 for s, _ in out):
            out.append((stop, float(check.step)))
    if not out:
        raise InvalidInputError(
            f"--step {check.step:g}: longer than the paper's range ({paper_stop:g} {check.unit})"
        )
    return out


def _vertical_skin_y(
    volume: CTVolume, x: float, z: float, y_grid: FloatArray
) -> tuple[float | None, str]:
    """The skin's y (LPS mm) on the vertical line at ``x, z`` (as the sweep finds it), or why
    there is none."""
    line = np.stack([np.full_like(y_grid, x), y_grid, np.full_like(y_grid, z)], axis=1)
    hu = _sample_line(volume, line)
    where = f"the vertical line x = {x:.1f}, z = {z:.1f} mm"
    if not np.isfinite(hu).any():
        return None, f"{where} is outside the series"
    entry = skin_entry_index(hu, float(y_grid[1] - y_grid[0]))
    if entry is None:
        return None, f"{where} does not enter the body from at least 5 mm of air in view"
    return float(y_grid[entry]), ""


@dataclass(frozen=True)
class _Placed:
    """A placement that fits: the start tip in the CT, the needle length, and per scan where
    its line enters the skin."""

    start_tip_mm: FloatArray
    length_mm: float
    entries_mm: tuple[FloatArray, ...]


def _corners(volume: CTVolume) -> FloatArray:
    """The LPS corners of the stack's first and last slices."""
    n, rows, cols = volume.shape
    return volume.voxel_to_patient(
        np.array(
            [[s, r, c] for s in (0, n - 1) for r in (0, rows - 1) for c in (0, cols - 1)],
            dtype=np.float64,
        )
    )


def _try_place(
    volume: CTVolume,
    scans: list[TwinScan],
    centre: FloatArray,
    check: BackgroundCheck,
) -> tuple[_Placed | None, str]:
    """The placement of the twin's ``scans`` (planned with the start tip at the origin) with
    the tips' middle at ``centre`` (x, z), or why it does not fit."""
    step = 0.25 * min(volume.pixel_spacing_mm)
    tips0 = np.array([s.tip_ct_mm for s in scans])
    dirs = np.array([s.direction_ct for s in scans])
    mid = 0.5 * (tips0.min(axis=0) + tips0.max(axis=0))
    shift = np.array([centre[0] - mid[0], 0.0, centre[2] - mid[2]])
    corners = _corners(volume)
    y_grid = np.arange(corners[:, 1].min(), corners[:, 1].max() + step, step)
    depth_y = -math.inf
    for s, tip in zip(scans, tips0 + shift, strict=True):
        skin_y, problem = _vertical_skin_y(volume, float(tip[0]), float(tip[2]), y_grid)
        if skin_y is None:
            return None, f"at {s.label} {problem}"
        depth_y = max(depth_y, skin_y + check.tip_depth_mm - float(tip[1]))
    shift[1] = depth_y
    tips = tips0 + shift
    # no needle inside the stack is longer than its bounding box's diagonal
    t = np.arange(0.0, float(np.linalg.norm(np.ptp(corners, axis=0))) + step, step)
    longest = math.inf
    entries: list[float] = []
    for s, tip, d in zip(scans, tips, dirs, strict=True):
        # the line from the tip back towards the root, as far as the image and the stack go
        pts = tip[None, :] - t[:, None] * d[None, :]
        inside = inside_many(volume, pts, EDGE_MARGIN_MM)
        if not inside[0]:
            return None, (
                f"at {s.label} the tip ({tip[0]:.1f}, {tip[1]:.1f}, {tip[2]:.1f}) mm is not "
                f"{EDGE_MARGIN_MM:g} mm inside the image and 1.5 slice thicknesses inside the stack"
            )
        n_in = int(np.argmin(inside)) if not inside.all() else inside.size
        longest = min(longest, float(t[n_in - 1]))
        # from the root side towards the tip: where the line enters the skin
        hu = _sample_line(volume, pts[:n_in][::-1])
        entry = skin_entry_index(hu, step)
        if entry is None:
            return None, (
                f"at {s.label} the needle's line does not enter the body from at least 5 mm of "
                "air in view"
            )
        entries.append(float(t[n_in - 1 - entry]))
    length = min(float(check.needle_length_mm), longest)
    if length < MIN_NEEDLE_MM:
        return None, (
            f"only {length:.1f} mm of needle fits the field of view and the stack from its tip, "
            f"under the {MIN_NEEDLE_MM:g} mm a needle must show to be measured"
        )
    for s, e in zip(scans, entries, strict=True):
        if length < e + ROOT_AIR_MM:
            return None, (
                f"at {s.label} the root would not be in the air: the needle enters the skin "
                f"{e:.1f} mm from its tip but only {length:.1f} mm of it fits the field of view"
            )
    return (
        _Placed(
            shift,
            length,
            tuple(tip - e * d for tip, e, d in zip(tips, entries, dirs, strict=True)),
        ),
        "",
    )


def plan_background_check(
    volume: CTVolume, setup: TwinSetup, check: BackgroundCheck
) -> BackgroundPlan:
    """The needles of ``check``'s verification study in ``volume`` (see the module docstring).

    ``setup``'s ``start_tip_ct_mm`` and ``render_length_mm`` are replaced by the placement's.

    Raises
    ------
    InvalidInputError
        when the motion does not fit the series (the message says why and what to change), or
        a command lies outside the robot's joint limits.
    """
    axis = check.motion_axis
    centre, width, z_shifts = placement_centre_mm(volume, check.center_x_mm, check.center_z_mm)
    widest_x = max(20.0, MAX_TRAVEL_OF_WIDTH * width)
    origin = replace(setup, start_tip_ct_mm=(0.0, 0.0, 0.0))
    ranges = _ranges(check)
    why = ""
    placed: _Placed | None = None
    stop = step = math.nan
    for stop, step in ranges:
        scans = twin_scans(origin, check.kind, axis, stop=stop, step=step)
        x_span = float(np.ptp([s.tip_ct_mm[0] for s in scans]))
        if check.stop is None and x_span > widest_x + 1e-9:
            why = why or (
                f"the tips would move {x_span:.0f} mm in x, more than "
                f"{100 * MAX_TRAVEL_OF_WIDTH:.0f} % of the body's width ({width:.0f} mm)"
            )
            continue
        for dz in z_shifts:
            placed, problem = _try_place(volume, scans, centre + np.array([0.0, 0.0, dz]), check)
            if placed is not None:
                centre = centre + np.array([0.0, 0.0, dz])
                break
            if dz == 0.0:
                why = why or problem
        if placed is not None:
            break
    if placed is None:
        raise InvalidInputError(
            f"--background {volume.identity.folder}: the {check.kind} along {axis} does not fit "
            f"the series: {why}; change --stop, --center-x-mm/--center-z-mm, --tip-depth-mm or "
            "--needle-length-mm"
        )
    x, y, z = (float(v) for v in placed.start_tip_mm)
    start = (x, y, z)
    final = replace(setup, start_tip_ct_mm=start, render_length_mm=placed.length_mm)
    twin = twin_scans(final, check.kind, axis, stop=stop, step=step)
    return _plan(volume, final, check, twin, placed, (stop, step), ranges, why, centre)


def _plan(
    volume: CTVolume,
    setup: TwinSetup,
    check: BackgroundCheck,
    twin: list[TwinScan],
    placed: _Placed,
    used: tuple[float, float],
    ranges: list[tuple[float, float]],
    why: str,
    centre: FloatArray,
) -> BackgroundPlan:
    """The plan of the placed twin: its scans' needles, manifest entries and truth."""
    axis = check.motion_axis
    exact = exact_errors(check.kind, twin, check.posture_positions)
    keep_positions = not (check.kind == "posture-check" and not check.posture_positions)
    diameter = gauge_diameter_mm(check.gauge)
    planned: list[BackgroundScan] = []
    for i, (s, e, entry) in enumerate(zip(twin, exact.scans, placed.entries_mm, strict=True)):
        manifest, truth = check_scan_fields(s, e, keep_positions=keep_positions)
        needle = Needle(s.tip_ct_mm, s.root_ct_mm, diameter, METAL_HU, bevel_deg=check.bevel_deg)
        n_samples = max(2, math.ceil(float(np.linalg.norm(needle.tip - entry)) / 0.25))
        inside = np.linspace(entry, needle.tip, n_samples)
        tip_hu = float(_sample_line(volume, needle.tip[None, :])[0])
        planned.append(
            BackgroundScan(
                name=f"scan_{i:02d}",
                needle=needle,
                manifest=dict(manifest),
                truth={
                    **truth,
                    "entry_mm": [float(v) for v in entry],
                    "tip_background_hu": tip_hu,
                    "tip_in_bone": bool(tip_hu >= BONE_HU),
                    "crosses_bone": bool(
                        np.nanmax(_sample_line(volume, inside), initial=-np.inf) >= BONE_HU
                    ),
                },
            )
        )
    stop, step = used
    defaults = POSITION_DEFAULTS if check.kind == "position-check" else POSTURE_DEFAULTS
    paper_stop, paper_step = defaults[axis]
    shrunk = check.stop is None and stop < paper_stop - 1e-9
    top = needle_manifest_keys(check.bevel_deg, diameter)
    est = setup.theta_r_est_deg
    how = f"compensated with theta_r = {est:g} deg" if est is not None else "uncompensated"
    if setup.mount_est is not None:
        how = "compensated with an estimated mount"
    return BackgroundPlan(
        scans=tuple(planned),
        truth={
            **setup_truth(setup, axis, exact),
            "range": {
                "unit": check.unit,
                "stop": stop,
                "step": step,
                "paper_stop": paper_stop,
                "paper_step": paper_step,
                "requested_stop": check.stop,
                "requested_step": check.step,
                "shrunk": shrunk,
                "why_shrunk": why if shrunk else None,
            },
            "plan": {
                **asdict(check),
                "axis": axis,
                "center_mm": [float(v) for v in centre],
                "diameter_mm": diameter,
                "needle_length_mm": placed.length_mm,
            },
        },
        manifest_top=top,
        description=(
            f"needlect {check.kind} along {axis} on a real background, true theta_r = "
            f"{setup.theta_r_true_deg:g} deg, {how}"
        ),
        kind=check.kind,
    )
