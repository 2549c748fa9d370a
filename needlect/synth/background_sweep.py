"""Where the needle goes in a real CT series (:class:`BackgroundSweep` -> :class:`BackgroundPlan`).

The paper's offset sweep (:mod:`needlect.synth.sweep`): the robot, rotated by θ_r about the
vertical, holds the needle vertical (root above, tip below: ``+y_CT``) and moves it along y_W in
``n_scans`` equal steps over ``travel_mm``, which moves it by ``Δx_CT = -cos θ_r Δy_W`` and
``Δz_CT = -sin θ_r Δy_W``.  The sweep's middle lies at ``center_x_mm, center_z_mm`` (default:
the centre of the body - the largest connected region above -400 HU - on the middle slice; where
the needles do not fit the stack there, the middle moves along z, nearest first).
Along each scan's vertical line the background is sampled: the skin is the first point above
:data:`SKIN_HU` below at least 5 mm of air.  One needle, translated: the tip lies at the same
height in every scan, ``tip_depth_mm`` below the deepest of the scans' skin points (so every tip
is at least that deep inside), or with ``tip_in_bone`` at the height where the most tips lie in
bone (:data:`BONE_HU`); the root lies ``needle_length_mm`` above the tip, lowered where the
field of view ends, and must be in the air above every scan's skin: the needle enters from the
air.  ``travel_mm`` None picks the longest of 200, 190, ... 20 mm that moves the needle in x over at
most 70 % of the body's width (it crosses the body's top, not its flanks) and for which every
scan's needle finds the body's skin and lies whole inside the field of view and the stack.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from needlect.errors import InvalidInputError
from needlect.synth.background import FloatArray
from needlect.synth.phantom import METAL_HU, Needle, gauge_diameter_mm
from needlect.synth.study import needle_manifest_keys
from needlect.volume import CTVolume

#: The first HU above this along a needle's line, below air, is the skin.
SKIN_HU = -300.0
#: Air: below this HU.
AIR_HU = -500.0
#: Bone: at or above this HU (cancellous bone and cortex; a head's brain and soft tissue lie
#: below 100 HU).
BONE_HU = 300.0
#: The body on a slice: connected regions above this HU (the largest is taken).
BODY_HU = -400.0
#: The longest automatic sweep moves the needle in x over this fraction of the body's width.
MAX_TRAVEL_OF_WIDTH = 0.7
#: Air above the skin for the needle to enter from the air (mm).
MIN_AIR_ABOVE_SKIN_MM = 5.0
#: Distance kept between a needle's end and the edge of the image (mm).
EDGE_MARGIN_MM = 3.0
#: The least length of needle (mm) a planned study shows: a shorter stub (a tip in bone just
#: below the field of view's top edge, say) is mostly its own ends and whatever it touches, no
#: lab calibrates with one, and the detector loses it to the bone around it.
MIN_NEEDLE_MM = 30.0


class _NeedlePlacement(Protocol):
    """What a background study's needle is placed and made by (read only)."""

    @property
    def center_x_mm(self) -> float | None: ...
    @property
    def center_z_mm(self) -> float | None: ...
    @property
    def tip_depth_mm(self) -> float: ...
    @property
    def needle_length_mm(self) -> float: ...
    @property
    def gauge(self) -> int: ...
    @property
    def bevel_deg(self) -> float: ...


def needle_checks(spec: _NeedlePlacement) -> list[tuple[bool, str]]:
    """The checks of the needle's placement and make that an offset sweep and a verification
    study on a real background share: (whether it holds, what is checked)."""
    checks = [
        (
            math.isfinite(spec.tip_depth_mm) and spec.tip_depth_mm >= 0,
            f"tip_depth_mm {spec.tip_depth_mm} (>= 0)",
        ),
        (
            math.isfinite(spec.needle_length_mm) and spec.needle_length_mm > 10,
            f"needle_length_mm {spec.needle_length_mm} (> 10)",
        ),
        (5.0 <= spec.bevel_deg <= 90.0, f"bevel_deg {spec.bevel_deg} (5..90)"),
    ]
    for value in (spec.center_x_mm, spec.center_z_mm):
        checks.append((value is None or math.isfinite(value), f"centre {value} (finite)"))
    try:
        gauge_diameter_mm(spec.gauge)
    except ValueError as exc:
        checks.append((False, str(exc)))
    return checks


