"""A synthetic mount sweep: the robot's linear axes moved with the needle's posture unchanged.

The robot stands with a known mount rotation (θ_r about the vertical and two small tilts,
:func:`needlect.calibrate.mount.ct_from_world_mount`) and axes that need not be quite square:
the x_W and y_W axes lean towards each other by half of ``squareness_deg`` each, so that the
angle between them is ``90° + squareness_deg`` while the nearest rotation to the axes is the
mount's own (the polar factor of a symmetric shear is the identity).  Scan ``i`` commands the
world position ``p_i``; its needle's tip is ``tip_0 + R · A · p_i`` in CT and its direction is
fixed: a needle tilted by ``needle_tilt_deg`` from the vertical within the axial plane, so that
vertical displacements are seen across the needle.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from needlect.calibrate.mount import AXIS_NAMES
from needlect.calibrate.rotations import ct_from_world_mount
from needlect.errors import InvalidInputError
from needlect.synth.phantom import Clutter, Needle
from needlect.synth.study import ManifestValue, PlannedScan, ScanPlan
from needlect.synth.sweep import default_body, sweep_stack

#: Default commanded travel per axis (mm): x_W 0 -> 100 per 20, y_W 0 -> 200 per 20.
DEFAULT_TRAVEL_MM: dict[str, tuple[float, float]] = {"x_w": (100.0, 20.0), "y_w": (200.0, 20.0)}


def mount_axes_matrix(squareness_deg: float) -> np.ndarray:
    """``A``: the robot's real x_W, y_W, z_W unit axes (columns, in an ideal square world
    frame) for an x_W–y_W angle of ``90° + squareness_deg``."""
    half = math.radians(squareness_deg) / 2.0
    ax = np.array([math.cos(half), -math.sin(half), 0.0])
    ay = np.array([-math.sin(half), math.cos(half), 0.0])
    return np.column_stack([ax, ay, [0.0, 0.0, 1.0]])


def mount_positions(travel_mm: dict[str, tuple[float, float]]) -> list[tuple[float, float, float]]:
    """The commanded positions: from the origin along each axis in turn, ``(stop, step)`` per
    axis name; the origin once."""
    positions: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0)]
    for name, (stop, step) in travel_mm.items():
        if name not in AXIS_NAMES:
            raise InvalidInputError(f"travel: unknown axis {name!r} (expected x_w, y_w, z_w)")
        if not (step > 0 and math.isfinite(stop) and stop != 0):
            raise InvalidInputError(f"travel along {name}: need a step > 0 and a stop != 0")
        k = AXIS_NAMES.index(name)
        n = math.floor(abs(stop) / step + 1e-9)
        for i in range(1, n + 1):
            p = [0.0, 0.0, 0.0]
            p[k] = math.copysign(i * step, stop)
            positions.append((p[0], p[1], p[2]))
    return positions


def mount_sweep_plan(
    theta_r_deg: float = -10.08,
    *,
    tilt_x_deg: float = 0.0,
    tilt_y_deg: float = 0.0,
    squareness_deg: float = 0.0,
    positions_w_mm: Sequence[Sequence[float]] | None = None,
    needle_tilt_deg: float = 30.0,
    rows: int = 512,
    cols: int = 512,
    pixel_mm: float = 0.8,
    thickness_mm: float = 1.0,
    spacing_mm: float | None = None,
    n_slices: int = 16,
    gauge: int = 18,
    needle_length_mm: float = 100.0,
    insertion_depth_mm: float = 30.0,
    clutter: bool = True,
    seed: int = 0,
) -> ScanPlan:
    """The mount sweep as a plan (kind ``mount-sweep``, manifest fields x_w_mm, y_w_mm, z_w_mm).

    Raises
    ------
    InvalidInputError
        when a parameter is out of range or a scan's needle leaves the field of view.
    """
    if not -45.0 < theta_r_deg < 45.0:
        raise InvalidInputError(f"theta_r_deg must be within (-45, 45) degrees, got {theta_r_deg}")
    for name, v in (("tilt_x_deg", tilt_x_deg), ("tilt_y_deg", tilt_y_deg)):
        if not -10.0 <= v <= 10.0:
            raise InvalidInputError(f"{name} must be within [-10, 10] degrees, got {v}")
    if not -5.0 <= squareness_deg <= 5.0:
        raise InvalidInputError(f"squareness_deg must be within [-5, 5], got {squareness_deg}")
    if not 0.0 <= needle_tilt_deg <= 60.0:
        raise InvalidInputError(f"needle_tilt_deg must be within [0, 60], got {needle_tilt_deg}")
    positions = np.asarray(
        mount_positions(DEFAULT_TRAVEL_MM) if positions_w_mm is None else positions_w_mm,
        dtype=np.float64,
    )
    if positions.ndim != 2 or positions.shape[1] != 3 or len(positions) < 4:
        raise InvalidInputError("a mount sweep needs at least 4 positions (x_W, y_W, z_W) in mm")
    spacing = float(spacing_mm if spacing_mm is not None else thickness_mm)
    base, diameter = sweep_stack(rows, cols, pixel_mm, thickness_mm, spacing, n_slices, 0.0, gauge)
    rot = ct_from_world_mount(
        math.radians(theta_r_deg), math.radians(tilt_x_deg), math.radians(tilt_y_deg)
    )
    axes = mount_axes_matrix(squareness_deg)
    scene = default_body(base) if clutter else None
    fov_h, fov_w = base.fov_mm
    cx, cy = base.center_xy_mm
    body_top = (
        scene.body_top_y_mm
        if scene is not None and scene.body_top_y_mm is not None
        else cy - 0.22 * fov_h
    )
    t = math.radians(needle_tilt_deg)
    direction = np.array([math.sin(t), math.cos(t), 0.0])  # root -> tip, down and to the left
    moves = positions @ (rot @ axes).T
    centre = 0.5 * (moves.min(axis=0) + moves.max(axis=0))
    # the sweep centred in the field of view, its middle tip at the insertion depth
    tip0 = np.array([cx, body_top + insertion_depth_mm, 0.0]) - centre
    rng = np.random.default_rng(np.random.SeedSequence([abs(int(seed)), 7]))
    extent = (n_slices - 1) * spacing
    scans: list[PlannedScan] = []
    margin = 2.0 * diameter + 2.0
    for i, (p, move) in enumerate(zip(positions, moves, strict=True)):
        tip = tip0 + move
        root = tip - needle_length_mm * direction
        for end in (tip, root):
            if abs(end[0] - cx) > 0.5 * fov_w - margin or abs(end[1] - cy) > 0.5 * fov_h - margin:
                raise InvalidInputError(
                    f"at (x_W, y_W, z_W) = ({p[0]:g}, {p[1]:g}, {p[2]:g}) mm the needle leaves "
                    f"the {fov_w:.0f} x {fov_h:.0f} mm field of view; use more pixels, larger "
                    "pixels or less travel"
                )
        frac = float(rng.uniform(0.35, 0.65)) if n_slices > 1 else 0.0
        z_mid = 0.5 * (tip[2] + root[2])
        geometry = replace(base, z_start_mm=float(z_mid - frac * extent))
        needle = Needle(
            (float(tip[0]), float(tip[1]), float(tip[2])),
            (float(root[0]), float(root[1]), float(root[2])),
            diameter,
        )
        manifest: dict[str, ManifestValue] = {
            "x_w_mm": float(p[0]),
            "y_w_mm": float(p[1]),
            "z_w_mm": float(p[2]),
        }
        truth: dict[str, object] = {
            "position_w_mm": [float(v) for v in p],
            "tip_ct_mm": [float(v) for v in tip],
        }
        scans.append(PlannedScan(f"scan_{i:02d}", geometry, (needle,), manifest, truth))
    truth_top: dict[str, object] = {
        "theta_r_deg": float(theta_r_deg),
        "tilt_x_deg": float(tilt_x_deg),
        "tilt_y_deg": float(tilt_y_deg),
        "squareness_deg": float(squareness_deg),
        "ct_from_world": rot.tolist(),
        "axes_world": axes.T.tolist(),
        "needle_direction_ct": direction.tolist(),
    }
    return ScanPlan(
        kind="mount-sweep",
        scans=tuple(scans),
        clutter=scene if scene is not None else Clutter(),
        truth=truth_top,
        description=(
            f"needlect synthetic mount sweep, theta_r = {theta_r_deg:g} deg, tilts "
            f"{tilt_x_deg:g} / {tilt_y_deg:g} deg"
        ),
    )
