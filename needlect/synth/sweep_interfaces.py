"""What an offset sweep's needle crosses (:class:`SweepInterfaces`, all off by default): the
solids added to the sweep's scene (:func:`with_interfaces`) and what the needle's axis passes
through (:func:`interface_truth`).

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
"""

from __future__ import annotations

import math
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
)
from needlect.synth.scan_geometry import ScanGeometry
from needlect.synth.solids import Rod, bone_rod, clip_rod, loop_points, stent_rods, wire_rods
from needlect.synth.study import PlannedScan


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


def narrow_body(geometry: ScanGeometry, specks: tuple[Sphere, ...]) -> Clutter:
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


def body_outline(scene: Clutter) -> Ellipse2D:
    """The body's outer outline (its skin): the first ellipse of :func:`body_clutter`."""
    first = scene.shapes[0] if scene.shapes else None
    if not isinstance(first, Ellipse2D):
        raise InvalidInputError("needlect synth: the interfaces need the body (clutter)")
    return first


def skin_y(skin: Ellipse2D, x_mm: float) -> float:
    """y (LPS mm) of the body's top surface above ``x_mm`` (the outline's upper half)."""
    a, b = skin.semi_axes_mm
    u = min(abs(x_mm - skin.center_xy_mm[0]) / a, 1.0)
    return float(skin.center_xy_mm[1] - b * math.sqrt(1.0 - u * u))