def raise_if_invalid(what: str, checks: list[tuple[bool, str]]) -> None:
    """ValueError naming the first of ``checks`` that does not hold."""
    for ok, checked in checks:
        if not ok:
            raise ValueError(f"invalid {what}: {checked}")


@dataclass(frozen=True)
class BackgroundSweep:
    """Where the needle goes in a background offset sweep (see the module docstring)."""

    theta_r_deg: float = -10.08
    #: y_W travel of the sweep (mm); None: the longest of 200, 190, ... 20 mm that fits
    travel_mm: float | None = None
    n_scans: int = 11
    #: x_CT and z_CT of the sweep's middle needle (mm); None: the body's centre
    center_x_mm: float | None = None
    center_z_mm: float | None = None
    tip_depth_mm: float = 30.0
    tip_in_bone: bool = False
    needle_length_mm: float = 120.0
    gauge: int = 18
    bevel_deg: float = 90.0

    def __post_init__(self) -> None:
        checks = [
            (-45.0 < self.theta_r_deg < 45.0, f"theta_r_deg {self.theta_r_deg} (-45..45)"),
            (
                self.travel_mm is None or (math.isfinite(self.travel_mm) and self.travel_mm > 0),
                f"travel_mm {self.travel_mm} (> 0)",
            ),
            (int(self.n_scans) >= 2, f"n_scans {self.n_scans} (>= 2)"),
        ]
        raise_if_invalid("background sweep", checks + needle_checks(self))


@dataclass(frozen=True)
class BackgroundScan:
    """One scan of a background sweep: its needle, manifest entry and truth."""

    name: str
    needle: Needle
    manifest: dict[str, Any]
    truth: dict[str, Any]


@dataclass(frozen=True)
class BackgroundPlan:
    """A study on a real background (an offset sweep, or a verification study): the scans and
    the top-level truth."""

    scans: tuple[BackgroundScan, ...]
    truth: dict[str, Any] = field(default_factory=dict)
    manifest_top: dict[str, Any] = field(default_factory=dict)
    description: str = ""
    #: the study's kind: ``offset-sweep``, or a verification kind
    #: (:mod:`needlect.synth.background_checks`)
    kind: str = "offset-sweep"


def _sample_line(volume: CTVolume, points: FloatArray) -> FloatArray:
    """Background HU at LPS ``points`` (trilinear); NaN outside the stack or the image."""
    from scipy.ndimage import map_coordinates

    ijk = volume.patient_to_voxel(points)
    n, rows, cols = volume.shape
    inside = (
        (ijk[:, 0] >= 0)
        & (ijk[:, 0] <= n - 1)
        & (ijk[:, 1] >= 0)
        & (ijk[:, 1] <= rows - 1)
        & (ijk[:, 2] >= 0)
        & (ijk[:, 2] <= cols - 1)
    )
    hu = map_coordinates(np.asarray(volume.hu), ijk.T, order=1, mode="nearest")
    return np.where(inside, hu, np.nan)


