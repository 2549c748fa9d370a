"""The offset sweep's scan plan (paper §IV.B, §V.A): :func:`offset_sweep_plan`, with the
interfaces its needle may cross
(:class:`~needlect.synth.sweep_interfaces.SweepInterfaces`).

Frames (the same as :mod:`needlect.frames`): CT = DICOM LPS mm; doctor frame X_D = +z_CT,
Y_D = -x_CT, Z_D = -y_CT (up for a supine patient); robot world frame with
``p_D = Rz(θ_r) p_W``.  The robot stands rotated by θ_r about the vertical axis and holds the
needle vertical (root above, tip below: root->tip = -Z_W = +y_CT = ``(0, 1, 0)``).  It moves along
y_W from 0 to 200 mm in 20 mm steps, so a step Δy_W moves the needle by

    Δz_CT = -sin θ_r · Δy_W,     Δx_CT = -cos θ_r · Δy_W,

consistent with eq. 18 (θ_r = -asin(Δz_CT / Δy_W)).  The needle at y_W = 0 sits at
``x_CT = 100 cos θ_r`` (so the sweep is centred in the field of view), ``z_CT = z0_mm`` and its tip
``insertion_depth_mm`` below the body's top surface; its root stays inside the field of view.
Each scan covers ``n_slices`` around the needle starting at a random (seeded) table position, so
the slice phase relative to the needle differs from scan to scan.

Truth
-----
``truth.json`` records θ_r and, per scan, the needle's true ``z_ct_mm`` (z of the axis midway
between root and tip), ``tip_mm``, ``root_mm``, ``direction`` (unit, root->tip), ``y_w_mm`` and
every generation parameter; with interfaces also ``axis_segments`` (what the axis passes
through from root to tip: :func:`~needlect.synth.phantom.axis_segments`), ``length_in_air_mm``,
``length_in_bone_mm``, ``tip_in`` (the material at the tip) and, where it enters the body,
``entry_mm`` and ``entry_angle_deg`` (between the axis and the skin's normal); the top level
lists the interfaces' solids.  Nothing in needlect's pipeline reads it; ``study.toml`` is complete
without it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, replace

import numpy as np

from needlect.errors import InvalidInputError
from needlect.synth.phantom import (
    Clutter,
    Needle,
    Sphere,
    body_clutter,
    gauge_diameter_mm,
)
from needlect.synth.scan_geometry import ScanGeometry
from needlect.synth.study import ManifestValue, PlannedScan, ScanPlan, seed_int
from needlect.synth.sweep_interfaces import (
    NO_INTERFACES,
    SweepInterfaces,
    body_outline,
    narrow_body,
    skin_y,
    with_interfaces,
)

DEFAULT_Y_W_MM: tuple[float, ...] = tuple(float(v) for v in range(0, 201, 20))


def default_body(geometry: ScanGeometry, *, specks: tuple[Sphere, ...] = ()) -> Clutter:
    """A torso scaled to the field of view, lying on the bed, with bone and bed clutter."""
    fov_h, fov_w = geometry.fov_mm
    cx, cy = geometry.center_xy_mm
    return body_clutter(
        (cx, cy + 0.05 * fov_h),
        0.38 * fov_w,
        0.27 * fov_h,
        fat_mm=min(15.0, 0.08 * fov_h),
        specks=specks,
    )


def sweep_stack(
    rows: int,
    cols: int,
    pixel_mm: float,
    thickness_mm: float,
    spacing_mm: float,
    n_slices: int,
    tilt_deg: float,
    gauge: int,
) -> tuple[ScanGeometry, float]:
    """The sweep's slice stack (before each scan's table position) and the needle's diameter;
    InvalidInputError for a parameter out of range."""
    try:
        geometry = ScanGeometry(
            rows=rows,
            cols=cols,
            pixel_mm=(pixel_mm, pixel_mm),
            slice_thickness_mm=thickness_mm,
            slice_spacing_mm=spacing_mm,
            n_slices=n_slices,
            gantry_tilt_deg=tilt_deg,
        )
        diameter = gauge_diameter_mm(gauge)
    except ValueError as exc:
        raise InvalidInputError(f"needlect synth: {exc}") from exc
    return geometry, diameter


def _draw_specks(
    rng: np.random.Generator, geometry: ScanGeometry, z0_mm: float, n_specks: int
) -> tuple[Sphere, ...]:
    """Draws ``n_specks`` small metal specks in the upper body, around the sweep's z."""
    fov_h, fov_w = geometry.fov_mm
    cx, cy = geometry.center_xy_mm
    return tuple(
        Sphere(
            (
                float(cx + rng.uniform(-0.3, 0.3) * fov_w),
                float(cy + rng.uniform(-0.1, 0.25) * fov_h),
                float(z0_mm + rng.uniform(-10.0, 45.0)),
            ),
            float(rng.uniform(0.4, 1.2)),
        )
        for _ in range(int(n_specks))
    )


