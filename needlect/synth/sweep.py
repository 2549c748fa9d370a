"""The offset sweep's scan plan (paper §IV.B, §V.A): :func:`offset_sweep_plan`, with the
interfaces its needle may cross (:class:`SweepInterfaces`).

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

Interfaces (:class:`SweepInterfaces`, all off by default)
---------------------------------------------------------
What a real needle crosses, as options of the sweep.  The body and the bone stay where they are
while the robot moves the needle, as in a real sweep:

* ``skin_entry``: the body's outline is narrowed to 0.43 of the field of view's width, so the
  sweep's needles (x from -100 to +100 mm) enter its flanks where the skin is inclined to them
  (up to ~55° on a 256 mm field of view); the tip lies ``insertion_depth_mm`` below the skin
  at the outermost needle (deeper at the others), the root in the air above.
* ``bone_crossing``: a rib (a bone rod, 5 mm radius, 1.2 mm cortex of 1500 HU around 300 HU)
  along the robot's travel, 8-14 mm above the tip, which every needle crosses.
* ``tip_in_bone``: a vertebral body (a bone rod of 14 mm radius along the travel) whose cortex
  every needle pierces, its tip 6 mm inside the cancellous core.
* ``crossing_metal``: two metal implants along z (6 mm rods) deep in the body on either side,
  whose streaks (rendered with ``--streaks``) cross the needles.
* ``wires``: an ECG lead (0.8 mm) lying on the skin along the travel 4 mm beside the needles'
  plane, a second lead along z on the skin between two needles, and three sternal cerclage
  loops (1 mm wire) between the central needles.
* ``stent``: a stent's mesh (10 mm radius, 0.4 mm struts) along z just beneath the tips.
* ``clips``: that many clips (5-10 mm long, 0.8 mm) 3-8 mm beside the needles' tissue parts.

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
from dataclasses import asdict, dataclass, replace

import numpy as np

from needlect.errors import InvalidInputError
from needlect.synth.phantom import (
    Clutter,
    Ellipse2D,
    Needle,
    Sphere,
    axis_segments,
    body_clutter,
    entry_angle_deg,
    gauge_diameter_mm,
)
from needlect.synth.scan_geometry import ScanGeometry
from needlect.synth.solids import Rod, bone_rod, clip_rod, loop_points, stent_rods, wire_rods
from needlect.synth.study import ManifestValue, PlannedScan, ScanPlan, seed_int

DEFAULT_Y_W_MM: tuple[float, ...] = tuple(float(v) for v in range(0, 201, 20))


@dataclass(frozen=True)
class SweepInterfaces:
    """The interfaces a sweep's needle crosses (see the module docstring); all off: today's
    phantom."""

    skin_entry: bool = False
    bone_crossing: bool = False
    tip_in_bone: bool = False
    crossing_metal: bool = False
    wires: bool = False
    stent: bool = False
    clips: int = 0

    @property
    def any(self) -> bool:
        return any(v for v in asdict(self).values())

    @property
    def label(self) -> str:
        """The options that are on, in short ("" for none): skin, rib, tip-in-bone, implants,
        wires, stent, clips N."""
        short = {
            "skin_entry": "skin",
            "bone_crossing": "rib",
            "tip_in_bone": "tip-in-bone",
            "crossing_metal": "implants",
            "wires": "wires",
            "stent": "stent",
        }
        on = [short[k] for k, v in asdict(self).items() if v and k in short]
        if self.clips:
            on.append(f"clips {self.clips}")
        return " ".join(on)


NO_INTERFACES = SweepInterfaces()

#: What :func:`interface_truth` counts as bone (the body's and the interfaces' names).
BONE_NAMES = frozenset(
    {
        "vertebral cortex",
        "vertebral core",
        "spinous process",
        "rib",
        "rib core",
        "vertebral body",
        "vertebral body core",
    }
)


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
    """The paper's installation-offset sweep as a plan (see the module docstring).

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
    try:
        base_geometry = ScanGeometry(
            rows=rows,
            cols=cols,
            pixel_mm=(pixel_mm, pixel_mm),
            slice_thickness_mm=thickness_mm,
            slice_spacing_mm=spacing,
            n_slices=n_slices,
            gantry_tilt_deg=tilt_deg,
        )
        diameter = gauge_diameter_mm(gauge)
    except ValueError as exc:
        raise InvalidInputError(f"needlect synth: {exc}") from exc
    theta = math.radians(theta_r_deg)
    rng = np.random.default_rng(seed_int(seed, 1))
    fov_h, fov_w = base_geometry.fov_mm
    cx, cy = base_geometry.center_xy_mm
    specks = tuple(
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
    scene = default_body(base_geometry, specks=specks) if clutter else Clutter()
    body_top = scene.body_top_y_mm if scene.body_top_y_mm is not None else cy - 0.22 * fov_h
    tip_y = body_top + insertion_depth_mm
    ct_w = ct_from_world(theta)
    if interfaces.skin_entry:
        if not clutter:
            raise InvalidInputError("needlect synth: --skin-entry needs the body (clutter)")
        scene = _narrow_body(base_geometry, specks)
        skin = _outline(scene)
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
        tip_y = _skin_y(skin, skin.center_xy_mm[0] + x_far) + insertion_depth_mm
    fov_top = cy - 0.5 * fov_h
    root_y = max(tip_y - needle_length_mm, fov_top + 0.03 * fov_h)
    if root_y >= tip_y - 10.0:
        raise InvalidInputError(
            f"the needle does not fit in the field of view ({fov_h:.1f} mm tall): "
            f"tip at y={tip_y:.1f} mm, field of view from y={fov_top:.1f} mm"
        )
    y_w = np.asarray(y_w_mm, dtype=np.float64)
    y_mid = 0.5 * (float(y_w.min()) + float(y_w.max()))
    down_ct = ct_w @ np.array([0.0, 0.0, -1.0])  # the needle points down: -Z_W
    x_half = 0.5 * fov_w - 2.0 * diameter - 2.0
    scans: list[PlannedScan] = []
    extent = (n_slices - 1) * spacing
    tan_tilt = math.tan(math.radians(tilt_deg))
    for i, yw in enumerate(y_w):
        offset = ct_w @ np.array([0.0, float(yw) - y_mid, 0.0])
        x = cx + float(offset[0])
        z = z0_mm + float((ct_w @ np.array([0.0, float(yw), 0.0]))[2])
        if abs(x - cx) > x_half:
            raise InvalidInputError(
                f"at y_W = {yw:g} mm the needle (x = {x:.1f} mm) leaves the "
                f"{fov_w:.1f} mm field of view; use more columns or larger pixels"
            )
        tip = np.array([x, tip_y, z])
        root = np.array([x, root_y, z])
        needle = Needle(
            (float(tip[0]), float(tip[1]), float(tip[2])),
            (float(root[0]), float(root[1]), float(root[2])),
            diameter,
        )
        # table position: the slice whose plane holds the needle's midpoint lands at a random
        # fraction of the stack (so the slice phase differs per scan)
        y_needle_mid = 0.5 * (tip_y + root_y)
        z_plane_mid = z - (y_needle_mid - cy) * tan_tilt
        frac = float(rng.uniform(0.35, 0.65)) if n_slices > 1 else 0.0
        geometry = replace(base_geometry, z_start_mm=float(z_plane_mid - frac * extent))
        name = f"scan_{i:02d}"
        manifest: dict[str, ManifestValue] = {
            "y_w_mm": float(yw),
            "ideal_direction_ct": [float(v) for v in down_ct],
        }
        truth: dict[str, object] = {"y_w_mm": float(yw)}
        scans.append(PlannedScan(name, geometry, (needle,), manifest, truth))
    if interfaces.any:
        scene, scans = _with_interfaces(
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


def _narrow_body(geometry: ScanGeometry, specks: tuple[Sphere, ...]) -> Clutter:
    """:func:`default_body` narrowed to 0.43 of the field of view's width (``skin_entry``)."""
    fov_h, fov_w = geometry.fov_mm
    cx, cy = geometry.center_xy_mm
    return body_clutter(
        (cx, cy + 0.05 * fov_h),
        0.43 * fov_w,
        0.27 * fov_h,
        fat_mm=min(15.0, 0.08 * fov_h),
        specks=specks,
    )


def _outline(scene: Clutter) -> Ellipse2D:
    """The body's outer outline (its skin): the first ellipse of :func:`body_clutter`."""
    first = scene.shapes[0] if scene.shapes else None
    if not isinstance(first, Ellipse2D):
        raise InvalidInputError("needlect synth: the interfaces need the body (clutter)")
    return first


def _skin_y(skin: Ellipse2D, x_mm: float) -> float:
    """y (LPS mm) of the body's top surface above ``x_mm`` (the outline's upper half)."""
    a, b = skin.semi_axes_mm
    u = min(abs(x_mm - skin.center_xy_mm[0]) / a, 1.0)
    return float(skin.center_xy_mm[1] - b * math.sqrt(1.0 - u * u))


def _with_interfaces(
    itf: SweepInterfaces,
    scene: Clutter,
    geometry: ScanGeometry,
    scans: list[PlannedScan],
    ct_w: np.ndarray,
    tip_y: float,
    seed: int,
) -> tuple[Clutter, list[PlannedScan]]:
    """The scene with the interfaces' solids, and the scans with their truth (module
    docstring)."""
    rng = np.random.default_rng(seed)
    skin = _outline(scene) if scene.shapes else None
    needles = [sc.needles[0] for sc in scans]
    xs = np.array([float(nd.tip[0]) for nd in needles])
    zs = np.array([float(nd.tip[2]) for nd in needles])
    order = np.argsort(xs)
    travel = ct_w @ np.array([0.0, 1.0, 0.0])  # the robot's y_W in CT (horizontal)
    across = np.array([-travel[2], 0.0, travel[0]])  # horizontal, across the needles' plane
    mid = np.array([float(xs.mean()), 0.0, float(zs.mean())])
    fov_h, fov_w = geometry.fov_mm
    reach = 0.75 * max(fov_w, fov_h)
    # z of the sweep's slices, and a reach beyond them that no slice sees (a tilted stack's
    # planes reach half the field of view's height further along z)
    z_first = min(float(sc.geometry.z_range_mm[0]) for sc in scans)
    z_last = max(float(sc.geometry.z_range_mm[1]) for sc in scans)
    z_lo, z_hi = z_first - fov_h, z_last + fov_h
    gaps = np.diff(xs[order])
    # midpoints between neighbouring needles (where thin metal lies beside them)
    between = [
        (
            float(0.5 * (xs[order][i] + xs[order][i + 1])),
            float(0.5 * (zs[order][i] + zs[order][i + 1])),
        )
        for i in range(len(xs) - 1)
    ]
    centre = int(np.argmin([abs(bx - mid[0]) for bx, _ in between])) if between else 0

    def along(y: float, y_end: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        a = mid + y * np.array([0.0, 1.0, 0.0]) - reach * travel
        b = mid + (y if y_end is None else y_end) * np.array([0.0, 1.0, 0.0]) + reach * travel
        return a, b

    solids: list[Rod] = []
    if itf.bone_crossing:
        solids.append(bone_rod(*along(tip_y - 14.0, tip_y - 8.0), 5.0, name="rib"))
    if itf.tip_in_bone:
        radius, cortex = 14.0, 1.2
        solids.append(
            bone_rod(
                *along(tip_y - 6.0 - cortex + radius),
                radius,
                cortex_mm=cortex,
                core_hu=250.0,
                name="vertebral body",
            )
        )
    if itf.crossing_metal:
        x_far = float(np.max(np.abs(xs - mid[0])))
        for sign in (-1.0, 1.0):
            x = float(mid[0] + sign * 0.5 * x_far)
            x = min(between, key=lambda bz: abs(bz[0] - x))[0] if between else x
            y = tip_y + 28.0
            solids.append(Rod((x, y, z_lo), (x, y, z_hi), 3.0, name="implant"))
    if itf.wires and skin is not None:
        a_skin = skin.semi_axes_mm[0]
        pts = []
        for t in np.linspace(-reach, reach, 241):
            p = mid + t * travel + 4.0 * across
            if abs(float(p[0]) - skin.center_xy_mm[0]) < 0.97 * a_skin:
                pts.append([float(p[0]), _skin_y(skin, float(p[0])) - 0.6, float(p[2])])
        if len(pts) >= 2:
            solids += wire_rods(pts, 0.8, name="ECG lead")
        if between:
            bx = between[min(len(between) - 1, centre + 2)][0]
            zz = np.linspace(z_lo, z_hi, 60)
            xx = bx + 3.0 * np.sin(zz / 25.0)
            lead = [
                [float(x), _skin_y(skin, float(x)) - 0.6, float(z)]
                for x, z in zip(xx, zz, strict=True)
            ]
            solids += wire_rods(lead, 0.8, name="ECG lead")
            bx, bz = between[centre]
            half = 0.3 * float(gaps[centre])
            for dz in (-15.0, 0.0, 15.0):
                loop = loop_points((bx, _skin_y(skin, bx) + 9.0, bz + dz), (half, 5.0))
                solids += wire_rods(loop, 1.0, name="cerclage wire")
    if itf.stent and between:
        bx, _ = between[max(0, centre - 1)]
        radius = min(6.0, 0.5 * float(gaps[max(0, centre - 1)]) - 3.0)
        y = tip_y - 25.0
        solids += stent_rods((bx, y, z_first - 12.0), (bx, y, z_last + 12.0), radius)
    for _ in range(int(itf.clips)):
        nd = needles[int(rng.integers(len(needles)))]
        lo = 0.2
        if skin is not None and (entry := entry_angle_deg(nd, skin)) is not None:
            lo = float(np.linalg.norm(entry[0] - nd.root)) / nd.length_mm + 0.05
        at = nd.root + float(rng.uniform(lo, 0.97)) * nd.length_mm * nd.direction
        off = rng.standard_normal(3)
        off -= float(off @ nd.direction) * nd.direction
        off /= float(np.linalg.norm(off))
        d = rng.standard_normal(3)  # across the offset: the clip passes no nearer than it
        d -= float(d @ off) * off
        solids.append(
            clip_rod(at + float(rng.uniform(3.0, 8.0)) * off, d, float(rng.uniform(5.0, 10.0)))
        )
    scene = replace(scene, solids=scene.solids + tuple(solids))
    return scene, [
        replace(sc, truth={**sc.truth, **interface_truth(sc.needles[0], scene)}) for sc in scans
    ]


def interface_truth(needle: Needle, scene: Clutter) -> dict[str, object]:
    """What the needle crosses (``axis_segments``, the length of it in air and in bone, the
    material at its tip) and where it enters the body (``entry_mm``, ``entry_angle_deg``)."""
    segments = axis_segments(needle, scene)

    out: dict[str, object] = {
        "axis_segments": [asdict(g) for g in segments],
        "length_in_air_mm": float(sum(g.length_mm for g in segments if g.name == "air")),
        "length_in_bone_mm": float(sum(g.length_mm for g in segments if g.name in BONE_NAMES)),
        "tip_in": segments[-1].name,
    }
    if scene.shapes and isinstance(scene.shapes[0], Ellipse2D):
        entry = entry_angle_deg(needle, scene.shapes[0])
        if entry is not None:
            out["entry_mm"] = [float(v) for v in entry[0]]
            out["entry_angle_deg"] = entry[1]
    return out