def inside_many(volume: CTVolume, points: FloatArray, margin_mm: float) -> NDArray[np.bool_]:
    """Per LPS point of ``points`` (``(n, 3)``), whether it lies inside the image with
    ``margin_mm`` to spare and inside the stack with 1.5 slice thicknesses to spare."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ijk = volume.patient_to_voxel(pts)
    s, r, c = ijk[:, 0], ijk[:, 1], ijk[:, 2]
    n, rows, cols = volume.shape
    sr, sc = volume.pixel_spacing_mm
    pos = volume.slice_positions_mm
    d = pts @ volume.slice_normal
    along = 1.5 * float(volume.slice_thickness_mm or abs(volume.slice_spacing_mm) or 1.0)
    return np.asarray(
        (margin_mm / sr <= r)
        & (r <= rows - 1 - margin_mm / sr)
        & (margin_mm / sc <= c)
        & (c <= cols - 1 - margin_mm / sc)
        & (pos[0] + along <= d)
        & (d <= pos[-1] - along)
        & (s >= 0)
        & (s <= n - 1),
        dtype=np.bool_,
    )


def _inside_mm(volume: CTVolume, point: FloatArray, margin_mm: float) -> bool:
    """Whether ``point`` lies inside the image with ``margin_mm`` to spare and inside the stack
    with 1.5 slice thicknesses to spare."""
    return bool(inside_many(volume, np.asarray(point)[None, :], margin_mm)[0])


def _stack_z_range(volume: CTVolume) -> tuple[float, float]:
    """The z range (LPS mm) of the stack's slice centres."""
    n, rows, cols = volume.shape
    ends = volume.voxel_to_patient(
        np.array([[0, (rows - 1) / 2, (cols - 1) / 2], [n - 1, (rows - 1) / 2, (cols - 1) / 2]])
    )
    return float(ends[:, 2].min()), float(ends[:, 2].max())


def body_centre_mm(volume: CTVolume) -> tuple[FloatArray, float]:
    """The centre (LPS mm) of the largest region above :data:`BODY_HU` on the middle slice, and
    its width along x (mm)."""
    from scipy.ndimage import label

    k = volume.n_slices // 2
    mask = np.asarray(volume.hu[k]) > BODY_HU
    labels, count = label(mask)
    if count == 0:
        raise InvalidInputError(
            f"--background {volume.identity.folder}: no body (nothing above {BODY_HU:g} HU) on "
            "the middle slice; give --center-x-mm and --center-z-mm"
        )
    sizes = np.bincount(labels.ravel())[1:]
    rr, cc = np.nonzero(labels == 1 + int(np.argmax(sizes)))
    pts = volume.voxel_to_patient(np.stack([np.full(rr.size, k), rr, cc], axis=1).astype(float))
    return pts.mean(axis=0), float(pts[:, 0].max() - pts[:, 0].min())


def placement_centre_mm(
    volume: CTVolume, center_x_mm: float | None, center_z_mm: float | None
) -> tuple[FloatArray, float, list[float]]:
    """Where a placement's middle starts (LPS mm): the body's centre (:func:`body_centre_mm`)
    with the given x and z put in its place; the body's width along x (mm); and the shifts
    along z the middle may take until the needles fit the stack (:func:`centre_z_shifts`; none
    where z is given)."""
    centre_body, width = body_centre_mm(volume)
    centre = centre_body.copy()
    if center_x_mm is not None:
        centre[0] = center_x_mm
    if center_z_mm is not None:
        centre[2] = center_z_mm
    z_shifts = [0.0] if center_z_mm is not None else centre_z_shifts(volume, float(centre[2]))
    return centre, width, z_shifts


def skin_entry_index(hu: FloatArray, step_mm: float) -> int | None:
    """Where a line sampled every ``step_mm`` from outside the body (``hu``, NaN outside the
    series) enters it: the first sample above :data:`SKIN_HU` if at least
    :data:`MIN_AIR_ABOVE_SKIN_MM` of air (in view) lies before it, else None."""
    air_run = math.ceil(MIN_AIR_ABOVE_SKIN_MM / step_mm)
    for j in np.flatnonzero(np.isfinite(hu)):
        if hu[j] > SKIN_HU:
            above = hu[max(0, j - air_run) : j]
            # (the last millimetre above the skin is partial volume: the median is air)
            if above.size == air_run and float(np.median(above)) < AIR_HU:
                return int(j)
            return None
    return None


def centre_z_shifts(volume: CTVolume, centre_z_mm: float) -> list[float]:
    """The shifts along z (mm) a placement's middle may take from ``centre_z_mm`` until its
    needles fit the stack (a tilted stack holds a vertical line only over part of its
    height): 0, then ±2 slice thicknesses at a time, nearest first, inside the stack's z."""
    step = 2.0 * float(volume.slice_thickness_mm or abs(volume.slice_spacing_mm) or 1.0)
    z_lo, z_hi = _stack_z_range(volume)
    return [0.0] + [
        sign * k * step
        for k in range(1, 1 + math.ceil((z_hi - z_lo) / step))
        for sign in (1.0, -1.0)
        if z_lo <= centre_z_mm + sign * k * step <= z_hi
    ]