def _needle_heights(
    geometry: ScanGeometry,
    scene: Clutter,
    *,
    clutter: bool,
    specks: tuple[Sphere, ...],
    interfaces: SweepInterfaces,
    ct_w: np.ndarray,
    y_w_mm: Sequence[float],
    insertion_depth_mm: float,
    needle_length_mm: float,
) -> tuple[Clutter, float, float]:
    """The scene, and the heights (y, LPS mm) of the needles' tip and root: the tip
    ``insertion_depth_mm`` below the body's top (with ``skin_entry``, below the narrowed body's
    skin at the outermost needle), the root ``needle_length_mm`` above it or at the top of the
    field of view; InvalidInputError where the needles do not fit."""
    fov_h, _ = geometry.fov_mm
    _, cy = geometry.center_xy_mm
    body_top = scene.body_top_y_mm if scene.body_top_y_mm is not None else cy - 0.22 * fov_h
    tip_y = body_top + insertion_depth_mm
    if interfaces.skin_entry:
        if not clutter:
            raise InvalidInputError("needlect synth: --skin-entry needs the body (clutter)")
        scene = narrow_body(geometry, specks)
        skin = body_outline(scene)
        y_w0 = np.asarray(y_w_mm, dtype=np.float64)
        x_far = max(
            abs(float((ct_w @ np.array([0.0, v - 0.5 * (y_w0.min() + y_w0.max()), 0.0]))[0]))
            for v in y_w0
        )
        if x_far > 0.97 * skin.semi_axes_mm[0]:
            raise InvalidInputError(
                f"needlect synth: --skin-entry: the sweep's needles (to {x_far:.0f} mm from the "
                f"centre) leave the {2 * skin.semi_axes_mm[0]:.0f} mm wide body; use a larger "
                "field of view"
            )
        tip_y = skin_y(skin, skin.center_xy_mm[0] + x_far) + insertion_depth_mm
    fov_top = cy - 0.5 * fov_h
    root_y = max(tip_y - needle_length_mm, fov_top + 0.03 * fov_h)
    if root_y >= tip_y - 10.0:
        raise InvalidInputError(
            f"the needle does not fit in the field of view ({fov_h:.1f} mm tall): "
            f"tip at y={tip_y:.1f} mm, field of view from y={fov_top:.1f} mm"
        )
    return scene, tip_y, root_y


def _sweep_scans(
    rng: np.random.Generator,
    geometry: ScanGeometry,
    y_w: np.ndarray,
    ct_w: np.ndarray,
    *,
    z0_mm: float,
    tip_y: float,
    root_y: float,
    diameter_mm: float,
    extent_mm: float,
) -> list[PlannedScan]:
    """One scan per y_W: the vertical needle where the robot moved it, and the table at a random
    position (the slice holding the needle's midpoint at 0.35-0.65 of the stack's
    ``extent_mm``, so the slice phase differs per scan); InvalidInputError where a needle leaves
    the field of view."""
    _, fov_w = geometry.fov_mm
    cx, cy = geometry.center_xy_mm
    y_mid = 0.5 * (float(y_w.min()) + float(y_w.max()))
    down_ct = ct_w @ np.array([0.0, 0.0, -1.0])  # the needle points down: -Z_W
    x_half = 0.5 * fov_w - 2.0 * diameter_mm - 2.0
    tan_tilt = math.tan(math.radians(geometry.gantry_tilt_deg))
    scans: list[PlannedScan] = []
    for i, yw in enumerate(y_w):
        offset = ct_w @ np.array([0.0, float(yw) - y_mid, 0.0])
        x = cx + float(offset[0])
        z = z0_mm + float((ct_w @ np.array([0.0, float(yw), 0.0]))[2])
        if abs(x - cx) > x_half:
            raise InvalidInputError(
                f"at y_W = {yw:g} mm the needle (x = {x:.1f} mm) leaves the "
                f"{fov_w:.1f} mm field of view; use more columns or larger pixels"
            )
        needle = Needle(
            (float(x), float(tip_y), float(z)), (float(x), float(root_y), float(z)), diameter_mm
        )
        # table position: the slice whose plane holds the needle's midpoint lands at a random
        # fraction of the stack (so the slice phase differs per scan)
        y_needle_mid = 0.5 * (tip_y + root_y)
        z_plane_mid = z - (y_needle_mid - cy) * tan_tilt
        frac = float(rng.uniform(0.35, 0.65)) if geometry.n_slices > 1 else 0.0
        scan_geometry = replace(geometry, z_start_mm=float(z_plane_mid - frac * extent_mm))
        manifest: dict[str, ManifestValue] = {
            "y_w_mm": float(yw),
            "ideal_direction_ct": [float(v) for v in down_ct],
        }
        truth: dict[str, object] = {"y_w_mm": float(yw)}
        scans.append(PlannedScan(f"scan_{i:02d}", scan_geometry, (needle,), manifest, truth))
    return scans