@dataclass(frozen=True)
class _SweepLayout:
    """Where a sweep's needles lie, for placing the interfaces beside them: their tips' x and z
    (in scan order), the robot's travel and the horizontal across the needles' plane (unit, in
    CT), the sweep's middle, how far a solid along the travel reaches, the z range the slices
    see and a wider one no slice sees, and the midpoints between neighbouring needles (by x)
    with their gaps and the one nearest the middle."""

    xs: np.ndarray
    zs: np.ndarray
    travel: np.ndarray
    across: np.ndarray
    mid: np.ndarray
    reach_mm: float
    z_first_mm: float
    z_last_mm: float
    z_lo_mm: float
    z_hi_mm: float
    gaps_mm: np.ndarray
    between: list[tuple[float, float]]
    centre: int

    def along(self, y: float, y_end: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The ends of a line along the travel through the middle, at height ``y`` (rising to
        ``y_end``), reaching beyond the field of view."""
        a = self.mid + y * np.array([0.0, 1.0, 0.0]) - self.reach_mm * self.travel
        b = (
            self.mid
            + (y if y_end is None else y_end) * np.array([0.0, 1.0, 0.0])
            + self.reach_mm * self.travel
        )
        return a, b


def _sweep_layout(
    geometry: ScanGeometry, scans: list[PlannedScan], ct_w: np.ndarray
) -> _SweepLayout:
    """Where the sweep's needles lie (:class:`_SweepLayout`)."""
    needles = [sc.needles[0] for sc in scans]
    xs = np.array([float(nd.tip[0]) for nd in needles])
    zs = np.array([float(nd.tip[2]) for nd in needles])
    order = np.argsort(xs)
    travel = ct_w @ np.array([0.0, 1.0, 0.0])  # the robot's y_W in CT (horizontal)
    across = np.array([-travel[2], 0.0, travel[0]])  # horizontal, across the needles' plane
    mid = np.array([float(xs.mean()), 0.0, float(zs.mean())])
    fov_h, fov_w = geometry.fov_mm
    # z of the sweep's slices, and a reach beyond them that no slice sees (a tilted stack's
    # planes reach half the field of view's height further along z)
    z_first = min(float(sc.geometry.z_range_mm[0]) for sc in scans)
    z_last = max(float(sc.geometry.z_range_mm[1]) for sc in scans)
    # midpoints between neighbouring needles (where thin metal lies beside them)
    between = [
        (
            float(0.5 * (xs[order][i] + xs[order][i + 1])),
            float(0.5 * (zs[order][i] + zs[order][i + 1])),
        )
        for i in range(len(xs) - 1)
    ]
    centre = int(np.argmin([abs(bx - mid[0]) for bx, _ in between])) if between else 0
    return _SweepLayout(
        xs,
        zs,
        travel,
        across,
        mid,
        0.75 * max(fov_w, fov_h),
        z_first,
        z_last,
        z_first - fov_h,
        z_last + fov_h,
        np.diff(xs[order]),
        between,
        centre,
    )


def _bone_and_implants(itf: SweepInterfaces, lay: _SweepLayout, tip_y: float) -> list[Rod]:
    """The rib the needles cross, the vertebral body their tips end in and the two implants
    deep in the body, as ``itf`` asks."""
    solids: list[Rod] = []
    if itf.bone_crossing:
        solids.append(bone_rod(*lay.along(tip_y - 14.0, tip_y - 8.0), 5.0, name="rib"))
    if itf.tip_in_bone:
        radius, cortex = 14.0, 1.2
        solids.append(
            bone_rod(
                *lay.along(tip_y - 6.0 - cortex + radius),
                radius,
                cortex_mm=cortex,
                core_hu=250.0,
                name="vertebral body",
            )
        )
    if itf.crossing_metal:
        x_far = float(np.max(np.abs(lay.xs - lay.mid[0])))
        for sign in (-1.0, 1.0):
            x = float(lay.mid[0] + sign * 0.5 * x_far)
            x = min(lay.between, key=lambda bz: abs(bz[0] - x))[0] if lay.between else x
            y = tip_y + 28.0
            solids.append(Rod((x, y, lay.z_lo_mm), (x, y, lay.z_hi_mm), 3.0, name="implant"))
    return solids


def _wires(lay: _SweepLayout, skin: Ellipse2D) -> list[Rod]:
    """An ECG lead on the skin along the travel beside the needles' plane, a second along z
    between two needles, and three cerclage loops between the central needles."""
    solids: list[Rod] = []
    a_skin = skin.semi_axes_mm[0]
    pts = []
    for t in np.linspace(-lay.reach_mm, lay.reach_mm, 241):
        p = lay.mid + t * lay.travel + 4.0 * lay.across
        if abs(float(p[0]) - skin.center_xy_mm[0]) < 0.97 * a_skin:
            pts.append([float(p[0]), skin_y(skin, float(p[0])) - 0.6, float(p[2])])
    if len(pts) >= 2:
        solids += wire_rods(pts, 0.8, name="ECG lead")
    if lay.between:
        bx = lay.between[min(len(lay.between) - 1, lay.centre + 2)][0]
        zz = np.linspace(lay.z_lo_mm, lay.z_hi_mm, 60)
        xx = bx + 3.0 * np.sin(zz / 25.0)
        lead = [
            [float(x), skin_y(skin, float(x)) - 0.6, float(z)] for x, z in zip(xx, zz, strict=True)
        ]
        solids += wire_rods(lead, 0.8, name="ECG lead")
        bx, bz = lay.between[lay.centre]
        half = 0.3 * float(lay.gaps_mm[lay.centre])
        for dz in (-15.0, 0.0, 15.0):
            loop = loop_points((bx, skin_y(skin, bx) + 9.0, bz + dz), (half, 5.0))
            solids += wire_rods(loop, 1.0, name="cerclage wire")
    return solids


def _draw_clips(
    rng: np.random.Generator, n: int, needles: list[Needle], skin: Ellipse2D | None
) -> list[Rod]:
    """Draws ``n`` clips, each 3-8 mm beside a needle's part in the body."""
    clips: list[Rod] = []
    for _ in range(int(n)):
        nd = needles[int(rng.integers(len(needles)))]
        lo = 0.2
        if skin is not None and (entry := entry_angle_deg(nd, skin)) is not None:
            lo = float(np.linalg.norm(entry[0] - nd.root)) / nd.length_mm + 0.05
        if lo >= 0.97:  # the needle enters the body at its tip: the clip beside the tip
            lo = 0.96
        at = nd.root + float(rng.uniform(lo, 0.97)) * nd.length_mm * nd.direction
        off = rng.standard_normal(3)
        off -= float(off @ nd.direction) * nd.direction
        off /= float(np.linalg.norm(off))
        d = rng.standard_normal(3)  # across the offset: the clip passes no nearer than it
        d -= float(d @ off) * off
        clips.append(
            clip_rod(at + float(rng.uniform(3.0, 8.0)) * off, d, float(rng.uniform(5.0, 10.0)))
        )
    return clips


def with_interfaces(
    itf: SweepInterfaces,
    scene: Clutter,
    geometry: ScanGeometry,
    scans: list[PlannedScan],
    ct_w: np.ndarray,
    tip_y: float,
    seed: int,
) -> tuple[Clutter, list[PlannedScan]]:
    """Adds the interfaces' solids to the scene, and their truth to the scans (module
    docstring)."""
    rng = np.random.default_rng(seed)
    skin = body_outline(scene) if scene.shapes else None
    lay = _sweep_layout(geometry, scans, ct_w)
    solids = _bone_and_implants(itf, lay, tip_y)
    if itf.wires and skin is not None:
        solids += _wires(lay, skin)
    if itf.stent and lay.between:
        bx, _ = lay.between[max(0, lay.centre - 1)]
        radius = min(6.0, 0.5 * float(lay.gaps_mm[max(0, lay.centre - 1)]) - 3.0)
        y = tip_y - 25.0
        solids += stent_rods((bx, y, lay.z_first_mm - 12.0), (bx, y, lay.z_last_mm + 12.0), radius)
    solids += _draw_clips(rng, itf.clips, [sc.needles[0] for sc in scans], skin)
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