def _try_sweep(
    volume: CTVolume, sweep: BackgroundSweep, travel: float, centre: FloatArray
) -> tuple[list[dict[str, Any]], str | None]:
    """The needles of a sweep over ``travel`` mm, or why they do not fit."""
    from needlect.frames import ct_from_world

    theta = math.radians(sweep.theta_r_deg)
    ct_w = ct_from_world(theta)
    y_w = np.linspace(0.0, travel, int(sweep.n_scans))
    y_mid = 0.5 * travel
    step = 0.25 * min(volume.pixel_spacing_mm)
    corners = volume.voxel_to_patient(
        np.array(
            [
                [s, r, c]
                for s in (0, volume.n_slices - 1)
                for r in (0, volume.shape[1] - 1)
                for c in (0, volume.shape[2] - 1)
            ],
            dtype=np.float64,
        )
    )
    y_grid = np.arange(corners[:, 1].min(), corners[:, 1].max() + step, step)
    scans: list[dict[str, Any]] = []
    for yw in y_w:
        offset = ct_w @ np.array([0.0, float(yw) - y_mid, 0.0])
        x, z = float(centre[0] + offset[0]), float(centre[2] + offset[2])
        line = np.stack([np.full_like(y_grid, x), y_grid, np.full_like(y_grid, z)], axis=1)
        hu = _sample_line(volume, line)
        valid = np.flatnonzero(np.isfinite(hu))
        if valid.size == 0:
            return (
                [],
                f"at y_W = {yw:g} mm the needle (x = {x:.1f}, z = {z:.1f} mm) is outside the "
                "series",
            )
        entry = skin_entry_index(hu, step)
        if entry is None:
            return [], (
                f"at y_W = {yw:g} mm the vertical line x = {x:.1f}, z = {z:.1f} mm does not enter "
                f"the body from at least {MIN_AIR_ABOVE_SKIN_MM:g} mm of air in view"
            )
        scans.append(
            {
                "y_w_mm": float(yw),
                "x": x,
                "z": z,
                "y_grid": y_grid,
                "hu": hu,
                "entry": entry,
                "first_valid": int(valid[0]),
                "last_valid": int(valid[-1]),
            }
        )
    deepest_skin = max(float(y_grid[s["entry"]]) for s in scans)
    if sweep.tip_in_bone:
        best, tip_y = 0, math.nan
        for row, y in enumerate(y_grid):
            n_bone = sum(
                1
                for s in scans
                if row > s["entry"] and np.isfinite(s["hu"][row]) and s["hu"][row] >= BONE_HU
            )
            if n_bone > best:
                best, tip_y = n_bone, float(y)
        if best == 0:
            return [], f"no scan's needle line crosses bone (>= {BONE_HU:g} HU)"
    else:
        tip_y = deepest_skin + sweep.tip_depth_mm
    top = max(float(y_grid[s["first_valid"]]) for s in scans) + EDGE_MARGIN_MM
    root_y = max(tip_y - sweep.needle_length_mm, top)
    highest_skin = min(float(y_grid[s["entry"]]) for s in scans)
    if tip_y - root_y < MIN_NEEDLE_MM:
        return [], (
            f"only {tip_y - root_y:.1f} mm of needle would show (the root at y = {root_y:.1f} "
            f"mm, the tip at y = {tip_y:.1f} mm), under the {MIN_NEEDLE_MM:g} mm a needle must "
            "show to be measured"
        )
    if root_y >= highest_skin - 1.0:
        return [], (
            f"the root (y = {root_y:.1f} mm) would not be in the air above every scan's skin "
            f"(the highest at y = {highest_skin:.1f} mm): too little air in view above the body"
        )
    for s in scans:
        tip = np.array([s["x"], tip_y, s["z"]])
        root = np.array([s["x"], root_y, s["z"]])
        for name, p in (("tip", tip), ("root", root)):
            if not _inside_mm(volume, p, EDGE_MARGIN_MM):
                return [], (
                    f"at y_W = {s['y_w_mm']:g} mm the needle's {name} ({p[0]:.1f}, {p[1]:.1f}, "
                    f"{p[2]:.1f}) mm is not {EDGE_MARGIN_MM:g} mm inside the image and 1.5 slice "
                    "thicknesses inside the stack"
                )
        s["tip"], s["root"] = tip, root
    return scans, None