def offset_sweep_plan(
    theta_r_deg: float = -10.08,
    *,
    rows: int = 512,
    cols: int = 512,
    pixel_mm: float = 0.8,
    thickness_mm: float = 2.5,
    spacing_mm: float | None = None,
    n_slices: int = 16,
    tilt_deg: float = 0.0,
    y_w_mm: Sequence[float] = DEFAULT_Y_W_MM,
    z0_mm: float = 0.0,
    gauge: int = 18,
    needle_length_mm: float = 120.0,
    insertion_depth_mm: float = 30.0,
    n_specks: int = 0,
    clutter: bool = True,
    seed: int = 0,
    interfaces: SweepInterfaces = NO_INTERFACES,
) -> ScanPlan:
    """Builds the paper's installation-offset sweep as a plan (see the module docstring).

    Raises
    ------
    InvalidInputError
        when the sweep leaves the field of view or a parameter is out of range.
    """
    from needlect.frames import ct_from_world

    if not -45.0 < theta_r_deg < 45.0:
        raise InvalidInputError(f"theta_r_deg must be within (-45, 45) degrees, got {theta_r_deg}")
    if len(y_w_mm) < 2:
        raise InvalidInputError("an offset sweep needs at least two y_W positions")
    spacing = float(spacing_mm if spacing_mm is not None else thickness_mm)
    base_geometry, diameter = sweep_stack(
        rows, cols, pixel_mm, thickness_mm, spacing, n_slices, tilt_deg, gauge
    )
    rng = np.random.default_rng(seed_int(seed, 1))
    specks = _draw_specks(rng, base_geometry, z0_mm, n_specks)
    scene = default_body(base_geometry, specks=specks) if clutter else Clutter()
    ct_w = ct_from_world(math.radians(theta_r_deg))
    scene, tip_y, root_y = _needle_heights(
        base_geometry,
        scene,
        clutter=clutter,
        specks=specks,
        interfaces=interfaces,
        ct_w=ct_w,
        y_w_mm=y_w_mm,
        insertion_depth_mm=insertion_depth_mm,
        needle_length_mm=needle_length_mm,
    )
    y_w = np.asarray(y_w_mm, dtype=np.float64)
    scans = _sweep_scans(
        rng,
        base_geometry,
        y_w,
        ct_w,
        z0_mm=z0_mm,
        tip_y=tip_y,
        root_y=root_y,
        diameter_mm=diameter,
        extent_mm=(n_slices - 1) * spacing,
    )
    if interfaces.any:
        scene, scans = with_interfaces(
            interfaces, scene, base_geometry, scans, ct_w, tip_y, seed_int(seed, 3)
        )
    params = {
        "theta_r_deg": float(theta_r_deg),
        "rows": rows,
        "cols": cols,
        "pixel_mm": float(pixel_mm),
        "thickness_mm": float(thickness_mm),
        "spacing_mm": spacing,
        "n_slices": int(n_slices),
        "tilt_deg": float(tilt_deg),
        "y_w_mm": [float(v) for v in y_w],
        "z0_mm": float(z0_mm),
        "gauge": int(gauge),
        "diameter_mm": diameter,
        "needle_length_mm": float(tip_y - root_y),
        "insertion_depth_mm": float(insertion_depth_mm),
        "n_specks": int(n_specks),
        "clutter": bool(clutter),
        "seed": int(seed),
        **({"interfaces": asdict(interfaces)} if interfaces.any else {}),
    }
    return ScanPlan(
        kind="offset-sweep",
        scans=tuple(scans),
        clutter=scene,
        truth={"theta_r_deg": float(theta_r_deg), "plan": params},
        description=f"needlect synthetic offset sweep, theta_r = {theta_r_deg:g} deg",
    )