def plan_background_sweep(volume: CTVolume, sweep: BackgroundSweep) -> BackgroundPlan:
    """The needles of an offset sweep in ``volume`` (see the module docstring).

    Raises
    ------
    InvalidInputError
        when the sweep does not fit the series (the message says why and what to change).
    """
    # without a given z, the sweep's middle may move along z from the body's centre (nearest
    # first) until the needles fit the stack (a tilted stack holds a vertical line only over
    # part of its height)
    centre, width, z_shifts = placement_centre_mm(volume, sweep.center_x_mm, sweep.center_z_mm)
    # the needles cross the body's top, not its flanks: x over at most 70 % of its width
    widest = max(20.0, MAX_TRAVEL_OF_WIDTH * width / abs(math.cos(math.radians(sweep.theta_r_deg))))
    travels = (
        [float(sweep.travel_mm)]
        if sweep.travel_mm is not None
        else [float(t) for t in range(200, 19, -10) if t <= widest or t == 20]
    )
    why = ""
    scans: list[dict[str, Any]] = []
    for travel in travels:
        for dz in z_shifts:
            scans, problem = _try_sweep(volume, sweep, travel, centre + np.array([0.0, 0.0, dz]))
            if problem is None:
                centre = centre + np.array([0.0, 0.0, dz])
                break
            if dz == 0.0:
                why = problem or why
        if scans:
            break
    if not scans:
        raise InvalidInputError(
            f"--background {volume.identity.folder}: the sweep does not fit the series: {why}; "
            "change --travel-mm, --center-x-mm/--center-z-mm, --tip-depth-mm or "
            "--needle-length-mm"
        )
    travel = float(scans[-1]["y_w_mm"])
    diameter = gauge_diameter_mm(sweep.gauge)
    down_ct = [0.0, 1.0, 0.0]
    planned: list[BackgroundScan] = []
    for i, s in enumerate(scans):
        needle = Needle(
            tuple(float(v) for v in s["tip"]),  # type: ignore[arg-type]
            tuple(float(v) for v in s["root"]),  # type: ignore[arg-type]
            diameter,
            METAL_HU,
            bevel_deg=sweep.bevel_deg,
        )
        ys = np.asarray(s["y_grid"])
        hu = np.asarray(s["hu"])
        inside = (ys >= float(ys[s["entry"]])) & (ys <= needle.tip[1])
        tip_hu = float(_sample_line(volume, needle.tip[None, :])[0])
        planned.append(
            BackgroundScan(
                name=f"scan_{i:02d}",
                needle=needle,
                manifest={"y_w_mm": s["y_w_mm"], "ideal_direction_ct": down_ct},
                truth={
                    "y_w_mm": s["y_w_mm"],
                    "entry_mm": [s["x"], float(ys[s["entry"]]), s["z"]],
                    "tip_background_hu": tip_hu,
                    "tip_in_bone": bool(tip_hu >= BONE_HU),
                    "crosses_bone": bool(np.nanmax(hu[inside], initial=-np.inf) >= BONE_HU),
                },
            )
        )
    params = {
        **asdict(sweep),
        "travel_mm": travel,
        "center_mm": [float(v) for v in centre],
        "diameter_mm": diameter,
        "needle_length_mm": planned[0].needle.length_mm,
    }
    top = needle_manifest_keys(sweep.bevel_deg, diameter)
    return BackgroundPlan(
        scans=tuple(planned),
        truth={"theta_r_deg": float(sweep.theta_r_deg), "plan": params},
        manifest_top=top,
        description=(
            f"needlect offset sweep on a real background, theta_r = {sweep.theta_r_deg:g} deg"
        ),
    )
